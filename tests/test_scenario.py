"""Scenarios: pure functions of their seed, collision-free, bounded placement."""

import numpy as np
import pytest

from swarmnav.sim_hil.scenario import SCENARIO_OBSTACLES, ScenarioError, generate_scenario, scenario_config


def test_presets_and_overrides():
    assert {s: scenario_config(s).n_obstacles for s in SCENARIO_OBSTACLES} == {"easy": 15, "medium": 30, "hard": 45}
    c = scenario_config("easy", uavs=7, obstacles=3)
    assert (c.n_uavs, c.n_obstacles) == (7, 3)
    with pytest.raises(ScenarioError, match="unknown scenario"):
        scenario_config("extreme")


@pytest.mark.parametrize(
    ("placement", "first_obstacle"),
    [("separated", [0.845376, 1.631415, 1.361529]), ("box", [0.513895, 1.420863, 1.602549])],
)
def test_same_seed_same_scenario_and_golden_values(placement, first_obstacle):
    a = generate_scenario(scenario_config("hard", placement=placement), 3)
    b = generate_scenario(scenario_config("hard", placement=placement), 3)
    np.testing.assert_array_equal(a.obstacles, b.obstacles)
    np.testing.assert_array_equal(a.starts, b.starts)
    np.testing.assert_array_equal(a.targets, b.targets)
    c = generate_scenario(scenario_config("hard", placement=placement), 4)
    assert not np.allclose(a.obstacles, c.obstacles)
    # numpy's PCG64 stream is fixed across machines: pin the first obstacle of seed 3
    np.testing.assert_allclose(a.obstacles[0], first_obstacle, atol=1e-6)


def test_the_default_placement_is_the_papers_box():
    from swarmnav.sim_hil.scenario import DEFAULT_PLACEMENT

    assert DEFAULT_PLACEMENT == "box" and scenario_config("hard").obstacle_placement == "box"


@pytest.mark.parametrize("placement", ["separated", "uniform", "box"])
@pytest.mark.parametrize("scenario", ["easy", "medium", "hard"])
def test_starts_and_targets_are_collision_free_with_margin(scenario, placement):
    cfg = scenario_config(scenario, placement=placement)
    overlapping = through_a_wall = 0
    for seed in range(20):
        s = generate_scenario(cfg, seed)
        size = np.array(cfg.arena_size_m)
        assert s.obstacles.shape == (cfg.n_obstacles, 3) and s.starts.shape == (5, 3)
        inset = 0.0 if placement == "box" else cfg.obstacle_radius_m  # box: centres anywhere in the box
        assert np.all(s.obstacles >= inset - 1e-9) and np.all(s.obstacles <= size - inset)
        through_a_wall += int(np.any((s.obstacles < cfg.obstacle_radius_m) | (s.obstacles > size - cfg.obstacle_radius_m)))
        od = np.linalg.norm(s.obstacles[:, None] - s.obstacles[None], axis=-1) + np.eye(len(s.obstacles)) * 9
        overlapping += int(od.min() < 2 * cfg.obstacle_radius_m)
        if placement == "separated":
            assert od.min() >= 2 * cfg.obstacle_radius_m
        gap = cfg.obstacle_radius_m + cfg.uav_radius_m + cfg.clearance_m
        for pts in (s.starts, s.targets):
            assert np.linalg.norm(pts[:, None] - s.obstacles[None], axis=-1).min() >= gap
            assert np.all(pts >= cfg.uav_radius_m + cfg.clearance_m) and np.all(pts <= size - cfg.uav_radius_m)
            pd = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(5) * 9
            assert pd.min() >= 2 * cfg.uav_radius_m + cfg.clearance_m
        assert np.all(np.linalg.norm(s.targets - s.starts, axis=-1) >= cfg.min_target_distance_m)
        assert len({tuple(t) for t in s.targets}) == 5
    if placement != "separated":  # independent centres overlap in most scenarios of every preset
        assert overlapping >= 10
    assert (through_a_wall >= 10) == (placement == "box")  # box: obstacles by a wall reach through it


def test_uniform_placement_is_seeded_and_refuses_unknown_placements():
    cfg = scenario_config("hard", placement="uniform")
    a, b = generate_scenario(cfg, 3), generate_scenario(cfg, 3)
    np.testing.assert_array_equal(a.obstacles, b.obstacles)
    assert not np.allclose(a.obstacles, generate_scenario(scenario_config("hard"), 3).obstacles)
    with pytest.raises(ScenarioError, match="unknown obstacle placement 'grid'"):
        scenario_config("hard", placement="grid")


def test_impossible_request_fails_fast_with_a_clear_error():
    with pytest.raises(ScenarioError, match="too dense"):
        generate_scenario(scenario_config("hard", obstacles=2000), 0)
    with pytest.raises(ScenarioError, match="too dense"):
        generate_scenario(scenario_config("hard", uavs=400), 0)
    with pytest.raises(ScenarioError):
        scenario_config("hard", uavs=0)


def test_reachability_sees_a_wall_of_obstacles_and_a_gap_in_it():
    from swarmnav.sim_hil.scenario import WorldConfig
    from swarmnav.sim_hil.stats import _voxel, free_space_grid, reachability, reachable_from

    # A 2.4 x 2.4 x 1.2 m box cut in two at x = 1.2 by three obstacles: inflated by the UAV's radius they leave no gap.
    config = WorldConfig(arena_size_m=(2.4, 2.4, 1.2), n_obstacles=3)
    wall = np.array([[1.2, 0.4, 0.6], [1.2, 1.2, 0.6], [1.2, 2.0, 0.6]])
    start, target = np.array([0.5, 1.2, 0.6]), np.array([1.9, 1.2, 0.6])

    def connected(obstacles, margin=0.0):
        free = free_space_grid(config, obstacles, margin_m=margin)
        return reachable_from(free, _voxel(start, 0.05, free.shape), _voxel(target, 0.05, free.shape))

    assert not connected(wall)
    assert connected(wall[[0, 2]])  # the middle obstacle removed: a 0.4 m gap for a 0.4 m UAV (plus margin)
    assert not connected(wall[[0, 2]], margin=0.25)  # but not with 0.25 m to spare on each side
    assert connected(np.zeros((0, 3)), margin=0.25)
    assert connected(np.zeros((0, 3)))
    # The presets: every UAV of the first evaluation scenarios can reach its target (docs/WORLD.md has 100 of hard).
    assert reachability(scenario_config("hard"), 2)["reachable_pct"] == 100.0
    with pytest.raises(ScenarioError, match="at least 1 scenario"):
        reachability(scenario_config("hard"), 0)


def test_the_command_line_offers_exactly_the_worlds_placements():
    from swarmnav.cli import DEFAULT_PLACEMENT as CLI_DEFAULT
    from swarmnav.cli import PLACEMENTS
    from swarmnav.sim_hil.scenario import DEFAULT_PLACEMENT, OBSTACLE_PLACEMENTS

    assert PLACEMENTS == OBSTACLE_PLACEMENTS and CLI_DEFAULT == DEFAULT_PLACEMENT


def test_free_components_match_a_breadth_first_search_on_random_grids():
    from collections import deque

    from swarmnav.sim_hil.stats import free_components

    def bfs_labels(free):
        labels, n = -np.ones(free.shape, dtype=int), 0
        for seed in zip(*np.nonzero(free)):
            if labels[seed] >= 0:
                continue
            labels[seed], queue = n, deque([seed])
            while queue:
                p = queue.popleft()
                for axis in range(free.ndim):
                    for step in (-1, 1):
                        q = list(p)
                        q[axis] += step
                        q = tuple(q)
                        if 0 <= q[axis] < free.shape[axis] and free[q] and labels[q] < 0:
                            labels[q] = n
                            queue.append(q)
            n += 1
        return labels

    rng = np.random.default_rng(0)
    for _ in range(20):
        free = rng.random(tuple(rng.integers(1, 12, size=3))) < rng.uniform(0.3, 0.8)
        ours, reference = free_components(free), bfs_labels(free)
        assert np.all((ours >= 0) == free)
        pairs = set(zip(ours[free].tolist(), reference[free].tolist()))  # the same partition: a bijection of labels
        assert len(pairs) == len(set(ours[free].tolist())) == len(set(reference[free].tolist()))
