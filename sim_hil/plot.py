"""3D drawings of a scenario (obstacles, starts, targets) and of flown trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from swarmnav.sim_hil.scenario import Scenario, WorldConfig


def plot_scenario(
    scenario: Scenario,
    config: WorldConfig,
    path: str | Path,
    trajectories: np.ndarray | None = None,
    title: str | None = None,
) -> Path:
    """Write a PNG; trajectories (T, N, 3), if given, are drawn as one line per UAV."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    u, v = np.mgrid[0 : 2 * np.pi : 14j, 0 : np.pi : 8j]
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)])
    for c in scenario.obstacles:
        x, y, z = (sphere * config.obstacle_radius_m) + c[:, None, None]
        ax.plot_surface(x, y, z, color="tab:red", alpha=0.35, linewidth=0)
    colours = plt.cm.tab10(np.arange(config.n_uavs) % 10)
    for i in range(config.n_uavs):
        s, t = scenario.starts[i], scenario.targets[i]
        ax.scatter(*s, color=colours[i], s=60, marker="o", depthshade=False)
        ax.scatter(*t, color=colours[i], s=90, marker="*", depthshade=False)
        if trajectories is None:
            ax.plot(*np.stack([s, t]).T, color=colours[i], linestyle=":", linewidth=1)
        else:
            ax.plot(*trajectories[:, i].T, color=colours[i], linewidth=1.6)
    lx, ly, lz = config.arena_size_m
    ax.set_xlim(0, lx)
    ax.set_ylim(0, ly)
    ax.set_zlim(0, lz)
    ax.set_box_aspect((lx, ly, lz))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(title or f"{config.scenario}: seed {scenario.seed}, {config.n_obstacles} obstacles, {config.n_uavs} UAVs")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
