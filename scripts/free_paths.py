"""Do the timed-out UAVs of an evaluation have a way to their target? (docs/TRAINING.md, session 13)

    python scripts/free_paths.py EVAL_JSON [--control 25] [--cell 0.05]

EVAL_JSON is a hard evaluation written by `swarmnav eval --json` (its per-episode outcomes). For every UAV that
neither arrived nor collided, and for a sample of UAVs that arrived (the control), the free space of its scenario is
flooded on a grid of --cell metres from its start: a cell is free when the UAV's sphere there clears every obstacle and
the walls. It prints whether the target is reachable and the path's bottleneck clearance: the largest extra margin
(0.05-0.3 m) around every obstacle that still leaves a way through. numpy only, about a second per UAV and margin.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from swarmnav.sim_hil.scenario import generate_scenario, scenario_config

MARGINS_M = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3)


def clearance_grid(obstacles: np.ndarray, points: np.ndarray, reach_m: float) -> np.ndarray:
    """Surface clearance of the UAV's sphere at each grid point: distance to the nearest obstacle minus reach_m."""
    clearance = np.full(points.shape[:-1], np.inf)
    for centre in obstacles:
        clearance = np.minimum(clearance, np.sqrt(((points - centre) ** 2).sum(-1)) - reach_m)
    return clearance


def connected(free: np.ndarray, a: tuple[int, ...], b: tuple[int, ...]) -> bool:
    """Is cell b reachable from cell a through free cells (6-connected flood fill)?"""
    if not (free[a] and free[b]):
        return False
    reach = np.zeros_like(free)
    reach[a] = True
    while True:
        grown = reach.copy()
        for axis in range(3):
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[axis], hi[axis] = slice(1, None), slice(None, -1)
            grown[tuple(lo)] |= reach[tuple(hi)]
            grown[tuple(hi)] |= reach[tuple(lo)]
        grown &= free
        if grown[b]:
            return True
        if (grown == reach).all():
            return False
        reach = grown


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("eval_json")
    p.add_argument("--control", type=int, default=25, help="UAVs that arrived, sampled as the control")
    p.add_argument("--cell", type=float, default=0.05, help="grid cell (m)")
    args = p.parse_args()
    cfg = scenario_config("hard")
    r = cfg.uav_radius_m
    axes = [np.arange(r, length - r + 1e-9, args.cell) for length in cfg.arena_size_m]  # inside the walls
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def cell(x: np.ndarray) -> tuple[int, ...]:
        return tuple(int(round((x[i] - r) / args.cell)) for i in range(3))

    episodes = json.load(open(args.eval_json))["per_episode"]
    timed_out, arrived = [], []
    for e in episodes:
        for i, (ok, hits) in enumerate(zip(e["arrived"], e["collisions"], strict=True)):
            (arrived if ok else timed_out if hits == 0 else []).append((e["seed"], i))
    rng = np.random.default_rng(0)
    control = [arrived[j] for j in rng.choice(len(arrived), min(args.control, len(arrived)), replace=False)]
    for name, group in (("timed out", timed_out), ("arrived (control)", control)):
        bottleneck = []
        for seed, i in group:
            s = generate_scenario(cfg, seed)
            clearance = clearance_grid(s.obstacles, points, cfg.obstacle_radius_m + r)
            best = None
            for margin in MARGINS_M:
                if not connected(clearance >= margin, cell(s.starts[i]), cell(s.targets[i])):
                    break
                best = margin
            bottleneck.append(best)
        reachable = sum(b is not None for b in bottleneck)
        counts = {m: sum(b == m for b in bottleneck) for m in MARGINS_M}
        print(f"{name}: {len(group)} UAVs, target reachable for {reachable}; bottleneck clearance (m): {counts}")


if __name__ == "__main__":
    main()
