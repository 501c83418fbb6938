"""Compiled kernels for the flight tick's numeric work (numba, optional): the graph of one world, the shield's clear test.

The numpy code in runtime/graph.py and runtime/shield.py is the reference and the path taken without numba
(`pip install swarmnav[fast]` adds it). On the runtime's arrays (5 UAVs, 45 obstacles) numpy's cost is its per-call
overhead, not the arithmetic: a build is 17 calls, the clear test about 20, each 1-2 us. A kernel is one call
that does the same float64 operations in the same order, so its figures are the numpy path's bit for bit
(tests/test_kernels.py); the freedoms are the numpy builder's own against the first one: the slot order of two
entities at exactly the same distance (the kernel keeps the lower column first; numpy's sort is not stable) and the
sign of a zero in an empty slot.

Which path: ``kernels`` of NeighbourGraphBuilder, Shield and RuntimeCore, or the environment's ``SWARMNAV_KERNELS``
(``auto``: numba when it imports, ``numpy``, ``numba``: refused in one line where numba is missing). The kernels
compile on first use (`warm_up`, which the runtime calls before its first tick) and are cached on disk next to
this file; where no cache folder is writable they still compile, every start (docs/FLIGHT.md has the costs).
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from swarmnav.runtime.errors import SwarmnavError

KERNEL_CHOICES = ("auto", "numpy", "numba")
KERNELS_ENV = "SWARMNAV_KERNELS"
NEVER_M2 = 1e300  # graph.py's _NEVER_M2: a squared distance beyond any sensor range
FAR_M2 = 1e18  # shield.py's _FAR_M2: out of sight

_compiled: dict | None = None  # the dispatchers, once numba has imported
_clear_jit = _fence_jit = _largest_jit = None  # three of them, as the globals _tick_after calls
_numba_error: str | None = None


def _compile() -> dict | None:
    """Import numba and define the kernels (compiled lazily, on first call); None where numba is not installed."""
    global _compiled, _numba_error
    if _compiled is not None or _numba_error is not None:
        return _compiled
    try:
        import numba
    except Exception as exc:  # not installed, or an install that does not load (a numpy it does not support)
        _numba_error = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:160]
        return None

    def jit(fn):
        try:
            return numba.njit(cache=True, nogil=True)(fn)
        except RuntimeError:  # no writable cache folder: compile on every start instead
            return numba.njit(cache=False, nogil=True)(fn)

    global _clear_jit, _fence_jit, _largest_jit
    with warnings.catch_warnings():  # a cache that cannot be written warns once per kernel; it still runs
        warnings.simplefilter("ignore", numba.NumbaWarning)
        compiled = {"graph": jit(_graph_one_world), "clear": jit(_shield_clear_one_world), "fence": jit(_fence_clear),
                    "tick": jit(_tick_clear), "largest": jit(_largest_abs)}  # fmt: skip
        # _tick_after calls three of them: numba resolves those globals when it compiles _tick_after, so they are
        # the compiled kernels by then
        _clear_jit, _fence_jit, _largest_jit = compiled["clear"], compiled["fence"], compiled["largest"]
        compiled["after"] = jit(_tick_after)
    _compiled = compiled
    return _compiled


def resolve(choice: str | None = None) -> str:
    """The path that runs: "numpy" or "numba", for a choice of KERNEL_CHOICES (None: $SWARMNAV_KERNELS, else auto)."""
    if choice is None:
        choice = os.environ.get(KERNELS_ENV, "auto") or "auto"
    if choice not in KERNEL_CHOICES:
        raise SwarmnavError(f"unknown kernels {choice!r} (from {KERNELS_ENV} or the caller): choose one of "
                            f"{', '.join(KERNEL_CHOICES)}")  # fmt: skip
    if choice == "numpy":
        return "numpy"
    if _compile() is None:
        if choice == "numba":
            raise SwarmnavError(f"kernels 'numba' asked for, but numba does not import ({_numba_error}): "
                                f"pip install 'swarmnav[fast]', or choose kernels auto or numpy")  # fmt: skip
        return "numpy"
    return "numba"


def kernel(name: str):
    """The compiled kernel `name` ("graph", "clear", "fence", "tick", "largest", "after"); only after resolve() gave
    "numba"."""
    return _compiled[name]


def warm_up() -> None:
    """Compile (or load from the cache) every kernel on the argument types the runtime passes, so that the first tick
    pays nothing for it."""
    if _compile() is None:
        return
    p, v = np.zeros((2, 3)), np.zeros((2, 3))
    ego, gone = np.arange(2, dtype=np.int64), np.zeros(2, dtype=np.bool_)
    graph = (np.empty((2, 6), np.float32), np.zeros((2, 4, 14), np.float32), np.zeros((2, 4, 7), np.float32),
             np.zeros((2, 4), np.bool_))  # fmt: skip
    _compiled["graph"](p, v, p + 1.0, np.ones((1, 3)), np.zeros((6, 3)), ego, gone, 4, 2.0, *graph)
    _compiled["clear"](p, v, np.ones((1, 3)), np.zeros((2, 3)), ego, ~gone, np.zeros(SHIELD_PARAMS))
    _compiled["fence"](p, v, ego, np.zeros(3), np.ones(3), np.ones(3))
    _compiled["tick"](1.0, np.zeros(2), np.ones(2, dtype=np.bool_), ego, 1.0, 0.5)
    _compiled["largest"](p.astype(np.float32), p)
    _compiled["after"](p.astype(np.float32), np.empty((2, 3)), p, v, np.ones((1, 3)), ego, ~gone, np.zeros(SHIELD_PARAMS),
                       True, np.zeros(3), np.ones(3), np.ones(3), True, 1.0, 3.0)  # fmt: skip


# -- the kernels (plain Python here; numba compiles them) -------------------------------------------------------
def _graph_one_world(p, v, targets, obstacles, walls, ego, gone, kk, range_m, self_features, node, edge, mask):
    """NeighbourGraphBuilder.build for one world: the same float64 operations per feature, in the same order.

    p, v, targets (N, 3); obstacles (M, 3); walls (6, 3) a point of each wall plane (wall w across axis w // 2);
    ego (A,) int64; gone (N,) bool; kk of the K slots may hold an entity. Fills every element of the graph's arrays,
    made by the caller (self_features (A, 6), node (A, K, 14), edge (A, K, 7) float32 and mask (A, K) bool) and
    reused from build to build by the runtime's builder: arrays a kernel returns, or that are made for each call,
    cost a microsecond each."""
    n, m, a = p.shape[0], obstacles.shape[0], ego.shape[0]
    nm = n + m
    wall0 = nm + n
    c = wall0 + 6
    d2 = np.empty(c)
    keys = np.empty(kk)
    order = np.empty(kk, np.int64)
    row = np.empty(14)
    for r in range(a):
        i = ego[r]
        px, py, pz = p[i, 0], p[i, 1], p[i, 2]
        # squared distances, as numpy sums them: ((x^2 + y^2) + z^2) + what is never seen
        for j in range(n):
            dx, dy, dz = p[j, 0] - px, p[j, 1] - py, p[j, 2] - pz
            s = dx * dx + dy * dy + dz * dz
            if j == i:
                s = s + NEVER_M2
            if gone[j]:
                s = s + NEVER_M2
            d2[j] = s
        for j in range(m):
            dx, dy, dz = obstacles[j, 0] - px, obstacles[j, 1] - py, obstacles[j, 2] - pz
            d2[n + j] = dx * dx + dy * dy + dz * dz
        for j in range(n):
            dx, dy, dz = targets[j, 0] - px, targets[j, 1] - py, targets[j, 2] - pz
            s = dx * dx + dy * dy + dz * dz
            if j != i:
                s = s + NEVER_M2
            d2[nm + j] = s
        for w in range(6):
            dx = walls[w, w // 2] - p[i, w // 2]
            d2[wall0 + w] = dx * dx
        # the kk nearest, nearest first (insertion into a sorted list; ties keep the lower column first)
        count = 0
        for j in range(c):
            s = d2[j]
            if count < kk:
                at = count
                count += 1
            elif s < keys[kk - 1]:
                at = kk - 1
            else:
                continue
            while at > 0 and keys[at - 1] > s:
                keys[at] = keys[at - 1]
                order[at] = order[at - 1]
                at -= 1
            keys[at] = s
            order[at] = j
        node[r] = 0.0  # every slot empty until an entity fills it (the arrays are reused from build to build)
        edge[r] = 0.0
        mask[r] = False
        for slot in range(kk):
            j = order[slot]
            distance = np.sqrt(keys[slot])
            if not distance <= range_m:  # out of range (or never seen): an empty slot, zeroed above
                continue
            for q in range(14):
                row[q] = 0.0
            if j < n:
                for x in range(3):
                    row[x] = p[j, x] - p[i, x]
                    row[3 + x] = v[j, x] - v[i, x]
                    row[6 + x] = targets[j, x] - p[j, x]
                row[10] = 1.0
            else:
                for x in range(3):
                    row[3 + x] = 0.0 - v[i, x]
                if j < nm:
                    for x in range(3):
                        row[x] = obstacles[j - n, x] - p[i, x]
                    row[11] = 1.0
                elif j < wall0:
                    for x in range(3):
                        row[x] = targets[j - nm, x] - p[i, x]
                    row[12] = 1.0
                else:
                    w = j - wall0
                    for x in range(3):
                        row[x] = (walls[w, x] - p[i, x]) * (1.0 if x == w // 2 else 0.0)
                    row[13] = 1.0
            row[9] = distance
            for q in range(14):
                node[r, slot, q] = row[q]
            for q in range(6):
                edge[r, slot, q] = node[r, slot, q]
            edge[r, slot, 6] = node[r, slot, 9]
            mask[r, slot] = True
        for x in range(3):
            self_features[r, x] = targets[i, x] - p[i, x]
            self_features[r, 3 + x] = v[i, x]


# the clear test's constants, one float64 array: dt, 1 / share - 1, the UAV and the obstacle centre gaps, k of a UAV
# and of an obstacle or a wall (1 / (2 beta)), the norm limit squared (negative: none), fence low, fence high, a_max_axis
SHIELD_PARAMS = 16


def _shield_clear_one_world(p, v, obstacles, a0, ego, present, params):
    """_ClearTest.passes for one world: g = d - gap + w (dt - k min(w, 0)) >= 0 for every entity, wall and limit
    column, each g the float64 operations of the numpy chain in its order. p, v (N, 3); obstacles (M, 3); a0 (A, 3)
    the egos' nominal accelerations; ego (A,) int64; present (N,) bool; params (SHIELD_PARAMS,)."""
    n, m, a = p.shape[0], obstacles.shape[0], ego.shape[0]
    dt, extra, uav_gap, obstacle_gap, k_uav, k_one, ball2 = (params[0], params[1], params[2], params[3], params[4],
                                                             params[5], params[6])  # fmt: skip
    for r in range(a):
        i = ego[r]
        px, py, pz = p[i, 0], p[i, 1], p[i, 2]
        ax, ay, az = a0[r, 0], a0[r, 1], a0[r, 2]
        tx, ty, tz = ax * dt, ay * dt, az * dt  # a dt
        sx, sy, sz = tx + v[i, 0], ty + v[i, 1], tz + v[i, 2]  # the velocity after the step
        for j in range(n + m):
            if j < n:
                rx, ry, rz = px - p[j, 0], py - p[j, 1], pz - p[j, 2]
                qx, qy, qz = sx - v[j, 0], sy - v[j, 1], sz - v[j, 2]
                if extra == 1.0:
                    qx, qy, qz = qx + tx, qy + ty, qz + tz
                else:
                    qx, qy, qz = qx + tx * extra, qy + ty * extra, qz + tz * extra
                floor = FAR_M2 if j == i else 1e-24
                gap, minus_k = uav_gap, -k_uav
            else:
                o = j - n
                rx, ry, rz = px - obstacles[o, 0], py - obstacles[o, 1], pz - obstacles[o, 2]
                qx, qy, qz = sx - 0.0, sy - 0.0, sz - 0.0
                floor, gap, minus_k = 1e-24, obstacle_gap, -k_one
            d2 = rx * rx + ry * ry + rz * rz + floor
            if j < n and not present[j] and d2 < FAR_M2:  # np.maximum's: NaN stays NaN
                d2 = FAR_M2
            d = np.sqrt(d2)
            w = (qx * rx + qy * ry + qz * rz + 0.0) / d
            low = w if w < 0.0 else 0.0
            g = (low * minus_k + dt) * w + d
            if not g >= gap:  # NaN: not met
                return False
        # the fence's walls (+e_k: the step's end and stop above the low side; -e_k: below the high side)
        for x in range(3):
            position, speed = p[i, x], (sx, sy, sz)[x]
            for sign, gap in ((1.0, params[7 + x]), (-1.0, -params[10 + x])):
                d, w = position * sign, speed * sign
                low = w if w < 0.0 else 0.0
                g = (low * -k_one + dt) * w + d
                if not g >= gap:
                    return False
            limit = params[13 + x]  # the box: -a_k >= -a_max_k and a_k >= -a_max_k
            acc = (ax, ay, az)[x]
            if not (acc * -1.0 >= -limit and acc >= -limit):
                return False
        if ball2 >= 0.0 and not -(ax * ax + ay * ay + az * az) >= -ball2:
            return False
    return True


def _fence_clear(p, v, rows, low, high, a_max):
    """geofence's common case: the position of every row and its stopping point at full braking inside [low, high].
    p, v (N, 3); rows (A,) int64, the rows to test (the egos'); low, high, a_max (3,)."""
    for r in rows:
        for x in range(3):
            stop = v[r, x] * abs(v[r, x]) / (2.0 * a_max[x])
            ahead = p[r, x] + stop
            if not (min(ahead, p[r, x]) >= low[x] and max(ahead, p[r, x]) <= high[x]):
                return False
    return True


def _tick_clear(now_s, received_s, flying, ego_rows, stale_neighbour_s, stale_self_s):
    """RuntimeCore.tick's common case: every vehicle's telemetry fresh (its age within stale_neighbour_s), every one
    flying, every ego's own within stale_self_s. received_s (N,) float64; flying (N,) bool; ego_rows (A,) int64."""
    for r in range(received_s.shape[0]):
        if not (now_s - received_s[r] <= stale_neighbour_s and flying[r]):
            return False
    for r in ego_rows:
        if not now_s - received_s[r] <= stale_self_s:
            return False
    return True


def _tick_after(
    nominal, accel, p, v, obstacles, ego, present, params, shield_on, low, high, a_axis, fence_on, a_min_axis, a_norm_sq
):
    """RuntimeCore.tick's common case after inference, in one call: accel[...] = nominal (float32 -> float64), and True
    exactly where every test the tick makes on it passes, so that the setpoints are the nominal untouched: every
    component finite and inside the limits' whole-array test (_largest_abs, then the tick's own inequalities), the
    shield's clear test where shield_on (_shield_clear_one_world's arguments), the geofence's on the egos' rows where
    fence_on (_fence_clear's). False: the tick takes its general path, which decides the same things again one by one.
    The parts are the kernels above, compiled (bound in _compile)."""
    largest = _largest_jit(nominal, accel)
    if not (largest <= a_min_axis and 3.0 * largest * largest <= a_norm_sq):  # NaN fails
        return False
    if shield_on and not _clear_jit(p, v, obstacles, accel, ego, present, params):
        return False
    return not fence_on or _fence_jit(p, v, ego, low, high, a_axis)


def _largest_abs(x, out):
    """out[...] = x (the actor's float32 output as float64) and np.abs(x).max() of the (A, 3) array, NaN where any
    element is NaN (0 for no rows): the tick's conversion and its first limits test in one call."""
    largest = 0.0
    nan = False
    for r in range(x.shape[0]):
        for k in range(x.shape[1]):
            value = np.float64(x[r, k])
            out[r, k] = value
            a = abs(value)
            if a != a:
                nan = True
            elif a > largest:
                largest = a
    return np.nan if nan else largest
