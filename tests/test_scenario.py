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


def test_same_seed_same_scenario_and_golden_values():
    a = generate_scenario(scenario_config("hard"), 3)
    b = generate_scenario(scenario_config("hard"), 3)
    np.testing.assert_array_equal(a.obstacles, b.obstacles)
    np.testing.assert_array_equal(a.starts, b.starts)
    np.testing.assert_array_equal(a.targets, b.targets)
    c = generate_scenario(scenario_config("hard"), 4)
    assert not np.allclose(a.obstacles, c.obstacles)
    # numpy's PCG64 stream is fixed across machines: pin the first obstacle of seed 3
    np.testing.assert_allclose(a.obstacles[0], [0.845376, 1.631415, 1.361529], atol=1e-6)


@pytest.mark.parametrize("scenario", ["easy", "medium", "hard"])
def test_starts_and_targets_are_collision_free_with_margin(scenario):
    cfg = scenario_config(scenario)
    for seed in range(20):
        s = generate_scenario(cfg, seed)
        size = np.array(cfg.arena_size_m)
        assert s.obstacles.shape == (cfg.n_obstacles, 3) and s.starts.shape == (5, 3)
        assert np.all(s.obstacles >= cfg.obstacle_radius_m - 1e-9) and np.all(
            s.obstacles <= size - cfg.obstacle_radius_m
        )
        od = np.linalg.norm(s.obstacles[:, None] - s.obstacles[None], axis=-1) + np.eye(len(s.obstacles)) * 9
        assert od.min() >= 2 * cfg.obstacle_radius_m
        gap = cfg.obstacle_radius_m + cfg.uav_radius_m + cfg.clearance_m
        for pts in (s.starts, s.targets):
            assert np.linalg.norm(pts[:, None] - s.obstacles[None], axis=-1).min() >= gap
            assert np.all(pts >= cfg.uav_radius_m + cfg.clearance_m) and np.all(pts <= size - cfg.uav_radius_m)
            pd = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(5) * 9
            assert pd.min() >= 2 * cfg.uav_radius_m + cfg.clearance_m
        assert np.all(np.linalg.norm(s.targets - s.starts, axis=-1) >= cfg.min_target_distance_m)
        assert len({tuple(t) for t in s.targets}) == 5


def test_impossible_request_fails_fast_with_a_clear_error():
    with pytest.raises(ScenarioError, match="too dense"):
        generate_scenario(scenario_config("hard", obstacles=2000), 0)
    with pytest.raises(ScenarioError, match="too dense"):
        generate_scenario(scenario_config("hard", uavs=400), 0)
    with pytest.raises(ScenarioError):
        scenario_config("hard", uavs=0)
