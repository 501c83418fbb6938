"""The observation graph: the one contract between training and flight.

Each agent i sees itself (self features) and up to K neighbour entities within
sensor range, nearest first, as slots with a boolean mask. The same function
builds the graph for one vehicle onboard and for a batch of worlds in training,
so the graph that flies is the graph that was trained on.

Layout (schema ``GRAPH_SCHEMA_VERSION``), all float32:

- ``self_features`` (..., A, 6): ``[p_target_i - p_i, v_i]``; (..., A, 7) with the stall memory on
  (a model trained with it, ``stall_horizon_s`` > 0): ``[p_target_i - p_i, v_i, stall_i]``, see `stall_update`.
- ``node_features`` (..., A, K, 14): the paper's s_other
  ``[p_j - p_i, v_j - v_i, p_target_j - p_j, d_ij]`` then a one-hot entity type
  ``[uav, obstacle, target, wall]``. Obstacles, targets and walls do not move
  (v_j = 0) and have no target (zeros).
- ``edge_features`` (..., A, K, 7): ``e_ij = [p_j - p_i, v_j - v_i, |p_j - p_i|]``.
- ``mask`` (..., A, K) bool: True where the slot holds an entity.

Entities are the other UAVs, the obstacles, the agent's own target and the six
arena walls (the nearest point of each wall plane). Walls are in the graph
because leaving the arena is a collision: a policy that cannot see the walls
cannot avoid them. Distances are between centres (for walls: to the plane).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRAPH_SCHEMA_VERSION = "swarmnav.graph/1"
SELF_FEATURES = ("target_dx", "target_dy", "target_dz", "vx", "vy", "vz")
NODE_FEATURES = (
    "dx", "dy", "dz", "dvx", "dvy", "dvz", "target_dx", "target_dy", "target_dz", "distance",
    "is_uav", "is_obstacle", "is_target", "is_wall",
)  # fmt: skip
EDGE_FEATURES = ("dx", "dy", "dz", "dvx", "dvy", "dvz", "distance")
ENTITY_TYPES = ("uav", "obstacle", "target", "wall")
SELF_DIM = len(SELF_FEATURES)
STALL_FEATURE = "stall"
STALL_PROGRESS_M = 0.05  # what counts as getting closer to the target (stall_update)
NODE_DIM = len(NODE_FEATURES)
EDGE_DIM = len(EDGE_FEATURES)
DEFAULT_K = 24
DEFAULT_SENSOR_RANGE_M = 2.0
N_WALLS = 6


def squared_norm(x: np.ndarray) -> np.ndarray:
    """|x|^2 over a last axis of 3; numpy's sum over a length-3 axis is several times slower."""
    return x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1] + x[..., 2] * x[..., 2]


@dataclass(frozen=True)
class NeighbourGraph:
    """The graph of a set of agents; leading dimensions are (worlds..., agents)."""

    self_features: np.ndarray  # (..., A, SELF_DIM) float32
    node_features: np.ndarray  # (..., A, K, NODE_DIM) float32
    edge_features: np.ndarray  # (..., A, K, EDGE_DIM) float32
    mask: np.ndarray  # (..., A, K) bool

    def as_inputs(self) -> dict[str, np.ndarray]:
        """The graph as the exported model's named inputs (agents flattened into the batch)."""
        k = self.mask.shape[-1]
        return {
            "self_features": self.self_features.reshape(-1, self.self_features.shape[-1]),
            "node_features": self.node_features.reshape(-1, k, NODE_DIM),
            "edge_features": self.edge_features.reshape(-1, k, EDGE_DIM),
            "mask": self.mask.reshape(-1, k),
        }


def self_dim(stall_horizon_s: float) -> int:
    """Width of the self features: SELF_DIM, plus one for the stall memory when its horizon is set."""
    return SELF_DIM + (1 if stall_horizon_s > 0 else 0)


def self_feature_names(stall_horizon_s: float) -> tuple[str, ...]:
    return SELF_FEATURES + ((STALL_FEATURE,) if stall_horizon_s > 0 else ())


def stall_update(
    best_m: np.ndarray, since_s: np.ndarray, distance_m: np.ndarray, dt_s: float | np.ndarray, arrived_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """One step of each UAV's stall memory: (closest distance to the target so far, seconds since it got closer).

    A UAV "gets closer" when its distance to the target falls STALL_PROGRESS_M below the closest it has been
    this episode (start both from the starting distance and 0). Within ``arrived_m`` of the target the clock
    stays at 0: there is nothing left to gain. The observation's memory (`stall_feature`): a UAV stopped in
    front of an obstacle cluster sees the same graph every step and, without it, the same action.
    """
    closer = distance_m < best_m - STALL_PROGRESS_M
    best = np.where(closer, distance_m, best_m)
    since = np.where(closer | (distance_m <= arrived_m), 0.0, since_s + dt_s)
    return best, since


def stall_step(best_m: float, since_s: float, distance_m: float, dt_s: float, arrived_m: float) -> tuple[float, float]:
    """`stall_update` for one UAV in Python floats: the onboard runtime's per-vehicle step, where numpy's per-call
    cost on arrays of a few elements would be most of the tick (tests/test_graph.py checks that the two agree)."""
    if distance_m < best_m - STALL_PROGRESS_M:
        return distance_m, 0.0
    return best_m, 0.0 if distance_m <= arrived_m else since_s + dt_s


def stall_feature(since_s: np.ndarray, horizon_s: float) -> np.ndarray:
    """The self feature ``stall``: seconds without getting closer as a fraction of the horizon, capped at 1."""
    return np.minimum(np.asarray(since_s, dtype=np.float64) / horizon_s, 1.0)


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


def build_neighbour_graph(
    positions: np.ndarray,
    velocities: np.ndarray,
    targets: np.ndarray,
    obstacles: np.ndarray,
    arena_size_m: np.ndarray | tuple[float, float, float],
    *,
    k: int = DEFAULT_K,
    sensor_range_m: float = DEFAULT_SENSOR_RANGE_M,
    ego: np.ndarray | list[int] | None = None,
    stall: np.ndarray | None = None,
    present: np.ndarray | None = None,
) -> NeighbourGraph:
    """Build the neighbour graph of every agent (or of the ``ego`` agents only).

    positions, velocities, targets: (..., N, 3) for the N UAVs of each world.
    obstacles: (..., M, 3) obstacle centres (M may be 0).
    arena_size_m: the arena spans [0, size] on each axis.
    ego: indices of the agents whose graphs to build (default: all N).
    stall: (..., N) the UAVs' `stall_feature`, for a model with the stall memory: a 7th self feature.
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
    self_feat = np.empty(lead + (a, SELF_DIM if stall is None else SELF_DIM + 1), dtype=np.float32)
    self_feat[..., 0:3] = t_i - p_i
    self_feat[..., 3:6] = v_i
    if stall is not None:
        s = np.asarray(stall, dtype=np.float64)
        self_feat[..., 6] = s if ego is None else s[..., ego_key]
    return NeighbourGraph(self_feat, node, edge, mask)
