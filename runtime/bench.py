"""`swarmnav bench runtime`: one tick for the swarm (graph build + inference + safety), no I/O, and beside it, on each
tick's own inputs and in the same run, what it is made of: the graph build, the bare onnxruntime call, the safety
shield (runtime/shield.py), and the same tick without the shield."""

from __future__ import annotations

import time

import numpy as np

from swarmnav.runtime.actor import OnnxActor
from swarmnav.runtime.benchmark import latency_stats_us
from swarmnav.runtime.core import RuntimeCore
from swarmnav.runtime.graph import build_neighbour_graph
from swarmnav.runtime.mission import Mission
from swarmnav.runtime.safety import SafetyConfig
from swarmnav.runtime.shield import Shield
from swarmnav.runtime.wire import FLAG_SHIELD, Telemetry

OBSTACLES = 45
_WARMUP_TICKS = 200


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


def bench_runtime(onnx_path: str, uavs: int = 5, ticks: int = 5000) -> dict:
    """Median/p99 of RuntimeCore.tick for `uavs` vehicles in swarm mode (`swarm`) and for one vehicle onboard
    (`one_vehicle`), as `swarmnav fly` flies them: behind the shield (cbf). Beside each tick, on that tick's inputs:
    the graph build (`graph`), the bare onnxruntime call on that graph (`inference`), the shield with the tick's
    accelerations (`shield`: what a tick spends in it), the shield acting (every UAV at v_max and full thrust toward
    its nearest obstacle: every UAV's problem solved), and the same tick without the shield (`shield_off`).
    Every sample of every figure comes from the same loop, so each ratio compares like with like on a busy machine."""
    rng = np.random.default_rng(0)
    mission = _mission(uavs, rng)
    actor = OnnxActor(onnx_path, threads=1)
    out: dict = {"uavs": uavs, "obstacles": OBSTACLES, "intra_op_threads": 1, "tick_shield": "cbf"}
    velocity = np.array([0.3, -0.2, 0.1])
    run = actor.session.run
    for mode, egos in (("swarm", list(mission.vehicle_ids)), ("one_vehicle", [1])):
        core = RuntimeCore(actor, mission, egos, safety=SafetyConfig(shield="cbf"))
        bare = RuntimeCore(actor, mission, egos, safety=SafetyConfig(shield="off"))
        shield = Shield(core.limits, uav_radius_m=mission.uav_radius_m, obstacle_radius_m=mission.obstacle_radius_m,
                        sensor_range_m=mission.sensor_range_m, dt_s=actor.dt_s, fence_low=core.fence[0],
                        fence_high=core.fence[1])  # fmt: skip
        ego_idx = [mission.vehicle_ids.index(vid) for vid in egos]
        # the acting case: every UAV at v_max straight at its nearest obstacle, full thrust at it on every axis
        nearest = mission.obstacles[np.linalg.norm(mission.obstacles[None] - mission.starts[:, None], axis=-1).argmin(-1)]
        toward = nearest - mission.starts
        rush = toward / np.linalg.norm(toward, axis=-1, keepdims=True) * core.limits.v_max_mps
        thrust = (np.sign(toward) * np.asarray(core.limits.a_max_axis_mps2))[ego_idx]
        names = ("tick", "graph", "inference", "shield", "shield_acting", "shield_off")
        samples: dict[str, list[float]] = {name: [] for name in names}
        interventions = {"tick": 0, "shield": 0, "shield_acting": 0}
        velocities = np.broadcast_to(velocity, mission.starts.shape)
        for i in range(ticks + _WARMUP_TICKS):
            now = time.monotonic()
            positions = mission.starts + 0.001 * (i % 100)
            for j, vid in enumerate(mission.vehicle_ids):
                telemetry = Telemetry(vid, i, time.time_ns(), i * 100, tuple(positions[j]), tuple(velocity), armed=True,
                                      landed_state=2)  # fmt: skip
                core.accept(telemetry, received_s=now)
                bare.accept(telemetry, received_s=now)
            t0 = time.perf_counter()
            setpoints = core.tick(now)
            t1 = time.perf_counter()
            graph = build_neighbour_graph(positions, velocities, mission.targets, mission.obstacles, mission.arena_size_m,
                                          k=actor.k, sensor_range_m=actor.sensor_range_m, ego=ego_idx)  # fmt: skip
            t2 = time.perf_counter()
            inputs = graph.as_inputs()
            t3 = time.perf_counter()
            (nominal,) = run(["acceleration"], inputs)
            t4 = time.perf_counter()
            result = shield.filter(positions, velocities, mission.obstacles, nominal.astype(np.float64), ego=ego_idx)
            t5 = time.perf_counter()
            acting = shield.filter(positions, rush, mission.obstacles, thrust, ego=ego_idx)
            t6 = time.perf_counter()
            bare.tick(now)
            t7 = time.perf_counter()
            if i >= _WARMUP_TICKS:
                for name, seconds in zip(names, (t1 - t0, t2 - t1, t4 - t3, t5 - t4, t6 - t5, t7 - t6)):
                    samples[name].append(seconds)
                interventions["tick"] += sum(1 for sp in setpoints if sp.flags & FLAG_SHIELD)
                interventions["shield"] += int(result.intervened.sum())
                interventions["shield_acting"] += int(acting.intervened.sum())
        out[mode] = {**latency_stats_us(samples["tick"]), "shield_interventions": interventions["tick"]}
        for name in names[1:]:
            key = {"graph": f"{mode}_graph", "inference": "inference" if mode == "swarm" else f"{mode}_inference"}.get(
                name, f"{mode}_{name}"
            )
            out[key] = latency_stats_us(samples[name])
            if name in interventions:
                out[key]["interventions"] = interventions[name]
        inference = out["inference" if mode == "swarm" else f"{mode}_inference"]["median_us"]
        tick = out[mode]["median_us"]
        out[f"{mode}_ratios"] = {
            "tick_over_inference": tick / inference,
            "tick_shield_off_over_inference": out[f"{mode}_shield_off"]["median_us"] / inference,
            "shield_share_of_tick": out[f"{mode}_shield"]["median_us"] / tick,
            "graph_share_of_tick": out[f"{mode}_graph"]["median_us"] / tick,
        }
    return out
