"""The world: the paper's dynamics, PyBullet contacts, the crash model (and fly-on), episodes."""

from dataclasses import replace

import numpy as np
import pytest

from swarmnav.sim_hil.scenario import Scenario, generate_scenario, scenario_config
from swarmnav.sim_hil.world import COLLISION_PENALTY, BatchedWorld

CFG = scenario_config("easy", uavs=2, obstacles=1)
FLY_ON = replace(CFG, collision_model="fly-on")  # the world before crash semantics, kept for comparison


def world_with(starts, targets, obstacles, cfg=CFG, **kw):
    w = BatchedWorld(cfg, 1, **kw)
    w.load_scenario(0, Scenario(0, np.asarray(obstacles, float), np.asarray(starts, float), np.asarray(targets, float)))
    return w


FAR_OBSTACLE = [[5.5, 5.5, 1.5]]


def test_dynamics_are_the_papers_semi_implicit_euler():
    w = world_with([[1, 1, 1], [4, 1, 1]], [[1, 4, 1], [4, 4, 1]], FAR_OBSTACLE)
    u = np.array([[[0.5, 0.25, 0.0], [0.0, 0.0, -0.5]]])
    w.step(u)
    v1 = u[0] * CFG.a_max_mps2 * CFG.dt_s
    np.testing.assert_allclose(w.velocities[0], v1)
    np.testing.assert_allclose(w.positions[0], np.array([[1, 1, 1], [4, 1, 1]]) + v1 * CFG.dt_s)
    w.step(u)
    v2 = v1 + u[0] * CFG.a_max_mps2 * CFG.dt_s
    np.testing.assert_allclose(w.positions[0], np.array([[1, 1, 1], [4, 1, 1]]) + (v1 + v2) * CFG.dt_s)


def test_speed_is_limited_and_actions_are_clipped():
    w = world_with([[1, 1, 1], [4, 1, 1]], [[1, 4, 1], [4, 4, 1]], FAR_OBSTACLE)
    for _ in range(30):
        w.step(np.array([[[5.0, 0, 0], [0, 1.0, 0]]]))
    assert np.linalg.norm(w.velocities[0], axis=-1).max() <= CFG.v_max_mps + 1e-9
    with pytest.raises(ValueError, match="NaN"):
        w.step(np.full((1, 2, 3), np.nan))


def test_fly_on_wall_stops_the_uav_and_counts_one_collision():
    w = world_with([[0.5, 3, 1], [4, 3, 1]], [[3, 3, 1], [4, 5.5, 1]], FAR_OBSTACLE, FLY_ON)
    for _ in range(10):
        r = w.step(np.array([[[-1.0, 0, 0], [0, 0, 0]]]))
    assert w.positions[0, 0, 0] == pytest.approx(CFG.uav_radius_m)
    assert w.velocities[0, 0, 0] == 0.0
    assert w._collisions[0, 0] == 1  # in contact for several steps, counted once
    assert w._collisions[0, 1] == 0
    assert w._collision_kinds[0].tolist() == [[0, 0, 1], [0, 0, 0]]  # obstacle, uav, wall
    assert r.rewards.shape == (1, 2)


def test_fly_on_obstacle_contact_is_counted_once_when_it_begins_and_again_after_leaving():
    # UAV 0 flies through an obstacle at (2, 3, 1)
    w = world_with([[1, 3, 1], [5, 5, 1]], [[4.5, 3, 1], [5, 1, 1]], [[2.0, 3.0, 1.0]], FLY_ON)
    counts = []
    for _ in range(25):
        w.step(np.array([[[1.0, 0, 0], [0, 0, 0]]]))
        counts.append(int(w._collisions[0, 0]))
    assert counts[-1] == 1  # one contact episode, many steps long
    assert counts.index(1) > 0
    assert w._collision_kinds[0, 0].tolist() == [1, 0, 0]


def test_fly_on_collision_reward_per_event_or_per_step_in_contact_counts_the_same_events():
    """collision_reward "contact" pays -100 for every step UAV 0 spends inside the obstacle; "event" once.
    The same flight, so every other reward term is equal, and the collision counts are the same."""
    flights = {}
    for mode in ("event", "contact"):
        w = world_with(
            [[1, 3, 1], [5, 5, 1]], [[4.5, 3, 1], [5, 1, 1]], [[2.0, 3.0, 1.0]], replace(FLY_ON, collision_reward=mode)
        )
        rewards, in_contact = [], []
        for _ in range(25):
            rewards.append(w.step(np.array([[[1.0, 0, 0], [0, 0, 0]]])).rewards[0, 0])
            in_contact.append(bool(w._contacts[0, 0].any()))
        flights[mode] = (np.array(rewards), np.array(in_contact), int(w._collisions[0, 0]))
    (r_event, contact, n_event), (r_contact, contact2, n_contact) = flights["event"], flights["contact"]
    assert (contact == contact2).all() and contact.sum() >= 2  # several steps inside the obstacle
    assert n_event == n_contact == 1
    weight = CFG.reward_weights[5]
    # the first step of contact costs the same; every further step costs another -100 under "contact"
    np.testing.assert_allclose(r_event - r_contact, 100.0 * weight * (contact & np.roll(contact, 1) & (np.arange(25) > 0)))
    with pytest.raises(ValueError, match="unknown collision reward 'often'"):
        replace(CFG, collision_reward="often")


@pytest.mark.parametrize("cfg", [CFG, FLY_ON], ids=["crash", "fly-on"])
def test_uav_uav_contact_is_a_collision_for_both(cfg):
    w = world_with([[1, 3, 1], [2, 3, 1]], [[4, 1, 1], [4, 5, 1]], FAR_OBSTACLE, cfg)
    for _ in range(6):
        w.step(np.array([[[1.0, 0, 0], [-1.0, 0, 0]]]))
    assert list(w._collisions[0]) == [1, 1]
    assert w._collision_kinds[0].tolist() == [[0, 1, 0], [0, 1, 0]]


# -- the crash model (the default, the paper's world) ------------------------------------------------------------
def fly_into_obstacle(cfg=CFG, steps=25):
    """UAV 0 flies at full thrust into an obstacle at (2, 3, 1); UAV 1 hovers far away."""
    w = world_with([[1, 3, 1], [5, 5, 1]], [[4.5, 3, 1], [5, 1, 1]], [[2.0, 3.0, 1.0]], cfg)
    results = [w.step(np.array([[[1.0, 0, 0], [0, 0, 0]]])) for _ in range(steps)]
    return w, results


def test_crash_stops_the_uav_at_its_first_collision_and_it_stays_out():
    w, results = fly_into_obstacle()
    alive = np.array([r.alive[0, 0] for r in results])
    crash_step = int(np.argmin(alive))
    assert not alive[crash_step:].any() and alive[:crash_step].all()
    where = w.positions[0, 0].copy()
    assert np.linalg.norm(where - [2.0, 3.0, 1.0]) < CFG.obstacle_radius_m + CFG.uav_radius_m  # stopped in contact
    assert (w.velocities[0, 0] == 0).all()
    w.step(np.array([[[1.0, 0, 0], [0, 0, 0]]]))  # its actions are ignored from now on
    np.testing.assert_array_equal(w.positions[0, 0], where)
    assert w._collisions[0].tolist() == [1, 0]  # exactly one event, however long it sits there
    assert w._collision_kinds[0, 0].tolist() == [1, 0, 0]
    assert not w._arrived[0, 0]


def test_a_crashed_uav_gets_its_one_penalty_and_no_reward_after_it():
    _, results = fly_into_obstacle()
    rewards = np.array([r.rewards[0, 0] for r in results])
    crash_step = int(np.argmin([r.alive[0, 0] for r in results]))
    assert rewards[crash_step] < COLLISION_PENALTY * CFG.reward_weights[5] + 20  # the -100 is in that step
    assert (rewards[crash_step + 1 :] == 0.0).all()
    assert (rewards[:crash_step] > -20).all()  # no penalty before it


def test_one_collision_event_per_collided_uav_even_touching_several_things():
    """UAV 0 runs into two overlapping obstacles at once; UAV 1 into the wall: one event each."""
    cfg = scenario_config("easy", uavs=2, obstacles=2)
    w = world_with([[1, 3, 1], [0.5, 5, 1]], [[4.5, 3, 1], [5, 1, 1]], [[1.8, 3.0, 1.0], [1.8, 3.1, 1.0]], cfg)
    for _ in range(10):
        w.step(np.array([[[1.0, 0, 0], [-1.0, 0, 0]]]))
    assert w._collisions[0].tolist() == [1, 1]
    assert w._collision_kinds[0].tolist() == [[1, 0, 0], [0, 0, 1]]


def test_a_crashed_uav_leaves_every_other_agents_graph():
    w = world_with([[1, 3, 1], [1.0, 4.5, 1]], [[4.5, 3, 1], [5, 5, 1]], [[2.0, 3.0, 1.0]])
    graph = w.observe()
    sees_uav = lambda g: bool((g.node_features[0, 1, :, 10] * g.mask[0, 1]).any())  # noqa: E731 - is_uav of UAV 1's slots
    assert sees_uav(graph)  # 1.5 m apart: in sensor range
    for _ in range(10):
        r = w.step(np.array([[[1.0, 0, 0], [0, 0, 0]]]))
    assert not r.alive[0, 0] and r.alive[0, 1]
    assert not sees_uav(r.graph)


def test_the_episode_ends_when_every_uav_has_arrived_or_crashed():
    # UAV 1 starts next to its target; UAV 0 crashes into the obstacle
    w = world_with([[1, 3, 1], [4, 1, 1]], [[4.5, 3, 1], [4, 1.05, 1]], [[2.0, 3.0, 1.0]])
    for _ in range(100):
        r = w.step(np.array([[[1.0, 0, 0], [0, 0, 0]]]))
        if r.done[0]:
            break
    assert r.done[0] and w.steps[0] < 20
    ((_, result),) = r.finished
    assert result.arrived.tolist() == [False, True] and result.collisions.tolist() == [1, 0]
    assert result.success.tolist() == [False, True]


def test_walls_that_stop_are_no_collision():
    w = world_with([[0.5, 3, 1], [4, 3, 1]], [[3, 3, 1], [4, 5.5, 1]], FAR_OBSTACLE, replace(CFG, boundary="stop"))
    for _ in range(10):
        r = w.step(np.array([[[-1.0, 0, 0], [0, 0, 0]]]))
    assert w.positions[0, 0, 0] == pytest.approx(CFG.uav_radius_m) and w.velocities[0, 0, 0] == 0.0
    assert r.alive[0].all() and w._collisions[0].tolist() == [0, 0]


def test_d_other_between_centres_is_the_surface_gap_plus_both_radii():
    cfg = replace(CFG, d_other="centre")
    gap = 0.1
    w = world_with([[2.0 + 0.4 + 0.2 + gap, 3, 1], [5, 5, 1]], [[5, 1, 1], [1, 5, 1]], [[2.0, 3.0, 1.0]], cfg)
    _, d_other = w._query_contacts()
    assert d_other[0, 0] == pytest.approx(gap + 0.6, abs=1e-4)


@pytest.mark.parametrize("model", ["crash", "fly-on"])
def test_random_flight_collision_frequency_over_rate_is_one_only_under_crash(model):
    """The paper's Table 2 has 100 x collision frequency = 2 x collision rate (InforMARL counts a UAV-UAV collision
    once per UAV of the pair as a half): here, one event per collided UAV under crash, many under fly-on."""
    from swarmnav.sim_hil.metrics import summarise

    cfg = replace(scenario_config("hard"), collision_model=model)
    left = iter(range(40, 80))
    w = BatchedWorld(cfg, 8, seed_source=lambda _w: next(left, None))
    w.reset(list(range(8)))
    rng = np.random.default_rng(0)
    results = []
    while w.active.any():
        results += [r for _, r in w.step(rng.uniform(-1, 1, (8, 5, 3))).finished]
    s = summarise(results)
    ratio = 100 * s["collision_frequency"] / s["collision_rate"]
    assert ratio == pytest.approx(1.0) if model == "crash" else ratio > 2.0


def test_d_other_from_pybullet_matches_the_geometry():
    cfg = replace(scenario_config("easy", uavs=2, obstacles=1), d_other="surface")
    # UAV 0 0.25 from the obstacle surface; UAV 1 far from all
    w = world_with([[2.0 + 0.4 + 0.2 + 0.25, 3, 1], [5, 5, 1]], [[5, 1, 1], [1, 5, 1]], [[2.0, 3.0, 1.0]], cfg)
    contact, d_other = w._query_contacts()
    assert d_other[0, 0] == pytest.approx(0.25, abs=1e-4)
    assert d_other[0, 1] == np.inf
    assert not contact.any()


@pytest.mark.parametrize("gap, expected", [(0.3, 0.3), (0.05, 0.05), (0.55, np.inf), (-0.1, -0.1)])
def test_d_other_between_two_uavs_is_their_surface_distance(gap, expected):
    """Both UAVs' spheres are grown by d_safe in PyBullet: their contact reaches 2 d_safe, d_other only d_safe."""
    cfg = replace(scenario_config("easy", uavs=2, obstacles=1), d_other="surface")
    x1 = 2.0 + 2 * cfg.uav_radius_m + gap
    w = world_with([[2.0, 3, 1], [x1, 3, 1]], [[5, 1, 1], [1, 5, 1]], FAR_OBSTACLE, cfg)
    contact, d_other = w._query_contacts()
    np.testing.assert_allclose(d_other[0], [expected, expected], atol=1e-4)
    assert contact[0, 0, 1] == contact[0, 1, 0] == (gap < 0)
    assert not contact[0, :, 2:].any()  # the obstacle is far


def test_episode_ends_early_when_every_uav_has_arrived_and_arrived_uavs_hold():
    w = world_with([[1, 1, 1], [4, 1, 1]], [[1, 1.05, 1], [4, 3.5, 1]], FAR_OBSTACLE)
    r = w.step(np.zeros((1, 2, 3)))
    assert w._arrived[0, 0] and not r.done[0]
    # UAV 0 arrived at the first step: 50 + hold 2.5 (+ orientation 0 at zero speed)
    assert r.rewards[0, 0] == pytest.approx(50 + 2.5)
    r = w.step(np.zeros((1, 2, 3)))
    assert r.rewards[0, 0] == pytest.approx(2.5)  # hold, no second arrival bonus
    done = False
    for _ in range(100):
        to = w.targets[0] - w.positions[0]
        u = np.clip(2 * to - 1.5 * w.velocities[0], -1, 1)[None]
        r = w.step(u)
        if r.done[0]:
            done = True
            break
    assert done and w.steps[0] < 100
    ((_, result),) = r.finished
    assert result.arrived.all() and result.steps == w.steps[0]


def test_time_limit_ends_the_episode_at_100_steps():
    w = world_with([[1, 1, 1], [4, 1, 1]], [[1, 5, 1], [4, 5, 1]], FAR_OBSTACLE)
    for t in range(100):
        r = w.step(np.zeros((1, 2, 3)))
        assert r.done[0] == (t == 99)
    assert r.finished[0][1].steps == 100 and not r.finished[0][1].arrived.any()


def test_batched_worlds_do_not_interact_and_match_single_worlds():
    cfg = scenario_config("hard")
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (30, 3, 5, 3))
    batch = BatchedWorld(cfg, 3)
    batch.reset([10, 11, 12])
    singles = [BatchedWorld(cfg, 1) for _ in range(3)]
    for s, seed in zip(singles, [10, 11, 12]):
        s.reset([seed])
    for t in range(30):
        rb = batch.step(actions[t])
        for b, s in enumerate(singles):
            rs = s.step(actions[t][b : b + 1])
            np.testing.assert_allclose(rb.rewards[b], rs.rewards[0])
    for b, s in enumerate(singles):
        np.testing.assert_array_equal(batch._collisions[b], s._collisions[0])


@pytest.mark.parametrize("model", ["crash", "fly-on"])
def test_state_dict_round_trip_continues_identically(model):
    """Mid-episode, crashed UAVs included: the restored world continues exactly."""
    import dataclasses

    cfg = dataclasses.replace(scenario_config("medium"), collision_model=model)
    a = BatchedWorld(cfg, 2)
    a.reset([1, 2])
    acts = np.random.default_rng(1).uniform(-1, 1, (20, 2, 5, 3))
    for t in range(10):
        a.step(acts[t])
    b = BatchedWorld(cfg, 2)
    b.load_state_dict(a.state_dict())
    for t in range(10, 20):
        ra, rb = a.step(acts[t]), b.step(acts[t])
        np.testing.assert_array_equal(ra.rewards, rb.rewards)
        np.testing.assert_array_equal(ra.alive, rb.alive)
        np.testing.assert_array_equal(ra.graph.node_features, rb.graph.node_features)
    if model == "crash":
        assert not a.alive.all()  # some UAVs were out when the state moved


def test_scenario_mismatch_is_refused():
    w = BatchedWorld(CFG, 1)
    with pytest.raises(ValueError, match="does not match"):
        w.load_scenario(0, generate_scenario(scenario_config("hard"), 0))


def _controller_actions(world, rng):
    """Towards the targets with noise: arrivals at different steps, and some contacts on the way."""
    to = world.targets - world.positions
    return np.clip(1.5 * to - 1.2 * world.velocities + rng.normal(0, 0.6, to.shape), -1, 1)


def _same_step(a, b):
    np.testing.assert_array_equal(a.rewards, b.rewards)
    np.testing.assert_array_equal(a.alive, b.alive)
    np.testing.assert_array_equal(a.done, b.done)
    assert [(w, r.seed, r.steps) for w, r in a.finished] == [(w, r.seed, r.steps) for w, r in b.finished]
    for (_, ra), (_, rb) in zip(a.finished, b.finished, strict=True):
        np.testing.assert_array_equal(ra.returns, rb.returns)
        np.testing.assert_array_equal(ra.collision_kinds, rb.collision_kinds)
    for name in ("self_features", "node_features", "edge_features", "mask"):
        assert getattr(a.graph, name).tobytes() == getattr(b.graph, name).tobytes(), name


@pytest.mark.parametrize("model", ["crash", "fly-on"])
def test_worlds_split_between_two_processes_compute_what_one_batch_computes(model):
    """ParallelWorld (half of the worlds in a worker process) against one BatchedWorld: the same rewards, ends,
    graphs and states bit for bit, new episodes' seeds asked for in the same order (a seed source whose answers
    depend on that order, and that parks worlds after a while), and a state that moves between the two, under both
    collision models (which UAVs are alive too)."""
    import dataclasses

    from swarmnav.sim_hil.parallel_world import ParallelWorld

    cfg = dataclasses.replace(scenario_config("easy"), collision_model=model)

    def seed_source():
        rng, asked = np.random.default_rng(7), [0]

        def next_seed(_world):
            asked[0] += 1
            return None if asked[0] > 7 else int(rng.integers(0, 10**6))  # then worlds park

        return next_seed

    one = BatchedWorld(cfg, 5, seed_source=seed_source())
    two = ParallelWorld(cfg, 5, seed_source=seed_source())
    try:
        assert two.split == 2
        g1, g2 = one.reset([3, 4, 5, 6, 7]), two.reset([3, 4, 5, 6, 7])
        assert g1.node_features.tobytes() == g2.node_features.tobytes()
        rng = np.random.default_rng(0)
        ends = []
        for t in range(250):
            u = _controller_actions(one, rng) if t >= 100 else np.zeros((5, 5, 3))  # hover: all time out at once
            r1, r2 = one.step(u), two.step(u)
            _same_step(r1, r2)
            ends.append(len(r1.finished))
        assert ends[99] == 5 and sum(ends) > 7 and not one.active.all()  # ends in both halves at once; some parked
        s1, s2 = one.state_dict(), two.state_dict()
        assert s1.keys() == s2.keys() and all(np.array_equal(s1[k], s2[k]) for k in s1)
        # A checkpoint's world state moves between the two: continue from fresh ones of the other kind (whose
        # seed sources, like one's by now, park every world that finishes).
        three = ParallelWorld(cfg, 5)
        three.load_state_dict(s1)
        four = BatchedWorld(cfg, 5)
        four.load_state_dict(s2)
        for _ in range(20):
            u = _controller_actions(one, rng)
            r1, r3, r4 = one.step(u), three.step(u), four.step(u)
            _same_step(r1, r3)
            _same_step(r1, r4)
        with pytest.raises(ValueError, match="holds 4 worlds, expected 5"):
            three.load_state_dict({k: v[:4] for k, v in s1.items()})
        with pytest.raises(ValueError, match="NaN"):
            three.step(np.full((5, 5, 3), np.nan))
        three.close()
    finally:
        one.close()
        two.close()


def test_a_world_process_that_dies_is_one_clear_error():
    from swarmnav.runtime.errors import SwarmnavError
    from swarmnav.sim_hil.parallel_world import ParallelWorld

    world = ParallelWorld(CFG, 2, seed_source=lambda _w: 1)
    try:
        world.reset([1, 2])
        world._proc.kill()
        world._proc.join()
        with pytest.raises(SwarmnavError, match=r"world process exited \(code -9\)"):
            world.step(np.zeros((2, 2, 3)))
    finally:
        world.close()


def test_a_world_state_written_with_the_stall_memorys_clocks_loads_and_continues_without_them():
    """Checkpoints of the builds that had the stall memory hold its clocks (``_closest``, ``_stall_s``) in their
    world state, whether or not a run used it: the state loads, the clocks dropped, and continues as it would."""
    w = world_with([[1.0, 1.0, 1.0], [3.0, 1.0, 1.0]], [[1.0, 4.0, 1.0], [3.0, 4.0, 1.0]], FAR_OBSTACLE)
    w.step(np.array([[[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]]))
    state = w.state_dict()
    assert "_stall_s" not in state and w.observe().self_features.shape == (1, 2, 6)
    again = BatchedWorld(CFG, 1)
    again.load_state_dict({**state, "_closest": state["_distance"].copy(), "_stall_s": np.full((1, 2), 0.3)})
    u = np.array([[[0.0, 0.5, 0.0], [0.0, 1.0, 0.0]]])
    a, b = w.step(u), again.step(u)
    np.testing.assert_array_equal(a.rewards, b.rewards)
    for name in ("self_features", "node_features", "edge_features", "mask"):
        np.testing.assert_array_equal(getattr(a.graph, name), getattr(b.graph, name))
    assert again.state_dict().keys() == state.keys()


def test_the_pettingzoo_env_passes_pettingzoos_own_api_test_and_crashed_agents_leave():
    from pettingzoo.test import parallel_api_test

    from swarmnav.sim_hil.pettingzoo_env import SwarmNavParallelEnv

    env = SwarmNavParallelEnv(scenario_config("hard"))
    parallel_api_test(env, num_cycles=200)
    obs, _ = env.reset(seed=3)
    assert len(obs) == 5
    left, rng = [], np.random.default_rng(0)
    while env.agents:
        live = list(env.agents)
        _, rewards, terminations, truncations, infos = env.step({a: rng.uniform(-1, 1, 3) for a in live})
        assert set(rewards) == set(live)
        left += [a for a in live if terminations[a] and not infos[a]]  # crashed before the episode's end
        assert all(a not in env.agents for a in left)
    env.close()
    assert left  # random flight in the hard scenario: someone crashes before the end
