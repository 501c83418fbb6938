"""A trained actor as an evaluation policy: deterministic mean action a = tanh(mu)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from swarmnav.runtime.graph import NeighbourGraph
from swarmnav.train.checkpoint import load_actor


class TorchPolicy:
    def __init__(self, path: str | Path, threads: int = 2) -> None:
        torch.set_num_threads(threads)
        self.actor, self.meta = load_actor(path)
        self.name = str(path)
        self.k = int(self.meta["k"])

    def act(self, graph: NeighbourGraph) -> np.ndarray:
        x = graph.as_inputs()
        with torch.no_grad():
            mu = self.actor(*(torch.from_numpy(x[n]) for n in ("self_features", "node_features", "edge_features", "mask")))
        return torch.tanh(mu).numpy().astype(np.float64).reshape(graph.self_features.shape[:-1] + (3,))
