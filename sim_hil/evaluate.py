"""Evaluate a policy on seeded episodes with the paper's metrics.

Episode i of an evaluation flies scenario seed ``seed + i``. Episodes are spread over
a batch of worlds; each world takes the next episode when its own ends, so the
result does not depend on how many worlds run at once.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from swarmnav.runtime.graph import DEFAULT_K, NeighbourGraph
from swarmnav.sim_hil.metrics import EpisodeResult, summarise
from swarmnav.sim_hil.scenario import WorldConfig
from swarmnav.sim_hil.world import BatchedWorld


def observed_by(policy, config: WorldConfig) -> WorldConfig:
    """The world config with the observation the policy needs: a policy trained with the stall memory says so
    (its ``stall_horizon_s``); the others fly the paper's memoryless observation."""
    return replace(config, stall_horizon_s=float(getattr(policy, "stall_horizon_s", 0.0)))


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
) -> EvaluationReport:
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

    config = observed_by(policy, config)
    world = BatchedWorld(config, n_worlds, k=k, seed_source=seed_source)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, unit="ep", desc=f"eval {config.scenario}")
    results: list[EpisodeResult] = []
    # A policy with memory (a recurrent actor) has reset(worlds): called for the worlds whose episode
    # just ended, and with None for all of them before the first step.
    reset = getattr(policy, "reset", None)
    try:
        graph = world.reset([seed + w for w in range(n_worlds)])
        if reset is not None:
            reset(None)
        while world.active.any():
            step = world.step(policy.act(graph))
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
    return EvaluationReport(summarise(results), results)
