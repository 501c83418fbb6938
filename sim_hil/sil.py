"""`swarmnav sil`: fly an exported actor through real MAVLink and Zenoh against simulated vehicles.

Separate processes, as they would run on a real swarm, talking real UDP MAVLink and real
Zenoh on loopback:

    sil_world (simulated PX4 vehicles + mission per episode)  <-MAVLink->  bridge x N  <-Zenoh->  runtime (1 or N)

Each episode is a fresh scenario (seed + i). The report has the paper's four metrics (the
same metric code and JSON keys as `swarmnav eval`), the setpoint latency measured at the
vehicles (LOCAL_POSITION_NED sent -> the setpoint echoing its time_boot_ms received) and every
process's counters. Every process is shut down on success, failure and Ctrl-C; a run whose
process died or whose vehicles never connected exits non-zero.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swarmnav.runtime.benchmark import latency_stats_us
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.mission import make_mission, write_mission
from swarmnav.runtime.reports import write_report_json
from swarmnav.sim_hil.metrics import EpisodeResult, summarise, summary_lines
from swarmnav.sim_hil.scenario import generate_scenario, scenario_config

REPO_ROOT = Path(__file__).resolve().parents[1]
# The best shipped student (docs/RESULTS.md); policies/ec-informappo-cl is the 5M-step run of the paper's budget.
DEFAULT_POLICY = REPO_ROOT / "policies" / "ec-informappo-cl20m-ft" / "student.onnx"
_SHUTDOWN_S = 5.0
# Lockstep: the runtime waits this long for every vehicle's state of a world step before it ticks on what it
# has (a partial round). The world stands still meanwhile, and the bridges' silence limit counts the
# vehicles' clock, so waiting costs only wall time; a loaded machine can take more than one 0.1 s tick.
LOCKSTEP_ROUND_TIMEOUT_S = 0.4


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
    summary: dict
    episodes: list[EpisodeResult]
    latency: dict
    counters: dict = field(default_factory=dict)
    wall_s: float = 0.0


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
        from swarmnav.runtime.actor import OnnxActor

        OnnxActor(self.policy)  # refuse a bad model before starting anything
        self.config = scenario_config(scenario, uavs, obstacles, placement)
        self.episodes, self.seed, self.clock, self.deployment = episodes, seed, clock, deployment
        self.progress = progress
        self.geofence = geofence
        self.trigger = trigger or ("telemetry" if clock == "lockstep" else "timer")
        self.position_rate_hz = position_rate_hz
        self.cpu_s: dict[str, float] = {}
        self.work_dir = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix="swarmnav-sil-"))
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.swarm = f"sil{os.getpid()}"
        self.children: list[Child] = []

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
        for child in self.children:
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + _SHUTDOWN_S
        for child in self.children:
            try:
                child.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait()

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
               "--trigger", trigger, "--zenoh-port", str(zenoh_port)] + ([] if self.geofence else ["--no-geofence"])  # fmt: skip
        if trigger == "telemetry" and self.clock == "lockstep":
            fly += ["--round-timeout", str(LOCKSTEP_ROUND_TIMEOUT_S)]
        if self.deployment == "swarm":
            runtimes = ["swarm"]
            self._spawn("runtime", fly + ["--swarm"])
        else:
            runtimes = [f"vehicle{i + 1}" for i in range(n)]
            for i in range(n):
                self._spawn(f"runtime{i + 1}", fly + ["--vehicle", str(i + 1)])
        for i in range(n):
            self._spawn(f"bridge{i + 1}", [
                "-m", "swarmnav.cli", "bridge", "--vehicle", str(i + 1), "--swarm", self.swarm,
                "--mavlink", f"udpin:127.0.0.1:{gcs_base + i}", "--zenoh-port", str(zenoh_port),
            ])  # fmt: skip
        trajectories = self.work_dir / "trajectories.npz"
        world = self._spawn("vehicles", [
            "-m", "swarmnav.sim_hil.sil_world", "--scenario", self.config.scenario, "--uavs", str(n),
            "--obstacles", str(self.config.n_obstacles), "--placement", self.config.obstacle_placement,
            "--seed", str(self.seed), "--episodes", str(self.episodes),
            "--clock", self.clock, "--swarm", self.swarm, "--runtimes", *runtimes, "--zenoh-port", str(zenoh_port),
            "--vehicle-port-base", str(vehicle_base), "--gcs-port-base", str(gcs_base),
            "--trajectories", str(trajectories), "--position-rate", str(self.position_rate_hz),
        ], stdout=subprocess.PIPE)  # fmt: skip
        cpu_start = self._cpu_times()
        t0 = time.monotonic()
        results: list[EpisodeResult] = []
        done: dict | None = None
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=self.episodes, unit="ep", desc=f"sil {self.config.scenario} {self.clock}")
        try:
            assert world.proc.stdout is not None
            os.set_blocking(world.proc.stdout.fileno(), False)
            buffer = b""
            while done is None:
                dead = self._died()
                if dead is not None:
                    raise SwarmnavError(f"{dead.name} exited with code {dead.proc.returncode} (log {dead.log}):\n"
                                        f"{dead.tail()}")  # fmt: skip
                chunk = world.proc.stdout.read() or b""
                buffer += chunk
                while b"\n" in buffer:
                    line, buffer = buffer.split(b"\n", 1)
                    event = json.loads(line)
                    if event["event"] == "episode":
                        results.append(EpisodeResult.from_json(event["result"]))
                        if bar is not None:
                            bar.update(1)
                            bar.set_postfix(success=f"{summarise(results)['success_rate']:.1f}%")
                    elif event["event"] == "done":
                        done = event
                    elif event["event"] == "error":
                        raise SwarmnavError(f"vehicles: {event['message']}")
                if not chunk:
                    if world.proc.poll() is not None and b"\n" not in buffer:
                        raise SwarmnavError(f"the vehicles process exited with code {world.proc.returncode} "
                                            f"(log {world.log}):\n{world.tail()}")  # fmt: skip
                    time.sleep(0.02)
        finally:
            if bar is not None:
                bar.close()
            cpu_end = self._cpu_times()
            self._shutdown()
        wall = time.monotonic() - t0
        self.cpu_s = {name: cpu_end[name] - cpu_start.get(name, 0.0) for name in cpu_end}
        counters = {child.name: _last_counters(child) for child in self.children if child.name != "vehicles"}
        counters["vehicles"] = {"lockstep_timeouts": done["lockstep_timeouts"], "late_steps": done["late_steps"],
                                "per_vehicle": done["vehicles"]}  # fmt: skip
        latency = latency_stats_us(done["latency_s"]) if done["latency_s"] else {}
        self.trajectories_path = Path(done["trajectories"])
        results.sort(key=lambda r: r.seed)
        return SilReport(summarise(results), results, latency, counters, wall)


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
    progress: bool = True, geofence: bool = True, placement: str | None = None,
) -> int:  # fmt: skip
    harness = SilHarness(policy, scenario, episodes, seed, clock, deployment, uavs, obstacles, progress=progress,
                         geofence=geofence, placement=placement)  # fmt: skip
    print(f"sil: {harness.policy.name}, {episodes} episodes of {scenario} from seed {seed}, {clock} clock, "
          f"{deployment} deployment; logs in {harness.work_dir}", flush=True)  # fmt: skip
    try:
        report = harness.run()
    except KeyboardInterrupt:
        print("sil: interrupted; every process was shut down", file=sys.stderr)
        return 130
    s = report.summary
    print("\n".join(summary_lines(s)))
    if report.latency:
        print(f"  setpoint latency    median {report.latency['median_us'] / 1000:.2f} ms, "
              f"p99 {report.latency['p99_us'] / 1000:.2f} ms ({report.latency['samples']} setpoints)")  # fmt: skip
    if clock == "lockstep":
        partial = sum(c.get("partial_rounds", 0) for name, c in report.counters.items() if name.startswith("runtime"))
        print(f"  partial rounds      {partial} (runtime ticks on a world step before every vehicle's state came)")
    print(f"  wall time           {report.wall_s:.1f} s")
    if json_path:
        shown = f"{harness.policy.parent.name}/{harness.policy.name}"
        payload = {
            "policy": str(harness.policy), "label": f"SIL {clock}, {deployment} ({shown})",
            "scenario": scenario, "seed": seed, "clock": clock, "deployment": deployment, "geofence": geofence,
            "uavs": harness.config.n_uavs, "obstacles": harness.config.n_obstacles,
            "placement": harness.config.obstacle_placement, **s, "wall_s": report.wall_s,
            "setpoint_latency": report.latency, "counters": report.counters,
            "per_episode": [e.to_json() for e in report.episodes],
        }  # fmt: skip
        write_report_json(json_path, payload)
    if plot_path:
        from swarmnav.sim_hil.plot import plot_scenario

        first = np.load(harness.trajectories_path)["arr_0"]
        scenario_0 = generate_scenario(harness.config, seed)
        plot_scenario(scenario_0, harness.config, plot_path, trajectories=first,
                      title=f"SIL {scenario} seed {seed}: flown through MAVLink + Zenoh")  # fmt: skip
        print(f"wrote {plot_path}")
    return 0
