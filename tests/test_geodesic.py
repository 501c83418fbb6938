"""The geodesic progress reward (WorldConfig.progress_reward "geodesic"): the detour field and the world's use of it."""

import dataclasses
import math

import numpy as np
import pytest

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.sim_hil.geodesic import MARGIN_M, DetourField
from swarmnav.sim_hil.scenario import Scenario, ScenarioError, generate_scenario, scenario_config
from swarmnav.sim_hil.world import BatchedWorld

HARD = scenario_config("hard")


def field_for(cfg=HARD):
    return DetourField(cfg.arena_size_m, cfg.uav_radius_m)


def test_in_an_empty_world_the_detour_is_zero_away_from_the_walls_and_positive_along_them():
    """The grid's own metric error is subtracted, so without obstacles phi is the paper's straight-line distance
    wherever the way keeps MARGIN_M from the walls; a way along a wall bends away from it."""
    f = field_for()
    targets = np.array([[3.0, 3.0, 1.0], [1.03, 2.51, 0.77], [5.2, 0.9, 1.3]])
    fields = f.compute(np.zeros((0, 3)), 0.4, 0.2, targets)
    assert fields.shape == (3, *f.shape)
    core_low, core_high = f.low + MARGIN_M, f.low + np.array([5.6, 5.6, 1.6]) - MARGIN_M
    points = np.random.default_rng(0).uniform(core_low, core_high, (3, 3))
    value, gradient = f.detour(fields, points)
    assert np.abs(value).max() < 1e-9 and np.abs(gradient).max() < 1e-6
    # along a wall the cheapest way keeps off it, so a UAV touching the wall x = 0 with its target 4 m along it has a
    # longer way than the straight line
    along = f.compute(np.zeros((0, 3)), 0.4, 0.2, np.array([[0.2, 1.0, 1.0]]))
    value, _ = f.detour(along, np.array([[0.2, 5.0, 1.0]]))
    assert value[0] > 0.2


def test_the_way_around_one_obstacle_is_longer_and_leads_to_the_target():
    """Start and target 1.5 m either side of an obstacle's centre: the way around the sphere that the UAV's centre
    must clear with the field's margin (radius R = 0.4 + 0.2 + MARGIN_M) is 2 sqrt(a^2 - R^2) + R (pi - 2 acos(R / a)),
    a detour of 0.696 m over 3.0 straight. The 26-connected grid measures a bent way up to 8 % long (its steps are 0,
    45 or 55 degrees off the axes), which the subtraction of the empty world's grid distance does not cancel, so it
    finds 0.83 m: more than the truth, never less (docs/WORLD.md). Beside the sphere it is 0; at the target too."""
    f = field_for()
    centre = np.array([3.0, 3.0, 1.0])
    start, target = centre - [1.5, 0, 0], centre + [1.5, 0, 0]
    fields = f.compute(centre[None], 0.4, 0.2, target[None])
    a, r = 1.5, 0.6 + MARGIN_M
    exact = 2 * math.sqrt(a * a - r * r) + r * (math.pi - 2 * math.acos(r / a)) - 2 * a
    value, _ = f.detour(fields, start[None])
    assert exact <= value[0] <= 1.6 * exact
    for side in (1.0, 2.0):  # the straight line from there clears the sphere with the margin
        beside, _ = f.detour(fields, (target + [0.0, side, 0.0])[None])
        assert abs(beside[0]) < 1e-9
    at_target, _ = f.detour(fields, target[None])
    assert at_target[0] == pytest.approx(0.0, abs=1e-9)


def test_descending_the_field_from_any_start_of_a_hard_scenario_reaches_the_target():
    """The way (d + detour at the nodes) has no pocket: from each UAV's start, stepping to the lowest of the 26
    neighbouring nodes reaches the target's cell, through nodes where the UAV's sphere clears every obstacle to within
    half a cell (hard scenarios, whose free space is a maze)."""
    f = field_for()
    steps = np.array([s for s in np.ndindex(3, 3, 3) if s != (1, 1, 1)]) - 1
    shape = np.array(f.shape)
    for seed in (3, 11):
        s = generate_scenario(HARD, seed)
        fields = f.compute(s.obstacles, 0.4, 0.2, s.targets)
        clearance = np.sqrt(((f.nodes[:, None] - s.obstacles[None]) ** 2).sum(-1)).min(-1) - 0.6
        for i in range(HARD.n_uavs):
            way = (fields[i].ravel() + np.linalg.norm(f.nodes - s.targets[i], axis=-1)).reshape(f.shape)
            goal = np.round((s.targets[i] - f.low) / f.cell).astype(int)
            node = np.round((s.starts[i] - f.low) / f.cell).astype(int)
            for _ in range(200):
                if np.abs(node - goal).max() <= 1:
                    break
                around = np.clip(node + steps, 0, shape - 1)
                node = around[np.argmin(way[tuple(around.T)])]
                assert clearance[np.ravel_multi_index(node, f.shape)] > -0.1, (seed, i, node)  # half a cell
            assert np.abs(node - goal).max() <= 1, (seed, i)


def test_interpolation_meets_the_nodes_and_its_gradient_is_the_derivative():
    f = field_for()
    s = generate_scenario(HARD, 7)
    fields = f.compute(s.obstacles, 0.4, 0.2, s.targets)
    rng = np.random.default_rng(0)
    nodes = rng.integers(0, len(f.nodes), 5)
    value, _ = f.detour(fields, f.nodes[nodes])
    np.testing.assert_allclose(value, fields.reshape(5, -1)[np.arange(5), nodes], atol=1e-12)
    points = rng.uniform([0.3, 0.3, 0.3], [5.7, 5.7, 1.7], (5, 3))
    _, gradient = f.detour(fields, points)
    eps = 1e-6
    numeric = np.stack(
        [(f.detour(fields, points + eps * e)[0] - f.detour(fields, points - eps * e)[0]) / (2 * eps) for e in np.eye(3)],
        axis=-1,
    )
    np.testing.assert_allclose(gradient, numeric, atol=1e-6)


def test_geodesic_rewards_equal_the_papers_without_obstacles_and_differ_behind_one():
    """The same flight in both worlds: with no obstacle the geodesic reward is the Euclidean one; with an obstacle
    between start and target, flying straight at the target earns less move reward under "geodesic" (the way
    around is longer than the straight line), and the episode's metrics are the same."""
    empty = scenario_config("easy", uavs=1, obstacles=0)
    one = scenario_config("easy", uavs=1, obstacles=1)
    start, target = [[1.5, 3.0, 1.0]], [[4.5, 3.0, 1.0]]

    def fly(cfg, obstacles):
        w = BatchedWorld(cfg, 1)
        w.load_scenario(0, Scenario(0, np.asarray(obstacles, float).reshape(-1, 3), np.asarray(start), np.asarray(target)))
        rewards = []
        for _ in range(12):
            to = w.targets - w.positions
            rewards.append(w.step(np.clip(2.0 * to - w.velocities, -1, 1)).rewards[0, 0])
        collisions = w.episode_collisions.copy()
        w.close()
        return np.array(rewards), collisions

    e_plain, _ = fly(empty, [])
    e_geo, _ = fly(dataclasses.replace(empty, progress_reward="geodesic"), [])
    np.testing.assert_allclose(e_geo, e_plain, atol=1e-9)
    o_plain, c_plain = fly(one, [[3.0, 3.0, 1.0]])
    o_geo, c_geo = fly(dataclasses.replace(one, progress_reward="geodesic"), [[3.0, 3.0, 1.0]])
    assert o_geo[:3].sum() < o_plain[:3].sum() - 0.5  # flying into the obstacle is less progress along the way round
    np.testing.assert_array_equal(c_geo, c_plain)


def test_an_unknown_progress_reward_is_one_line():
    with pytest.raises(ScenarioError, match="unknown progress reward 'straight'"):
        dataclasses.replace(HARD, progress_reward="straight")
    from swarmnav.train.config import MAPPOConfig

    with pytest.raises(SwarmnavError, match="unknown progress_reward 'straight'"):
        MAPPOConfig(progress_reward="straight")
