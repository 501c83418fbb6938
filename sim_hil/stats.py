"""Neighbourhood statistics: how many entities an agent sees, which is how the graph's K was chosen."""

from __future__ import annotations

import numpy as np

from swarmnav.runtime.graph import build_neighbour_graph
from swarmnav.sim_hil.scenario import WorldConfig, generate_scenario


def neighbourhood_counts(config: WorldConfig, scenarios: int = 300, points_per_line: int = 11) -> dict[str, float]:
    """Entities within sensor range per agent, with UAVs placed along their start-target lines
    (where they fly). Returns mean, percentiles, max and the share of agents that K=24 truncates."""
    counts = []
    for seed in range(scenarios):
        s = generate_scenario(config, seed)
        for f in np.linspace(0.0, 1.0, points_per_line):
            p = s.starts + (s.targets - s.starts) * f
            g = build_neighbour_graph(
                p,
                np.zeros_like(p),
                s.targets,
                s.obstacles,
                config.arena_size_m,
                k=512,
                sensor_range_m=config.sensor_range_m,
            )
            counts.extend(g.mask.sum(-1).tolist())
    c = np.asarray(counts)
    return {
        "mean": float(c.mean()),
        "p50": float(np.percentile(c, 50)),
        "p90": float(np.percentile(c, 90)),
        "p99": float(np.percentile(c, 99)),
        "max": float(c.max()),
        "over_k24_pct": float(100 * (c > 24).mean()),
    }
