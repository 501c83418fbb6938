"""Evaluate a policy on seeded episodes with the paper's metrics.

Episode i of an evaluation flies scenario seed ``seed + i``. Episodes are spread over
a batch of worlds; each world takes the next episode when its own ends, so the
result does not depend on how many worlds run at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from swarmnav.runtime.graph import DEFAULT_K, NeighbourGraph
from swarmnav.runtime.limits import VehicleLimits
from swarmnav.runtime.shield import Shield, ShieldConfig, ShieldCounters
from swarmnav.sim_hil.metrics import EpisodeResult, summarise
from swarmnav.sim_hil.scenario import WorldConfig
from swarmnav.sim_hil.world import BatchedWorld


def world_limits(config: WorldConfig) -> VehicleLimits:
    """The world's dynamics as a vehicle envelope: each axis at most a_max (the action u * a_max), the norm that the
    box's corner reaches, v_max, and the walls as the fence of the UAV's centre."""
    arena = np.asarray(config.arena_size_m, dtype=np.float64)
    r = config.uav_radius_m
    corner = float(np.ceil(config.a_max_mps2 * np.sqrt(3.0) * 1e4) / 1e4)  # rounded up: the norm never binds
    return VehicleLimits(
        a_max_mps2=corner, a_max_axis_mps2=(config.a_max_mps2,) * 3, v_max_mps=config.v_max_mps,
        geofence_min_m=(r, r, r), geofence_max_m=tuple(float(x) for x in arena - r), min_altitude_m=r,
        source="world",
    )  # fmt: skip


def world_shield(config: WorldConfig, shield_config: ShieldConfig | None = None) -> Shield:
    """The runtime's shield (runtime/shield.py) for the world's UAVs, obstacles, walls, sensor range and step."""
    return Shield(
        world_limits(config), uav_radius_m=config.uav_radius_m, obstacle_radius_m=config.obstacle_radius_m,
        sensor_range_m=config.sensor_range_m, dt_s=config.dt_s, config=shield_config,
    )  # fmt: skip


def shield_actions(shield: Shield, world: BatchedWorld, actions: np.ndarray, counters: ShieldCounters) -> np.ndarray:
    """The policy's actions u (B, N, 3) filtered by the shield as the world's UAVs would fly them (a = u * a_max),
    back as u; counted for the UAVs that fly (active worlds, not crashed)."""
    a_max = world.config.a_max_mps2
    nominal = np.clip(np.asarray(actions, dtype=np.float64).reshape(world.positions.shape), -1.0, 1.0) * a_max
    alive = world.alive
    result = shield.filter(world.positions, world.velocities, world.obstacles, nominal, present=alive)
    counters.add(result, counted=alive & world.active[:, None])
    return np.clip(result.acceleration / a_max, -1.0, 1.0)


class Policy(Protocol):
    name: str

    def act(self, graph: NeighbourGraph) -> np.ndarray:
        """Actions u in [-1, 1]^3 for every agent of the graph: (..., N, 3)."""


@dataclass
class EvaluationReport:
    summary: dict
    episodes: list[EpisodeResult]

    def to_json(self, **extra) -> dict:
        return {**extra, **self.summary, "per_episode": [e.to_json() for e in self.episodes]}


def evaluate(
    policy: Policy,
    config: WorldConfig,
    episodes: int,
    seed: int,
    *,
    n_worlds: int = 32,
    k: int = DEFAULT_K,
    progress: bool = False,
    shield: Shield | None = None,
) -> EvaluationReport:
    """Fly ``episodes`` episodes from scenario seed ``seed``; with ``shield``, every action goes through it first
    (the summary's "shield" holds its counters)."""
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    n_worlds = min(n_worlds, episodes)
    next_episode = n_worlds

    def seed_source(_world: int) -> int | None:
        nonlocal next_episode
        if next_episode >= episodes:
            return None
        next_episode += 1
        return seed + next_episode - 1

    world = BatchedWorld(config, n_worlds, k=k, seed_source=seed_source)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, unit="ep", desc=f"eval {config.scenario}")
    results: list[EpisodeResult] = []
    counters = ShieldCounters()
    # A policy with memory (a recurrent actor) has reset(worlds): called for the worlds whose episode
    # just ended, and with None for all of them before the first step.
    reset = getattr(policy, "reset", None)
    try:
        graph = world.reset([seed + w for w in range(n_worlds)])
        if reset is not None:
            reset(None)
        while world.active.any():
            actions = policy.act(graph)
            if shield is not None:
                actions = shield_actions(shield, world, actions, counters)
            step = world.step(actions)
            graph = step.graph
            results.extend(r for _, r in step.finished)
            if reset is not None and step.finished:
                reset([w for w, _ in step.finished])
            if bar is not None and step.finished:
                bar.update(len(step.finished))
                bar.set_postfix(success=f"{summarise(results)['success_rate']:.1f}%")
    finally:
        world.close()
        if bar is not None:
            bar.close()
    results.sort(key=lambda r: r.seed)
    summary = summarise(results)
    if shield is not None:
        summary["shield"] = {"mode": "cbf", **counters.as_dict()}
    return EvaluationReport(summary, results)
