"""Evaluate an actor with Gaussian noise added to its mean action (in u, before the tanh): do the stuck UAVs get out?

    python scripts/noisy_eval.py ACTOR SIGMA [EPISODES]

Hard validation episodes from seed 1,500,000, the noise seeded (numpy seed 0). The shipped evaluation is
deterministic (the issue's rule); this is a diagnostic (docs/TRAINING.md, session 13).
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from swarmnav.runtime.graph import NeighbourGraph
from swarmnav.sim_hil.evaluate import evaluate
from swarmnav.sim_hil.metrics import summary_lines
from swarmnav.sim_hil.scenario import scenario_config
from swarmnav.train.policy import TorchPolicy


class NoisyPolicy:
    def __init__(self, path: str, sigma: float) -> None:
        self.policy = TorchPolicy(path)
        self.name, self.k, self.stall_horizon_s = path, self.policy.k, self.policy.stall_horizon_s
        self.sigma, self.rng = sigma, np.random.default_rng(0)

    def act(self, graph: NeighbourGraph) -> np.ndarray:
        x = graph.as_inputs()
        with torch.no_grad():
            names = ("self_features", "node_features", "edge_features", "mask")
            mu = self.policy.actor(*(torch.from_numpy(x[n]) for n in names)).numpy()
        u = np.tanh(mu + self.sigma * self.rng.normal(size=mu.shape))
        return u.astype(np.float64).reshape(graph.self_features.shape[:-1] + (3,))


if __name__ == "__main__":
    actor, sigma = sys.argv[1], float(sys.argv[2])
    episodes = int(sys.argv[3]) if len(sys.argv) > 3 else 300
    report = evaluate(NoisyPolicy(actor, sigma), scenario_config("hard"), episodes, 1_500_000)
    print(f"{actor} with noise sigma {sigma}, {episodes} hard validation episodes:")
    print("\n".join(summary_lines(report.summary)))
