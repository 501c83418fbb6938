"""The first implementations of the graph builder, the shield's filter and the runtime's tick, frozen (from commit
e1dd286, before the speed work of issues 26 and 27): the equality tests hold today's code to them, output for
output, on many random worlds. Test code only; nothing imports it outside tests/.
"""

import math
import time

import numpy as np

from swarmnav.runtime.core import RuntimeCore, is_flying
from swarmnav.runtime.graph import (
    DEFAULT_K,
    DEFAULT_SENSOR_RANGE_M,
    ENTITY_TYPES,
    N_WALLS,
    NODE_DIM,
    SELF_DIM,
    NeighbourGraph,
    squared_norm,
)
from swarmnav.runtime.limits import enforce_acceleration
from swarmnav.runtime.safety import brake, geofence
from swarmnav.runtime.shield import _FAR_M2, Shield, ShieldResult, _rowdot
from swarmnav.runtime.wire import (
    FLAG_CLAMPED,
    FLAG_GEOFENCE,
    FLAG_HOLD_BAD_OUTPUT,
    FLAG_HOLD_STALE_SELF,
    FLAG_POLICY,
    FLAG_SHIELD,
    Setpoint,
)


# -- runtime/graph.py ----------------------------------------------------------------------------------------------
def _template(n: int, m: int, a: int, ego: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Constant parts of the entity table: one-hot type per entity, an inf at each ego's own slot."""
    kinds = np.concatenate([np.zeros(n), np.ones(m), [2], np.full(N_WALLS, 3)]).astype(np.int64)
    types = np.eye(len(ENTITY_TYPES), dtype=np.float32)[kinds]
    self_inf = np.zeros((a, n + m + 1 + N_WALLS))
    self_inf[np.arange(a), list(ego)] = np.inf
    return types, self_inf


_TEMPLATES: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
_EDGE_COLUMNS = np.array([0, 1, 2, 3, 4, 5, 9])
_WALL_AXIS_SELECT = np.repeat(np.eye(3), 2, axis=0)  # wall w lies across axis w // 2
_WALL_HIGH = np.tile([0.0, 1.0], 3)[:, None]  # odd walls are at the far side of the arena


_OFFSETS: dict[tuple, np.ndarray] = {}


def _row_offsets(rows_shape: tuple[int, ...], row_length: int) -> np.ndarray:
    """Offsets that turn per-row indices into indices of the flattened (rows, row_length) array."""
    key = (rows_shape, row_length)
    if key not in _OFFSETS:
        _OFFSETS[key] = (np.arange(int(np.prod(rows_shape))) * row_length).reshape(rows_shape + (1,))
    return _OFFSETS[key]


def build_neighbour_graph_v1(
    positions: np.ndarray,
    velocities: np.ndarray,
    targets: np.ndarray,
    obstacles: np.ndarray,
    arena_size_m: np.ndarray | tuple[float, float, float],
    *,
    k: int = DEFAULT_K,
    sensor_range_m: float = DEFAULT_SENSOR_RANGE_M,
    ego: np.ndarray | list[int] | None = None,
    present: np.ndarray | None = None,
) -> NeighbourGraph:
    """Build the neighbour graph of every agent (or of the ``ego`` agents only).

    positions, velocities, targets: (..., N, 3) for the N UAVs of each world.
    obstacles: (..., M, 3) obstacle centres (M may be 0).
    arena_size_m: the arena spans [0, size] on each axis.
    ego: indices of the agents whose graphs to build (default: all N).
    present: (..., N) bool, False for a UAV that has left the world (crashed): it is in no other agent's graph.
    """
    p = np.asarray(positions, dtype=np.float64)
    v = np.asarray(velocities, dtype=np.float64)
    tgt = np.asarray(targets, dtype=np.float64)
    obs = np.asarray(obstacles, dtype=np.float64)
    n, m = p.shape[-2], obs.shape[-2]
    if ego is None:
        ego_key: tuple[int, ...] = tuple(range(n))
        p_i, v_i, t_i = p, v, tgt
    else:
        ego_key = tuple(int(i) for i in np.atleast_1d(ego))
        p_i, v_i, t_i = p[..., ego_key, :], v[..., ego_key, :], tgt[..., ego_key, :]
    a = len(ego_key)
    lead = p.shape[:-2]
    e = n + m + 1 + N_WALLS
    key = (n, m, ego_key)
    if key not in _TEMPLATES:
        _TEMPLATES[key] = _template(n, m, a, ego_key)
    types, self_inf = _TEMPLATES[key]

    # Relative positions of every entity seen from each ego: UAVs and obstacles, the ego's
    # target, and the nearest point of the wall planes x=0, x=Lx, y=0, y=Ly, z=0, z=Lz.
    size = np.asarray(arena_size_m, dtype=np.float64)
    rel = np.concatenate(
        [
            np.concatenate([p, obs], axis=-2)[..., None, :, :] - p_i[..., :, None, :],
            (t_i - p_i)[..., :, None, :],
            _WALL_AXIS_SELECT * ((_WALL_HIGH * size) - p_i[..., :, None, :]),
        ],
        axis=-2,
    )
    dist = np.sqrt(squared_norm(rel))
    feat = np.empty(lead + (a, e, 10), dtype=np.float32)
    feat[..., 0:3] = rel
    feat[..., :n, 3:6] = v[..., None, :, :] - v_i[..., :, None, :]
    feat[..., n:, 3:6] = -v_i[..., :, None, :]
    feat[..., :n, 6:9] = (tgt - p)[..., None, :, :]
    feat[..., n:, 6:9] = 0.0
    feat[..., 9] = dist

    # Nearest first; the ego itself and out-of-range entities sort last and are masked out.
    sort_key = np.where(dist <= sensor_range_m, dist, np.inf) + self_inf
    if present is not None:  # a UAV that left the world is no one's neighbour
        gone = ~np.asarray(present, dtype=bool)
        if gone.any():
            sort_key[..., :n] += np.where(gone, np.inf, 0.0)[..., None, :]
    kk = min(k, e)
    entity = np.argsort(sort_key, axis=-1)[..., :kk]
    flat = entity + _row_offsets(entity.shape[:-1], e)
    mask = np.isfinite(sort_key.reshape(-1)[flat])
    node = np.concatenate([feat.reshape(-1, 10)[flat], types[entity]], axis=-1)
    node *= mask[..., None]
    if kk < k:  # fewer entities than slots: pad with empty slots
        node = np.concatenate([node, np.zeros(node.shape[:-2] + (k - kk, NODE_DIM), dtype=np.float32)], axis=-2)
        mask = np.concatenate([mask, np.zeros(mask.shape[:-1] + (k - kk,), dtype=bool)], axis=-1)
    edge = np.ascontiguousarray(node[..., _EDGE_COLUMNS])  # onnxruntime would copy a strided input anyway
    self_feat = np.empty(lead + (a, SELF_DIM), dtype=np.float32)
    self_feat[..., 0:3] = t_i - p_i
    self_feat[..., 3:6] = v_i
    return NeighbourGraph(self_feat, node, edge, mask)


# -- runtime/shield.py: Shield.filter -----------------------------------------------------------------------
class ShieldV1(Shield):
    """The shield with its first filter (the solver, the barrier and the braking are the same functions)."""

    def _entities(self, n: int, m: int, ego: tuple[int, ...]) -> tuple[np.ndarray, ...]:
        """Per-entity constants (the N UAVs, then the M obstacles) seen from the egos, cached: the centre distance
        kept, 1 / (2 beta), beta, the ego's share of the constraint and its inverse, an out-of-sight distance at
        each ego's own column, and where each ego meets itself in `filter`'s dot products."""
        key = (n, m, ego)
        if key not in self._layouts:
            beta, share = self.braking_mps2, self.config.neighbour_share
            is_uav = np.arange(n + m) < n
            gap = np.where(is_uav, self._uav_gap_m, self._obstacle_gap_m)
            beta_e = np.where(is_uav, beta / share, beta)  # a pair brakes together: each its share of it
            share_e = np.where(is_uav, share, 1.0)
            itself = np.zeros((len(ego), n + m))
            itself[np.arange(len(ego)), list(ego)] = _FAR_M2
            own = (np.arange(3 * len(ego)), np.tile(ego, 3))  # in the dot products: each ego's row against itself
            self._layouts[key] = (gap, 0.5 / beta_e, beta_e, share_e, 1.0 / share_e, itself, own)
        return self._layouts[key]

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
        Neighbours and obstacles count within the sensor range, between centres, as in the policy's graph."""
        p = np.asarray(positions, dtype=np.float64)
        v = np.asarray(velocities, dtype=np.float64)
        a0 = np.asarray(nominal, dtype=np.float64)
        lead, n = p.shape[:-2], p.shape[-2]
        everyone = tuple(range(n))
        if ego is None:
            ego_key = everyone
        else:
            ego_key = tuple(map(int, ego)) if isinstance(ego, (list, tuple)) else tuple(np.atleast_1d(ego).tolist())
        na = len(ego_key)
        if a0.shape != lead + (na, 3):
            raise ValueError(f"nominal has shape {a0.shape}, expected {lead + (na, 3)}")
        if not math.isfinite(a0.sum()):  # a NaN or an inf anywhere makes the sum one
            raise ValueError("nominal accelerations contain NaN or inf")
        b = math.prod(lead)
        obs = np.asarray(obstacles, dtype=np.float64)
        m = obs.shape[-2]
        p, v, a0 = p.reshape(b, n, 3), v.reshape(b, n, 3), a0.reshape(b, na, 3)
        if obs.ndim == 2:
            obs = obs[None] if b == 1 else np.broadcast_to(obs, (b, m, 3))
        else:
            obs = obs.reshape(b, m, 3)
        gap, inv2beta, beta_e, share_e, inv_share, itself, own = self._entities(n, m, ego_key)
        if ego_key == everyone:
            pe, ve = p, v
        else:
            pe, ve = p[:, ego_key], v[:, ego_key]
        dt = self.dt_s
        partial = 1.0 - self.config.gamma

        # Every UAV and obstacle seen from every ego, from one matmul of dot products (no (A, E, 3) arrays: this is
        # the common tick's cost): rel = p_i - e_j, d = |rel|, the normal n = rel / d from the entity to the ego.
        a_dt = a0 * dt
        ents = np.concatenate([p, obs], axis=1)  # (b, E, 3), E = N + M
        e = n + m
        dots = np.concatenate([pe, ve, a_dt], axis=1) @ np.concatenate([ents, v], axis=1).transpose(0, 2, 1)
        p_e, v_e, a_e, p_v = dots[:, :na, :e], dots[:, na : 2 * na, :e], dots[:, 2 * na :, :e], dots[:, :na, e:]
        with_self = dots[:, own[0], own[1]].reshape(b, 3, na, 1)  # p_i . p_i, v_i . p_i, a_i dt . p_i
        d2 = with_self[:, 0] + _rowdot(ents, ents)[:, None, :] - 2.0 * p_e + itself
        if present is not None:
            gone = ~np.asarray(present, dtype=bool).reshape(b, n)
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
        x1 = pe + y * dt
        stop = x1 + y * np.abs(y) * self._inv2beta
        low_room, high_room = np.minimum(x1, stop) - self.fence_low, self.fence_high - np.maximum(x1, stop)
        if partial > 0.0:
            stop0 = pe + ve * np.abs(ve) * self._inv2beta
            low_room -= partial * (np.minimum(pe, stop0) - self.fence_low)
            high_room -= partial * (self.fence_high - np.maximum(pe, stop0))
        inside = np.abs(a0).max() <= self._a_axis_min if self._a_uniform else (np.abs(a0) <= self._a_axis).all()
        if self._ball is not None:
            inside = inside and squared_norm(a0).max() <= self._ball**2
        ok = g >= 0.0
        if inside and ok.all() and (low_room >= 0.0).all() and (high_room >= 0.0).all():  # the common tick
            shape = lead + (na,)
            return ShieldResult(a0.reshape(lead + (na, 3)).copy(), np.zeros(shape, bool), np.zeros(shape, bool), np.zeros(shape))

        # Some ego's nominal breaks a constraint (or the limits): the halfspaces n . a >= lb of every ego that may
        # cut the box (lb above the least the box reaches along any direction), then exactly those that do.
        beta = self.braking_mps2
        seen = d2 <= self.sensor_range_m**2
        lb = share_e * self._lower_bound(s, w0d / d, beta_e)
        wi, ai, ei = np.nonzero(seen & (lb > -self._support))
        apart = d[wi, ai, ei][:, None]
        normals = np.where(apart > 1e-9, (pe[wi, ai] - ents[wi, ei]) / apart, [0.0, 0.0, 1.0])  # centres on top: up
        bound = lb[wi, ai, ei]
        cut = bound > -np.abs(normals) @ self._a_axis  # a constraint the whole box meets is never active
        wi, ai, normals, bound, broken = wi[cut], ai[cut], normals[cut], bound[cut], ~ok[wi, ai, ei][cut]
        s_wall = np.concatenate([pe - self.fence_low, self.fence_high - pe], axis=-1)  # (b, A, 6): +e_k, then -e_k
        lb_wall = self._lower_bound(s_wall, np.concatenate([ve, -ve], axis=-1), beta)
        cut_wall = lb_wall > -np.concatenate([self._a_axis, self._a_axis])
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


# -- runtime/core.py: RuntimeCore.tick ----------------------------------------------------------------------
class RuntimeCoreV1(RuntimeCore):
    """The runtime with its first tick, its graph built by build_neighbour_graph and its shield ShieldV1."""

    def set_mission(self, mission, source: str = "mission") -> None:
        super().set_mission(mission, source)
        if self._shield is not None:
            s = self._shield
            self._shield = ShieldV1(s.limits, uav_radius_m=mission.uav_radius_m, obstacle_radius_m=mission.obstacle_radius_m,
                                    sensor_range_m=s.sensor_range_m, dt_s=s.dt_s, config=s.config,
                                    fence_low=self._fence_low, fence_high=self._fence_high)  # fmt: skip

    def tick(self, now_s: float | None = None) -> list[Setpoint]:
        """Setpoints for every flying ego vehicle that has telemetry (a brake-and-hold for stale ones); none for an
        ego with no telemetry yet, or one that is disarmed or on the ground."""
        now_s = time.monotonic() if now_s is None else now_s
        cfg, c = self.safety, self.counters
        c.ticks += 1
        a_axis = self._a_axis
        fresh = self.live_vehicles(now_s)
        stale = len(self._latest) - len(fresh)
        c.neighbours_dropped_stale += stale
        setpoints: list[Setpoint] = []
        flying: list[int] = []
        wall_ns = time.time_ns()
        for vid in self.egos:
            item = self._latest.get(vid)
            if item is None:
                c.hold_no_telemetry += 1
                continue  # nothing known about ourselves: nothing to command
            if not is_flying(item.telemetry):
                c.grounded_no_setpoint += 1
                continue  # disarmed or on the ground (crashed): not ours to command
            if now_s - item.received_s > cfg.stale_self_s:
                c.hold_stale_self += 1
                hold = enforce_acceleration(self.limits, brake(item.telemetry.velocity, a_axis, cfg.hold_time_constant_s))[0]
                setpoints.append(self._setpoint(vid, item.telemetry, hold, FLAG_HOLD_STALE_SELF, wall_ns))
                continue
            flying.append(vid)
        if flying:
            order = sorted(fresh)
            tel = [self._latest[v].telemetry for v in order]
            p = np.array([t.position for t in tel], dtype=np.float64)
            v = np.array([t.velocity for t in tel], dtype=np.float64)
            present = None  # the common tick: nobody grounded
            if not all(is_flying(t) for t in tel):
                present = np.array([is_flying(t) for t in tel])
                c.neighbours_absent_grounded += int((~present).sum())
            targets, ego_idx = self._layout_v1(tuple(order), tuple(flying))
            graph = build_neighbour_graph_v1(
                p, v, targets, self.mission.obstacles, self.mission.arena_size_m,
                k=self.actor.k, sensor_range_m=self.actor.sensor_range_m, ego=ego_idx, present=present,
            )  # fmt: skip
            accel = self.actor.accelerations(graph).astype(np.float64)
            # every array below is in the egos' order (`flying`): p and v are in sorted-id order, hence ego_idx
            p_ego, v_ego = (p, v) if ego_idx == list(range(len(order))) else (p[ego_idx], v[ego_idx])
            flags = np.zeros(len(flying), dtype=np.int64)
            # The common tick takes none of these branches: each check is one whole-array test first.
            if not np.isfinite(accel).all():
                bad = ~np.isfinite(accel).all(axis=-1)
                c.hold_bad_output += int(bad.sum())
                accel[bad] = brake(v_ego[bad], a_axis, cfg.hold_time_constant_s)
                flags[bad] |= FLAG_HOLD_BAD_OUTPUT
            if self._shield is not None:  # the policy behind its safety filter; held UAVs brake as they are
                policy = flags == 0
                shielded = self._shield.filter(p, v, self.mission.obstacles, accel, ego=ego_idx, present=present)
                changed = shielded.intervened & policy
                accel = np.where(changed[:, None], shielded.acceleration, accel)
                flags[changed] |= FLAG_SHIELD
                self.shield_counters.add(shielded, counted=policy)
                c.extra["shield"] = self.shield_counters.as_dict()
            if not self._within_limits(accel):
                accel, clamped = enforce_acceleration(self.limits, accel)
                c.clamped += int(clamped.sum())
                flags[clamped] |= FLAG_CLAMPED
            if cfg.geofence:
                accel, fenced = geofence(p_ego, v_ego, accel, self._fence_low, self._fence_high, a_axis)
                if fenced.any():
                    c.geofence += int(fenced.sum())
                    flags[fenced] |= FLAG_GEOFENCE
                    if not self._within_limits(accel):  # the braking inside the norm limit too
                        accel, clamped = enforce_acceleration(self.limits, accel)
                        c.clamped += int(clamped.sum())
                        flags[clamped] |= FLAG_CLAMPED
            for vid, row, flag in zip(flying, accel.tolist(), flags.tolist()):
                setpoints.append(self._setpoint(vid, self._latest[vid].telemetry, row, flag or FLAG_POLICY, wall_ns))
        c.setpoints += len(setpoints)
        return setpoints

    def _layout_v1(self, order: tuple[int, ...], flying: tuple[int, ...]) -> tuple[np.ndarray, list[int]]:
        """Targets in `order` and the egos' rows, cached: the set of live vehicles rarely changes."""
        key = (order, flying)
        if not hasattr(self, "_layout_cache_v1") or self._layout_cache_v1.get("key") != key:
            self._layout_cache_v1 = {"key": key, "targets": np.array([self._targets[vid] for vid in order]),
                                  "ego_idx": [order.index(vid) for vid in flying]}  # fmt: skip
        return self._layout_cache_v1["targets"], self._layout_cache_v1["ego_idx"]
