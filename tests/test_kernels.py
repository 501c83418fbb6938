"""The compiled kernels (runtime/kernels.py) give the numpy path's figures: the graph of one world bit for bit, the
shield's clear test the same decision, the runtime's setpoints the same; the choice of path is explicit and a bad
one is refused in one line. Without numba only the numpy path's tests run."""

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarmnav.runtime import kernels
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import NeighbourGraphBuilder, build_neighbour_graph
from swarmnav.runtime.limits import VehicleLimits
from swarmnav.runtime.safety import geofence
from swarmnav.runtime.shield import Shield, ShieldConfig, _ClearTest

HAS_NUMBA = kernels.resolve("auto") == "numba"
needs_numba = pytest.mark.skipif(not HAS_NUMBA, reason="numba is not installed (pip install 'swarmnav[fast]')")
GRAPH_ARRAYS = ("self_features", "node_features", "edge_features", "mask")


def graph_case(rng, n, m, *, tied=False):
    """One world of n UAVs and m obstacles in a random arena (`tied`: on a 0.5 m grid, where distances tie), and
    the builder's options: K, the range (nothing to everything in it), an ego subset, crashed UAVs."""
    arena = rng.uniform(1.0, 8.0, 3)
    p, t, o = rng.uniform(0, arena, (n, 3)), rng.uniform(0, arena, (n, 3)), rng.uniform(0, arena, (m, 3))
    v = rng.normal(0, 1, (n, 3))
    if tied:
        p, t, o, arena = np.round(p * 2) / 2, np.round(t * 2) / 2, np.round(o * 2) / 2, np.ceil(arena)
        v[:, 0] = 0.0
    options = {
        "k": int(rng.choice([1, 8, 24, 64, 200])),
        "sensor_range_m": float(rng.choice([0.05, 0.3, 2.0, 5.0, 100.0])),
        "ego": None if rng.random() < 0.5 else sorted(rng.choice(n, int(rng.integers(1, n + 1)), replace=False).tolist()),
        "present": None if rng.random() < 0.5 else rng.random(n) < rng.choice([0.0, 0.5, 0.8]),
    }
    return (p, v, t, o, tuple(arena)), options


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()


def assert_same_graph(got, want, where) -> None:
    """Every array of the same dtype, shape and values, and the slots that hold an entity the same bytes (an empty
    slot is zeros on both paths; the sign of such a zero follows the order of the entities out of range)."""
    for name in GRAPH_ARRAYS:
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), (where, name)
    assert same_bits(got.self_features, want.self_features), where
    assert same_bits(got.node_features[want.mask], want.node_features[want.mask]), where
    assert same_bits(got.edge_features[want.mask], want.edge_features[want.mask]), where


# -- the graph ---------------------------------------------------------------------------------------------------
@needs_numba
def test_the_compiled_graph_is_the_numpy_graph_bit_for_bit_on_random_worlds():
    """1-8 UAVs among 0-60 obstacles, K 1-200, ranges from nothing to everything, ego subsets, crashed UAVs: every
    array of the graph has the numpy builder's dtype, shape and values, every slot that holds an entity its bytes."""
    rng = np.random.default_rng(2627)
    for case in range(300):
        args, options = graph_case(rng, int(rng.integers(1, 9)), int(rng.integers(0, 61)))
        want = build_neighbour_graph(*args, **options, kernels="numpy")
        got = build_neighbour_graph(*args, **options, kernels="numba")
        assert_same_graph(got, want, case)


@needs_numba
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(1, 6),
    m=st.integers(0, 8),
    k=st.integers(1, 30),
    coords=st.lists(st.floats(-3.0, 9.0, allow_nan=False, width=32), min_size=3 * 20, max_size=3 * 20),
    speeds=st.lists(st.floats(-2.0, 2.0, allow_nan=False, width=32), min_size=18, max_size=18),
    gone=st.lists(st.booleans(), min_size=6, max_size=6),
)
def test_the_compiled_graph_is_the_numpy_graph_bit_for_bit_on_generated_worlds(n, m, k, coords, speeds, gone):
    """Hypothesis's worlds: UAVs, targets and obstacles anywhere (outside the arena too, on top of each other),
    any K: the same bytes (ties aside: the distances, masks and self features always, every slot where no two
    entities are at the same distance)."""
    xyz = np.array(coords, dtype=np.float64).reshape(-1, 3)
    p, t, o = xyz[:n], xyz[6 : 6 + n], xyz[12 : 12 + m]
    v = np.array(speeds, dtype=np.float64).reshape(6, 3)[:n]
    present = ~np.array(gone[:n])
    options = {"k": k, "sensor_range_m": 2.0, "present": present}
    want = build_neighbour_graph(p, v, t, o, (6.0, 6.0, 2.0), **options, kernels="numpy")
    got = build_neighbour_graph(p, v, t, o, (6.0, 6.0, 2.0), **options, kernels="numba")
    for name in ("self_features", "mask"):
        assert same_bits(getattr(got, name), getattr(want, name)), name
    np.testing.assert_array_equal(got.node_features[..., 9], want.node_features[..., 9])
    distance = want.node_features[..., 9]
    for i in range(len(distance)):
        d = distance[i][want.mask[i]]
        if len(np.unique(d)) == len(d):  # no ties: the same slots
            seen = want.mask[i]
            assert same_bits(got.node_features[i, seen], want.node_features[i, seen])
            assert same_bits(got.edge_features[i, seen], want.edge_features[i, seen])
            np.testing.assert_array_equal(got.node_features[i], want.node_features[i])
        else:  # ties: the same rows as a set
            assert sorted(map(tuple, got.node_features[i])) == sorted(map(tuple, want.node_features[i]))


@needs_numba
def test_on_tied_distances_the_compiled_graph_holds_the_same_entities_nearest_first():
    """On a 0.5 m grid distances tie exactly: the slot order of two entities at one distance is each path's own
    (the kernel keeps the lower column first), so masks, self features and the distances are the same, slot for
    slot, and the rows nearer than the farthest kept the same as a set."""
    rng = np.random.default_rng(2628)
    for _ in range(150):
        args, options = graph_case(rng, int(rng.integers(1, 9)), int(rng.integers(0, 61)), tied=True)
        want = build_neighbour_graph(*args, **options, kernels="numpy")
        got = build_neighbour_graph(*args, **options, kernels="numba")
        np.testing.assert_array_equal(got.mask, want.mask)
        assert same_bits(got.self_features, want.self_features)
        np.testing.assert_array_equal(got.node_features[..., 9], want.node_features[..., 9])
        for i in range(len(got.mask)):
            d = got.node_features[i, got.mask[i], 9]
            if len(d):
                nearer = [g.node_features[i, g.mask[i] & (g.node_features[i, :, 9] < d[-1])] for g in (got, want)]
                assert sorted(map(tuple, nearer[0])) == sorted(map(tuple, nearer[1]))


@needs_numba
def test_the_runtime_builder_with_its_targets_set_once_builds_the_numpy_graph():
    """The runtime's use: one builder per mission, targets set once, builds given none, then new obstacles."""
    rng = np.random.default_rng(7)
    (p, v, t, o, arena), _ = graph_case(rng, 5, 45)
    builders = [NeighbourGraphBuilder(5, o, arena, ego=[0, 2, 4], kernels=path) for path in ("numpy", "numba")]
    assert [b.kernels for b in builders] == ["numpy", "numba"]
    for b in builders:
        b.set_targets(t)
    for step in range(20):
        if step == 10:
            o = rng.uniform(0, arena, (45, 3))
            for b in builders:
                b.set_obstacles(o)
        p = p + rng.normal(0, 0.05, p.shape)
        want, got = (b.build(p, v, None) for b in builders)
        assert_same_graph(got, want, step)


@needs_numba
def test_a_reusing_builder_refills_one_graph_and_leaves_nothing_of_the_last_build():
    """The runtime's builder (reuse=True) returns the same arrays every build, its model inputs views of them; each
    build is the numpy graph, whatever the one before held: the swarm packed among the obstacles (every slot full),
    then spread out of each other's range (most slots empty), UAVs crashing and coming back, then packed again."""
    rng = np.random.default_rng(11)
    arena = (6.0, 6.0, 2.0)
    o = rng.uniform(0, arena, (45, 3))
    t = rng.uniform(0, arena, (5, 3))
    reusing = NeighbourGraphBuilder(5, o, arena, ego=[0, 1, 3], kernels="numba", reuse=True)
    fresh = NeighbourGraphBuilder(5, o, arena, ego=[0, 1, 3], kernels="numpy")
    for b in (reusing, fresh):
        b.set_targets(t)
    corners = np.array([[0.1, 0.1, 0.1], [5.9, 5.9, 1.9], [0.1, 5.9, 1.9], [5.9, 0.1, 0.1], [3.0, 3.0, 1.0]])
    first = None
    for step in range(30):
        packed = step < 10 or step >= 20
        p = rng.uniform([2.5, 2.5, 0.8], [3.5, 3.5, 1.2], (5, 3)) if packed else corners + rng.normal(0, 0.02, (5, 3))
        v = rng.normal(0, 1, (5, 3))
        present = None if step % 3 else rng.random(5) < 0.6
        got, want = reusing.build(p, v, None, present=present), fresh.build(p, v, None, present=present)
        assert_same_graph(got, want, step)
        first = first or got
        assert got is first  # the same graph, refilled
        inputs = got.as_inputs()
        assert all(np.shares_memory(inputs[name], getattr(got, name)) for name in GRAPH_ARRAYS)
    assert fresh.build(p, v, None) is not fresh.build(p, v, None)  # without reuse: a new graph every build


def test_the_bound_actor_reads_each_refill_of_its_graph_as_session_run_does():
    """OnnxActor.bound runs the model on the reusing builder's own arrays (onnxruntime's I/O binding): after every
    refill it gives exactly what OnnxActor.accelerations gives on the same graph, in the one array it returns."""
    from swarmnav.policies import shipped_policy
    from swarmnav.runtime.actor import OnnxActor

    actor = OnnxActor(shipped_policy())
    rng = np.random.default_rng(5)
    arena = (6.0, 6.0, 2.0)
    builder = NeighbourGraphBuilder(5, rng.uniform(0, arena, (45, 3)), arena, ego=[0, 2, 4], kernels="numba", reuse=True)
    builder.set_targets(rng.uniform(0, arena, (5, 3)))
    graph = builder.build(rng.uniform(0, arena, (5, 3)), np.zeros((5, 3)), None)
    infer = actor.bound(graph)
    out, before = infer(), None
    for step in range(12):
        assert builder.build(rng.uniform(0, arena, (5, 3)), rng.normal(0, 1, (5, 3)), None) is graph
        got = infer()
        assert got is out and got.shape == (3, 3)
        np.testing.assert_array_equal(got, actor.accelerations(graph))
        assert before is None or not np.array_equal(got, before), step  # it follows the refill
        before = got.copy()
    numpy_builder = NeighbourGraphBuilder(5, rng.uniform(0, arena, (45, 3)), arena, kernels="numpy")
    unbound = numpy_builder.build(rng.uniform(0, arena, (5, 3)), np.zeros((5, 3)), rng.uniform(0, arena, (5, 3)))
    with pytest.raises(ValueError, match="refilled in place"):
        actor.bound(unbound)  # a new graph every build: a binding would hold the first one's arrays


def test_batched_worlds_build_with_numpy_whatever_the_choice():
    """Training's batches stay on the numpy path (one call there already covers many rows): the same graphs."""
    builder = NeighbourGraphBuilder(5, np.zeros((4, 3, 3)), (6.0, 6.0, 2.0), kernels="auto")
    assert builder.kernels == "numpy"


# -- the shield's clear test -----------------------------------------------------------------------------------------
def clear_tests(limits, config, n, m, ego):
    return [_ClearTest(Shield(limits, config=config, kernels=path), (), n, m, tuple(ego)) for path in ("numpy", "numba")]


@needs_numba
def test_the_compiled_clear_test_decides_as_the_numpy_one_on_random_states_near_its_edge():
    """Random worlds scaled so that about half the ticks pass: 1-6 UAVs among 0-50 obstacles, ego subsets, crashed
    UAVs, states from hovering to v_max close to obstacles and walls, nominals through exactly the box to beyond it,
    other limits (a binding norm) and shares (a neighbour's share above one half): the same decision every time."""
    rng = np.random.default_rng(2626)
    decisions = {True: 0, False: 0}
    for case in range(1500):
        limits = VehicleLimits() if case % 3 else VehicleLimits(a_max_mps2=float(rng.uniform(1.5, 3.0)),
                                                                 a_max_axis_mps2=tuple(rng.uniform(1.0, 2.5, 3)))  # fmt: skip
        config = ShieldConfig() if case % 4 else ShieldConfig(neighbour_share=float(rng.uniform(0.5, 1.0)), margin_m=0.05)
        n, m = int(rng.integers(1, 7)), int(rng.integers(0, 51))
        ego = sorted(rng.choice(n, int(rng.integers(1, n + 1)), replace=False).tolist()) if rng.random() < 0.4 else range(n)
        ego = list(ego)
        p = rng.uniform(0.3, [5.7, 5.7, 1.7], (n, 3))
        v = rng.normal(0, 0.8, (n, 3)) * rng.random()
        obstacles = rng.uniform(0, [6, 6, 2], (m, 3)) * (1.0 if rng.random() < 0.5 else 3.0)
        nominal = rng.uniform(-3, 3, (len(ego), 3)) * rng.random() * (rng.random() < 0.9)
        if case % 5 == 0:
            nominal = np.sign(nominal) * np.asarray(limits.a_max_axis_mps2)  # every axis exactly at the box
        present = (rng.random((1, n)) < 0.7) if rng.random() < 0.4 else None  # (worlds, N), as filter passes it
        numpy_test, numba_test = clear_tests(limits, config, n, m, ego)
        want = numpy_test.passes(p, v, obstacles, nominal, present)
        assert numba_test.passes(p, v, obstacles, nominal, present) == want, case
        decisions[want] += 1
    assert min(decisions.values()) > 300  # both answers, many times


@needs_numba
def test_the_ticks_one_call_after_inference_is_exactly_its_parts_together():
    """_tick_after (the common tick's one compiled call after inference) copies the nominal to float64 and says True
    exactly where the largest-component test, the shield's clear test (shield on) and the fence's on the egos' rows
    (fence on) all pass: random states near each test's edge, NaN and inf among the nominals."""
    rng = np.random.default_rng(27)
    after, clear, fence, largest = (kernels.kernel(k) for k in ("after", "clear", "fence", "largest"))
    low, high = np.array([0.2, 0.2, 0.2]), np.array([5.8, 5.8, 1.8])
    outcomes = {True: 0, False: 0}
    for case in range(1500):
        limits = VehicleLimits() if case % 3 else VehicleLimits(a_max_mps2=float(rng.uniform(1.5, 3.0)),
                                                                 a_max_axis_mps2=tuple(rng.uniform(1.0, 2.5, 3)))  # fmt: skip
        n, m = int(rng.integers(1, 7)), int(rng.integers(0, 40))
        ego = sorted(rng.choice(n, int(rng.integers(1, n + 1)), replace=False).tolist())
        p = rng.uniform(0.3, [5.7, 5.7, 1.7], (n, 3))
        v = rng.normal(0, 0.8, (n, 3)) * rng.random()
        obstacles = rng.uniform(0, [6, 6, 2], (m, 3)) * (1.0 if rng.random() < 0.5 else 3.0)
        nominal = (rng.uniform(-3, 3, (len(ego), 3)) * rng.random()).astype(np.float32)
        if case % 50 == 0:
            nominal[-1, int(rng.integers(3))] = rng.choice([np.nan, np.inf, -np.inf])
        shield = Shield(limits, fence_low=low, fence_high=high, kernels="numba")
        o, rows, everyone, params = shield.compiled_clear_args(n, obstacles, ego)
        a_axis = np.asarray(limits.a_max_axis_mps2, dtype=np.float64)
        a_min, a_norm_sq = float(a_axis.min()), limits.a_max_mps2**2
        shield_on, fence_on = case % 4 != 1, case % 4 != 2
        accel, copy = np.empty((len(ego), 3)), np.empty((len(ego), 3))
        big = largest(nominal, copy)
        want = (big <= a_min and 3 * big * big <= a_norm_sq and (not shield_on or clear(p, v, o, copy, rows, everyone, params))
                and (not fence_on or fence(p, v, rows, low, high, a_axis)))  # fmt: skip
        got = after(nominal, accel, p, v, o, rows, everyone, params, shield_on, low, high, a_axis, fence_on, a_min, a_norm_sq)
        assert got == want, case
        np.testing.assert_array_equal(accel, nominal.astype(np.float64))
        outcomes[bool(want)] += 1
    assert min(outcomes.values()) > 300  # both answers, many times


@needs_numba
@pytest.mark.filterwarnings("ignore:invalid value encountered")
def test_the_compiled_clear_test_fails_on_nan_or_inf_as_the_numpy_one():
    numpy_test, numba_test = clear_tests(VehicleLimits(), ShieldConfig(), 2, 1, [0, 1])
    p, v, o = np.array([[3.0, 3.0, 1.0], [4.0, 3.0, 1.0]]), np.zeros((2, 3)), np.array([[1.0, 1.0, 1.0]])
    for bad in (np.nan, np.inf, -np.inf):
        for where in ("p", "v", "a"):
            args = {"p": p.copy(), "v": v.copy(), "a": np.zeros((2, 3))}
            args[where][1, 2] = bad
            want = numpy_test.passes(args["p"], args["v"], o, args["a"], None)
            assert numba_test.passes(args["p"], args["v"], o, args["a"], None) == want, (bad, where)
    assert numba_test.passes(p, v, o, np.zeros((2, 3)), None)


@needs_numba
def test_the_geofence_kernel_agrees_with_the_geofences_common_case():
    rng = np.random.default_rng(3)
    fence = kernels.kernel("fence")
    low, high, a_max = np.array([0.2, 0.2, 0.2]), np.array([5.8, 5.8, 1.8]), np.array([2.0, 1.5, 2.5])
    outcomes = set()
    for _ in range(2000):
        p = rng.uniform(0.0, [6.0, 6.0, 2.0], (int(rng.integers(1, 6)), 3))
        v = rng.normal(0, 1.0, p.shape)
        _, fenced = geofence(p, v, np.zeros_like(p), low, high, a_max)
        stop = p + v * np.abs(v) / (2.0 * a_max)
        inside = bool((np.minimum(stop, p) >= low).all() and (np.maximum(stop, p) <= high).all())
        assert fence(p, v, np.arange(len(p)), low, high, a_max) == inside
        assert inside <= (not fenced.any())
        outcomes.add(inside)
    assert outcomes == {True, False}


# -- the runtime -------------------------------------------------------------------------------------------------
@needs_numba
def test_the_runtime_sends_the_same_setpoints_and_counts_on_either_path():
    """Scripted flights of the shipped policy (swarm and one vehicle, shield on and off, telemetry missing, late,
    stale and from grounded vehicles, speeds that make the shield and the fence act): every setpoint (vehicle, seq,
    acceleration, flags) and every counter the same on the numpy and the compiled path."""
    from swarmnav.policies import shipped_policy
    from swarmnav.runtime.actor import OnnxActor
    from swarmnav.runtime.core import RuntimeCore
    from swarmnav.runtime.mission import make_mission, parse_mission
    from swarmnav.runtime.safety import SafetyConfig
    from swarmnav.runtime.wire import Telemetry
    from swarmnav.sim_hil.scenario import generate_scenario, scenario_config

    actor = OnnxActor(shipped_policy())
    flags_seen = 0
    for case in range(4):
        rng = np.random.default_rng(case)
        n = (5, 3, 8, 5)[case]
        s = generate_scenario(scenario_config("hard"), case)
        m = parse_mission(make_mission(np.r_[s.starts, s.targets][:n], np.r_[s.targets, s.starts][:n], s.obstacles, swarm="t"))
        ids = list(m.vehicle_ids)
        egos = ids if case % 2 else [ids[int(rng.integers(n))]]
        safety = SafetyConfig(shield="cbf" if case < 3 else "off")
        cores = [RuntimeCore(actor, m, egos, safety, kernels=path) for path in ("numpy", "numba")]
        assert [c.kernels for c in cores] == ["numpy", "numba"]
        pos, vel = m.starts.copy(), np.zeros((n, 3))
        for t in range(40):
            now = 100.0 + 0.1 * t
            for j, vid in enumerate(ids):
                if rng.random() < 0.1:
                    continue
                vel[j] = rng.normal(0, 3, 3) if rng.random() < 0.05 else np.clip(vel[j] + rng.normal(0, 0.3, 3), -1.5, 1.5)
                pos[j] += vel[j] * 0.1
                late = rng.choice([0.0, 0.05, 0.7, 1.2], p=[0.85, 0.05, 0.05, 0.05])
                telemetry = Telemetry(vid, t, 0, t * 100, tuple(pos[j]), tuple(vel[j]), armed=rng.random() > 0.05,
                                      landed_state=2)  # fmt: skip
                for core in cores:
                    core.accept(telemetry, received_s=now - late)
            sent = [[(sp.vehicle, sp.seq, sp.t_boot_ms, sp.acceleration, sp.flags) for sp in c.tick(now)] for c in cores]
            assert sent[0] == sent[1], (case, t)
            flags_seen |= sum(1 << sp[4] for sp in sent[0])
        assert cores[0].counters.as_dict() == cores[1].counters.as_dict()
    assert flags_seen.bit_count() >= 4  # policy, hold, geofence, shield: the branches were taken


# -- the choice ---------------------------------------------------------------------------------------------------
def test_the_numpy_path_is_chosen_explicitly_and_a_bad_choice_is_refused_in_one_line(monkeypatch):
    assert kernels.resolve("numpy") == "numpy"
    assert NeighbourGraphBuilder(2, np.zeros((1, 3)), (6.0, 6.0, 2.0), kernels="numpy").kernels == "numpy"
    assert Shield(VehicleLimits(), kernels="numpy").kernels == "numpy"
    for bad in ("fast", "NUMBA", ""):
        with pytest.raises(SwarmnavError, match="unknown kernels") as err:
            NeighbourGraphBuilder(2, np.zeros((1, 3)), (6.0, 6.0, 2.0), kernels=bad)
        assert "\n" not in str(err.value)
        with pytest.raises(SwarmnavError, match="unknown kernels"):
            Shield(VehicleLimits(), kernels=bad)
    monkeypatch.setenv(kernels.KERNELS_ENV, "numpy")
    assert kernels.resolve() == "numpy"
    monkeypatch.setenv(kernels.KERNELS_ENV, "gpu")
    with pytest.raises(SwarmnavError, match="SWARMNAV_KERNELS"):
        kernels.resolve()


def test_without_numba_auto_is_numpy_and_numba_is_refused_in_one_line(monkeypatch):
    """numba missing (or not loading): auto takes numpy, an explicit numba says what to install."""
    monkeypatch.setattr(kernels, "_compiled", None)
    monkeypatch.setattr(kernels, "_numba_error", "ModuleNotFoundError: No module named 'numba'")
    assert kernels.resolve("auto") == "numpy"
    assert NeighbourGraphBuilder(2, np.zeros((1, 3)), (6.0, 6.0, 2.0), kernels="auto").kernels == "numpy"
    with pytest.raises(SwarmnavError, match=r"swarmnav\[fast\]") as err:
        kernels.resolve("numba")
    assert "\n" not in str(err.value)


def test_the_runtime_layer_imports_and_builds_without_numba():
    """numba is optional: with it hidden, the graph and the shield still run (on numpy) and auto says so."""
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import numpy as np\n"
        "from swarmnav.runtime.graph import build_neighbour_graph, NeighbourGraphBuilder\n"
        "from swarmnav.runtime.shield import Shield\n"
        "from swarmnav.runtime.limits import VehicleLimits\n"
        "b = NeighbourGraphBuilder(2, np.zeros((1, 3)), (6.0, 6.0, 2.0))\n"
        "g = b.build(np.ones((2, 3)), np.zeros((2, 3)), np.ones((2, 3)))\n"
        "s = Shield(VehicleLimits()); s.filter(np.full((1, 3), 3.0), np.zeros((1, 3)), np.zeros((0, 3)), np.zeros((1, 3)))\n"
        "print(b.kernels, s.kernels)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["numpy", "numpy"]


@needs_numba
def test_with_no_writable_cache_folder_the_kernels_still_compile_and_run(tmp_path):
    """A process that can write no cache folder (numba finds no cache locator: not next to the source, not
    NUMBA_CACHE_DIR, no home) still gets every kernel, uncached, compiled in memory on first use (the cheapest one
    run here: each compile costs seconds)."""
    code = (
        "from numba.core import caching\n"
        "caching.CacheImpl._locator_classes = []  # what numba is left with where no folder is writable\n"
        "import numpy as np\n"
        "from swarmnav.runtime import kernels\n"
        "names = ('graph', 'clear', 'fence', 'after')\n"
        "print(kernels.resolve('auto'), *(type(kernels.kernel(k)._cache).__name__ for k in names))\n"
        "p, v = np.array([[1.0, 1.0, 1.0], [0.1, 1.0, 1.0]]), np.array([[0.1, 0.0, 0.0], [-1.0, 0.0, 0.0]])\n"
        "fence = kernels.kernel('fence')\n"
        "rows = np.arange(2)\n"
        "print(fence(p, v, rows[:1], np.full(3, 0.2), np.full(3, 5.8), np.full(3, 2.0)), fence(p, v, rows,\n"
        "      np.full(3, 0.2), np.full(3, 5.8), np.full(3, 2.0)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["numba", "NullCache", "NullCache", "NullCache", "NullCache", "True", "False"]


@needs_numba
def test_bench_runtime_reports_the_bare_calls_beside_the_tick():
    """`swarmnav bench runtime`'s figures from one short run: on the compiled path the tick, its own actor call, the
    bare session.run and the bare bound call, each over every tick, and the ratios of the tick to each; the numpy path
    (no bound call: its graph is new every build) has no bound figure."""
    from swarmnav.policies import shipped_policy
    from swarmnav.runtime.bench import bench_runtime

    figures = bench_runtime(str(shipped_policy()), ticks=40, startup=False)
    assert figures["kernels"] == ["numpy", "numba"]
    for mode, bare in (("swarm", "inference"), ("one_vehicle", "one_vehicle_inference")):
        for name in (mode, bare, f"{mode}_inference_bound", f"{mode}_inference_in_tick"):
            assert figures[name]["samples"] == 40 and figures[name]["median_us"] > 0, name
        ratios = figures[f"{mode}_ratios"]
        assert ratios["tick_over_inference"] == figures[mode]["median_us"] / figures[bare]["median_us"]
        assert ratios["tick_over_inference_bound"] == figures[mode]["median_us"] / figures[f"{mode}_inference_bound"]["median_us"]
        assert f"{mode}_inference_bound" not in figures["numpy"]
