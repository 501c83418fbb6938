"""The safety shield (runtime/shield.py): flown through the world's own dynamics and collision test (BatchedWorld),
the shielded motion never collides where the constraints guarantee it; the solver is the exact projection."""

import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, nnls

from swarmnav.runtime import kernels as runtime_kernels
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.limits import VehicleLimits
from swarmnav.runtime.shield import Shield, ShieldConfig, ShieldCounters, closest_acceleration
from swarmnav.sim_hil.evaluate import evaluate, world_limits, world_shield
from swarmnav.sim_hil.scenario import Scenario, WorldConfig, scenario_config
from swarmnav.sim_hil.scripted import GotoController, scripted_controller
from swarmnav.sim_hil.world import BatchedWorld

FEW = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
HORIZON_STEPS = 25  # 2.5 s: braking from full speed takes 0.75 s; the rest shows the UAV stays clear, still pushing

# The one-world clear test runs numpy or compiled (runtime/kernels.py): the tests of one world run on both paths.
KERNELS = ["numpy", "numba"] if runtime_kernels.resolve("auto") == "numba" else ["numpy"]
on_both_paths = pytest.mark.parametrize("kernels", KERNELS)

finite = st.floats(-1.0, 1.0, allow_nan=False)
vector = st.tuples(finite, finite, finite).map(np.array)


def speed_up_to_v_max(x) -> np.ndarray:
    """A vector of the unit cube as a velocity of any direction and any speed up to 1.5 m/s."""
    return x / max(1.0, float(np.linalg.norm(x))) * 1.5


def unit(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    n = np.linalg.norm(x)
    assume(n > 1e-3)
    return x / n


def barrier(gap_m: float, normal_speed_mps: float, braking_mps2: float) -> float:
    """h = gap - stopping distance of the normal approach speed, written out independently of the shield."""
    return gap_m - max(-normal_speed_mps, 0.0) ** 2 / (2.0 * braking_mps2)


def world_shield_on(config: WorldConfig, kernels: str) -> Shield:
    """world_shield (sim_hil/evaluate.py) with its one-world clear test on the given path."""
    return Shield(world_limits(config), uav_radius_m=config.uav_radius_m, obstacle_radius_m=config.obstacle_radius_m,
                  sensor_range_m=config.sensor_range_m, dt_s=config.dt_s, kernels=kernels)  # fmt: skip


def open_world(n_uavs: int, n_obstacles: int, size_m: float = 20.0) -> WorldConfig:
    """A world of the default dynamics whose walls are far away (the shield's one-constraint cases), where no UAV
    ever arrives (its target is never reached)."""
    return WorldConfig(n_uavs=n_uavs, n_obstacles=n_obstacles, arena_size_m=(size_m,) * 3, d_min_m=1e-9, max_steps=10_000)


def fly(config: WorldConfig, obstacles, positions, velocities, nominal_of, shield: Shield, steps: int = HORIZON_STEPS):
    """Fly one world from the given state with the shield on every action; nominal_of(world) -> (N, 3) m/s^2.
    Returns (collision events per UAV, infeasible steps per UAV)."""
    world = BatchedWorld(config, 1)
    try:
        far = np.full((config.n_uavs, 3), config.arena_size_m[0] - 1.0)
        world.load_scenario(0, Scenario(0, np.asarray(obstacles, dtype=np.float64).reshape(-1, 3), np.asarray(positions), far))
        world.velocities[0] = velocities
        counters = ShieldCounters()
        infeasible = np.zeros(config.n_uavs, dtype=np.int64)
        for _ in range(steps):
            nominal = nominal_of(world)[None]
            result = shield.filter(world.positions, world.velocities, world.obstacles, nominal, present=world.alive)
            counters.add(result, counted=world.alive)
            infeasible += result.infeasible[0]
            world.step(result.acceleration / config.a_max_mps2, observe=False)
        assert counters.infeasible_steps == int(infeasible.sum())
        return world.episode_collisions[0], infeasible
    finally:
        world.close()


def full_thrust_at(world: BatchedWorld, i: int, point: np.ndarray) -> np.ndarray:
    """The box corner that points UAV i at `point`: every axis at a_max toward it."""
    return np.sign(point - world.positions[0, i]) * world.config.a_max_mps2


# -- one constraint: never infeasible from a safe state, never a collision ---------------------------------------------
@on_both_paths
@FEW
@given(direction=vector, gap=st.floats(0.05, 1.5), velocity=vector, chase=st.booleans())
def test_full_thrust_at_an_obstacle_from_any_safe_state_never_hits_it(direction, gap, velocity, chase, kernels):
    config = open_world(1, 1)
    shield = world_shield_on(config, kernels)
    margin = shield.config.margin_m
    centre = np.full(3, 10.0)
    n = unit(direction)
    p = centre + n * (0.6 + gap)
    v = speed_up_to_v_max(velocity)
    assume(barrier(gap - margin, float(n @ v), 2.0) >= 0.0)
    steer = (lambda w: full_thrust_at(w, 0, centre)[None]) if chase else (lambda w, a=-n * 2.0: a[None])
    collisions, infeasible = fly(config, [centre], [p], [v], steer, shield)
    assert collisions.sum() == 0 and infeasible.sum() == 0


@on_both_paths
@FEW
@given(direction=vector, gap=st.floats(0.05, 1.5), v1=vector, v2=vector, corners=st.none() | st.tuples(vector, vector))
def test_two_shielded_uavs_at_full_thrust_at_each_other_never_collide(direction, gap, v1, v2, corners, kernels):
    """Full thrust at each other, or (corners) each at a fixed corner of the box: one fleeing at v_max, one chasing."""
    config = open_world(2, 0)
    shield = world_shield_on(config, kernels)
    n = unit(direction)
    p1 = np.full(3, 10.0)
    p2 = p1 - n * (0.4 + gap)  # n points from UAV 2 to UAV 1
    v1, v2 = speed_up_to_v_max(v1), speed_up_to_v_max(v2)
    assume(barrier(gap - shield.config.margin_m, float(n @ (v1 - v2)), 4.0) >= 0.0)  # the pair brakes together

    def at_each_other(world):
        if corners is not None:
            return np.where(np.stack(corners) >= 0, 2.0, -2.0)
        return np.stack([full_thrust_at(world, 0, world.positions[0, 1]), full_thrust_at(world, 1, world.positions[0, 0])])

    collisions, infeasible = fly(config, np.zeros((0, 3)), [p1, p2], [v1, v2], at_each_other, shield)
    assert collisions.sum() == 0 and infeasible.sum() == 0


@on_both_paths
@FEW
@given(start=st.tuples(st.floats(0.4, 5.6), st.floats(0.4, 5.6), st.floats(0.4, 1.6)), velocity=vector, corner=vector)
def test_full_thrust_into_the_walls_and_corners_never_touches_them(start, velocity, corner, kernels):
    config = WorldConfig(n_uavs=1, n_obstacles=0, d_min_m=1e-9)
    shield = world_shield_on(config, kernels)
    p, v = np.array(start), speed_up_to_v_max(velocity)
    low, high = shield.fence_low, shield.fence_high
    assume(all(barrier(p[k] - low[k], v[k], 2.0) >= 0 and barrier(high[k] - p[k], -v[k], 2.0) >= 0 for k in range(3)))
    thrust = np.where(corner >= 0, 2.0, -2.0)
    collisions, infeasible = fly(config, np.zeros((0, 3)), [p], [v], lambda w: thrust[None], shield)
    assert collisions.sum() == 0 and infeasible.sum() == 0


# -- the hard world: every collision of a shielded swarm follows an infeasible step ------------------------------------
@on_both_paths
@settings(max_examples=2, deadline=None)
@given(seed=st.integers(1_000_000, 2_000_000))
def test_in_hard_worlds_a_shielded_swarm_collides_only_after_an_infeasible_step(seed, kernels):
    config = scenario_config("hard")
    shield = world_shield_on(config, kernels)
    rush = GotoController(config, gain=50.0)  # bang-bang: every axis at a_max toward the target, through whatever is there
    worlds = 6
    world = BatchedWorld(config, worlds)
    try:
        graph = world.reset([seed + i for i in range(worlds)])
        infeasible_seen = np.zeros((worlds, config.n_uavs), dtype=bool)  # a UAV that has been infeasible once
        counters = ShieldCounters()
        unexplained = 0
        for _ in range(config.max_steps):
            nominal = np.clip(rush.act(graph), -1, 1) * config.a_max_mps2
            alive = world.alive & world.active[:, None]
            result = shield.filter(world.positions, world.velocities, world.obstacles, nominal, present=world.alive)
            counters.add(result, counted=alive)
            infeasible_seen |= result.infeasible & alive
            before = world.episode_collisions
            step = world.step(result.acceleration / config.a_max_mps2)
            graph = step.graph
            for w, i in zip(*np.nonzero((world.episode_collisions > before) & alive)):
                # Its own steps all feasible, it can only have been hit by a neighbour that was not
                touching = np.linalg.norm(world.positions[w] - world.positions[w, i], axis=-1) < 2 * config.uav_radius_m
                unexplained += not (infeasible_seen[w, i] or (infeasible_seen[w] & touching & alive[w]).any())
            if not world.active.any():
                break
        assert unexplained == 0
        assert counters.interventions > 0  # the rush is shielded all the time: the shield is really in the loop
    finally:
        world.close()


# -- what passes, what brakes --------------------------------------------------------------------------------------
def test_a_hovering_uav_far_from_everything_keeps_any_nominal_bit_for_bit():
    shield = Shield(VehicleLimits())
    rng = np.random.default_rng(0)
    nominal = rng.uniform(-2.0, 2.0, (100, 1, 3))
    result = shield.filter(np.full((100, 1, 3), [3.0, 3.0, 1.0]), np.zeros((100, 1, 3)), np.zeros((0, 3)), nominal)
    assert np.array_equal(result.acceleration, nominal) and not result.intervened.any() and not result.infeasible.any()


@FEW
@given(seed=st.integers(0, 2**31))
def test_a_shielded_acceleration_passes_the_shield_unchanged(seed):
    rng = np.random.default_rng(seed)
    config = scenario_config("hard")
    shield = world_shield(config)
    p = rng.uniform(0.3, [5.7, 5.7, 1.7], (4, 5, 3))
    v = rng.uniform(-0.9, 0.9, (4, 5, 3))
    obstacles = rng.uniform(0.0, [6.0, 6.0, 2.0], (4, 45, 3))
    first = shield.filter(p, v, obstacles, rng.uniform(-2.0, 2.0, (4, 5, 3)))
    again = shield.filter(p, v, obstacles, first.acceleration)
    safe = ~first.infeasible
    assert np.array_equal(again.acceleration[safe], first.acceleration[safe])
    assert not again.intervened[safe].any()


@on_both_paths
def test_an_infeasible_state_brakes_at_the_limit_along_the_normal_and_is_counted(kernels):
    shield = Shield(VehicleLimits(), kernels=kernels)
    # 2 cm from the margin, at 1.5 m/s straight at an obstacle: no acceleration can stop it in time
    obstacle = np.array([[2.0, 3.0, 1.0]])
    p = np.array([[[2.0 + 0.6 + shield.config.margin_m + 0.02, 3.0, 1.0]]])
    v = np.array([[[-1.5, 0.0, 0.0]]])
    result = shield.filter(p, v, obstacle, np.array([[[-2.0, 1.0, -2.0]]]))
    assert result.infeasible.all() and result.intervened.all()
    np.testing.assert_allclose(result.acceleration[0, 0], [2.0, 0.0, 0.0])  # full braking, straight along the normal
    counters = ShieldCounters()
    counters.add(result)
    counters.add(shield.filter(p, -v, obstacle, np.zeros((1, 1, 3))))  # receding: nothing to do
    assert counters.as_dict()["infeasible_steps"] == 1 and counters.as_dict()["decisions"] == 2
    assert counters.as_dict()["interventions"] == 1
    assert counters.as_dict()["mean_delta_a_mps2"] == pytest.approx(np.linalg.norm([4.0, -1.0, 2.0]))


@on_both_paths
def test_a_crashed_uav_is_no_ones_neighbour(kernels):
    shield = Shield(VehicleLimits(), kernels=kernels)
    p = np.array([[3.0, 3.0, 1.0], [3.0, 3.0 + 0.5, 1.0]])
    v = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    nominal = np.array([[0.0, 2.0, 0.0], [0.0, -2.0, 0.0]])
    assert shield.filter(p, v, np.zeros((0, 3)), nominal).intervened.all()
    alone = shield.filter(p, v, np.zeros((0, 3)), nominal, present=np.array([True, False]))
    assert not alone.intervened[0]


# -- batched equals one by one ---------------------------------------------------------------------------------------
@on_both_paths
@FEW
@given(seed=st.integers(0, 2**31))
def test_batched_equals_one_world_and_one_ego_at_a_time(seed, kernels):
    rng = np.random.default_rng(seed)
    shield = world_shield_on(scenario_config("hard"), kernels)
    p = rng.uniform(0.3, [5.7, 5.7, 1.7], (3, 5, 3))
    v = rng.uniform(-0.9, 0.9, (3, 5, 3))
    obstacles = rng.uniform(0.0, [6.0, 6.0, 2.0], (3, 45, 3))
    nominal = rng.uniform(-2.0, 2.0, (3, 5, 3))
    present = rng.random((3, 5)) > 0.2
    batched = shield.filter(p, v, obstacles, nominal, present=present)
    assert batched.intervened.any()
    for w in range(3):
        one_world = shield.filter(p[w], v[w], obstacles[w], nominal[w], present=present[w])
        np.testing.assert_allclose(one_world.acceleration, batched.acceleration[w], atol=1e-12)
        for i in range(5):
            one = shield.filter(p[w], v[w], obstacles[w], nominal[w, [i]], ego=[i], present=present[w])
            np.testing.assert_allclose(one.acceleration[0], batched.acceleration[w, i], atol=1e-12)
            assert one.infeasible[0] == batched.infeasible[w, i]


# -- the solver --------------------------------------------------------------------------------------------------------
@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**31), k=st.integers(1, 12), ball=st.booleans())
def test_the_solver_returns_the_exact_projection_or_proves_there_is_none(seed, k, ball):
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(1, k, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    bounds = rng.uniform(-3.0, 1.5, (1, k))
    nominal = rng.uniform(-2.5, 2.5, (1, 3))
    axis = np.array([2.0, 1.5, 2.5])
    radius = 2.2 if ball else None
    a, feasible = closest_acceleration(nominal, normals, bounds, axis, radius)
    box = [(-x, x) for x in axis]
    if not feasible[0]:  # no point of the box (the ball's inscribed cube, conservatively) meets every constraint
        lp = linprog(np.zeros(3), A_ub=-normals[0], b_ub=-bounds[0], bounds=box)
        assert lp.status == 2 or (ball and np.linalg.norm(lp.x) > radius)
        return
    a = a[0]
    assert (normals[0] @ a >= bounds[0] - 1e-9).all() and (np.abs(a) <= axis + 1e-9).all()
    if ball:
        assert a @ a <= radius**2 + 1e-9
    # KKT: a - nominal is a non-negative combination of the active constraints' normals (and the ball's -a)
    rows = [normals[0][normals[0] @ a - bounds[0] < 1e-7]]
    rows.append(np.diag(np.where(a > axis - 1e-7, -1.0, 0.0)) + np.diag(np.where(a < -axis + 1e-7, 1.0, 0.0)))
    if ball and a @ a > radius**2 - 1e-7:
        rows.append(-a[None])
    active = np.concatenate(rows)
    _, residual = nnls(active.T, a - nominal[0])
    assert residual < 1e-6


# -- configuration, imports, evaluation --------------------------------------------------------------------------------
def test_bad_shield_settings_are_refused_in_one_line():
    for bad in ({"margin_m": -0.1}, {"gamma": 0.0}, {"neighbour_share": 0.3}):
        with pytest.raises(SwarmnavError) as err:
            ShieldConfig(**bad)
        assert "\n" not in str(err.value)
    with pytest.raises(SwarmnavError):
        Shield(VehicleLimits(), config=ShieldConfig(margin_m=0.9))  # no room left inside the fence


def test_the_shield_imports_without_torch_or_pybullet():
    code = ("import sys; sys.modules['torch'] = None; sys.modules['pybullet'] = None\n"
            "import numpy as np\nfrom swarmnav.runtime.shield import Shield\nfrom swarmnav.runtime.limits import VehicleLimits\n"
            "shield = Shield(VehicleLimits())\n"
            "print(shield.filter(np.ones((1, 3)), np.zeros((1, 3)), np.zeros((0, 3)), np.zeros((1, 3))).intervened)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "[False]" in out.stdout


def test_the_world_limits_are_the_world_dynamics():
    config = scenario_config("hard")
    limits = world_limits(config)
    assert limits.a_max_axis_mps2 == (2.0, 2.0, 2.0) and limits.v_max_mps == 1.5
    assert limits.a_max_mps2 >= 2.0 * np.sqrt(3.0)  # the norm never cuts the box the world's u * a_max spans
    np.testing.assert_allclose(limits.fence_low, [0.2, 0.2, 0.2])
    np.testing.assert_allclose(limits.fence_high, [5.8, 5.8, 1.8])


def test_evaluating_scripted_goto_with_the_shield_reports_it_and_collides_less():
    config = scenario_config("hard")
    policy = scripted_controller("goto", config)
    off = evaluate(policy, config, 8, 1_000_000, n_worlds=8)
    on = evaluate(policy, config, 8, 1_000_000, n_worlds=8, shield=world_shield(config))
    shield = on.summary["shield"]
    assert shield["mode"] == "cbf" and shield["interventions"] > 0 and shield["decisions"] > shield["interventions"]
    assert shield["mean_delta_a_mps2"] > 0 and "infeasible_steps" in shield and "shield" not in off.summary
    assert on.summary["collision_rate"] < off.summary["collision_rate"]


@FEW
@given(seed=st.integers(0, 2**31), axis=st.tuples(*[st.floats(0.5, 3.0)] * 3), norm=st.floats(0.5, 6.0))
def test_the_shielded_acceleration_is_inside_the_vehicle_limits_whatever_they_are(seed, axis, norm):
    rng = np.random.default_rng(seed)
    shield = Shield(VehicleLimits(a_max_mps2=norm, a_max_axis_mps2=axis))
    p = rng.uniform(0.3, [5.7, 5.7, 1.7], (4, 5, 3))
    result = shield.filter(p, rng.uniform(-0.9, 0.9, (4, 5, 3)), rng.uniform(0.0, [6.0, 6.0, 2.0], (4, 45, 3)),
                           rng.uniform(-4.0, 4.0, (4, 5, 3)))  # fmt: skip
    a = result.acceleration
    assert (np.abs(a) <= np.array(axis) + 1e-9).all() and (np.linalg.norm(a, axis=-1) <= norm + 1e-9).all()


def test_eval_shield_cbf_writes_its_counters_and_does_not_depend_on_the_batch(tmp_path):
    from swarmnav.cli import main

    runs = {}
    for name, extra in (("off", ["--worlds", "3"]), ("one", ["--shield", "cbf", "--worlds", "1"]),
                        ("three", ["--shield", "cbf", "--worlds", "3"])):  # fmt: skip
        out = tmp_path / f"{name}.json"
        assert main(["eval", "--policy", "scripted:goto", "--episodes", "3", "--seed", "1000000", "--quiet",
                     "--json", str(out), *extra]) == 0  # fmt: skip
        runs[name] = json.loads(out.read_text())
    assert runs["off"]["shield"] == {"mode": "off"}
    one, three = dict(runs["one"]["shield"]), dict(runs["three"]["shield"])
    assert one.pop("mean_delta_a_mps2") == pytest.approx(three.pop("mean_delta_a_mps2"), rel=1e-12)  # summed in another order
    assert one == three and one["mode"] == "cbf"
    outcome = [(e["seed"], e["arrived"], e["collisions"], e["steps"]) for e in runs["one"]["per_episode"]]
    assert outcome == [(e["seed"], e["arrived"], e["collisions"], e["steps"]) for e in runs["three"]["per_episode"]]


def test_the_filter_gives_the_first_filters_accelerations_bit_for_bit():
    """Today's filter (prepared layouts and buffers) against the first one (tests/reference_v1.py) on random worlds:
    one and batched, 1-6 UAVs among 0-50 obstacles (one map or one per world), ego subsets, crashed UAVs, nominal
    commands from zero to beyond the limits, other limits and settings (gamma < 1, a binding norm): every output
    array is the same, bit for bit, and again when the same shield filters it a second time."""
    from reference_v1 import ShieldV1

    rng = np.random.default_rng(26)
    interventions = 0
    for case in range(300):
        limits = VehicleLimits() if case % 3 else VehicleLimits(a_max_mps2=float(rng.uniform(1.5, 3.0)),
                                                                 a_max_axis_mps2=tuple(rng.uniform(1.0, 2.5, 3)))  # fmt: skip
        gamma, margin = float(rng.uniform(0.2, 1.0)), float(rng.uniform(0, 0.1))
        config = ShieldConfig() if case % 4 else ShieldConfig(gamma=gamma, margin_m=margin)
        first, now = ShieldV1(limits, config=config), Shield(limits, config=config)
        lead = () if case % 2 else (int(rng.integers(1, 4)),)
        n, m = int(rng.integers(1, 7)), int(rng.integers(0, 51))
        p, v = rng.uniform(0.3, [5.7, 5.7, 1.7], lead + (n, 3)), rng.normal(0, 0.8, lead + (n, 3))
        obstacles = rng.uniform(0, [6, 6, 2], (lead + (m, 3)) if rng.random() < 0.5 else (m, 3))
        ego = None if rng.random() < 0.5 else sorted(rng.choice(n, int(rng.integers(1, n + 1)), replace=False).tolist())
        nominal = rng.uniform(-3, 3, lead + (n if ego is None else len(ego), 3)) * (rng.random() < 0.7)
        present = (rng.random(lead + (n,)) < 0.7) if rng.random() < 0.4 else None
        want = first.filter(p, v, obstacles, nominal, ego=ego, present=present)
        for _ in range(2):
            got = now.filter(p, v, obstacles, nominal, ego=ego, present=present)
            for name in ("acceleration", "intervened", "infeasible", "delta_mps2"):
                a, b = getattr(want, name), getattr(got, name)
                assert a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes(), (case, name)
        interventions += int(want.intervened.sum())
    assert interventions > 100  # the solver's cases, not only the common tick's


def _same(want, got, where) -> None:
    for name in ("acceleration", "intervened", "infeasible", "delta_mps2"):
        a, b = getattr(want, name), getattr(got, name)
        assert a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes(), (where, name)


@on_both_paths
def test_the_filter_gives_the_second_filters_accelerations_bit_for_bit_on_random_worlds(kernels):
    """Today's filter (one batched test of the common tick for one world, then the filter as it was) against the
    filter before that test (tests/reference_shield_v2.py): one world, up to 12 worlds and a 2-D batch, 1-6 UAVs
    among 0-50 obstacles, states up to v_max and close to obstacles, ego subsets, crashed UAVs, nominal commands
    from zero through exactly the limits to beyond them, other limits (a binding norm) and settings (gamma < 1): every
    output array is the same, bit for bit, twice in a row."""
    from reference_shield_v2 import Shield as ShieldV2

    rng = np.random.default_rng(2626)
    passed = solved = 0
    for case in range(400):
        limits = VehicleLimits() if case % 3 else VehicleLimits(a_max_mps2=float(rng.uniform(1.5, 3.0)),
                                                                 a_max_axis_mps2=tuple(rng.uniform(1.0, 2.5, 3)))  # fmt: skip
        config = ShieldConfig() if case % 5 else ShieldConfig(gamma=float(rng.uniform(0.2, 1.0)), margin_m=0.05)
        before, now = ShieldV2(limits, config=config), Shield(limits, config=config, kernels=kernels)
        lead = [(), (int(rng.integers(1, 13)),), (2, int(rng.integers(1, 4)))][case % 3]
        n, m = int(rng.integers(1, 7)), int(rng.integers(0, 51))
        p = rng.uniform(0.3, [5.7, 5.7, 1.7], lead + (n, 3))
        v = rng.normal(0, 0.8, lead + (n, 3)) * rng.random()
        obstacles = rng.uniform(0, [6, 6, 2], (lead + (m, 3)) if rng.random() < 0.5 else (m, 3))
        ego = None if rng.random() < 0.5 else sorted(rng.choice(n, int(rng.integers(1, n + 1)), replace=False).tolist())
        a = len(ego) if ego is not None else n
        nominal = rng.uniform(-3, 3, lead + (a, 3)) * rng.random() * (rng.random() < 0.8)
        if case % 4 == 0:  # a saturated policy: every axis exactly at the box
            nominal = np.sign(nominal) * np.asarray(limits.a_max_axis_mps2)
        present = (rng.random(lead + (n,)) < 0.7) if rng.random() < 0.4 else None
        want = before.filter(p, v, obstacles, nominal, ego=ego, present=present)
        for _ in range(2):
            _same(want, now.filter(p, v, obstacles, nominal, ego=ego, present=present), case)
        passed += not want.intervened.any()
        solved += int(want.intervened.sum())
    assert passed > 40 and solved > 300  # both paths: the common tick's and the solver's


@on_both_paths
@pytest.mark.parametrize("gain", [1.0, 50.0])
def test_the_filter_gives_the_second_filters_accelerations_bit_for_bit_in_flight(gain, kernels):
    """The states a flight meets: 8 hard worlds flown with scripted goto (gain 1; gain 50, bang-bang through
    whatever is there) behind the shield, each step filtered by today's filter and by the one before it
    (tests/reference_shield_v2.py), batched and world by world: the same arrays, bit for bit, and the same flight."""
    from reference_shield_v2 import Shield as ShieldV2

    config = scenario_config("hard")
    now, before = world_shield_on(config, kernels), ShieldV2(world_limits(config), uav_radius_m=config.uav_radius_m,
                                                 obstacle_radius_m=config.obstacle_radius_m,
                                                 sensor_range_m=config.sensor_range_m, dt_s=config.dt_s)  # fmt: skip
    goto = GotoController(config, gain=gain)
    world = BatchedWorld(config, 8)
    try:
        graph = world.reset(list(range(2_600_000, 2_600_008)))
        steps = interventions = 0
        while world.active.any() and steps < 60:
            nominal = np.clip(goto.act(graph), -1, 1) * config.a_max_mps2
            args = (world.positions, world.velocities, world.obstacles, nominal)
            want = before.filter(*args, present=world.alive)
            _same(want, now.filter(*args, present=world.alive), steps)
            if steps % 10 == 0:
                for w in range(8):
                    one = [x[w] for x in args]
                    _same(before.filter(*one, present=world.alive[w]), now.filter(*one, present=world.alive[w]), (steps, w))
            interventions += int(want.intervened.sum())
            graph = world.step(want.acceleration / config.a_max_mps2).graph
            steps += 1
        assert interventions > 20
    finally:
        world.close()


@on_both_paths
@pytest.mark.filterwarnings("ignore:invalid value encountered")  # an inf meets a zero in the common tick's test first
def test_a_nan_or_inf_nominal_is_refused_in_one_world_and_among_many(kernels):
    shield = Shield(VehicleLimits(), kernels=kernels)
    p, v = np.full((4, 2, 3), [3.0, 3.0, 1.0]) + [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], np.zeros((4, 2, 3))
    for bad in (np.nan, np.inf):
        nominal = np.zeros((4, 2, 3))
        nominal[2, 1, 0] = bad
        with pytest.raises(ValueError, match="NaN or inf"):
            shield.filter(p, v, np.zeros((0, 3)), nominal)
        with pytest.raises(ValueError, match="NaN or inf"):
            shield.filter(p[2], v[2], np.zeros((0, 3)), nominal[2])


@on_both_paths
def test_a_result_that_changed_nothing_cannot_be_changed_in_place(kernels):
    """The common tick's flags are shared by every such result: read-only, so no caller can corrupt the next."""
    shield = Shield(VehicleLimits(), kernels=kernels)
    result = shield.filter(np.array([[3.0, 3.0, 1.0]]), np.zeros((1, 3)), np.zeros((0, 3)), np.zeros((1, 3)))
    assert not result.intervened.any()
    with pytest.raises(ValueError):
        result.intervened[0] = True
    result.acceleration[0] = 1.0  # the acceleration is the caller's own copy
    again = shield.filter(np.array([[3.0, 3.0, 1.0]]), np.zeros((1, 3)), np.zeros((0, 3)), np.zeros((1, 3)))
    assert not again.acceleration.any()
