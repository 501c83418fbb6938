"""`swarmnav bench e2e`: setpoint latency through every process beside the transport floor, and each one's CPU.

Simulated vehicles stream LOCAL_POSITION_NED over UDP in real time; the bridges (one per vehicle, or one for all,
bridge/host_bridge.py) and the runtime run as separate processes over real Zenoh (mutual TLS, signed MAVLink, as
`swarmnav sil`); the runtime ticks as soon as every vehicle has reported (telemetry trigger), so the figure is the
pipeline, not a tick period. Latency is measured at the vehicles: from the datagram with a LOCAL_POSITION_NED leaving
to the setpoint that echoes its time_boot_ms arriving in that vehicle's socket (the kernel's receive time: one thread
serves every simulated vehicle, and when it reads a vehicle's socket is the simulator's business, reported apart as
``host_read_delay_mean_us``).

The floor is the same run with an echo in the runtime's place (``python -m swarmnav.sim_hil.bench_e2e --echo``):
the same MAVLink/UDP and Zenoh hops, the same processes and keys, and a setpoint published for each state the
moment it arrives (in Zenoh's callback, as zenoh-python's z_pong). What the loop spends above it is the runtime's:
waiting for the round's last vehicle, the tick, the hand-over between threads.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import numpy as np

from swarmnav.runtime.benchmark import latency_stats_us
from swarmnav.sim_hil.scenario import EVALUATION_SEED_START
from swarmnav.sim_hil.sil import DEFAULT_POLICY, SilHarness


def _run(policy, uavs: int, rate_hz: float, obstacles: int | None, bridges: str, runtime: str, seed: int) -> dict:
    harness = SilHarness(policy or DEFAULT_POLICY, "hard", episodes=1, seed=seed, clock="realtime", uavs=uavs,
                         obstacles=obstacles, progress=False, trigger="telemetry", position_rate_hz=rate_hz,
                         bridges=bridges, runtime=runtime)  # fmt: skip
    report = harness.run()
    per_vehicle = report.counters["vehicles"]["per_vehicle"]
    return {
        "latency_s": harness.latency_s,
        "wall_s": report.wall_s,
        "cpu_s": harness.cpu_s,
        "lockstep_timeouts": report.counters["vehicles"]["lockstep_timeouts"],
        "late_steps": report.counters["vehicles"]["late_steps"],
        "median_by_vehicle_s": report.counters["vehicles"]["latency_median_by_vehicle_s"],
        "read_delay_us": sum(v.get("setpoint_read_delay_us", 0) for v in per_vehicle),
        "setpoints_timed": sum(v.get("setpoints_timed", 0) for v in per_vehicle),
    }


def _pooled(runs: list[dict]) -> dict:
    """The runs' figures together: latency over every sample, CPU over the total wall time, per-vehicle medians."""
    wall = sum(r["wall_s"] for r in runs)
    cpu: dict[str, float] = {}
    for r in runs:
        for name, s in r["cpu_s"].items():
            cpu[name] = cpu.get(name, 0.0) + 100.0 * s / wall
    bridge_cpu = [v for k, v in cpu.items() if k.startswith("bridge")]
    by_vehicle = np.array([[np.nan if x is None else x for x in r["median_by_vehicle_s"]] for r in runs], dtype=float)
    return {
        "latency": latency_stats_us([x for r in runs for x in r["latency_s"]]),
        "wall_s": wall,
        "bridge_processes": len(bridge_cpu),
        "cpu_pct_of_one_core": {
            "vehicles_process": cpu.get("vehicles", 0.0),
            "runtime": sum(v for k, v in cpu.items() if k.startswith("runtime")),
            "bridge_mean": sum(bridge_cpu) / max(len(bridge_cpu), 1),
            "bridge_max": max(bridge_cpu, default=0.0),
            "bridges_total": sum(bridge_cpu),
        },
        "lockstep_timeouts": sum(r["lockstep_timeouts"] for r in runs),
        "late_steps": sum(r["late_steps"] for r in runs),
        "median_by_vehicle_us": [round(float(x) * 1e6, 1) for x in np.nanmedian(by_vehicle, axis=0)],
        "host_read_delay_mean_us": sum(r["read_delay_us"] for r in runs) / max(sum(r["setpoints_timed"] for r in runs), 1),
    }


def bench_e2e(policy: str | None = None, uavs: int = 5, rate_hz: float = 50.0, episodes: int = 2,
              obstacles: int | None = None, bridges: str = "auto") -> dict:  # fmt: skip
    """The floor (echo) and the loop (the policy) in this one call, same vehicles, bridges and keys, alternating
    one episode of each ``episodes`` times (so that a change in the machine's load falls on both alike)."""
    floors, loops = [], []
    for i in range(episodes):
        seed = EVALUATION_SEED_START + i
        floors.append(_run(policy, uavs, rate_hz, obstacles, bridges, "echo", seed))
        loops.append(_run(policy, uavs, rate_hz, obstacles, bridges, "policy", seed))
    floor, loop = _pooled(floors), _pooled(loops)
    above = {f"{k}_above_floor_us": loop["latency"][f"{k}_us"] - floor["latency"][f"{k}_us"] for k in ("median", "p99")}
    return {
        "uavs": uavs,
        "position_rate_hz": rate_hz,
        "episodes": episodes,
        "bridge_processes": loop["bridge_processes"],
        "floor": floor["latency"],
        "latency": loop["latency"],
        **above,
        "wall_s": loop["wall_s"],
        "cpu_pct_of_one_core": loop["cpu_pct_of_one_core"],
        "floor_cpu_pct_of_one_core": floor["cpu_pct_of_one_core"],
        "lockstep_timeouts": loop["lockstep_timeouts"],
        "late_steps": loop["late_steps"],
        # where the time above the floor goes, per vehicle in the order the vehicles send their states
        "floor_median_by_vehicle_us": floor["median_by_vehicle_us"],
        "latency_median_by_vehicle_us": loop["median_by_vehicle_us"],
        # after a setpoint's arrival (where latency ends), how long it waited for the one thread serving every
        # simulated vehicle of the host to read it: the simulator's, not the transport's
        "floor_host_read_delay_mean_us": floor["host_read_delay_mean_us"],
        "host_read_delay_mean_us": loop["host_read_delay_mean_us"],
    }


# -- the echo: the runtime's place, no runtime ---------------------------------------------------
def run_echo(swarm: str, zenoh_port: int | None, keys: str | None) -> int:
    """Answer every vehicle's telemetry with a zero-acceleration setpoint echoing its time_boot_ms, from Zenoh's
    callback; acknowledge every mission as the swarm runtime does. Until SIGTERM/SIGINT; prints its counters."""
    import zenoh

    from swarmnav.runtime import wire
    from swarmnav.runtime.keys import SWARM_RUNTIME
    from swarmnav.runtime.zenoh_session import open_session

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    session = open_session(None, zenoh_port, keys=keys, node=SWARM_RUNTIME if keys else None)
    block = zenoh.CongestionControl.BLOCK
    publishers: dict[int, object] = {}
    seq = {"n": 0}
    lock = threading.Lock()  # Zenoh may call back from several threads: one seq per setpoint, rising per vehicle
    counters = {"setpoints_sent": 0, "telemetry_rejected": 0, "missions_acked": 0}
    ack = session.declare_publisher(wire.mission_ack_key(swarm, wire.runtime_name(None)), congestion_control=block,
                                    encoding=wire.ENCODING_MISSION_ACK)  # fmt: skip

    def on_telemetry(sample) -> None:
        try:
            t = wire.decode_telemetry(sample.payload.to_bytes())
        except wire.WireError:
            counters["telemetry_rejected"] += 1
            return
        with lock:
            pub = publishers.get(t.vehicle)
            if pub is None:
                pub = publishers[t.vehicle] = session.declare_publisher(
                    wire.key(swarm, t.vehicle, "setpoint"), congestion_control=block, encoding=wire.ENCODING_SETPOINT
                )
            seq["n"] += 1
            setpoint = wire.Setpoint(t.vehicle, seq["n"], time.time_ns(), t.t_boot_ms, (0.0, 0.0, 0.0))
            pub.put(wire.encode_setpoint(setpoint))
            counters["setpoints_sent"] += 1

    def on_mission(sample) -> None:
        try:
            scenario = json.loads(sample.payload.to_bytes()).get("scenario", {})
        except ValueError:
            return
        ack.put(json.dumps(scenario))
        counters["missions_acked"] += 1

    subs = [session.declare_subscriber(wire.key(swarm, "*", "telemetry"), on_telemetry),
            session.declare_subscriber(wire.mission_key(swarm), on_mission)]  # fmt: skip
    try:
        stop.wait()
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()
        print(f"echo counters: {json.dumps(counters)}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="bench e2e's echo: the transport floor's stand-in for the runtime")
    p.add_argument("--echo", action="store_true", required=True)
    p.add_argument("--swarm", required=True)
    p.add_argument("--zenoh-port", type=int, default=None)
    p.add_argument("--keys", default=None, help="the swarm's keys: join as runtime-swarm")
    args = p.parse_args(argv)
    return run_echo(args.swarm, args.zenoh_port, args.keys)


if __name__ == "__main__":
    sys.exit(main())
