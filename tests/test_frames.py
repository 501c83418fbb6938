"""World (x east, y north, z up) <-> MAVLink NED: the one conversion, its known vectors and the shared origin."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from swarmnav.bridge.frames import local_ned_to_world_position, ned_to_world, world_position_to_local_ned, world_to_ned

finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)
vectors = st.tuples(finite, finite, finite)


def test_known_vectors():
    np.testing.assert_array_equal(world_to_ned([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0])  # east 1 m is NED east
    np.testing.assert_array_equal(world_to_ned([0.0, 1.0, 0.0]), [1.0, 0.0, 0.0])  # north 1 m is NED north
    np.testing.assert_array_equal(world_to_ned([0.0, 0.0, 1.0]), [0.0, 0.0, -1.0])  # up 1 m is down -1 m
    np.testing.assert_array_equal(ned_to_world([0.0, 0.0, 2.0]), [0.0, 0.0, -2.0])  # 2 m down is z = -2
    np.testing.assert_array_equal(ned_to_world([3.0, -4.0, 0.0]), [-4.0, 3.0, 0.0])


@given(vectors)
def test_world_ned_round_trip(v):
    np.testing.assert_allclose(ned_to_world(world_to_ned(v)), v, rtol=0, atol=1e-9)
    np.testing.assert_allclose(world_to_ned(ned_to_world(v)), v, rtol=0, atol=1e-9)


@given(vectors, vectors)
def test_position_round_trip_with_origin(p, origin_ned):
    p_ned = world_position_to_local_ned(p, origin_ned)
    np.testing.assert_allclose(local_ned_to_world_position(p_ned, origin_ned), p, rtol=0, atol=1e-7)


def test_origin_offset():
    # The vehicle's local NED origin is 10 m north, 20 m east and 1 m above (down -1) the arena corner.
    origin_ned = (10.0, 20.0, -1.0)
    np.testing.assert_allclose(local_ned_to_world_position([0.0, 0.0, 0.0], origin_ned), [20.0, 10.0, 1.0])
    # 1 m north, 2 m east, 3 m up of its own origin
    np.testing.assert_allclose(local_ned_to_world_position([1.0, 2.0, -3.0], origin_ned), [22.0, 11.0, 4.0])
    np.testing.assert_allclose(world_position_to_local_ned([22.0, 11.0, 4.0], origin_ned), [1.0, 2.0, -3.0])


def test_batches_keep_their_shape():
    v = np.arange(24, dtype=float).reshape(2, 4, 3)
    out = world_to_ned(v)
    assert out.shape == v.shape
    np.testing.assert_array_equal(out[1, 2], [v[1, 2, 1], v[1, 2, 0], -v[1, 2, 2]])
    np.testing.assert_array_equal(ned_to_world(out), v)
