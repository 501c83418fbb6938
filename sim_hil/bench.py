"""`swarmnav bench world`: world steps per second, graph observations included."""

from __future__ import annotations

import itertools
import os
import time

import numpy as np

from swarmnav.sim_hil.scenario import scenario_config
from swarmnav.sim_hil.world import BatchedWorld


def _steps_per_s(n_worlds: int, steps: int, scenario: str, repeats: int) -> tuple[float, float]:
    """Env steps per second of wall-clock time and per second of this process's CPU time (median of the repeats):
    on a shared machine the second is the one that other processes do not move."""
    config = scenario_config(scenario)
    seeds = itertools.count(0)
    world = BatchedWorld(config, n_worlds, seed_source=lambda _w: next(seeds))
    try:
        world.reset([next(seeds) for _ in range(n_worlds)])
        rng = np.random.default_rng(0)
        actions = rng.uniform(-1, 1, size=(64, n_worlds, config.n_uavs, 3))
        rates, cpu_rates = [], []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            for i in range(steps):
                world.step(actions[i % 64])
            rates.append(steps * n_worlds / (time.perf_counter() - t0))
            cpu_rates.append(steps * n_worlds / max(time.process_time() - c0, 1e-9))
        return float(np.median(rates)), float(np.median(cpu_rates))
    finally:
        world.close()


def bench_world(scenario: str = "hard", batch_worlds: int = 64, seconds: float = 10.0) -> dict:
    """Single-world and batched env steps per second (median of 5 timed repeats each).

    Random actions in [-1, 1]: episodes end when every UAV has crashed (or at the time limit), and resets
    (scenario generation) are part of the figure, as they are in training.
    """
    if hasattr(os, "sched_getaffinity"):
        cores = len(os.sched_getaffinity(0))
    else:
        cores = os.cpu_count()
    per_repeat = seconds / 10
    single, single_cpu = _steps_per_s(1, max(200, int(per_repeat * 3000)), scenario, 5)
    batched_steps = max(10, int(per_repeat * 8000 / batch_worlds))
    batched, batched_cpu = _steps_per_s(batch_worlds, batched_steps, scenario, 5)
    return {
        "scenario": scenario,
        "uavs": scenario_config(scenario).n_uavs,
        "obstacles": scenario_config(scenario).n_obstacles,
        "single_world_steps_per_s": single,
        "batched_worlds": batch_worlds,
        "batched_env_steps_per_s": batched,
        "single_world_steps_per_cpu_s": single_cpu,
        "batched_env_steps_per_cpu_s": batched_cpu,
        "available_cores": cores,
    }
