"""`swarmnav bench runtime`: one tick for the swarm (graph build + inference + safety), no I/O, and beside it the
safety shield (runtime/shield.py) on each tick's state and accelerations."""

from __future__ import annotations

import time

import numpy as np

from swarmnav.runtime.actor import OnnxActor
from swarmnav.runtime.benchmark import latency_stats_us
from swarmnav.runtime.core import RuntimeCore
from swarmnav.runtime.mission import Mission
from swarmnav.runtime.shield import Shield
from swarmnav.runtime.wire import Telemetry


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
    obstacles = rng.uniform(0.4, [5.6, 5.6, 1.6], (45, 3))
    return Mission(
        swarm="bench", vehicle_ids=tuple(range(1, n + 1)),
        starts=_clear_points(rng, n, obstacles, 0.8), targets=_clear_points(rng, n, obstacles, 0.8),
        obstacles=obstacles, obstacle_radius_m=0.4, arena_size_m=arena,
        uav_radius_m=0.2, sensor_range_m=2.0, scenario={},
    )  # fmt: skip


def bench_runtime(onnx_path: str, uavs: int = 5, ticks: int = 5000) -> dict:
    """Median/p99 of RuntimeCore.tick for `uavs` vehicles in swarm mode, and for one vehicle onboard; beside each
    tick, the shield on that tick's state with the tick's accelerations (`shield`, what a tick adds), and on the same
    positions with every UAV at v_max and full thrust toward its nearest obstacle (`shield_acting`: every UAV's
    problem solved)."""
    rng = np.random.default_rng(0)
    mission = _mission(uavs, rng)
    actor = OnnxActor(onnx_path, threads=1)
    out = {"uavs": uavs, "obstacles": 45, "intra_op_threads": 1}
    velocity = np.array([0.3, -0.2, 0.1])
    for mode, egos in (("swarm", list(mission.vehicle_ids)), ("one_vehicle", [1])):
        core = RuntimeCore(actor, mission, egos)
        shield = Shield(core.limits, uav_radius_m=mission.uav_radius_m, obstacle_radius_m=mission.obstacle_radius_m,
                        sensor_range_m=mission.sensor_range_m, fence_low=core.fence[0], fence_high=core.fence[1])  # fmt: skip
        ego_idx = [mission.vehicle_ids.index(vid) for vid in egos]
        # the acting case: every UAV at v_max straight at its nearest obstacle, full thrust at it on every axis
        nearest = mission.obstacles[np.linalg.norm(mission.obstacles[None] - mission.starts[:, None], axis=-1).argmin(-1)]
        toward = nearest - mission.starts
        rush = toward / np.linalg.norm(toward, axis=-1, keepdims=True) * core.limits.v_max_mps
        thrust = (np.sign(toward) * np.asarray(core.limits.a_max_axis_mps2))[ego_idx]
        samples, shield_samples, acting_samples, interventions, acting_interventions = [], [], [], 0, 0
        for i in range(ticks + 200):
            now = time.monotonic()
            positions = mission.starts + 0.001 * (i % 100)
            for j, vid in enumerate(mission.vehicle_ids):
                telemetry = Telemetry(vid, i, time.time_ns(), i * 100, tuple(positions[j]), tuple(velocity), armed=True,
                                      landed_state=2)  # fmt: skip
                core.accept(telemetry, received_s=now)
            t0 = time.perf_counter()
            setpoints = core.tick(now)
            t1 = time.perf_counter()
            velocities = np.broadcast_to(velocity, positions.shape)
            accel = np.array([sp.acceleration for sp in setpoints])
            t2 = time.perf_counter()
            result = shield.filter(positions, velocities, mission.obstacles, accel, ego=ego_idx)
            t3 = time.perf_counter()
            t4 = time.perf_counter()
            acting = shield.filter(positions, rush, mission.obstacles, thrust, ego=ego_idx)
            t5 = time.perf_counter()
            if i >= 200:
                samples.append(t1 - t0)
                shield_samples.append(t3 - t2)
                acting_samples.append(t5 - t4)
                interventions += int(result.intervened.sum())
                acting_interventions += int(acting.intervened.sum())
        out[mode] = latency_stats_us(samples)
        out[f"{mode}_shield"] = {**latency_stats_us(shield_samples), "interventions": interventions}
        out[f"{mode}_shield_acting"] = {**latency_stats_us(acting_samples), "interventions": acting_interventions}
    return out
