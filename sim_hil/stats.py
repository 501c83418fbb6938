"""Neighbourhood statistics: how many entities an agent sees, which is how the graph's K was chosen."""

from __future__ import annotations

import numpy as np

from swarmnav.runtime.graph import build_neighbour_graph
from swarmnav.sim_hil.scenario import ScenarioError, WorldConfig, generate_scenario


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


def free_space_grid(config: WorldConfig, obstacles: np.ndarray, cell_m: float = 0.05, margin_m: float = 0.0) -> np.ndarray:
    """Voxels (cell-centred, ``cell_m`` wide) where a UAV's centre is free: farther than r_uav + margin from the walls
    and than r_obstacle + r_uav + margin from every obstacle centre. (X, Y, Z) booleans."""
    size = np.asarray(config.arena_size_m, dtype=np.float64)
    shape = tuple(int(n) for n in np.round(size / cell_m))
    axes = [(np.arange(n) + 0.5) * cell_m for n in shape]
    r_wall = config.uav_radius_m + margin_m
    free = np.ones(shape, dtype=bool)
    for axis, centres in enumerate(axes):
        inside = (centres > r_wall) & (centres < size[axis] - r_wall)
        free &= inside.reshape([-1 if a == axis else 1 for a in range(3)])
    r2 = (config.obstacle_radius_m + config.uav_radius_m + margin_m) ** 2
    for o in obstacles:
        d2 = sum(((axes[a] - o[a]) ** 2).reshape([-1 if b == a else 1 for b in range(3)]) for a in range(3))
        free &= d2 > r2
    return free


def _voxel(point: np.ndarray, cell_m: float, shape: tuple[int, ...]) -> tuple[int, ...]:
    return tuple(int(i) for i in np.clip((np.asarray(point) / cell_m).astype(int), 0, np.asarray(shape) - 1))


def free_components(free: np.ndarray) -> np.ndarray:
    """Label the face-connected components of the free voxels: voxels share a label exactly when a UAV centre can
    move between them through free voxels; blocked voxels get -1.

    Min-label propagation with pointer jumping: every free voxel starts labelled with its own flat index, then
    repeatedly takes the smallest label among itself and its free face neighbours and jumps to its label's label.
    A label is always the index of a voxel in the same component, and at the fixed point neighbours agree, so each
    component carries one label (its smallest index). Pointer jumping makes long corridors converge in far fewer
    rounds than propagation one voxel per round (a 2D snake corridor of 881 voxels: 45 rounds against 881)."""
    size = free.size
    labels = np.where(free, np.arange(size).reshape(free.shape), size)
    while True:
        new = labels.copy()
        for axis in range(free.ndim):
            lo = [slice(None)] * free.ndim
            hi = [slice(None)] * free.ndim
            lo[axis], hi[axis] = slice(None, -1), slice(1, None)
            lo_t, hi_t = tuple(lo), tuple(hi)
            both = free[lo_t] & free[hi_t]
            np.minimum(new[lo_t], np.where(both, labels[hi_t], size), out=new[lo_t])
            np.minimum(new[hi_t], np.where(both, labels[lo_t], size), out=new[hi_t])
        flat = new.reshape(-1)
        inside = flat < size
        flat[inside] = flat[flat[inside]]  # pointer jumping: a voxel's label's label is in the same component
        if np.array_equal(new, labels):
            return np.where(free, labels, -1)
        labels = new


def reachable_from(free: np.ndarray, start: tuple[int, ...], goal: tuple[int, ...]) -> bool:
    """Is ``goal`` connected to ``start`` through face-adjacent free voxels?"""
    if not (free[start] and free[goal]):
        return False
    components = free_components(free)
    return bool(components[start] == components[goal])


def reachability(
    config: WorldConfig, scenarios: int, seed: int = 1_000_000, cell_m: float = 0.05, margin_m: float = 0.0
) -> dict[str, float]:
    """Share of UAVs whose target a UAV sphere can reach from its start around the (static) obstacles, over scenario
    seeds ``seed ..``: the ceiling of any policy's arrival rate (other UAVs, which move, are not obstacles here)."""
    if scenarios < 1 or margin_m < 0 or cell_m <= 0:
        raise ScenarioError(
            f"reachability needs at least 1 scenario, a margin >= 0 and a cell > 0 (got {scenarios}, {margin_m}, {cell_m})"
        )
    ok = []
    for s in range(seed, seed + scenarios):
        scenario = generate_scenario(config, s)
        free = free_space_grid(config, scenario.obstacles, cell_m, margin_m)
        components = free_components(free)
        for start, target in zip(scenario.starts, scenario.targets, strict=True):
            a, b = _voxel(start, cell_m, free.shape), _voxel(target, cell_m, free.shape)
            ok.append(bool(free[a] and free[b] and components[a] == components[b]))
    return {"uavs": len(ok), "reachable_pct": 100.0 * float(np.mean(ok))}
