"""When and where a policy's collisions begin: before or after the UAV's first arrival, at which step of the
episode, at what speed, how far from the target, and which wall (side walls or floor/ceiling); and how many
steps each UAV spends in contact (InforMARL counts its collisions so, once per step in contact); for the UAV-UAV
contacts, whether one of the two had arrived and how far apart their targets are.

    python scripts/collision_timing.py POLICY [--scenario hard] [--placement uniform] [--episodes 200] [--seed 1500000]

POLICY is anything `swarmnav eval --policy` takes. The default seeds are validation seeds (never used for
evaluation or training). A diagnostic for docs/TRAINING.md, not a metric: the episode outcomes are those of
`swarmnav eval` on the same seeds.
"""

from __future__ import annotations

import argparse

import numpy as np

from swarmnav.cli import load_policy
from swarmnav.sim_hil.evaluate import observed_by
from swarmnav.sim_hil.metrics import COLLISION_KINDS
from swarmnav.sim_hil.scenario import DEFAULT_PLACEMENT, OBSTACLE_PLACEMENTS, SCENARIO_OBSTACLES, scenario_config
from swarmnav.sim_hil.world import BatchedWorld

BATCH = 25


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policy")
    p.add_argument("--scenario", default="hard", choices=tuple(SCENARIO_OBSTACLES))
    p.add_argument("--placement", default=DEFAULT_PLACEMENT, choices=OBSTACLE_PLACEMENTS)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=1_500_000)
    args = p.parse_args()
    config = scenario_config(args.scenario, placement=args.placement)
    policy = load_policy(args.policy, config)
    config = observed_by(policy, config)
    low, high = config.uav_radius_m, np.asarray(config.arena_size_m) - config.uav_radius_m
    events: list[tuple[int, int, bool, float, float]] = []  # kind, step, after arrival, speed, distance to target
    all_gaps: list[float] = []  # distance between the targets of every pair of UAVs
    pairs: list[tuple[float, bool]] = []  # per UAV-UAV contact: distance between the two targets, one had arrived
    wall_axes = np.zeros(3, dtype=int)
    n_uavs, contact_steps = 0, 0
    for start in range(args.seed, args.seed + args.episodes, BATCH):
        batch = min(BATCH, args.seed + args.episodes - start)
        world = BatchedWorld(config, batch, seed_source=lambda _w: None)  # no new episodes: worlds just stop
        graph = world.reset([start + w for w in range(batch)])
        gaps = np.linalg.norm(world.targets[:, :, None] - world.targets[:, None], axis=-1)
        all_gaps.extend(gaps[:, *np.triu_indices(config.n_uavs, 1)].ravel().tolist())
        step = 0
        try:
            while world.active.any():
                kinds, arrived, active = world._collision_kinds.copy(), world._arrived.copy(), world.active.copy()
                touching = world._contacts[:, :, : config.n_uavs].copy()
                graph = world.step(policy.act(graph)).graph
                step += 1
                began = np.maximum(world._collision_kinds - kinds, 0)
                began[~active] = 0
                contact_steps += int(world._contacts[active].any(-1).sum())
                met = world._contacts[:, :, : config.n_uavs] & ~touching
                met[~active] = False
                for b, i, j in zip(*np.nonzero(np.triu(met, 1))):
                    gap = float(np.linalg.norm(world.targets[b, i] - world.targets[b, j]))
                    pairs.append((gap, bool(arrived[b, i] or arrived[b, j])))
                for b, i, k in zip(*np.nonzero(began)):
                    p_i = world.positions[b, i]
                    events.append((int(k), step, bool(arrived[b, i]), float(np.linalg.norm(world.velocities[b, i])),
                                   float(np.linalg.norm(world.targets[b, i] - p_i))))  # fmt: skip
                    if COLLISION_KINDS[k] == "wall":
                        wall_axes += np.isclose(p_i, low) | np.isclose(p_i, high)
        finally:
            world.close()
        n_uavs += batch * config.n_uavs
    print(f"{args.policy} on {args.scenario} ({args.placement}), {args.episodes} episodes from seed {args.seed}:")
    for k, name in enumerate(COLLISION_KINDS):
        mine = [e for e in events if e[0] == k]
        if not mine:
            print(f"  {name:8s} no events")
            continue
        steps, after, speed, dist = (np.array([e[j] for e in mine]) for j in range(1, 5))
        print(f"  {name:8s} {len(mine) / n_uavs:.3f} per UAV: after arrival {after.mean() * 100:.0f} %, "
              f"step median {np.median(steps):.0f} (first 10 steps {np.mean(steps <= 10) * 100:.0f} %), "
              f"speed median {np.median(speed):.2f} m/s, target {np.median(dist):.2f} m away (median)")  # fmt: skip
    if pairs:
        gap, one_arrived = np.array([g for g, _ in pairs]), np.array([a for _, a in pairs])
        near_all = np.mean(np.array(all_gaps) < 1.0) * 100
        print(f"  UAV-UAV contacts: {len(pairs)}; one of the two had arrived in {one_arrived.mean() * 100:.0f} %; their "
              f"targets {np.median(gap):.2f} m apart (median), within 1 m of each other in {np.mean(gap < 1.0) * 100:.0f} % "
              f"(of all pairs of targets: {near_all:.0f} %)")  # fmt: skip
    print(f"  wall contacts by axis: x {wall_axes[0]}, y {wall_axes[1]}, z (floor/ceiling) {wall_axes[2]}")
    print(
        f"  collision frequency {len(events) / n_uavs:.3f} events per UAV per episode; counted once per step in "
        f"contact instead: {contact_steps / n_uavs:.3f}"
    )


if __name__ == "__main__":
    main()
