"""Evaluate an actor with its mean action perturbed or its stall input removed (docs/TRAINING.md, session 13).

    python scripts/noisy_eval.py ACTOR --sigma 1.0 [--episodes 300]
    python scripts/noisy_eval.py ACTOR --zero-stall [--episodes 300]

Hard validation episodes from seed 1,500,000. --sigma adds Gaussian noise to the mean action in u, before the tanh
(numpy seed 0): do the stuck UAVs get out? --zero-stall flies a model with the stall memory with that input held at 0:
does the actor use it? The shipped evaluation is deterministic and complete (the issue's rule); these are diagnostics.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch

from swarmnav.runtime.graph import SELF_DIM, NeighbourGraph
from swarmnav.sim_hil.evaluate import evaluate
from swarmnav.sim_hil.metrics import summary_lines
from swarmnav.sim_hil.scenario import scenario_config
from swarmnav.train.policy import TorchPolicy


class DiagnosticPolicy:
    def __init__(self, path: str, sigma: float, zero_stall: bool) -> None:
        self.policy = TorchPolicy(path)
        self.name, self.k, self.stall_horizon_s = path, self.policy.k, self.policy.stall_horizon_s
        if zero_stall and self.stall_horizon_s == 0:
            raise SystemExit(f"{path}: observes no stall memory; --zero-stall needs a model that does")
        self.sigma, self.zero_stall, self.rng = sigma, zero_stall, np.random.default_rng(0)

    def act(self, graph: NeighbourGraph) -> np.ndarray:
        if self.zero_stall:
            self_features = graph.self_features.copy()
            self_features[..., SELF_DIM] = 0.0
            graph = dataclasses.replace(graph, self_features=self_features)
        x = graph.as_inputs()
        with torch.no_grad():
            names = ("self_features", "node_features", "edge_features", "mask")
            mu = self.policy.actor(*(torch.from_numpy(x[n]) for n in names)).numpy()
        if self.sigma:
            mu = mu + self.sigma * self.rng.normal(size=mu.shape)
        return np.tanh(mu).astype(np.float64).reshape(graph.self_features.shape[:-1] + (3,))


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("actor")
    p.add_argument("--sigma", type=float, default=0.0, help="noise std on the mean action, in u (pre-tanh)")
    p.add_argument("--zero-stall", action="store_true", help="hold the stall memory's input at 0")
    p.add_argument("--episodes", type=int, default=300)
    args = p.parse_args()
    policy = DiagnosticPolicy(args.actor, args.sigma, args.zero_stall)
    report = evaluate(policy, scenario_config("hard"), args.episodes, 1_500_000)
    what = f"sigma {args.sigma}" + (", stall input 0" if args.zero_stall else "")
    print(f"{args.actor} ({what}), {args.episodes} hard validation episodes:")
    print("\n".join(summary_lines(report.summary)))
