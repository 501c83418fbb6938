"""`swarmnav sil`: fly an exported actor through real MAVLink and Zenoh against simulated vehicles.

Separate processes, as they would run on a real swarm, talking real UDP MAVLink and real
Zenoh on loopback:

    sil_world (simulated PX4 vehicles + mission per episode)  <-MAVLink->  bridge x N  <-Zenoh->  runtime (1 or N)

Each episode is a fresh scenario (seed + i). The report has the paper's four metrics (the
same metric code and JSON keys as `swarmnav eval`), the setpoint latency measured at the
vehicles (LOCAL_POSITION_NED sent -> the setpoint echoing its time_boot_ms received) and every
process's counters. Every process is shut down on success, failure, SIGINT and SIGTERM alike; a
run whose process died, whose vehicles never connected or that a signal stopped exits non-zero.
Nothing finished is lost: the results JSON is rewritten (atomically) as episodes finish, and on
a stop or a failure it holds every finished episode with ``"interrupted": true``.

The harness also keeps the swarm's current mission (runtime/mission_store.py): a runtime that
starts late or again asks it for the episode being flown.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swarmnav.bridge.mavlink_bridge import MIN_SETPOINT_RATE_HZ
from swarmnav.policies import shipped_policy
from swarmnav.runtime.benchmark import latency_stats_us
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.limits import load_limits, write_limits
from swarmnav.runtime.mission import make_mission, write_mission
from swarmnav.runtime.mission_store import MissionStore
from swarmnav.runtime.reports import write_report_json
from swarmnav.runtime.stopping import stop_on_signals
from swarmnav.runtime.zenoh_session import open_session
from swarmnav.sim_hil.metrics import EpisodeResult, summarise, summary_lines
from swarmnav.sim_hil.scenario import generate_scenario, scenario_config

# The policy flown by default, installed with the package (policies/__init__.py; docs/RESULTS.md has its figures).
DEFAULT_POLICY = shipped_policy()
_SHUTDOWN_S = 5.0
# Lockstep: the runtime waits this long for every vehicle's state of a world step before it ticks on what it
# has (a partial round). The world stands still meanwhile, and the bridges' silence limit counts the
# vehicles' clock, so waiting costs only wall time; a loaded machine can take more than one 0.1 s tick.
LOCKSTEP_ROUND_TIMEOUT_S = 0.4
PROGRESS_WRITE_S = 5.0  # the results JSON is rewritten at most this often while episodes finish
# From this many UAVs on, `bridges="auto"` serves the vehicles from host bridges (bridge/host_bridge.py) of
# HOST_BRIDGE_VEHICLES each instead of one process per vehicle as onboard. Chosen by `swarmnav bench e2e`
# (docs/BRIDGE.md, docs/BENCHMARKS.md e2e): 50 bridge processes cost 139 % of a core on this 2-core machine; one
# process for all 50 got too small a share of the cores beside a training job and fell seconds behind; five of ten
# kept up. At 5 UAVs both forms are within the noise, so a small swarm flies as onboard.
HOST_BRIDGE_FROM_UAVS = 10
HOST_BRIDGE_VEHICLES = 10
BRIDGES = ("auto", "per-vehicle", "host")
SETPOINT_RATE_HZ = MIN_SETPOINT_RATE_HZ  # the bridges' re-send rate, either clock (see _run)
RUNTIMES = ("policy", "echo")  # echo: bench_e2e's transport floor, a setpoint for each state at once


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _free_udp_block(n: int, tries: int = 50) -> int:
    """A base port with n consecutive free UDP ports (for vehicles or bridges)."""
    rng = np.random.default_rng()
    for _ in range(tries):
        base = int(rng.integers(20000, 60000 - n))
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise SwarmnavError(f"no block of {n} free UDP ports found on loopback")


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path

    def tail(self, lines: int = 6) -> str:
        try:
            text = self.log.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join("    " + line for line in text[-lines:])


@dataclass
class SilReport:
    summary: dict  # empty when no episode finished
    episodes: list[EpisodeResult]
    latency: dict
    counters: dict = field(default_factory=dict)
    wall_s: float = 0.0
    interrupted: bool = False  # stopped (a signal, `stop()`) before every requested episode finished


class SilHarness:
    def __init__(
        self,
        policy: str | Path | None = None,
        scenario: str = "hard",
        episodes: int = 10,
        seed: int = 1_000_000,
        clock: str = "lockstep",
        deployment: str = "swarm",
        uavs: int | None = None,
        obstacles: int | None = None,
        work_dir: str | Path | None = None,
        progress: bool = True,
        geofence: bool = True,
        trigger: str | None = None,
        position_rate_hz: float = 50.0,
        placement: str | None = None,
        limits_path: str | Path | None = None,
        on_episode: Callable[[list[EpisodeResult]], None] | None = None,
        secure: bool = True,
        shield: str = "off",
        bridges: str = "auto",
        runtime: str = "policy",
    ) -> None:
        self.policy = Path(policy) if policy else DEFAULT_POLICY
        if not self.policy.is_file():
            raise SwarmnavError(f"{self.policy}: no such exported actor (pass --policy PATH.onnx)")
        if clock not in ("lockstep", "realtime"):
            raise SwarmnavError(f"unknown clock {clock!r}: lockstep or realtime")
        if deployment not in ("swarm", "per-vehicle"):
            raise SwarmnavError(f"unknown deployment {deployment!r}: swarm or per-vehicle")
        if episodes < 1:
            raise SwarmnavError(f"--episodes must be at least 1, got {episodes}")
        if bridges not in BRIDGES:
            raise SwarmnavError(f"unknown bridges {bridges!r}: {', '.join(BRIDGES)}")
        if runtime not in RUNTIMES or (runtime == "echo" and deployment != "swarm"):
            raise SwarmnavError(f"runtime {runtime!r} ({deployment}): policy, or echo with the swarm deployment")
        from swarmnav.runtime.actor import OnnxActor

        self.limits_path = None if limits_path is None else Path(limits_path)
        OnnxActor(self.policy, limits=load_limits(self.limits_path))  # refuse a bad model or limits before starting anything
        self.config = scenario_config(scenario, uavs, obstacles, placement)
        self.host_bridge = bridges == "host" or (bridges == "auto" and self.config.n_uavs >= HOST_BRIDGE_FROM_UAVS)
        self.runtime = runtime
        self.episodes, self.seed, self.clock, self.deployment = episodes, seed, clock, deployment
        self.progress = progress
        self.geofence = geofence
        self.shield = shield  # the runtime's safety shield (fly --shield); "off" flies the policy alone, as eval
        self.trigger = trigger or ("telemetry" if clock == "lockstep" else "timer")
        self.position_rate_hz = position_rate_hz
        self.cpu_s: dict[str, float] = {}
        self.latency_s: list[float] = []  # every setpoint latency the vehicles measured (s)
        self.work_dir = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix="swarmnav-sil-"))
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.swarm = f"sil{os.getpid()}"
        self.secure = secure  # fresh keys for every run (docs/SECURITY.md): every process a node of the swarm
        self.keys_dir: Path | None = None
        self.children: list[Child] = []
        self.results: list[EpisodeResult] = []  # the episodes finished so far, in the order they finished
        self.on_episode = on_episode
        self._stop = threading.Event()

    def stop(self) -> None:
        """End the run where it stands (signal-safe): `run` stops every process and returns what finished."""
        self._stop.set()

    # -- processes -----------------------------------------------------------------------------
    def _spawn(self, name: str, argv: list[str], stdout=None) -> Child:
        log = self.work_dir / f"{name}.log"
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
        with log.open("w") as log_file:
            proc = subprocess.Popen(
                [sys.executable, *argv], stdout=stdout if stdout is not None else log_file, stderr=log_file,
                stdin=subprocess.DEVNULL, env=env, start_new_session=True,
            )  # fmt: skip
        child = Child(name, proc, log)
        self.children.append(child)
        return child

    def _shutdown(self) -> None:
        # SIGTERM, which every child treats as SIGINT: the vehicles process still reports what it finished
        for child in self.children:
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + _SHUTDOWN_S
        for child in self.children:
            try:
                child.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait()

    def _envelope_args(self) -> list[str]:
        """`--limits FILE` for the bridges and the vehicles: the operator's file. Without the geofence (a step-by-step
        comparison with `swarmnav eval`, whose world has none) their fence is widened too; every other limit stays."""
        if self.geofence:
            return [] if self.limits_path is None else ["--limits", str(self.limits_path)]
        limits = load_limits(self.limits_path)
        unfenced = dataclasses.replace(limits, geofence_min_m=(-1000.0,) * 3, geofence_max_m=(1000.0,) * 3,
                                       min_altitude_m=-1000.0)  # fmt: skip
        return ["--limits", str(write_limits(unfenced, self.work_dir / "limits-no-geofence.json"))]

    def _cpu_times(self) -> dict[str, float]:
        """CPU seconds (user + system) each child has used so far."""
        import psutil

        out = {}
        for child in self.children:
            try:
                t = psutil.Process(child.proc.pid).cpu_times()
                out[child.name] = t.user + t.system
            except psutil.Error:
                pass
        return out

    def _died(self) -> Child | None:
        for child in self.children:
            if child.proc.poll() is not None and child.name != "vehicles":
                return child
        return None

    # -- the run -------------------------------------------------------------------------------
    def run(self) -> SilReport:
        n = self.config.n_uavs
        zenoh_port = _free_port()
        if self.secure:
            from swarmnav.runtime.keys import init_keys

            folder = Path(tempfile.mkdtemp(prefix="keys-", dir=self.work_dir))
            self.keys_dir = init_keys(
                folder, swarm=self.swarm, vehicles=list(range(1, n + 1)), host_bridge=self.host_bridge
            ).folder
        node = {"keys": self.keys_dir, "node": "mission"} if self.keys_dir is not None else {}
        # The harness opens the swarm's Zenoh hub first and holds it for the whole run, with the mission store:
        # a runtime that dies and starts again finds both.
        session = open_session(port=zenoh_port, **node)
        store = MissionStore(session, self.swarm)
        try:
            return self._run(n, zenoh_port)
        finally:
            store.close()
            session.close()

    def _run(self, n: int, zenoh_port: int) -> SilReport:
        vehicle_base, gcs_base = _free_udp_block(n), _free_udp_block(n)
        first = generate_scenario(self.config, self.seed)
        mission_path = self.work_dir / "mission.json"
        write_mission(make_mission(first.starts, first.targets, first.obstacles, swarm=self.swarm,
                                   arena_size_m=self.config.arena_size_m, uav_radius_m=self.config.uav_radius_m,
                                   obstacle_radius_m=self.config.obstacle_radius_m,
                                   sensor_range_m=self.config.sensor_range_m,
                                   scenario={"name": self.config.scenario, "seed": self.seed}), mission_path)  # fmt: skip
        trigger = self.trigger
        fly = ["-m", "swarmnav.cli", "fly", "--onnx", str(self.policy), "--mission", str(mission_path),
               "--trigger", trigger, "--zenoh-port", str(zenoh_port), "--shield", self.shield]  # fmt: skip
        fly += [] if self.geofence else ["--no-geofence"]
        if self.limits_path is not None:
            fly += ["--limits", str(self.limits_path)]
        keys = [] if self.keys_dir is None else ["--keys", str(self.keys_dir)]
        fly += keys
        if trigger == "telemetry" and self.clock == "lockstep":
            fly += ["--round-timeout", str(LOCKSTEP_ROUND_TIMEOUT_S)]
        if self.runtime == "echo":
            runtimes = ["swarm"]
            self._spawn("runtime", ["-m", "swarmnav.sim_hil.bench_e2e", "--echo", "--swarm", self.swarm,
                                    "--zenoh-port", str(zenoh_port), *keys])  # fmt: skip
        elif self.deployment == "swarm":
            runtimes = ["swarm"]
            self._spawn("runtime", fly + ["--swarm"])
        else:
            runtimes = [f"vehicle{i + 1}" for i in range(n)]
            for i in range(n):
                self._spawn(f"runtime{i + 1}", fly + ["--vehicle", str(i + 1)])
        # The bridges and the vehicles enforce the same envelope as the runtime, with the same stream rate asked for;
        # at the end the harness stops everything, so a bridge leaves its vehicle holding rather than landing it.
        envelope = self._envelope_args()
        rate = ["--telemetry-rate", str(min(self.position_rate_hz, 250.0)), "--on-exit", "hold"]
        # A bridge re-sends the latest setpoint when no new one came for a period: PX4's offboard keep-alive. Lockstep:
        # it does so on the wall clock while the world waits for a step, which the vehicles' clock does not count; at
        # 50 vehicles those copies were most of the setpoints the one vehicles process parsed (it fell behind its
        # streams and every bridge held its vehicle). Realtime: the runtime answers every state (20-50 Hz), and at the
        # default 20 Hz the re-sends raced the answers of a 20 Hz stream, copies the vehicles parsed and the bridges
        # framed and signed for nothing. The fewest a bridge sends, on both clocks.
        rate += ["--setpoint-rate", str(SETPOINT_RATE_HZ)]
        for first in range(1, n + 1, HOST_BRIDGE_VEHICLES) if self.host_bridge else ():
            last = min(n, first + HOST_BRIDGE_VEHICLES - 1)
            self._spawn(f"bridge{first}-{last}", [
                "-m", "swarmnav.cli", "bridge", "--vehicles", f"{first}-{last}", "--swarm", self.swarm,
                "--mavlink-port-base", str(gcs_base), "--zenoh-port", str(zenoh_port), *rate, *envelope, *keys,
            ])  # fmt: skip
        for i in range(0 if self.host_bridge else n):
            self._spawn(f"bridge{i + 1}", [
                "-m", "swarmnav.cli", "bridge", "--vehicle", str(i + 1), "--swarm", self.swarm,
                "--mavlink", f"udpin:127.0.0.1:{gcs_base + i}", "--zenoh-port", str(zenoh_port), *rate, *envelope,
                *keys,
            ])  # fmt: skip
        trajectories = self.work_dir / "trajectories.npz"
        world = self._spawn("vehicles", [
            "-m", "swarmnav.sim_hil.sil_world", "--scenario", self.config.scenario, "--uavs", str(n),
            "--obstacles", str(self.config.n_obstacles), "--placement", self.config.obstacle_placement,
            "--seed", str(self.seed), "--episodes", str(self.episodes),
            "--clock", self.clock, "--swarm", self.swarm, "--runtimes", *runtimes, "--zenoh-port", str(zenoh_port),
            "--vehicle-port-base", str(vehicle_base), "--gcs-port-base", str(gcs_base),
            "--trajectories", str(trajectories), "--position-rate", str(self.position_rate_hz), *envelope, *keys,
        ], stdout=subprocess.PIPE)  # fmt: skip
        cpu_start = self._cpu_times()
        cpu_end: dict[str, float] = {}
        t0 = time.monotonic()
        self.results = []
        self._done: dict | None = None
        self._buffer = b""
        self._bar = None
        if self.progress:
            from tqdm import tqdm

            self._bar = tqdm(total=self.episodes, unit="ep", desc=f"sil {self.config.scenario} {self.clock}")
        try:
            assert world.proc.stdout is not None
            os.set_blocking(world.proc.stdout.fileno(), False)
            while self._done is None and not self._stop.is_set():
                dead = self._died()
                if dead is not None:
                    raise SwarmnavError(f"{dead.name} exited with code {dead.proc.returncode} (log {dead.log}):\n"
                                        f"{dead.tail()}")  # fmt: skip
                chunk = self._read_events(world)
                if not chunk and self._done is None:
                    if world.proc.poll() is not None and b"\n" not in self._buffer:
                        raise SwarmnavError(f"the vehicles process exited with code {world.proc.returncode} "
                                            f"(log {world.log}):\n{world.tail()}")  # fmt: skip
                    self._stop.wait(0.02)
        finally:
            if self._bar is not None:
                self._bar.close()
            cpu_end = self._cpu_times()
            self._shutdown()
            if self._done is None and world.proc.stdout is not None:
                self._read_events(world, final=True)  # what the vehicles finished and reported on the way out
        wall = time.monotonic() - t0
        self.cpu_s = {name: cpu_end[name] - cpu_start.get(name, 0.0) for name in cpu_end}
        counters = {child.name: _last_counters(child) for child in self.children if child.name != "vehicles"}
        done = self._done
        latency = {}
        if done is not None:
            counters["vehicles"] = {"lockstep_timeouts": done["lockstep_timeouts"], "late_steps": done["late_steps"],
                                    "per_vehicle": done["vehicles"],
                                    "latency_median_by_vehicle_s": done.get("latency_median_by_vehicle_s", [])}  # fmt: skip
            self.latency_s = list(done["latency_s"])
            latency = latency_stats_us(done["latency_s"]) if done["latency_s"] else {}
            self.trajectories_path = Path(done["trajectories"])
        results = sorted(self.results, key=lambda r: r.seed)
        interrupted = len(results) < self.episodes
        return SilReport(summarise(results) if results else {}, results, latency, counters, wall, interrupted)

    def _read_events(self, world: Child, final: bool = False) -> bytes:
        """Take the vehicles process's event lines that have arrived (``final``: everything left in the pipe)."""
        chunk = world.proc.stdout.read() or b""
        self._buffer += chunk
        if final and self._buffer and not self._buffer.endswith(b"\n"):
            self._buffer += b"\n"
        while b"\n" in self._buffer:
            line, self._buffer = self._buffer.split(b"\n", 1)
            try:
                event = json.loads(line)
            except ValueError:
                if final:
                    continue  # a line cut short by the stop
                raise SwarmnavError(f"vehicles: not an event line: {line[:120]!r}") from None
            if event["event"] == "episode":
                self.results.append(EpisodeResult.from_json(event["result"]))
                if self._bar is not None:
                    self._bar.update(1)
                    self._bar.set_postfix(success=f"{summarise(self.results)['success_rate']:.1f}%")
                if self.on_episode is not None:
                    self.on_episode(self.results)
            elif event["event"] == "done":
                self._done = event
            elif event["event"] == "error" and not final:
                raise SwarmnavError(f"vehicles: {event['message']}")
        return chunk


def _last_counters(child: Child) -> dict:
    """The counters a child printed on exit ('... counters: {json}')."""
    try:
        lines = child.log.read_text(errors="replace").splitlines()
    except OSError:
        return {}
    for line in reversed(lines):
        if "counters" in line and "{" in line:
            try:
                return json.loads(line[line.index("{") :])
            except ValueError:
                continue
    return {}


def run_sil(
    policy: str | None, scenario: str, episodes: int, seed: int, clock: str, deployment: str,
    json_path: str | None, plot_path: str | None, uavs: int | None = None, obstacles: int | None = None,
    progress: bool = True, geofence: bool = True, placement: str | None = None, limits_path: str | None = None,
    secure: bool = True,
    shield: str = "off",
    bridges: str = "auto",
) -> int:  # fmt: skip
    """`swarmnav sil`: 0 when every episode finished; a stop by SIGINT or SIGTERM exits 128 + the signal's number,
    a failure raises; in both cases the JSON holds every finished episode and ``"interrupted": true``."""
    writer = _ResultsWriter(json_path)
    harness = SilHarness(policy, scenario, episodes, seed, clock, deployment, uavs, obstacles, progress=progress,
                         geofence=geofence, placement=placement, limits_path=limits_path, secure=secure,
                         on_episode=writer.progress, shield=shield, bridges=bridges)  # fmt: skip
    writer.head = {
        "policy": str(harness.policy), "label": f"SIL {clock}, {deployment} ({harness.policy.parent.name}/{harness.policy.name})",
        "scenario": scenario, "seed": seed, "clock": clock, "deployment": deployment, "geofence": geofence,
        "shield": shield,
        "uavs": harness.config.n_uavs, "obstacles": harness.config.n_obstacles,
        "placement": harness.config.obstacle_placement, "collision_model": harness.config.collision_model,
        "boundary": harness.config.boundary, "episodes_requested": episodes,
        "limits": str(limits_path) if limits_path else "defaults",
        "zenoh": "mutual TLS and access control, fresh keys" if secure else "unauthenticated (--insecure)",
        "mavlink": "signed with each vehicle link's key" if secure else "unsigned (--insecure)",
        "bridges": f"host bridges of {HOST_BRIDGE_VEHICLES} vehicles" if harness.host_bridge else "one per vehicle",
    }  # fmt: skip
    print(f"sil: {harness.policy.name}, {episodes} episodes of {scenario} from seed {seed}, {clock} clock, "
          f"{deployment} deployment, Zenoh {'over mutual TLS with fresh keys' if secure else 'unauthenticated'}, "
          f"MAVLink {'signed' if secure else 'unsigned'}; "
          f"logs in {harness.work_dir}", flush=True)  # fmt: skip
    with stop_on_signals(harness.stop) as stopped:
        try:
            report = harness.run()
        except SwarmnavError:
            writer.write(harness.results, interrupted=True)  # a failed run loses nothing that finished
            raise
    writer.write(report.episodes, interrupted=report.interrupted, report=report)
    if report.interrupted:
        why = f"stopped by {stopped.name}" if stopped.stopped else "stopped"
        where = f"; {json_path} holds them" if json_path else ""
        print(f"sil: {why} after {len(report.episodes)} of {episodes} episodes; every process was shut down{where}",
              file=sys.stderr, flush=True)  # fmt: skip
        if report.episodes:
            print("\n".join(summary_lines(report.summary)))
        return stopped.exit_code(otherwise=1)
    s = report.summary
    print("\n".join(summary_lines(s)))
    if report.latency:
        print(f"  setpoint latency    median {report.latency['median_us'] / 1000:.2f} ms, "
              f"p99 {report.latency['p99_us'] / 1000:.2f} ms ({report.latency['samples']} setpoints)")  # fmt: skip
    if clock == "lockstep":
        partial = sum(c.get("partial_rounds", 0) for name, c in report.counters.items() if name.startswith("runtime"))
        print(f"  partial rounds      {partial} (runtime ticks on a world step before every vehicle's state came)")
    print(f"  wall time           {report.wall_s:.1f} s")
    if plot_path:
        from swarmnav.sim_hil.plot import plot_scenario

        first = np.load(harness.trajectories_path)["arr_0"]
        scenario_0 = generate_scenario(harness.config, seed)
        plot_scenario(scenario_0, harness.config, plot_path, trajectories=first,
                      title=f"SIL {scenario} seed {seed}: flown through MAVLink + Zenoh")  # fmt: skip
        print(f"wrote {plot_path}")
    return 0


class _ResultsWriter:
    """The SIL results JSON, rewritten atomically as episodes finish (at most every PROGRESS_WRITE_S) and at the end.
    Until the run has finished it says ``"interrupted": true``: a file left by a run that was killed tells the truth."""

    def __init__(self, path: str | None) -> None:
        self.path = path
        self.head: dict = {}
        self._written_at = -float("inf")

    def progress(self, results: list[EpisodeResult]) -> None:
        if self.path and time.monotonic() - self._written_at >= PROGRESS_WRITE_S:
            self.write(results, interrupted=True)

    def write(self, results: list[EpisodeResult], *, interrupted: bool, report: SilReport | None = None) -> None:
        if not self.path:
            return
        results = sorted(results, key=lambda r: r.seed)
        payload = {**self.head, **(summarise(results) if results else {"episodes": 0}), "interrupted": interrupted}
        if report is not None:
            payload.update(wall_s=report.wall_s, setpoint_latency=report.latency, counters=report.counters)
        payload["per_episode"] = [e.to_json() for e in results]
        write_report_json(self.path, payload)
        self._written_at = time.monotonic()
