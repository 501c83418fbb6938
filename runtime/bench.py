"""`swarmnav bench runtime`: one tick for the swarm (graph build + inference + safety), no I/O, and beside it, on each
tick's own inputs and in the same run, what it is made of: the graph build, the bare onnxruntime call, the safety
shield (runtime/shield.py), and the same tick without the shield; on the numpy path and on the compiled one
(runtime/kernels.py) side by side, alternating tick by tick, and what the compiled path costs at start-up."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from swarmnav.runtime.actor import OnnxActor
from swarmnav.runtime.benchmark import latency_stats_us
from swarmnav.runtime.core import RuntimeCore
from swarmnav.runtime.graph import NeighbourGraphBuilder, build_neighbour_graph
from swarmnav.runtime.mission import Mission
from swarmnav.runtime.safety import SafetyConfig
from swarmnav.runtime.shield import Shield
from swarmnav.runtime.wire import FLAG_SHIELD, Telemetry

try:  # bench_ab runs this file against earlier commits, which have no compiled path
    from swarmnav.runtime import kernels as _kernels
except ImportError:
    _kernels = None

OBSTACLES = 45
_WARMUP_TICKS = 200
_NAMES = ("tick", "graph", "inference", "shield", "shield_acting", "shield_off", "graph_one_off", "shield_in_tick",
          "inference_in_tick", "inference_bound")  # fmt: skip


def _clear_points(rng: np.random.Generator, n: int, obstacles: np.ndarray, clearance_m: float) -> np.ndarray:
    """n points at least `clearance_m` from every obstacle centre and from each other (as a scenario's starts)."""
    points: list[np.ndarray] = []
    while len(points) < n:
        x = rng.uniform(0.4, [5.6, 5.6, 1.6])
        if np.linalg.norm(obstacles - x, axis=-1).min() >= clearance_m and all(np.linalg.norm(x - q) >= 0.6 for q in points):
            points.append(x)
    return np.array(points)


def _mission(n: int, rng: np.random.Generator) -> Mission:
    arena = (6.0, 6.0, 2.0)
    obstacles = rng.uniform(0.4, [5.6, 5.6, 1.6], (OBSTACLES, 3))
    return Mission(
        swarm="bench", vehicle_ids=tuple(range(1, n + 1)),
        starts=_clear_points(rng, n, obstacles, 0.8), targets=_clear_points(rng, n, obstacles, 0.8),
        obstacles=obstacles, obstacle_radius_m=0.4, arena_size_m=arena,
        uav_radius_m=0.2, sensor_range_m=2.0, scenario={},
    )  # fmt: skip


def _paths(kernels: tuple[str, ...] | None) -> tuple[str | None, ...]:
    """The paths to time: numpy, and the compiled one where numba imports (None: a package without the choice)."""
    if _kernels is None:
        return (None,)
    if kernels is None:
        kernels = ("numpy", "numba") if _kernels.resolve("auto") == "numba" else ("numpy",)
    return tuple(_kernels.resolve(k) for k in kernels)


def _opt(path: str | None) -> dict:
    return {} if path is None else {"kernels": path}


def bench_runtime(onnx_path: str, uavs: int = 5, ticks: int = 5000, kernels: tuple[str, ...] | None = None,
                  startup: bool = True) -> dict:  # fmt: skip
    """Median/p99 of RuntimeCore.tick for `uavs` vehicles in swarm mode (`swarm`) and for one vehicle onboard
    (`one_vehicle`), as `swarmnav fly` flies them: behind the shield (cbf). Beside each tick, on that tick's inputs:
    the graph build (`graph`), the bare onnxruntime call on that graph (`inference`), the shield with the tick's
    accelerations (`shield_in_tick`: what a tick spends in it, timed right after inference; `shield`: Shield.filter
    called whole, just after), the shield acting (every UAV at v_max and full thrust toward
    its nearest obstacle: every UAV's problem solved), and the same tick without the shield (`shield_off`). The tick's
    own actor call (`inference_in_tick`, RuntimeCore.last_inference_s: the graph's inputs and onnxruntime, inside the
    tick) is its inference under the tick's own conditions: the bare call is timed warm, right after the tick ran the
    same model on the same inputs, while the tick follows the rest of the loop's work. The graph
    is the runtime's build (a builder per mission, obstacles and targets set once); `graph_one_off` is
    build_neighbour_graph given everything on every call (its builder cached by layout), as training and tools call it.
    The tick's shield call is Shield.compiled_clear_test where there is one, then Shield.filter only where it fails.
    Every sample of every figure comes from the same loop, so each ratio compares like with like on a busy machine.

    kernels: the paths to time (default numpy and, where numba imports, numba), each tick on every path, the order
    alternating. The top-level figures are the last path's (the one `fly` takes by default), the others' under their
    name (`numpy`), and `side_by_side` has one row per path and mode. startup: also time, in fresh processes, what the
    compiled path costs before the first tick (numba's import and the kernels' compile: cache empty, cache filled,
    no cache folder writable)."""
    paths = _paths(kernels)
    rng = np.random.default_rng(0)
    mission = _mission(uavs, rng)
    actor = OnnxActor(onnx_path, threads=1)
    out: dict = {"uavs": uavs, "obstacles": OBSTACLES, "intra_op_threads": 1, "tick_shield": "cbf",
                 "kernels": [p or "numpy" for p in paths]}  # fmt: skip
    velocity = np.array([0.3, -0.2, 0.1])
    velocities = np.ascontiguousarray(np.broadcast_to(velocity, mission.starts.shape))  # as the runtime's arrays are
    # the bare call on a session of its own: calls of another kind between the tick's own (session.run between I/O-bound
    # runs) slow both down, which no flight does
    run = OnnxActor(onnx_path, threads=1).session.run
    by_path: dict = {p or "numpy": {} for p in paths}
    for mode, egos in (("swarm", list(mission.vehicle_ids)), ("one_vehicle", [1])):
        ego_idx = [mission.vehicle_ids.index(vid) for vid in egos]
        cores = {p: RuntimeCore(actor, mission, egos, safety=SafetyConfig(shield="cbf"), **_opt(p)) for p in paths}
        bares = {p: RuntimeCore(actor, mission, egos, safety=SafetyConfig(shield="off"), **_opt(p)) for p in paths}
        limits, fence = cores[paths[0]].limits, cores[paths[0]].fence
        shields = {p: Shield(limits, uav_radius_m=mission.uav_radius_m, obstacle_radius_m=mission.obstacle_radius_m,
                             sensor_range_m=mission.sensor_range_m, dt_s=actor.dt_s, fence_low=fence[0], fence_high=fence[1],
                             **_opt(p)) for p in paths}  # fmt: skip
        # the acting case: every UAV at v_max straight at its nearest obstacle, full thrust at it on every axis
        nearest = mission.obstacles[np.linalg.norm(mission.obstacles[None] - mission.starts[:, None], axis=-1).argmin(-1)]
        toward = nearest - mission.starts
        rush = toward / np.linalg.norm(toward, axis=-1, keepdims=True) * limits.v_max_mps
        thrust = (np.sign(toward) * np.asarray(limits.a_max_axis_mps2))[ego_idx]
        # the runtime's graph builder: one per mission, its obstacles and targets set once (RuntimeCore's)
        shape = {"k": actor.k, "sensor_range_m": actor.sensor_range_m, "ego": ego_idx}
        builders = {p: NeighbourGraphBuilder(uavs, mission.obstacles, mission.arena_size_m, **shape, **_opt(p)) for p in paths}
        for builder in builders.values():
            builder.set_targets(mission.targets)
        # what the tick itself calls on the common tick: the compiled clear test where there is one, else filter
        clears = {p: getattr(shields[p], "compiled_clear_test", lambda *a: None)(uavs, mission.obstacles, ego_idx)
                  for p in paths}  # fmt: skip
        samples = {p: {name: [] for name in _NAMES} for p in paths}
        interventions = {p: {"tick": 0, "shield": 0, "shield_acting": 0} for p in paths}
        for i in range(ticks + _WARMUP_TICKS):
            now = time.monotonic()
            positions = mission.starts + 0.001 * (i % 100)
            for j, vid in enumerate(mission.vehicle_ids):
                telemetry = Telemetry(vid, i, time.time_ns(), i * 100, tuple(positions[j]), tuple(velocity), armed=True,
                                      landed_state=2)  # fmt: skip
                for p in paths:
                    cores[p].accept(telemetry, received_s=now)
                    bares[p].accept(telemetry, received_s=now)
            for p in paths if i % 2 else paths[::-1]:
                core, shield = cores[p], shields[p]
                t0 = time.perf_counter()
                setpoints = core.tick(now)
                t1 = time.perf_counter()
                in_tick = getattr(core, "last_inference_s", None)  # the tick's own actor call (None: an older package)
                graph = builders[p].build(positions, velocities, None)
                t2 = time.perf_counter()
                inputs = graph.as_inputs()
                t3 = time.perf_counter()
                (nominal,) = run(["acceleration"], inputs)
                t4 = time.perf_counter()
                bound = getattr(core, "bound_inference", None)  # the tick's own bound call, its graph this tick's
                if bound is not None:
                    bound()
                t4b = time.perf_counter()
                nominal64 = nominal.astype(np.float64)
                t5a = time.perf_counter()
                clear = clears[p]  # right after inference, as in the tick
                if clear is None or not clear(positions, velocities, nominal64):
                    shield.filter(positions, velocities, mission.obstacles, nominal64, ego=ego_idx)
                t5b = time.perf_counter()
                result = shield.filter(positions, velocities, mission.obstacles, nominal.astype(np.float64), ego=ego_idx)
                t5 = time.perf_counter()
                acting = shield.filter(positions, rush, mission.obstacles, thrust, ego=ego_idx)
                t6 = time.perf_counter()
                bares[p].tick(now)
                t7 = time.perf_counter()
                build_neighbour_graph(positions, velocities, mission.targets, mission.obstacles, mission.arena_size_m,
                                      k=actor.k, sensor_range_m=actor.sensor_range_m, ego=ego_idx, **_opt(p))  # fmt: skip
                t8 = time.perf_counter()
                if i >= _WARMUP_TICKS:
                    for name, seconds in zip(_NAMES, (t1 - t0, t2 - t1, t4 - t3, t5 - t5b, t6 - t5, t7 - t6, t8 - t7,
                                                     t5b - t5a, in_tick, t4b - t4 if bound is not None else None)):  # fmt: skip
                        if seconds is not None:
                            samples[p][name].append(seconds)
                    counted = interventions[p]
                    counted["tick"] += sum(1 for sp in setpoints if sp.flags & FLAG_SHIELD)
                    counted["shield"] += int(result.intervened.sum())
                    counted["shield_acting"] += int(acting.intervened.sum())
        for p in paths:
            by_path[p or "numpy"].update(_figures(mode, samples[p], interventions[p]))
    rows = []
    for path, figures in by_path.items():
        for mode in ("swarm", "one_vehicle"):
            inference = "inference" if mode == "swarm" else f"{mode}_inference"
            rows.append({"kernels": path, "mode": mode, "tick_us": figures[mode]["median_us"],
                         "graph_us": figures[f"{mode}_graph"]["median_us"],
                         "graph_one_off_us": figures[f"{mode}_graph_one_off"]["median_us"],
                         "shield_us": figures[f"{mode}_shield"]["median_us"],
                         "shield_in_tick_us": figures[f"{mode}_shield_in_tick"]["median_us"],
                         "inference_us": figures[inference]["median_us"],
                         "inference_in_tick_us": figures.get(f"{mode}_inference_in_tick", {}).get("median_us"),
                         "inference_bound_us": figures.get(f"{mode}_inference_bound", {}).get("median_us"),
                         "tick_shield_off_us": figures[f"{mode}_shield_off"]["median_us"],
                         "shield_acting_us": figures[f"{mode}_shield_acting"]["median_us"],
                         **figures[f"{mode}_ratios"]})  # fmt: skip
    out["side_by_side"] = rows
    last = paths[-1] or "numpy"
    out.update(by_path[last])  # the default path's figures where `swarmnav bench runtime` prints them
    if len(by_path) > 1:
        for path, figures in by_path.items():
            if path != last:  # the default path's are the top-level ones
                out[path] = figures
            for mode in ("swarm", "one_vehicle"):  # printed beside the default path's ratios
                out[f"{mode}_ratios"][f"{path}_tick_over_inference"] = figures[f"{mode}_ratios"]["tick_over_inference"]
    if startup and _kernels is not None and "numba" in out["kernels"]:
        out["numba_startup"] = numba_startup_s()
    return out


def _figures(mode: str, samples: dict[str, list[float]], interventions: dict[str, int]) -> dict:
    """One path's figures of one mode, as `swarmnav bench runtime` has always named them."""
    out: dict = {mode: {**latency_stats_us(samples["tick"]), "shield_interventions": interventions["tick"]}}
    for name in _NAMES[1:]:
        if not samples[name]:  # a figure the package under test does not have (bench_ab's before side)
            continue
        key = {"graph": f"{mode}_graph", "inference": "inference" if mode == "swarm" else f"{mode}_inference"}.get(
            name, f"{mode}_{name}"
        )
        out[key] = latency_stats_us(samples[name])
        if name in interventions:
            out[key]["interventions"] = interventions[name]
    inference = out["inference" if mode == "swarm" else f"{mode}_inference"]["median_us"]
    tick = out[mode]["median_us"]
    in_tick = out.get(f"{mode}_inference_in_tick", {}).get("median_us", float("nan"))
    bound = out.get(f"{mode}_inference_bound", {}).get("median_us", float("nan"))
    out[f"{mode}_ratios"] = {
        "tick_over_inference": tick / inference,
        "tick_over_inference_in_tick": tick / in_tick,
        "tick_over_inference_bound": tick / bound,
        "tick_shield_off_over_inference": out[f"{mode}_shield_off"]["median_us"] / inference,
        "shield_share_of_tick": out[f"{mode}_shield_in_tick"]["median_us"] / tick,
        "graph_share_of_tick": out[f"{mode}_graph"]["median_us"] / tick,
    }
    return out


_STARTUP = """
import json, sys, time
if sys.argv[1] == "none":  # what numba is left with where no cache folder is writable
    from numba.core import caching
    caching.CacheImpl._locator_classes = []
t0 = time.perf_counter()
import numba
t1 = time.perf_counter()
from swarmnav.runtime import kernels
kernels.resolve("numba")
kernels.warm_up()
t2 = time.perf_counter()
print(json.dumps({"numba_import_s": t1 - t0, "kernels_ready_s": t2 - t1, "total_s": t2 - t0}))
"""


def numba_startup_s() -> dict:
    """What a flight process pays before its first tick on the compiled path (RuntimeCore compiles the kernels when
    it is made), each in a fresh process: the cache folder empty (the first start), the same folder again (every
    later start), and no folder writable (every start compiles)."""
    out: dict = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for name, arg in (("cache_empty", "cache"), ("cache_filled", "cache"), ("no_cache_folder", "none")):
            done = subprocess.run([sys.executable, "-c", _STARTUP, arg], env=env, capture_output=True, text=True, check=True)
            out[name] = json.loads(done.stdout.strip().splitlines()[-1])
    return out
