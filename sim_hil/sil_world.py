"""The SIL harness's vehicles process: the simulated swarm, plus the mission of each episode on Zenoh.

Runs `SimulatedSwarm` and, before every episode's first state goes out, publishes that
episode's mission on `swarmnav/<swarm>/mission` and waits until every runtime named in
``--runtimes`` has acknowledged it (so no setpoint of the new episode is computed against
the old map). Writes one JSON line per event on stdout for the harness:

    {"event": "episode", "index": i, "result": {...EpisodeResult.to_json()...}}
    {"event": "done", "latency_s": [...], "vehicles": [...], "lockstep_timeouts": n, "trajectories": "PATH.npz"}
    {"event": "error", "message": "..."}

Started by `swarmnav sil`; run `python -m swarmnav.sim_hil.sil_world --help` to use it alone.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from dataclasses import asdict

import numpy as np

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.limits import load_limits
from swarmnav.runtime.wire import ENCODING_MISSION, mission_ack_key, mission_key
from swarmnav.runtime.zenoh_session import open_session
from swarmnav.sim_hil.metrics import EpisodeResult
from swarmnav.sim_hil.scenario import OBSTACLE_PLACEMENTS, scenario_config
from swarmnav.sim_hil.vehicles import EpisodeStart, SimulatedSwarm, load_signing_keys


def _emit(payload: dict) -> None:
    sys.stdout.write(json.dumps(payload, separators=(",", ":")) + "\n")
    sys.stdout.flush()


class MissionAnnouncer:
    """Publish each episode's mission and block until every named runtime acknowledged it."""

    def __init__(self, session, swarm: str, runtimes: list[str], timeout_s: float) -> None:
        self.session, self.swarm, self.timeout_s = session, swarm, timeout_s
        self._acks: dict[str, dict] = {}
        self._cond = threading.Condition()
        self._subs = [session.declare_subscriber(mission_ack_key(swarm, name), self._on_ack(name)) for name in runtimes]
        self.runtimes = runtimes

    def _on_ack(self, name: str):
        def handler(sample) -> None:
            try:
                scenario = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            with self._cond:
                self._acks[name] = scenario
                self._cond.notify_all()

        return handler

    def announce(self, start: EpisodeStart) -> None:
        want = start.mission.get("scenario", {})
        payload = json.dumps(start.mission)
        deadline = time.monotonic() + self.timeout_s
        next_publish = 0.0
        with self._cond:
            while not all(self._acks.get(name) == want for name in self.runtimes):
                now = time.monotonic()
                if now >= deadline:
                    missing = [n for n in self.runtimes if self._acks.get(n) != want]
                    raise SwarmnavError(f"runtime(s) {missing} did not acknowledge episode {start.index}'s mission "
                                        f"within {self.timeout_s:g} s")  # fmt: skip
                if now >= next_publish:  # re-publish until acknowledged: a runtime may join late
                    self.session.put(mission_key(self.swarm), payload, encoding=ENCODING_MISSION)
                    next_publish = now + 0.5
                self._cond.wait(timeout=0.05)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="hard")
    p.add_argument("--uavs", type=int, default=None)
    p.add_argument("--obstacles", type=int, default=None)
    p.add_argument("--placement", choices=OBSTACLE_PLACEMENTS, default=None)
    p.add_argument("--seed", type=int, default=1_000_000)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--swarm", default="sil")
    p.add_argument("--runtimes", nargs="+", required=True, help="names of the runtimes that must acknowledge missions")
    p.add_argument("--zenoh-port", type=int, default=None)
    p.add_argument("--zenoh-config", default=None, help="json5 Zenoh config (default: the loopback mesh on --zenoh-port)")
    p.add_argument("--vehicle-port-base", type=int, default=14580)
    p.add_argument("--gcs-port-base", type=int, default=14540)
    p.add_argument("--connect-timeout", type=float, default=60.0, help="s for every vehicle to be armed in OFFBOARD")
    p.add_argument("--trajectories", required=True, help="where to save every episode's trajectory (.npz)")
    p.add_argument("--position-rate", type=float, default=50.0, help="LOCAL_POSITION_NED rate, Hz (realtime)")
    p.add_argument("--limits", default=None, help="the vehicles' envelope (limits file, runtime/limits.py)")
    p.add_argument("--keys", default=None, help="the swarm's keys: publish missions as its mission node, sign each "
                   "vehicle's MAVLink with its link's key (docs/SECURITY.md)")  # fmt: skip
    args = p.parse_args(argv)

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(args.zenoh_config, args.zenoh_port, keys=args.keys, node="mission" if args.keys else None)
    announcer = MissionAnnouncer(session, args.swarm, args.runtimes, timeout_s=30.0)

    def on_end(result: EpisodeResult) -> None:
        _emit({"event": "episode", "index": len(swarm.results), "result": result.to_json()})

    # The harness: episodes from the scenario's starts in the air; on the lockstep clock episode 0 waits until every
    # vehicle is armed in OFFBOARD, so that all start together as in training.
    config = scenario_config(args.scenario, args.uavs, args.obstacles, args.placement)
    swarm = SimulatedSwarm(
        config, seed=args.seed, clock=args.clock,
        episodes=args.episodes, start="air", limits=load_limits(args.limits), start_when_offboard=args.clock == "lockstep",
        position_rate_hz=args.position_rate, vehicle_port_base=args.vehicle_port_base, gcs_port_base=args.gcs_port_base,
        swarm=args.swarm, on_episode_start=announcer.announce, on_episode_end=on_end,
        signing_keys=None if args.keys is None else load_signing_keys(args.keys, config.n_uavs),
    )  # fmt: skip
    code = 0
    try:
        swarm.start()
        t0 = time.monotonic()
        while not swarm.wait(0.2):
            if stop.is_set():
                code = 130
                break
            if not swarm.all_offboard_once and time.monotonic() - t0 > args.connect_timeout:
                modes = ", ".join(f"{s.system_id}: {'armed' if s.armed else 'disarmed'} {s.mode}" for s in swarm.vehicle_status())
                raise SwarmnavError(f"not every vehicle was armed in OFFBOARD within {args.connect_timeout:g} s ({modes})")
        trajectories = swarm.trajectories
        np.savez_compressed(args.trajectories, *trajectories)
        latencies = [s for link in swarm.links for s in link.latencies_s]
        _emit({
            "event": "done",
            "latency_s": [round(x, 7) for x in latencies],
            # per vehicle, in the order the vehicles send their states each step: how long a state waits for the
            # round's last one shows as the first vehicles' latency above the last's (docs/BENCHMARKS.md, e2e)
            "latency_median_by_vehicle_s": [round(float(np.median(link.latencies_s)), 7) if link.latencies_s else None
                                            for link in swarm.links],
            "vehicles": [asdict(s) for s in swarm.vehicle_stats()],
            "lockstep_timeouts": swarm.lockstep_timeouts,
            "late_steps": swarm.late_steps,
            "trajectories": args.trajectories,
        })  # fmt: skip
    except SwarmnavError as exc:
        _emit({"event": "error", "message": str(exc)})
        code = 2
    except Exception as exc:  # report anything else on the protocol too, then fail
        _emit({"event": "error", "message": f"{type(exc).__name__}: {exc}"})
        code = 1
    finally:
        try:
            swarm.close()
        except Exception as exc:
            _emit({"event": "error", "message": f"vehicles failed: {type(exc).__name__}: {exc}"})
            code = code or 1
        announcer.close()
        session.close()
    return code


if __name__ == "__main__":
    sys.exit(main())
