"""The safety shield: the acceleration closest to the policy's that keeps each UAV able to stop short of what it sees.

For each ego UAV, from what its policy sees (the other UAVs within sensor range and their velocities, the obstacle
spheres within range, the fence box its centre must stay in) and the vehicle's limits (runtime/limits.py, never a
model's metadata), `Shield.filter` returns

    a* = argmin |a - a_nominal|^2   subject to   n_j . a >= lb_j          one per obstacle, neighbour and wall
                                                 |a_x|, |a_y|, |a_z| <= a_max_axis,   |a| <= a_max

**The barrier.** For each thing j to keep away from, n_j is the unit normal from j to the UAV (a wall: its inward
normal), s the gap between the surfaces less the margin, w = n . (v - v_j) (> 0: receding), and

    h = s - max(-w, 0)^2 / (2 beta)

the gap that would be left after braking at beta along n. beta is the braking the limits allow in every direction
(b = min(a_max_axis, a_max): a = b n is inside the box and the ball for every unit n); for a neighbour the two UAVs
brake together, beta = 2 b. The discrete-time CBF condition on the world's step (v' = v + a dt, p' = p + v' dt) is
h(s', w') >= (1 - gamma) h(s, w), with s', w' taken along today's normal. h(s', w') grows with w', so the condition
is w' >= w'_min: the halfspace n . a >= lb = (w'_min - w) / dt. Toward a neighbour each UAV takes half of it,
n . a_i >= lb / 2; the neighbour's own shield, which sees the same two states, takes the other half.

**What it guarantees.** A step that meets every constraint keeps h >= 0, so s' >= 0: after the step the UAV's sphere
lies at least the margin from every surface it saw (its centre is on the far side of the tangent plane). Measured
again along the new normal at the next step, h can only be larger (the true gap is at least the tangent plane's, and
a sphere's normal turns with the motion so that the approach speed along it is no larger). So from a state with
h >= 0 one obstacle, one wall or one cooperating neighbour alone never makes the problem infeasible: braking at b
along n keeps h' >= h, for every later step too. Several at once can: then the UAV brakes as hard as the limits
allow along the most constraining normal and the step is counted as infeasible. The world's speed clip
(|v'| <= v_max) only shortens a step toward an obstacle or a wall; a neighbour that cannot take its half (its own
problem infeasible, or its speed clipped while it flies away at v_max) can leave the pair short of the guarantee.
Within the 2 m sensor range, a neighbour first seen is always inside the safe set: two UAVs closing at 2 v_max
(3 m/s) need 9 / (2 * 2b) = 1.125 m to stop, and they are at least 2 - 0.3 - 0.4 - margin apart when first seen.

**The solver.** Three variables, the box and the halfspaces that cut it (one the whole box satisfies can never be
active, and is left out exactly): the optimum is the projection of a_nominal onto the affine set of at most three
active constraints (and, where the limits' norm is below the box's corner, onto the sphere), so it is the closest
feasible one among those projections (`project_onto_constraints`, every subset at once, batched). Constraint
generation keeps the subsets few (`closest_acceleration`): solve with the box and a working set, add the constraint
the answer misses most, repeat; one or two rounds near one obstacle. No QP library, no tolerance on optimality.
Most ticks need none of it: a nominal acceleration that meets every constraint passes unchanged, bit for bit.

**The common tick's cost.** On these arrays (5 egos, 50 entities) numpy's cost per call, not the arithmetic, is
the cost, so the test that every nominal already meets every constraint is one chain of about twenty whole-array
calls into buffers made once per layout (`_ClearTest`): every obstacle, neighbour, wall and limit is one column of
the same barrier expression, decided by one comparison. Only where it fails does `_filter` run, the filter as it was
before that test (a matmul of dot products, its own test, the halfspaces, the solver): the figures are the same, bit
for bit (tests/reference_shield_v2.py keeps that filter). The test is for one world, the runtime's call; many worlds
at once (an evaluation's 32) go straight to `_filter`, since among them some UAV needs the solver on almost every
step.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from swarmnav.runtime import kernels as _kernels
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import DEFAULT_SENSOR_RANGE_M, squared_norm
from swarmnav.runtime.limits import VehicleLimits

SHIELD_MODES = ("off", "cbf")
_FEASIBLE_TOL = 1e-9  # m/s^2: a candidate acceleration may miss a constraint by this much (float rounding)
_SINGULAR = 1e-9  # Gram determinant below which two or three constraint normals count as parallel
_BOX_NORMALS = np.concatenate([np.eye(3), -np.eye(3)])  # the box's rows: +-e_k . a >= -a_max_axis_k
_FAR_M2 = 1e18  # a squared distance that puts an entity out of sight (the ego itself, a UAV that left the world)


@dataclass(frozen=True)
class ShieldConfig:
    """The shield's choices (docs/FLIGHT.md, "Safety shield")."""

    margin_m: float = 0.02  # the gap the barrier keeps between surfaces (UAV-obstacle, UAV-UAV, UAV-wall)
    gamma: float = 1.0  # discrete-time CBF rate: h(x') >= (1 - gamma) h(x); 1 acts only at the safe set's edge
    neighbour_share: float = 0.5  # the ego's share of a pair's constraint (reciprocal: the other takes the rest)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.margin_m) and 0.0 <= self.margin_m <= 1.0):
            raise SwarmnavError(f"shield margin_m must be in [0, 1] m, got {self.margin_m!r}")
        if not (math.isfinite(self.gamma) and 0.0 < self.gamma <= 1.0):
            raise SwarmnavError(f"shield gamma must be in (0, 1], got {self.gamma!r}")
        if not (math.isfinite(self.neighbour_share) and 0.5 <= self.neighbour_share <= 1.0):
            raise SwarmnavError(f"shield neighbour_share must be in [0.5, 1], got {self.neighbour_share!r}")


@dataclass(frozen=True)
class ShieldResult:
    """The filtered accelerations of the egos and what the shield did to each."""

    # A result that changed nothing shares its flags and deltas with every other such result: read-only arrays.
    acceleration: np.ndarray  # (..., A, 3) m/s^2, world frame (always the caller's own array)
    intervened: np.ndarray  # (..., A) bool: differs from the nominal
    infeasible: np.ndarray  # (..., A) bool: no acceleration met every constraint; braking instead
    delta_mps2: np.ndarray  # (..., A) |a - a_nominal|
    untouched: bool = False  # True: the common tick's result (every nominal met every constraint), nothing to count


@dataclass
class ShieldCounters:
    """What the shield did over a flight or an evaluation (the eval JSON's "shield", the runtime's counters)."""

    decisions: int = 0  # ego accelerations filtered
    interventions: int = 0  # of those, changed
    infeasible_steps: int = 0  # of those, no acceleration met every constraint (braking instead)
    delta_sum_mps2: float = 0.0  # sum of |a - a_nominal| over the interventions

    def add(self, result: ShieldResult, counted: np.ndarray | None = None) -> None:
        """Count a result; ``counted`` (same shape as result.intervened) selects the decisions that were flown."""
        intervened, infeasible, delta = result.intervened, result.infeasible, result.delta_mps2
        if result.untouched or not (np.count_nonzero(intervened) or np.count_nonzero(infeasible)):  # nothing to sum
            self.decisions += int(intervened.size if counted is None else np.count_nonzero(counted))
            return
        if counted is not None:
            intervened, infeasible, delta = intervened & counted, infeasible & counted, delta[counted & intervened]
            self.decisions += int(np.count_nonzero(counted))
        else:
            delta = delta[intervened]
            self.decisions += int(intervened.size)
        self.interventions += int(np.count_nonzero(intervened))
        self.infeasible_steps += int(np.count_nonzero(infeasible))
        self.delta_sum_mps2 += float(delta.sum())

    def as_dict(self) -> dict:
        return {
            "decisions": self.decisions,
            "interventions": self.interventions,
            "intervention_rate": self.interventions / self.decisions if self.decisions else 0.0,
            "mean_delta_a_mps2": self.delta_sum_mps2 / self.interventions if self.interventions else 0.0,
            "infeasible_steps": self.infeasible_steps,
        }


def _einsum_rowdot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("...k,...k->...", x, y)


_rowdot = getattr(np, "vecdot", _einsum_rowdot)  # x . y over the last axis: numpy >= 2's vecdot is the fastest


def _cross(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """x cross y over a last axis of 3 (np.cross spends most of its time on axis bookkeeping)."""
    out = np.empty(x.shape)  # x and y of one shape
    out[..., 0] = x[..., 1] * y[..., 2] - x[..., 2] * y[..., 1]
    out[..., 1] = x[..., 2] * y[..., 0] - x[..., 0] * y[..., 2]
    out[..., 2] = x[..., 0] * y[..., 1] - x[..., 1] * y[..., 0]
    return out


_SUBSETS: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _subsets(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every subset of 1, 2 and 3 of m constraints, as index arrays (cached)."""
    if m not in _SUBSETS:
        pairs = np.array(list(itertools.combinations(range(m), 2)), dtype=np.int64).reshape(-1, 2)
        triples = np.array(list(itertools.combinations(range(m), 3)), dtype=np.int64).reshape(-1, 3)
        _SUBSETS[m] = (np.arange(m), pairs, triples)
    return _SUBSETS[m]


def project_onto_constraints(
    nominal: np.ndarray, normals: np.ndarray, bounds: np.ndarray, ball_radius: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The point closest to each nominal (E, 3) satisfying normals . a >= bounds (E, m, 3 unit rows; E, m) and,
    with ball_radius, |a| <= ball_radius: exactly, by trying the projection onto every set of at most three active
    constraints (with the ball: at most two and the sphere) and keeping the closest that is feasible.
    A row of zeros with bound -1 is padding (always met). Returns (the points, which problems were feasible)."""
    e, m = bounds.shape
    a0 = nominal[:, None, :]
    one, two, three = _subsets(m)
    residual = bounds - np.einsum("emk,ek->em", normals, nominal)  # how far each plane is from the nominal
    real = np.abs(normals).sum(-1) > 0.5  # not padding
    candidates = [nominal[:, None, :]]
    valid = [np.ones((e, 1), dtype=bool)]
    # one active plane: a = a0 + r n
    candidates.append(a0 + residual[..., None] * normals)
    valid.append(real)
    # two: a = a0 + mu_i n_i + mu_j n_j with the 2x2 Gram system
    if len(two):
        ni, nj = normals[:, two[:, 0]], normals[:, two[:, 1]]
        ri, rj = residual[:, two[:, 0]], residual[:, two[:, 1]]
        g = (ni * nj).sum(-1)
        det = 1.0 - g * g
        ok = (det > _SINGULAR) & real[:, two[:, 0]] & real[:, two[:, 1]]
        safe = np.where(ok, det, 1.0)
        mu_i, mu_j = (ri - g * rj) / safe, (rj - g * ri) / safe
        candidates.append(a0 + mu_i[..., None] * ni + mu_j[..., None] * nj)
        valid.append(ok)
    # three: the vertex where the three planes meet (Cramer's rule with cross products)
    if len(three):
        n1, n2, n3 = normals[:, three[:, 0]], normals[:, three[:, 1]], normals[:, three[:, 2]]
        b1, b2, b3 = bounds[:, three[:, 0]], bounds[:, three[:, 1]], bounds[:, three[:, 2]]
        c23, c31, c12 = _cross(n2, n3), _cross(n3, n1), _cross(n1, n2)
        det = (n1 * c23).sum(-1)
        ok = np.abs(det) > _SINGULAR
        safe = np.where(ok, det, 1.0)[..., None]
        candidates.append((b1[..., None] * c23 + b2[..., None] * c31 + b3[..., None] * c12) / safe)
        valid.append(ok)
    if ball_radius is not None:
        pts, ok = _ball_candidates(nominal, normals, bounds, residual, real, two, ball_radius)
        candidates.append(pts)
        valid.append(ok)
    cand = np.concatenate(candidates, axis=1)  # (E, C, 3)
    ok = np.concatenate(valid, axis=1)
    slack = np.einsum("eck,emk->ecm", cand, normals) - bounds[:, None, :]
    ok &= (slack >= -_FEASIBLE_TOL).all(-1)
    if ball_radius is not None:
        ok &= squared_norm(cand) <= ball_radius * ball_radius * (1.0 + 1e-12) + _FEASIBLE_TOL
    dist = np.where(ok, squared_norm(cand - a0), np.inf)
    best = np.argmin(dist, axis=1)
    feasible = np.isfinite(dist[np.arange(e), best])
    return cand[np.arange(e), best], feasible


def _ball_candidates(nominal, normals, bounds, residual, real, two, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Projections of the nominal onto the sphere |a| = radius, alone and within one or two active planes."""
    e, m = bounds.shape
    out, valid = [], []
    norm = np.sqrt(squared_norm(nominal))
    out.append((nominal * (radius / np.maximum(norm, 1e-12))[:, None])[:, None, :])
    valid.append((norm > 1e-12)[:, None])
    # one plane n . a = b: the circle of centre b n and radius sqrt(R^2 - b^2); the nearest point of it
    centre = bounds[..., None] * normals
    q = nominal[:, None, :] + residual[..., None] * normals  # the nominal projected onto the plane
    off = q - centre
    off_norm = np.sqrt(squared_norm(off))
    rho2 = radius * radius - bounds * bounds
    ok = real & (rho2 >= 0.0) & (off_norm > 1e-12)
    out.append(centre + off * (np.sqrt(np.maximum(rho2, 0.0)) / np.maximum(off_norm, 1e-12))[..., None])
    valid.append(ok)
    # two planes: the line x0 + t d meets the sphere at t = +-sqrt(R^2 - |x0|^2); the one nearer the nominal
    if len(two):
        ni, nj = normals[:, two[:, 0]], normals[:, two[:, 1]]
        bi, bj = bounds[:, two[:, 0]], bounds[:, two[:, 1]]
        g = (ni * nj).sum(-1)
        det = 1.0 - g * g
        ok = (det > _SINGULAR) & real[:, two[:, 0]] & real[:, two[:, 1]]
        safe = np.where(ok, det, 1.0)
        x0 = ((bi - g * bj) / safe)[..., None] * ni + ((bj - g * bi) / safe)[..., None] * nj  # the line's point nearest 0
        d = _cross(ni, nj) / np.sqrt(safe)[..., None]
        t2 = radius * radius - squared_norm(x0)
        ok &= t2 >= 0.0
        t = np.sqrt(np.maximum(t2, 0.0)) * np.where(((nominal[:, None, :] - x0) * d).sum(-1) >= 0.0, 1.0, -1.0)
        out.append(x0 + t[..., None] * d)
        valid.append(ok)
    return np.concatenate(out, axis=1), np.concatenate(valid, axis=1)


def closest_acceleration(
    nominal: np.ndarray, normals: np.ndarray, bounds: np.ndarray, a_max_axis: np.ndarray, ball_radius: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The acceleration closest to each nominal (E, 3) inside the box |a_k| <= a_max_axis_k (and the ball) that meets
    normals . a >= bounds (E, k, 3 unit rows; E, k; zero rows with bound -1 are padding), exactly.

    Constraint generation: solve the problem with the box and a working set of the constraints
    (`project_onto_constraints`; first the constraint that the box's nearest point to the nominal misses most), add
    the constraint the solution misses most, again, until the solution meets
    them all (then it is the optimum of the whole problem: it is optimal for fewer constraints and feasible for
    all) or the working problem is infeasible (then so is the whole). Each round adds one constraint per problem
    still open, so the rounds are few (one or two near a single obstacle) and each enumerates a handful of planes.
    Returns (the accelerations, which problems were feasible)."""
    e, k = bounds.shape
    box_normals = np.broadcast_to(_BOX_NORMALS, (e, 6, 3))
    box_bounds = np.broadcast_to(-np.concatenate([a_max_axis, a_max_axis]), (e, 6))
    out = np.empty((e, 3))
    feasible = np.ones(e, dtype=bool)
    todo = np.arange(e)
    # per open problem, its constraints in the working set: first the one the box's nearest point misses most
    if k:
        start = np.clip(nominal, -a_max_axis, a_max_axis)
        working = np.argmin(np.einsum("ekj,ej->ek", normals, start) - bounds, axis=1)[:, None]
    else:
        working = np.zeros((e, 0), dtype=np.int64)
    while len(todo):
        rows = todo[:, None]
        a, ok = project_onto_constraints(
            nominal[todo],
            np.concatenate([box_normals[todo], normals[rows, working]], axis=1),
            np.concatenate([box_bounds[todo], bounds[rows, working]], axis=1),
            ball_radius,
        )
        slack = np.einsum("ekj,ej->ek", normals[todo], a) - bounds[todo]
        worst = np.argmin(slack, axis=1) if k else np.zeros(len(todo), dtype=np.int64)
        met = slack[np.arange(len(todo)), worst] >= -_FEASIBLE_TOL if k else np.ones(len(todo), dtype=bool)
        closed = ~ok | met
        out[todo[closed]] = a[closed]
        feasible[todo[closed]] = ok[closed]
        working = np.concatenate([working[~closed], worst[~closed, None]], axis=1)
        todo = todo[~closed]
    return out, feasible


def _rows(x: np.ndarray) -> np.ndarray:
    """One world's (..., 3) array as the C-ordered (rows, 3) float64 array the compiled kernels take."""
    if x.ndim != 2:
        x = x.reshape(-1, 3)
    return x if x.flags.c_contiguous else np.ascontiguousarray(x)


def _bounded_get(cache: dict, key, make):
    """``cache[key]``, made by ``make()`` on a miss; a cache of 32 layouts is emptied before it grows past them."""
    value = cache.get(key)
    if value is None:
        if len(cache) >= 32:
            cache.clear()
        value = cache[key] = make()
    return value


class _FilterLayout:
    """`Shield.filter`'s constants and buffers for one layout (worlds, UAVs, obstacles, egos)."""

    def __init__(self, shield: Shield, b: int, n: int, m: int, ego: tuple[int, ...]) -> None:
        beta, share = shield.braking_mps2, shield.config.neighbour_share
        na = len(ego)
        is_uav = np.arange(n + m) < n
        self.gap = np.where(is_uav, shield._uav_gap_m, shield._obstacle_gap_m)
        self.beta_e = np.where(is_uav, beta / share, beta)  # a pair brakes together: each its share of it
        self.share_e = np.where(is_uav, share, 1.0)
        self.inv2beta, self.inv_share = 0.5 / self.beta_e, 1.0 / self.share_e
        self.itself = np.zeros((na, n + m))
        self.itself[np.arange(na), list(ego)] = _FAR_M2
        # where each ego's row meets its own column in the flattened dot products (b, 3 A, N + M + N)
        rows = np.arange(3 * na)
        self.own = (np.arange(b)[:, None] * (3 * na * (n + m + n)) + rows * (n + m + n) + np.tile(ego, 3)).reshape(-1)
        self.all_egos = ego == tuple(range(n))
        # the matmul's operands, as the concatenations they replace: [p, obstacles, v] (b, N + M + N, 3) and
        # [p_egos, v_egos, a dt] (b, 3 A, 3)
        self.right = np.empty((b, n + m + n, 3))
        self.right_t = self.right.transpose(0, 2, 1)
        self.ents = self.right[:, : n + m]
        self.uav_position, self.obstacle_position, self.uav_velocity = (
            self.right[:, :n], self.right[:, n : n + m], self.right[:, n + m :])  # fmt: skip
        self.left = np.empty((b, 3 * na, 3))
        self.ego_position, self.ego_velocity, self.a_dt = self.left[:, :na], self.left[:, na : 2 * na], self.left[:, 2 * na :]
        self.step_ends = np.empty((2, b, na, 3))


class _ClearTest:
    """The common tick's one batched test, for one world's layout (UAVs, obstacles, egos) with gamma = 1: does every
    ego's nominal already meet every constraint (obstacles, neighbours, walls, the limits)? Twenty-one whole-array
    numpy calls into buffers and views made once: on these small arrays numpy's cost per call, not the arithmetic, is
    the tick's cost, and a call whose operands broadcast, or whose output is strided, costs about twice one whose
    operands all have its shape.

    Every constraint is one column of g = d - gap + w (dt - k min(w, 0)) >= 0 over (egos, columns), so that
    one chain of operations and one minimum decide them all:
    - an entity j (a UAV, an obstacle): d = |p_i - p_j|, w = (p_i - p_j) . (v_i + a_i dt / share_j - v_j) / d, the
      normal speed after the step, k = 1 / (2 beta_j): g is `_filter`'s barrier after the step, the quantity whose
      sign the halfspace n . a >= lb states. rel and q are kept axis first, (2, 3, ...), so that |rel|^2 and rel . q
      are one product and one sum over the axis (whose fourth row adds d2's floor: an ego's own column out of sight);
    - a wall: d = +-p_k, gap = +-fence_k, w = +-(v + a dt)_k, k = 1 / (2 b): the step's end and its stopping point
      both inside the fence (`_filter`'s x1 and stop);
    - a limit: d = -+a_k, gap = -a_max_axis_k, w = 0: |a_k| <= a_max_axis_k; where the norm binds, one more column,
      a_max^2 - |a|^2.
    The walls' and limits' columns go through the entities' arithmetic too (on points far away), then are
    overwritten: every call writes whole arrays. NaN or inf anywhere makes the minimum NaN or -inf: the test fails
    and `_filter` does the rest (and refuses a NaN nominal). This test and `_filter`'s differ only by rounding where
    a constraint is met with no slack, and there the solver returns the nominal unchanged too (it meets every
    constraint within the solver's tolerance)."""

    def __init__(self, shield: Shield, lead: tuple[int, ...], n: int, m: int, ego: tuple[int, ...]) -> None:
        b, na, e = math.prod(lead), len(ego), n + m  # the entities: the N UAVs, then the M obstacles
        ball = shield._ball is not None
        c = e + 12 + ball  # the columns: the entities, 6 walls and 6 limits (+e_k, then -e_k), the norm
        dt, share = shield.dt_s, shield.config.neighbour_share
        inv2beta = 0.5 / shield.braking_mps2
        self.dt, self.extra_share = dt, 1.0 / share - 1.0  # a neighbour's q: v_i + a_i dt + (1 / share - 1) a_i dt - v_j
        self.ego = None if ego == tuple(range(n)) else np.array(ego, dtype=np.int64)
        # the entities' positions and velocities (the walls' and limits' columns: far away, at rest)
        self.entity = np.zeros((b, 2, c, 3))
        self.entity[:, 0, e:, 0] = 1e9
        self.uav_position, self.obstacles, self.uav_velocity = (
            self.entity[:, 0, :n], self.entity[:, 0, n:e], self.entity[:, 1, :n])  # fmt: skip
        # the egos': p and v + a dt (rel's and q's), then a and 0 (the limits')
        self.own = np.zeros((2, 2, b, na, 3))
        self.ego_position, self.step_velocity, self.nominal = self.own[0, 0], self.own[1, 0], self.own[0, 1]
        self.ego_velocity = None if self.ego is None else np.empty((b, na, 3))
        self.a_dt, self.dt_full = np.empty((b, na, 3)), np.full((b, na, 3), dt)
        self.own_col = self.own[:, 0].transpose(0, 3, 1, 2)[..., None]  # (2, 3, b, A, 1)
        self.entity_row = self.entity.transpose(1, 3, 0, 2)[:, :, :, None, :]  # (2, 3, b, 1, C)
        self.a_dt_col = self.a_dt.transpose(2, 0, 1)[..., None]
        # rel = p_i - p_j and q = v_i + a_i dt / share_j - v_j: (2, 3, b, A, C); their products with rel, d2's floor
        self.rel_q = np.empty((2, 3, b, na, c))
        self.rel, self.q_uav = self.rel_q[0], self.rel_q[1, ..., :n]
        self.products = np.zeros((2, 4, b, na, c))
        self.products[0, 3] = 1e-24
        self.products[0, 3][:, np.arange(na), list(ego)] = _FAR_M2
        self.products_xyz = self.products[:, :3]
        self.sums = np.empty((2, b, na, c))  # |rel|^2 (floored), rel . q
        self.d2, self.rel_dot_q, self.uav_d2 = self.sums[0], self.sums[1], self.sums[0, ..., :n]
        self.dw = np.empty((2, b, na, c))  # d, w
        self.d, self.w = self.dw[0], self.dw[1]
        self.walls_limits = self.dw[..., e : e + 12].reshape(2, b, na, 2, 2, 3)
        assert self.walls_limits.base is not None  # a view, not a copy
        self.own_wall = self.own.transpose(0, 2, 3, 1, 4)[:, :, :, None]  # (2, b, A, 1, 2, 3)
        self.signs = np.array([[[1.0], [-1.0]], [[-1.0], [1.0]]])  # (+e_k, -e_k) x (walls, limits)
        self.d_ball = self.d[..., -1] if ball else None
        is_uav = np.arange(e) < n
        none = np.zeros(0)
        columns = (
            (np.where(is_uav, shield._uav_gap_m, shield._obstacle_gap_m), shield.fence_low, -shield._a_axis,
             -shield.fence_high, -shield._a_axis, [-shield._ball**2] if ball else none),  # gap
            (np.where(is_uav, share * inv2beta, inv2beta), np.full(3, inv2beta), np.zeros(3), np.full(3, inv2beta),
             np.zeros(3 + ball)),  # k
            (np.full(e, dt), np.full(3, dt), np.zeros(3), np.full(3, dt), np.zeros(3 + ball)),  # dt
        )  # fmt: skip
        # the per-column constants spread over the whole array: same-shape operands are the cheap numpy calls
        self.gap, minus_k, self.dt_col = (np.broadcast_to(np.concatenate(x), (b, na, c)).copy() for x in columns)
        self.minus_k = -minus_k
        self.zero = np.zeros((b, na, c))
        self.g, self.met = np.empty((b, na, c)), np.empty((b, na, c), dtype=bool)
        self.size = self.met.size
        # the flags of a result that passes (shared by every such result, so read-only)
        self.no_flags, self.no_delta = np.zeros(lead + (na,), dtype=bool), np.zeros(lead + (na,))
        self.no_flags.flags.writeable = self.no_delta.flags.writeable = False
        # the compiled test (runtime/kernels.py), for one world
        self._kernel = _kernels.kernel("clear") if b == 1 and shield.kernels == "numba" else None
        self._ego_index, self._everyone_present = np.array(ego, dtype=np.int64), np.ones(n, dtype=np.bool_)
        self._params = np.concatenate([[dt, 1.0 / share - 1.0, shield._uav_gap_m, shield._obstacle_gap_m, share * inv2beta,
                                        inv2beta, shield._ball**2 if ball else -1.0], shield.fence_low, shield.fence_high,
                                       shield._a_axis]).astype(np.float64)  # fmt: skip

    def passes(self, p, v, obstacles, a0, present) -> bool:
        """True when every ego's nominal meets every constraint (p, v: (b, N, 3), or (N, 3) for one world; a0 the
        same with A rows; obstacles (M, 3) or (b, M, 3); present None or (b, N))."""
        if self._kernel is not None:  # one world, compiled: the same chain of operations in one call
            return self._kernel(_rows(p), _rows(v), _rows(obstacles), _rows(a0), self._ego_index,
                                self._everyone_present if present is None else present.reshape(-1), self._params)  # fmt: skip
        np.copyto(self.uav_position, p)
        np.copyto(self.obstacles, obstacles)
        np.copyto(self.uav_velocity, v)
        if self.ego is None:
            np.copyto(self.ego_position, self.uav_position)
            ve = self.uav_velocity  # (b, N, 3) as the buffers are: a call whose operands have one shape is the cheap one
        else:
            np.take(self.uav_position, self.ego, axis=1, out=self.ego_position)
            ve = np.take(self.uav_velocity, self.ego, axis=1, out=self.ego_velocity)
        np.copyto(self.nominal, a0)
        a_dt = np.multiply(a0, self.dt_full, out=self.a_dt)
        np.add(a_dt, ve, out=self.step_velocity)
        np.subtract(self.own_col, self.entity_row, out=self.rel_q)
        if self.extra_share == 1.0:
            np.add(self.q_uav, self.a_dt_col, out=self.q_uav)
        else:
            np.add(self.q_uav, self.a_dt_col * self.extra_share, out=self.q_uav)
        np.multiply(self.rel_q, self.rel, out=self.products_xyz)
        np.add.reduce(self.products, axis=1, out=self.sums)
        if present is not None and np.count_nonzero(present) < present.size:  # a crashed UAV: out of sight
            np.maximum(self.uav_d2, np.where(present, 0.0, _FAR_M2)[:, None, :], out=self.uav_d2)
        d, w, g = self.d, self.w, self.g
        np.sqrt(self.d2, out=d)
        np.divide(self.rel_dot_q, d, out=w)
        np.multiply(self.own_wall, self.signs, out=self.walls_limits)
        if self.d_ball is not None:
            np.negative(np.vecdot(a0, a0), out=self.d_ball)
        np.minimum(w, self.zero, out=g)
        np.multiply(g, self.minus_k, out=g)
        np.add(g, self.dt_col, out=g)
        np.multiply(g, w, out=g)
        np.add(g, d, out=g)
        return np.count_nonzero(np.greater_equal(g, self.gap, out=self.met)) == self.size  # NaN: not met


class Shield:
    """The CBF filter for one vehicle type in one arena: `filter` is batched over worlds and egos.

    limits: the vehicle's envelope (acceleration box and norm, and the fence box its centre stays in, unless
    ``fence_low``/``fence_high`` narrow it, as a mission's arena does); dt_s: how long each acceleration holds (the
    world's step, the runtime's tick); kernels: the one-world clear test's path (runtime/kernels.py; None:
    $SWARMNAV_KERNELS, else auto), the same decisions either way."""

    def __init__(
        self,
        limits: VehicleLimits,
        *,
        uav_radius_m: float = 0.2,
        obstacle_radius_m: float = 0.4,
        sensor_range_m: float = DEFAULT_SENSOR_RANGE_M,
        dt_s: float = 0.1,
        config: ShieldConfig | None = None,
        fence_low: np.ndarray | None = None,
        fence_high: np.ndarray | None = None,
        kernels: str | None = None,
    ) -> None:
        if kernels is not None and kernels not in _kernels.KERNEL_CHOICES:
            _kernels.resolve(kernels)  # refused in one line
        self._kernels_choice, self._kernels = kernels, None
        for name, value in (("uav_radius_m", uav_radius_m), ("obstacle_radius_m", obstacle_radius_m),
                            ("sensor_range_m", sensor_range_m), ("dt_s", dt_s)):  # fmt: skip
            if not (math.isfinite(value) and value > 0.0):
                raise SwarmnavError(f"shield {name} must be a positive number, got {value!r}")
        self.limits = limits
        self.config = config or ShieldConfig()
        c = self.config
        self.dt_s = float(dt_s)
        self.sensor_range_m = float(sensor_range_m)
        self._a_axis = np.asarray(limits.a_max_axis_mps2, dtype=np.float64)
        self._a_axis_min = float(self._a_axis.min())
        self._a_uniform = bool((self._a_axis == self._a_axis_min).all())
        self._ball = limits.a_max_mps2 if limits.a_max_mps2**2 < float(self._a_axis @ self._a_axis) else None
        self.braking_mps2 = min(float(self._a_axis.min()), limits.a_max_mps2)  # b: available along every direction
        self._support = float(np.sqrt(self._a_axis @ self._a_axis))  # the box's reach along any unit direction, at most
        self._obstacle_gap_m = uav_radius_m + obstacle_radius_m + c.margin_m  # centre distances kept
        self._uav_gap_m = 2.0 * uav_radius_m + c.margin_m
        low = limits.fence_low if fence_low is None else np.asarray(fence_low, dtype=np.float64)
        high = limits.fence_high if fence_high is None else np.asarray(fence_high, dtype=np.float64)
        self.fence_low, self.fence_high = low + c.margin_m, high - c.margin_m  # the centre's box, with the margin
        if not (self.fence_low < self.fence_high).all():
            raise SwarmnavError(f"shield: the fence {list(low)}..{list(high)} leaves no room inside a {c.margin_m} m margin")
        # The box rows of every projection problem: +-e_k . a >= -a_max_axis_k.
        self._box_normals = np.concatenate([np.eye(3), -np.eye(3)])
        self._box_bounds = -np.concatenate([self._a_axis, self._a_axis])
        self._inv2beta = 0.5 / self.braking_mps2
        self._layouts: dict[tuple, _FilterLayout] = {}
        self._tests: dict[tuple, _ClearTest] | None = {} if self.config.gamma == 1.0 else None
        self._everyone: dict[int, tuple[int, ...]] = {}
        self._last_ego: tuple[list | None, tuple[int, ...]] = (None, ())

    @property
    def kernels(self) -> str:
        """The path of the one-world clear test: "numpy" or "numba" (runtime/kernels.py; resolved on first use)."""
        if self._kernels is None:
            self._kernels = _kernels.resolve(self._kernels_choice)
        return self._kernels

    def compiled_clear_test(self, n: int, obstacles: np.ndarray, ego: list[int]):
        """For one world of n UAVs among these obstacles (a mission's: they do not move) and these egos, the compiled
        clear test as one call, ``clear(p, v, nominal) -> bool`` on C-ordered float64 (N, 3), (N, 3), (A, 3) arrays,
        every UAV present: True exactly where `filter` would return the nominal untouched. None where there is no
        compiled test (the numpy path, gamma < 1). The runtime's tick calls it before `filter`."""
        args = self.compiled_clear_args(n, obstacles, ego)
        if args is None:
            return None
        kernel = _kernels.kernel("clear")
        obstacles, ego_index, everyone, params = args
        return lambda p, v, nominal: kernel(p, v, obstacles, nominal, ego_index, everyone, params)

    def compiled_clear_args(self, n: int, obstacles: np.ndarray, ego: list[int]) -> tuple | None:
        """The arguments of the compiled clear test besides p, v and the nominal, for compiled_clear_test's layout:
        (obstacles, ego rows, everyone present, the test's constants); None where there is no compiled test. The
        runtime's tick passes them to its one call after inference (runtime/kernels.py _tick_after)."""
        if self._tests is None or self.kernels != "numba":
            return None
        obstacles = np.ascontiguousarray(np.asarray(obstacles, dtype=np.float64).reshape(-1, 3))
        ego_key = tuple(int(i) for i in ego)
        key = ((), n, len(obstacles), ego_key)
        test = _bounded_get(self._tests, key, lambda: _ClearTest(self, (), n, len(obstacles), ego_key))
        return obstacles, test._ego_index, test._everyone_present, test._params

    # -- the barrier -------------------------------------------------------------------------------------------
    def _lower_bound(self, s: np.ndarray, w: np.ndarray, beta: float | np.ndarray) -> np.ndarray:
        """lb of n . (relative acceleration) >= lb: the discrete-time CBF condition for gap s, normal speed w."""
        dt, gamma = self.dt_s, self.config.gamma
        approach = np.minimum(w, 0.0)
        h = s - approach * approach / (2.0 * beta)
        room = s - (1.0 - gamma) * h  # s' - (1 - gamma) h must stay >= the braking term
        w_min = np.where(
            room >= 0.0,
            beta * (dt - np.sqrt(dt * dt + 2.0 * np.maximum(room, 0.0) / beta)),  # the root with w' <= 0
            -room / dt,  # already inside the margin: recede
        )
        return (w_min - w) / dt

    # -- the filter --------------------------------------------------------------------------------------------
    def _layout(self, b: int, n: int, m: int, ego: tuple[int, ...]) -> _FilterLayout:
        """Per-entity constants (the N UAVs, then the M obstacles) seen from the egos and the filter's buffers, made
        once per layout: the centre distance kept, 1 / (2 beta), beta, the ego's share of the constraint and its
        inverse, an out-of-sight distance at each ego's own column, and where each ego meets itself in `filter`'s
        dot products."""
        return _bounded_get(self._layouts, (b, n, m, ego), lambda: _FilterLayout(self, b, n, m, ego))

    def filter(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        obstacles: np.ndarray,
        nominal: np.ndarray,
        *,
        ego: np.ndarray | list[int] | None = None,
        present: np.ndarray | None = None,
    ) -> ShieldResult:
        """Filtered accelerations of the ego UAVs (all N by default; ``ego`` as in build_neighbour_graph).

        positions, velocities: (..., N, 3) every UAV of each world (the egos and their possible neighbours);
        obstacles: (..., M, 3) or (M, 3) obstacle centres; nominal: (..., A, 3) the egos' accelerations (m/s^2,
        finite); present: (..., N) bool, False for a UAV that has left the world (crashed): no one's neighbour.
        Neighbours and obstacles count within the sensor range, between centres, as in the policy's graph.
        A Shield keeps its scratch arrays between calls: one caller at a time (the runtime ticks under a lock)."""
        p = np.asarray(positions, dtype=np.float64)
        v = np.asarray(velocities, dtype=np.float64)
        given = a0 = np.asarray(nominal, dtype=np.float64)
        lead, n = p.shape[:-2], p.shape[-2]
        if ego is None:
            ego_key = self._everyone.get(n) or self._everyone.setdefault(n, tuple(range(n)))
        elif type(ego) is list and ego == self._last_ego[0]:  # the runtime's egos, tick after tick
            ego_key = self._last_ego[1]
        else:
            ego_key = tuple(map(int, ego)) if isinstance(ego, (list, tuple)) else tuple(np.atleast_1d(ego).tolist())
            if type(ego) is list:
                self._last_ego = (list(ego), ego_key)
        na = len(ego_key)
        if a0.shape != lead + (na, 3):
            raise ValueError(f"nominal has shape {a0.shape}, expected {lead + (na, 3)}")
        b = math.prod(lead)
        obs = np.asarray(obstacles, dtype=np.float64)
        m = obs.shape[-2]
        if len(lead) > 1:  # (b, ...) arrays below; one world or one axis of worlds as given
            p, v, a0 = p.reshape(b, n, 3), v.reshape(b, n, 3), a0.reshape(b, na, 3)
            if obs.ndim > 2:
                obs = obs.reshape(b, m, 3)
        if present is not None:
            present = np.asarray(present, dtype=bool).reshape(b, n)
        if self._tests is None or b > 1:
            # gamma < 1: `_filter`'s own test (which keeps (1 - gamma) of today's barrier). Many worlds at once (an
            # evaluation): some world needs the solver on almost every call, so the test would only add its cost.
            return self._filter(p.reshape(b, n, 3), v.reshape(b, n, 3), obs, a0.reshape(b, na, 3), lead, ego_key, present)
        key = (lead, n, m, ego_key)
        test = self._tests.get(key) or _bounded_get(self._tests, key, lambda: _ClearTest(self, lead, n, m, ego_key))
        if test.passes(p, v, obs, a0, present):  # the common tick: nothing to do
            return ShieldResult(given.copy(), test.no_flags, test.no_flags, test.no_delta, untouched=True)
        return self._filter(p.reshape(1, n, 3), v.reshape(1, n, 3), obs, a0.reshape(1, na, 3), lead, ego_key, present)

    def _filter(self, p, v, obs, a0, lead, ego_key, present) -> ShieldResult:
        """`filter` as it was before `_ClearTest`, on (b, ...) arrays: its test of the common tick (for gamma < 1 the
        only one), then the constraints of the egos whose nominal breaks one, solved."""
        a_abs = np.abs(a0)
        a_largest = float(a_abs.max()) if a_abs.size else 0.0
        if not math.isfinite(a_largest):  # max is NaN or inf where any element is
            raise ValueError("nominal accelerations contain NaN or inf")
        b, n, na, m = p.shape[0], p.shape[1], a0.shape[1], obs.shape[-2]
        lay = self._layout(b, n, m, ego_key)
        gap, inv2beta, inv_share, itself, own = lay.gap, lay.inv2beta, lay.inv_share, lay.itself, lay.own
        # One matmul of dot products (see below), its operands filled into the layout's buffers: the UAVs, the
        # obstacles and the UAVs' velocities (`ents` is its first N + M rows), the egos' positions, velocities and
        # a dt.
        lay.uav_position[...] = p
        lay.obstacle_position[...] = obs
        lay.uav_velocity[...] = v
        if lay.all_egos:
            pe, ve = p, v
        else:
            pe, ve = p[:, ego_key], v[:, ego_key]
        lay.ego_position[...] = pe
        lay.ego_velocity[...] = ve
        dt = self.dt_s
        a_dt = np.multiply(a0, dt, out=lay.a_dt)
        ents = lay.ents
        partial = 1.0 - self.config.gamma

        # Every UAV and obstacle seen from every ego, from one matmul of dot products (no (A, E, 3) arrays: this is
        # the common tick's cost): rel = p_i - e_j, d = |rel|, the normal n = rel / d from the entity to the ego.
        e = n + m
        dots = lay.left @ lay.right_t
        p_e, v_e, a_e, p_v = dots[:, :na, :e], dots[:, na : 2 * na, :e], dots[:, 2 * na :, :e], dots[:, :na, e:]
        with_self = dots.reshape(-1).take(own).reshape(b, 3, na, 1)  # p_i . p_i, v_i . p_i, a_i dt . p_i
        d2 = with_self[:, 0] + _rowdot(ents, ents)[:, None, :] - 2.0 * p_e + itself
        if present is not None:
            gone = ~present
            if gone.any():
                d2[:, :, :n] += np.where(gone, _FAR_M2, 0.0)[:, None, :]
        d = np.sqrt(np.maximum(d2, 1e-24))
        s = d - gap
        # d n . (v_i - v_j), the normal speed times d (obstacles do not move); with the nominal acceleration's
        # step (toward a neighbour, with the other's share assumed: w + n . a dt / share), the normal speed after it.
        w0d = with_self[:, 1] - v_e
        w0d[:, :, :n] += _rowdot(p, v)[:, None, :] - p_v
        w1 = (w0d + (with_self[:, 2] - a_e) * inv_share) / d
        g = s + w1 * (dt - np.minimum(w1, 0.0) * inv2beta)  # the barrier after the step: s' - max(-w', 0)^2 / (2 beta)
        if partial > 0.0:
            approach = np.minimum(w0d / d, 0.0)
            g -= partial * (s - approach * approach * inv2beta)
        # The fence's walls, axis by axis: where the step ends (x1) and where braking after it would stop, both
        # inside the fence (for gamma < 1, less (1 - gamma) of today's room). An entity beyond the sensor range
        # passes at any speed up to v_max; a faster one falls through to the exact test below, which leaves it out.
        y = ve + a_dt
        ends = lay.step_ends  # (2, b, A, 3): x1, then the stopping point
        x1 = np.add(pe, np.multiply(y, dt, out=ends[0]), out=ends[0])
        stop = np.add(x1, y * np.abs(y) * self._inv2beta, out=ends[1])
        ok = g >= 0.0
        low_room, high_room = np.minimum(x1, stop) - self.fence_low, self.fence_high - np.maximum(x1, stop)
        # For gamma = 1 `filter` comes here only where `_ClearTest` failed: no test of the common tick again (where
        # the two disagree by rounding, below finds no ego to solve and returns the same arrays).
        if partial > 0.0:
            inside = a_largest <= self._a_axis_min if self._a_uniform else (a_abs <= self._a_axis).all()
            if self._ball is not None:
                inside = inside and squared_norm(a0).max() <= self._ball**2
            stop0 = pe + ve * np.abs(ve) * self._inv2beta
            low_room -= partial * (np.minimum(pe, stop0) - self.fence_low)
            high_room -= partial * (self.fence_high - np.maximum(pe, stop0))
            if inside and ok.all() and (low_room >= 0.0).all() and (high_room >= 0.0).all():
                shape = lead + (na,)
                return ShieldResult(a0.reshape(lead + (na, 3)).copy(), np.zeros(shape, bool), np.zeros(shape, bool),
                                    np.zeros(shape))  # fmt: skip

        # Some ego's nominal breaks a constraint (or the limits): the halfspaces n . a >= lb of every ego that may
        # cut the box (lb above the least the box reaches along any direction), then exactly those that do.
        beta = self.braking_mps2
        seen = d2 <= self.sensor_range_m**2
        lb = lay.share_e * self._lower_bound(s, w0d / d, lay.beta_e)
        wi, ai, ei = np.nonzero(seen & (lb > -self._support))
        apart = d[wi, ai, ei][:, None]
        normals = np.where(apart > 1e-9, (pe[wi, ai] - ents[wi, ei]) / apart, [0.0, 0.0, 1.0])  # centres on top: up
        bound = lb[wi, ai, ei]
        cut = bound > -np.abs(normals) @ self._a_axis  # a constraint the whole box meets is never active
        wi, ai, normals, bound, broken = wi[cut], ai[cut], normals[cut], bound[cut], ~ok[wi, ai, ei][cut]
        s_wall = np.concatenate([pe - self.fence_low, self.fence_high - pe], axis=-1)  # (b, A, 6): +e_k, then -e_k
        lb_wall = self._lower_bound(s_wall, np.concatenate([ve, -ve], axis=-1), beta)
        cut_wall = lb_wall > self._box_bounds
        wj, aj, kj = np.nonzero(cut_wall)
        flat_a0 = a0.reshape(-1, 3)
        need = (np.abs(flat_a0) > self._a_axis).any(-1)
        if self._ball is not None:
            need |= squared_norm(flat_a0) > self._ball**2
        row = np.concatenate([wi * na + ai, wj * na + aj])
        wall_ok = np.concatenate([low_room, high_room], axis=-1) >= 0.0
        need[row[np.concatenate([broken, ~wall_ok[wj, aj, kj]])]] = True
        nrm = np.concatenate([normals, self._box_normals[kj]])
        bound = np.concatenate([bound, lb_wall[wj, aj, kj]])
        out = flat_a0.copy()
        infeasible = np.zeros(b * na, dtype=bool)
        if need.any():
            self._solve(np.flatnonzero(need), row, nrm, bound, flat_a0, out, infeasible)
        out = out.reshape(lead + (na, 3))
        a0 = a0.reshape(out.shape)
        return ShieldResult(out, (out != a0).any(-1), infeasible.reshape(lead + (na,)), np.sqrt(squared_norm(out - a0)))

    def _solve(self, egos, row, nrm, lb, a0, out, infeasible) -> None:
        """The projection problems of the egos (flat rows) whose nominal breaks a constraint, in one batch."""
        problem = np.full(len(out), -1)
        problem[egos] = np.arange(len(egos))
        slot = problem[row]  # problem index of each constraint (-1: an ego whose nominal is fine)
        mine = slot >= 0
        slot, nrm, lb = slot[mine], nrm[mine], lb[mine]
        counts = np.bincount(slot, minlength=len(egos))
        e, k = len(egos), int(counts.max()) if len(slot) else 0
        normals = np.zeros((e, k, 3))
        bounds = np.full((e, k), -1.0)
        if len(slot):
            order = np.argsort(slot, kind="stable")
            slot, nrm, lb = slot[order], nrm[order], lb[order]
            start = np.concatenate([[0], np.cumsum(counts)[:-1]])
            col = np.arange(len(slot)) - start[slot]
            normals[slot, col] = nrm
            bounds[slot, col] = lb
        a, feasible = closest_acceleration(a0[egos], normals, bounds, self._a_axis, self._ball)
        out[egos] = np.clip(a, -self._a_axis, self._a_axis)
        if not feasible.all():
            bad = np.flatnonzero(~feasible)
            out[egos[bad]] = self._brake(normals[bad], bounds[bad])
            infeasible[egos[bad]] = True

    def _brake(self, normals: np.ndarray, bounds: np.ndarray) -> np.ndarray:
        """Infeasible: the hardest acceleration the limits allow along the normal of the constraint that is
        furthest from being met by it (the most constraining one)."""
        with np.errstate(divide="ignore"):
            reach = np.min(self._a_axis / np.abs(normals), axis=-1)  # along n, the box's edge
        reach = np.minimum(reach, self.limits.a_max_mps2)
        real = np.abs(normals).sum(-1) > 0.5
        shortfall = np.where(real, bounds - reach, -np.inf)
        worst = np.argmax(shortfall, axis=-1)
        pick = np.arange(len(normals))
        return normals[pick, worst] * reach[pick, worst][:, None]
