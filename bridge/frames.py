"""The one place where the world's axes meet MAVLink's NED.

The world is ENU-like: x east, y north, z up, metres, with the arena's corner at the origin.
MAVLink local frames (LOCAL_POSITION_NED, SET_POSITION_TARGET_LOCAL_NED in
MAV_FRAME_LOCAL_NED) are north, east, down. The swarm shares one local origin: each
vehicle's local NED origin is the world origin plus ``origin_ned`` (zero in SIL; for real
vehicles, their EKF origins' offsets from the arena corner).
"""

from __future__ import annotations

import numpy as np

# The swap is its own inverse: (a, b, c) -> (b, a, -c) both ways. One gather and one multiply: the simulated vehicles
# convert every state message they send, and np.stack of three slices cost 5-8 us a vector (a profile at 50 vehicles).
_SWAP = np.array([1, 0, 2], dtype=np.intp)
_FLIP = np.array([1.0, 1.0, -1.0])


def world_to_ned(v) -> np.ndarray:
    """A world vector (x east, y north, z up) as NED (north, east, down); works on (..., 3)."""
    return np.asarray(v, dtype=np.float64).take(_SWAP, axis=-1) * _FLIP


def ned_to_world(v) -> np.ndarray:
    """A NED vector (north, east, down) as a world vector (x east, y north, z up)."""
    return np.asarray(v, dtype=np.float64).take(_SWAP, axis=-1) * _FLIP


def world_position_to_local_ned(p, origin_ned=(0.0, 0.0, 0.0)) -> np.ndarray:
    return world_to_ned(p) - np.asarray(origin_ned, dtype=np.float64)


def local_ned_to_world_position(p_ned, origin_ned=(0.0, 0.0, 0.0)) -> np.ndarray:
    return ned_to_world(np.asarray(p_ned, dtype=np.float64) + np.asarray(origin_ned, dtype=np.float64))
