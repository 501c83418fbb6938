"""The observation graph: the contract between training and flight."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmnav.runtime.graph import (
    EDGE_DIM,
    ENTITY_TYPES,
    GRAPH_SCHEMA_VERSION,
    NODE_DIM,
    SELF_DIM,
    build_neighbour_graph,
)

ARENA = (6.0, 6.0, 2.0)
TYPE = {name: 10 + i for i, name in enumerate(ENTITY_TYPES)}


def random_world(rng, n=5, m=45):
    p = rng.uniform(0.2, np.array(ARENA) - 0.2, (n, 3))
    v = rng.normal(0, 0.7, (n, 3))
    t = rng.uniform(0.2, np.array(ARENA) - 0.2, (n, 3))
    o = rng.uniform(0.4, np.array(ARENA) - 0.4, (m, 3))
    return p, v, t, o


def slot_set(graph, agent):
    """The agent's slots as a set of rounded feature rows (order-free)."""
    rows = graph.node_features[agent][graph.mask[agent]]
    return sorted(tuple(np.round(r, 5)) for r in rows)


def test_shapes_dtypes_and_schema():
    p, v, t, o = random_world(np.random.default_rng(0))
    g = build_neighbour_graph(p, v, t, o, ARENA, k=24)
    assert g.self_features.shape == (5, SELF_DIM) and g.self_features.dtype == np.float32
    assert g.node_features.shape == (5, 24, NODE_DIM) and g.node_features.dtype == np.float32
    assert g.edge_features.shape == (5, 24, EDGE_DIM)
    assert g.mask.shape == (5, 24) and g.mask.dtype == bool
    assert GRAPH_SCHEMA_VERSION == "swarmnav.graph/1"


def test_features_follow_the_paper():
    p, v, t, o = random_world(np.random.default_rng(1), m=0)
    g = build_neighbour_graph(p, v, t, o, ARENA, k=24, sensor_range_m=100.0)
    np.testing.assert_allclose(g.self_features[0], np.r_[t[0] - p[0], v[0]], rtol=1e-6)
    # find UAV 1 in agent 0's slots by its relative position
    uav_slots = np.flatnonzero(g.node_features[0, :, TYPE["uav"]] == 1)
    rel = g.node_features[0, uav_slots, 0:3]
    j = uav_slots[np.argmin(np.abs(rel - (p[1] - p[0])).sum(-1))]
    np.testing.assert_allclose(g.node_features[0, j, 0:3], p[1] - p[0], rtol=1e-5)
    np.testing.assert_allclose(g.node_features[0, j, 3:6], v[1] - v[0], rtol=1e-5)
    np.testing.assert_allclose(g.node_features[0, j, 6:9], t[1] - p[1], rtol=1e-5)
    np.testing.assert_allclose(g.node_features[0, j, 9], np.linalg.norm(p[1] - p[0]), rtol=1e-5)
    np.testing.assert_allclose(g.edge_features[0, j], np.r_[p[1] - p[0], v[1] - v[0], np.linalg.norm(p[1] - p[0])], rtol=1e-5)
    # the own target: relative position, zero velocity, no target of its own
    tgt = np.flatnonzero(g.node_features[0, :, TYPE["target"]] == 1)
    assert len(tgt) == 1
    np.testing.assert_allclose(g.node_features[0, tgt[0], 0:3], t[0] - p[0], rtol=1e-5)
    np.testing.assert_allclose(g.node_features[0, tgt[0], 3:6], -v[0], rtol=1e-5)
    assert not g.node_features[0, tgt[0], 6:9].any()
    # walls: six, each the nearest point of its plane
    walls = g.node_features[0, g.node_features[0, :, TYPE["wall"]] == 1, 0:3]
    assert len(walls) == 6
    np.testing.assert_allclose(np.sort(np.abs(walls).sum(-1)), np.sort(np.r_[p[0], np.array(ARENA) - p[0]]), rtol=1e-5)
    assert (np.count_nonzero(walls, axis=-1) <= 1).all()


def test_slots_are_nearest_first_and_the_ego_is_not_its_own_neighbour():
    p, v, t, o = random_world(np.random.default_rng(2))
    g = build_neighbour_graph(p, v, t, o, ARENA, k=24)
    for i in range(5):
        d = g.node_features[i, g.mask[i], 9]
        assert np.all(np.diff(d) >= 0)
        assert not np.any((g.node_features[i, :, TYPE["uav"]] == 1) & (g.node_features[i, :, 9] == 0) & g.mask[i])


def test_one_agent_onboard_equals_its_row_of_the_swarm():
    p, v, t, o = random_world(np.random.default_rng(3))
    full = build_neighbour_graph(p, v, t, o, ARENA)
    for i in range(5):
        one = build_neighbour_graph(p, v, t, o, ARENA, ego=[i])
        np.testing.assert_array_equal(one.node_features[0], full.node_features[i])
        np.testing.assert_array_equal(one.mask[0], full.mask[i])


def test_batch_of_worlds_equals_worlds_one_by_one():
    rng = np.random.default_rng(4)
    worlds = [random_world(rng) for _ in range(3)]
    stacked = [np.stack(x) for x in zip(*worlds)]
    batch = build_neighbour_graph(*stacked, ARENA)
    for b, w in enumerate(worlds):
        single = build_neighbour_graph(*w, ARENA)
        np.testing.assert_array_equal(batch.node_features[b], single.node_features)
        np.testing.assert_array_equal(batch.self_features[b], single.self_features)


world_seeds = st.integers(min_value=0, max_value=2**31 - 1)


@settings(max_examples=40, deadline=None)
@given(seed=world_seeds, n=st.integers(2, 8), m=st.integers(0, 60))
def test_reordering_entities_does_not_change_the_graph(seed, n, m):
    rng = np.random.default_rng(seed)
    p, v, t, o = random_world(rng, n, m)
    g = build_neighbour_graph(p, v, t, o, ARENA)
    perm_u, perm_o = rng.permutation(n), rng.permutation(m)
    g2 = build_neighbour_graph(p[perm_u], v[perm_u], t[perm_u], o[perm_o], ARENA)
    for new_i, old_i in enumerate(perm_u):
        np.testing.assert_array_equal(g2.node_features[new_i], g.node_features[old_i])
        np.testing.assert_array_equal(g2.mask[new_i], g.mask[old_i])


@settings(max_examples=40, deadline=None)
@given(seed=world_seeds, r=st.floats(0.3, 3.0))
def test_nothing_beyond_sensor_range_appears(seed, r):
    p, v, t, o = random_world(np.random.default_rng(seed))
    g = build_neighbour_graph(p, v, t, o, ARENA, sensor_range_m=r, k=64)
    assert np.all(g.node_features[..., 9][g.mask] <= r + 1e-6)
    # and everything within range does appear (k=64 leaves room for all)
    for i in range(5):
        d_obs = np.linalg.norm(o - p[i], axis=-1)
        shown = (g.node_features[i, :, TYPE["obstacle"]] == 1) & g.mask[i]
        assert shown.sum() == (d_obs <= r).sum()


def test_no_neighbours_gives_all_false_mask_and_finite_zero_features():
    p = np.array([[3.0, 3.0, 1.0]])
    g = build_neighbour_graph(p, np.zeros((1, 3)), np.array([[5.9, 5.9, 1.9]]), np.zeros((0, 3)), (60, 60, 20),
                              sensor_range_m=0.5)  # fmt: skip
    assert not g.mask.any()
    assert np.isfinite(g.node_features).all() and not g.node_features.any()
    assert np.isfinite(g.edge_features).all() and not g.edge_features.any()


@settings(max_examples=30, deadline=None)
@given(seed=world_seeds, k=st.integers(1, 30))
def test_overflow_keeps_the_k_nearest(seed, k):
    p, v, t, o = random_world(np.random.default_rng(seed), 5, 60)
    wide = build_neighbour_graph(p, v, t, o, ARENA, k=200)
    narrow = build_neighbour_graph(p, v, t, o, ARENA, k=k)
    for i in range(5):
        d_all = np.sort(wide.node_features[i, wide.mask[i], 9])
        d_kept = narrow.node_features[i, narrow.mask[i], 9]
        np.testing.assert_allclose(d_kept, d_all[:k])


def test_entity_exactly_at_sensor_range_is_included():
    p = np.array([[1.0, 1.0, 1.0], [3.0, 1.0, 1.0]])  # 2.0 apart
    g = build_neighbour_graph(p, np.zeros((2, 3)), p + 0.01, np.zeros((0, 3)), (60, 60, 20), sensor_range_m=2.0)
    uav = (g.node_features[0, :, TYPE["uav"]] == 1) & g.mask[0]
    assert uav.sum() == 1


@pytest.mark.parametrize("k", [1, 8, 100])
def test_fewer_entities_than_slots_pads_with_empty_slots(k):
    p, v, t, o = random_world(np.random.default_rng(5), 2, 3)
    g = build_neighbour_graph(p, v, t, o, ARENA, k=k)
    assert g.mask.shape == (2, k)
    assert not g.node_features[~g.mask].any()


# -- today's builder against the first one (tests/reference_v1.py) ---------------------------------------------------
def graph_case(rng, lead, n, m, *, tied=False):
    """A random world of n UAVs and m obstacles in a random arena; `tied`: on a 0.5 m grid, where distances tie."""
    arena = rng.uniform(1.0, 8.0, 3)
    p, t, o = rng.uniform(0, arena, lead + (n, 3)), rng.uniform(0, arena, lead + (n, 3)), rng.uniform(0, arena, lead + (m, 3))
    v = rng.normal(0, 1, lead + (n, 3))
    if tied:
        p, t, o, arena = np.round(p * 2) / 2, np.round(t * 2) / 2, np.round(o * 2) / 2, np.ceil(arena)
        v[..., 0] = 0.0  # exact zeros too
    options = {
        "k": int(rng.choice([1, 8, 24, 64, 200])),
        "sensor_range_m": float(rng.choice([0.05, 0.3, 2.0, 5.0, 100.0])),  # 0.05: nothing in range
        "ego": None if rng.random() < 0.5 else sorted(rng.choice(n, int(rng.integers(1, n + 1)), replace=False).tolist()),
        # crashed UAVs: some, or all but none
        "present": None if rng.random() < 0.5 else rng.random(lead + (n,)) < rng.choice([0.0, 0.5, 0.8]),
    }
    return (p, v, t, o, tuple(arena)), options


def test_the_builder_gives_the_first_builders_graph_value_for_value_on_many_random_worlds():
    """Random worlds (one and batched, 1-8 UAVs, 0-60 obstacles, K from 1 to 200, nothing to everything in range, ego
    subsets, crashed UAVs): every feature, mask and shape equals the first builder's (as IEEE
    values: a zero's sign may differ in a masked slot). Run twice per world: a reused builder gives the same."""
    from reference_v1 import build_neighbour_graph_v1

    rng = np.random.default_rng(27)
    for case in range(400):
        lead = () if case % 2 else (int(rng.integers(1, 4)),)
        args, options = graph_case(rng, lead, int(rng.integers(1, 9)), int(rng.integers(0, 61)))
        first = build_neighbour_graph_v1(*args, **options)
        for _ in range(2):
            now = build_neighbour_graph(*args, **options)
            for name in ("self_features", "node_features", "edge_features", "mask"):
                a, b = getattr(first, name), getattr(now, name)
                assert a.dtype == b.dtype and a.shape == b.shape, name
                np.testing.assert_array_equal(b, a, err_msg=f"case {case}: {name}")


def test_on_tied_distances_the_slots_hold_the_same_entities_nearest_first():
    """Positions on a 0.5 m grid tie distances exactly: the order of two entities at the same distance is the sort's
    to choose (and, at the K-th slot, which of them is kept), so the slots hold the same distances as the first
    builder's, nearest first, and the same rows, as a set, short of the farthest distance kept."""
    from reference_v1 import build_neighbour_graph_v1

    rng = np.random.default_rng(26)
    for _ in range(150):
        args, options = graph_case(rng, (), int(rng.integers(1, 9)), int(rng.integers(0, 61)), tied=True)
        first, now = build_neighbour_graph_v1(*args, **options), build_neighbour_graph(*args, **options)
        np.testing.assert_array_equal(now.mask, first.mask)
        np.testing.assert_array_equal(now.self_features, first.self_features)
        for i in range(len(now.mask)):
            d = now.node_features[i, now.mask[i], 9]
            np.testing.assert_array_equal(d, first.node_features[i, first.mask[i], 9])
            assert np.all(np.diff(d) >= 0)
            if len(d):
                nearer = [g.node_features[i, g.mask[i] & (g.node_features[i, :, 9] < d[-1])] for g in (now, first)]
                assert sorted(map(tuple, nearer[0])) == sorted(map(tuple, nearer[1]))


def test_a_builder_reused_for_new_states_gives_fresh_graphs_that_it_never_touches_again():
    """The runtime's builder, made once per mission: each build equals a one-off build of that state, a graph it
    returned is not changed by the builds after it (its arrays are the caller's), and targets set once serve the
    builds given none."""
    from swarmnav.runtime.graph import NeighbourGraphBuilder

    rng = np.random.default_rng(5)
    p, v, t, o = random_world(rng)
    builder = NeighbourGraphBuilder(5, o, ARENA, ego=[1, 3])
    first = builder.build(p, v, t)
    kept = first.node_features.copy()
    for _ in range(5):
        p2, v2, t2, _ = random_world(rng)
        got = builder.build(p2, v2, t2, present=np.array([True, False, True, True, True]))
        want = build_neighbour_graph(p2, v2, t2, o, ARENA, ego=[1, 3], present=np.array([True, False, True, True, True]))
        np.testing.assert_array_equal(got.node_features, want.node_features)
        np.testing.assert_array_equal(got.mask, want.mask)
    np.testing.assert_array_equal(first.node_features, kept)
    builder.set_targets(t)  # a mission's targets, set once: builds given none use them
    for name in ("self_features", "node_features", "edge_features", "mask"):
        np.testing.assert_array_equal(getattr(builder.build(p, v, None), name), getattr(first, name))
    with pytest.raises(ValueError, match="positions have shape"):
        builder.build(p[:4], v[:4], t[:4])
