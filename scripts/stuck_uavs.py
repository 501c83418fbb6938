"""Where the timed-out UAVs of a policy end on hard validation episodes (seeds from 1,500,000; docs/TRAINING.md, session 12).

    python scripts/stuck_uavs.py ACTOR EPISODES

For every UAV that neither arrived nor collided: its distance to its target, speed, the surface distance to the nearest
obstacle and UAV, how close another UAV is to its target, how close the nearest obstacle surface is to its target, and
how many UAVs of the episode arrived.
"""

import sys

import numpy as np

from swarmnav.cli import load_policy
from swarmnav.sim_hil.evaluate import observed_by
from swarmnav.sim_hil.scenario import scenario_config
from swarmnav.sim_hil.world import BatchedWorld

policy_spec, episodes = sys.argv[1], int(sys.argv[2])
config = scenario_config("hard")
policy = load_policy(policy_spec, config)
config = observed_by(policy, config)
B = 25
rows = []
for start in range(1_500_000, 1_500_000 + episodes, B):
    world = BatchedWorld(config, B, seed_source=lambda w: None)
    graph = world.reset([start + w for w in range(B)])
    while world.active.any():
        step = world.step(policy.act(graph))
        graph = step.graph
        for b, r in step.finished:
            p, v = world.positions[b], world.velocities[b]
            for i in np.flatnonzero(~r.arrived & (r.collisions == 0)):
                d = np.linalg.norm(world.targets[b, i] - p[i])
                obs = np.linalg.norm(world.obstacles[b] - p[i], axis=1) - config.obstacle_radius_m - config.uav_radius_m
                others = [j for j in range(config.n_uavs) if j != i]
                uav = np.linalg.norm(p[others] - p[i], axis=1) - 2 * config.uav_radius_m
                near_target = np.linalg.norm(p[others] - world.targets[b, i], axis=1)
                obs_t = np.linalg.norm(world.obstacles[b] - world.targets[b, i], axis=1) - config.obstacle_radius_m
                rows.append(
                    (
                        r.seed,
                        i,
                        d,
                        np.linalg.norm(v[i]),
                        obs.min(),
                        uav.min(),
                        near_target.min(),
                        obs_t.min(),
                        int(r.arrived.sum()),
                    )
                )
    world.close()
print(f"{len(rows)} timed-out UAVs in {episodes} episodes")
print("seed uav | d_target speed | obstacle_surface uav_surface | other_uav_to_my_target obstacle_surface_to_target |")
print("  arrived_in_episode")
for r in rows:
    print(f"{r[0]} {r[1]} | {r[2]:.2f} {r[3]:.2f} | {r[4]:.2f} {r[5]:.2f} | {r[6]:.2f} {r[7]:.2f} | {r[8]}")
a = np.array([r[2:] for r in rows])
if len(a):
    names = ("d_target", "speed", "obstacle", "uav", "other-uav-to-target", "obstacle-to-target")
    print("medians: " + " ".join(f"{n} {m:.2f}" for n, m in zip(names, np.median(a[:, :6], 0), strict=True)))
