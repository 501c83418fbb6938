"""A trained actor as an evaluation policy: the deterministic mean action a = tanh(mu) (what the exported actor flies,
and the MAPPO reference's evaluation), or with ``actions="sample"`` the training's own a = tanh(u), u ~ N(mu, std)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from swarmnav.runtime.graph import NeighbourGraph
from swarmnav.train.checkpoint import load_actor

ACTION_MODES = ("mean", "sample")


class TorchPolicy:
    def __init__(self, path: str | Path, threads: int = 2, actions: str = "mean", seed: int = 0) -> None:
        if actions not in ACTION_MODES:
            raise ValueError(f"actions must be one of {ACTION_MODES}, got {actions!r}")
        torch.set_num_threads(threads)
        self.actor, self.meta = load_actor(path)
        self.name = str(path)
        self.k = int(self.meta["k"])
        # sampled actions: one generator for the whole evaluation (so a run depends on its seed and on how many worlds
        # step together, which decides the order of the draws)
        self._generator = torch.Generator().manual_seed(int(seed)) if actions == "sample" else None

    def act(self, graph: NeighbourGraph) -> np.ndarray:
        with torch.no_grad():
            mu = actor_mean(self.actor, graph)
            if self._generator is not None:
                mu = mu + self.actor.std() * torch.randn(mu.shape, generator=self._generator, dtype=mu.dtype)
        return squashed_actions(mu, graph)


def actor_mean(actor: torch.nn.Module, graph: NeighbourGraph) -> torch.Tensor:
    """A graph actor's pre-tanh mean mu on every agent of the graph, (agents, 3)."""
    x = graph.as_inputs()
    return actor(*(torch.from_numpy(x[n]) for n in ("self_features", "node_features", "edge_features", "mask")))


def squashed_actions(u: torch.Tensor, graph: NeighbourGraph) -> np.ndarray:
    """a = tanh(u) in the graph's (..., N, 3) shape, float64 as the world takes it."""
    return torch.tanh(u).numpy().astype(np.float64).reshape(graph.self_features.shape[:-1] + (3,))
