"""`swarmnav bench runtime`: one tick for the swarm (graph build + inference + safety), no I/O."""

from __future__ import annotations

import time

import numpy as np

from swarmnav.runtime.actor import OnnxActor
from swarmnav.runtime.benchmark import latency_stats_us
from swarmnav.runtime.core import RuntimeCore
from swarmnav.runtime.mission import Mission
from swarmnav.runtime.wire import Telemetry


def _mission(n: int, rng: np.random.Generator) -> Mission:
    arena = (6.0, 6.0, 2.0)
    return Mission(
        swarm="bench", vehicle_ids=tuple(range(1, n + 1)),
        starts=rng.uniform(0.4, [5.6, 5.6, 1.6], (n, 3)), targets=rng.uniform(0.4, [5.6, 5.6, 1.6], (n, 3)),
        obstacles=rng.uniform(0.4, [5.6, 5.6, 1.6], (45, 3)), obstacle_radius_m=0.4, arena_size_m=arena,
        uav_radius_m=0.2, sensor_range_m=2.0, scenario={},
    )  # fmt: skip


def bench_runtime(onnx_path: str, uavs: int = 5, ticks: int = 5000) -> dict:
    """Median/p99 of RuntimeCore.tick for `uavs` vehicles in swarm mode, and for one vehicle onboard."""
    rng = np.random.default_rng(0)
    mission = _mission(uavs, rng)
    actor = OnnxActor(onnx_path, threads=1)
    out = {"uavs": uavs, "obstacles": 45, "intra_op_threads": 1}
    for mode, egos in (("swarm", list(mission.vehicle_ids)), ("one_vehicle", [1])):
        core = RuntimeCore(actor, mission, egos)
        samples = []
        for i in range(ticks + 200):
            now = time.monotonic()
            for j, vid in enumerate(mission.vehicle_ids):
                p = mission.starts[j] + 0.001 * (i % 100)
                telemetry = Telemetry(vid, i, time.time_ns(), i * 100, tuple(p), (0.3, -0.2, 0.1), armed=True, landed_state=2)
                core.accept(telemetry, received_s=now)
            t0 = time.perf_counter()
            core.tick(now)
            if i >= 200:
                samples.append(time.perf_counter() - t0)
        out[mode] = latency_stats_us(samples)
    return out
