"""The observation graph: the one contract between training and flight.

Each agent i sees itself (self features) and up to K neighbour entities within
sensor range, nearest first, as slots with a boolean mask. The same function
builds the graph for one vehicle onboard and for a batch of worlds in training,
so the graph that flies is the graph that was trained on.

Layout (schema ``GRAPH_SCHEMA_VERSION``), all float32:

- ``self_features`` (..., A, 6): ``[p_target_i - p_i, v_i]``.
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

import threading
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


_EDGE_COLUMNS = np.array([0, 1, 2, 3, 4, 5, 9])
_WALL_AXIS_SELECT = np.repeat(np.eye(3), 2, axis=0)  # wall w lies across axis w // 2
_WALL_HIGH = np.tile([0.0, 1.0], 3)[:, None]  # odd walls are at the far side of the arena
_SELF_ROWS = np.array([6, 7, 8, 3, 4, 5])  # the entity table's rows that are the self features
_BUILDERS = threading.local()  # per thread: build_neighbour_graph's builders, one per layout (scratch is not shared)
_MAX_CACHED_BUILDERS = 32


class NeighbourGraphBuilder:
    """`build_neighbour_graph` for one layout (N UAVs, M obstacles, the arena, K, the range, the egos), prepared once:
    the obstacle part, the entity types and every scratch array live in buffers that each `build` refills.

    The onboard runtime keeps one per mission (its obstacles never move); build_neighbour_graph keeps one per layout
    and thread and copies the obstacles in. Not thread-safe: a builder's scratch belongs to one caller at a time.
    The graphs it returns are fresh arrays, never its buffers.

    How (the cost of a build is the number of numpy operations, not their size): every entity is a column of one
    float64 table of absolute values, [position, velocity, target - position] (..., 9, C): the UAVs, the obstacles,
    every UAV's target and a point of each wall plane. Seen from all egos at once that is one subtraction, entity
    minus ego, into the node table (..., A, 14, C + 1), feature by feature over whole rows; a wall's offset is then
    kept on its axis only. An ego sees its own target only, never itself (a range of -1 at those columns). Then
    the distances, one sort of each ego's keys, and the K nearest columns gathered (a masked slot gathers the last
    column, all zeros) and rounded to float32 once. Each feature is the float64 operation the first builder did,
    so a graph is value for value the one it built (tests/test_graph.py keeps that builder and checks); the
    slot order of two entities at exactly the same distance may differ (both are nearest first), and so may the
    sign of a zero.
    """

    def __init__(
        self,
        n_uavs: int,
        obstacles: np.ndarray,
        arena_size_m: np.ndarray | tuple[float, float, float],
        *,
        k: int = DEFAULT_K,
        sensor_range_m: float = DEFAULT_SENSOR_RANGE_M,
        ego: np.ndarray | list[int] | tuple[int, ...] | None = None,
    ) -> None:
        obs = np.asarray(obstacles, dtype=np.float64)
        n, m = int(n_uavs), obs.shape[-2]
        lead = obs.shape[:-2]
        ego_key = tuple(range(n)) if ego is None else tuple(int(i) for i in np.atleast_1d(ego))
        if any(not -n <= i < n for i in ego_key):
            raise IndexError(f"ego indices {list(ego_key)} out of range for {n} UAVs")
        self.ego = tuple(i % n for i in ego_key)
        self._all_egos = self.ego == tuple(range(n))
        self._ego_index = np.array(self.ego, dtype=np.int64)
        a, nm = len(self.ego), n + m
        walls = nm + n  # the first wall's column
        c = walls + N_WALLS  # columns: UAVs, obstacles, the UAVs' targets, walls
        self.n_uavs, self.k, self.sensor_range_m, self.lead = n, int(k), float(sensor_range_m), lead
        self._n_entities = nm + 1 + N_WALLS  # what each ego may see: everything but itself and the others' targets
        self._kk = min(int(k), self._n_entities)
        self._positions_shape = lead + (n, 3)
        entities = np.zeros(lead + (9, c))
        entities[..., 0:3, n:nm] = np.swapaxes(obs, -1, -2)
        entities[..., 0:3, walls:] = (_WALL_HIGH * np.asarray(arena_size_m, dtype=np.float64)).T
        self._entities = entities
        table = np.zeros(lead + (a, NODE_DIM, c + 1))  # the last column stays zero: the empty slot
        for kind, (lo, hi) in enumerate(((0, n), (n, nm), (nm, walls), (walls, c))):
            table[..., 10 + kind, lo:hi] = 1.0
        self._table = table
        self._flat_table = table.reshape(-1)
        rows = int(np.prod(lead + (a,), dtype=np.int64))
        # where feature f of ego row r starts in the flat table: slot s then gathers column order[r, s] of it
        self._feature_start = (np.arange(rows * NODE_DIM) * (c + 1)).reshape(lead + (a, 1, NODE_DIM))
        self._empty_column = c
        # an entity is in range when its distance is at most this: the range; -1 (never) at each ego's own column
        # and at the other UAVs' targets
        self._range = np.full((a, c), float(sensor_range_m))
        self._range[:, nm:walls] = -1.0
        self._range[np.arange(a), self._ego_index] = -1.0
        self._range[np.arange(a), nm + self._ego_index] = float(sensor_range_m)
        self._slots = np.arange(self._kk)
        self._squares = np.empty(lead + (a, 3, c))
        self._distance_sq = np.empty(lead + (a, c))
        # views into the buffers, made once (slicing costs as much as a small operation)
        self._uav_position, self._uav_velocity = entities[..., 0:3, :n], entities[..., 3:6, :n]
        self._uav_to_target, self._target = entities[..., 6:9, :n], entities[..., 0:3, nm:walls]
        self._obstacles = entities[..., 0:3, n:nm]
        self._motion = entities[..., None, 0:6, :]
        self._uav_motion = entities[..., 0:6, :n]
        self._table_motion = table[..., 0:6, :c]
        self._table_to_target, self._uav_to_target_seen = table[..., 6:9, :n], entities[..., None, 6:9, :n]
        self._table_walls = table[..., 0:3, walls:c]
        self._wall_axis = np.ascontiguousarray(_WALL_AXIS_SELECT.T)  # (3, 6): wall w keeps the offset on its axis
        self._table_relative, self._table_distance = table[..., 0:3, :c], table[..., 9, :c]
        self._squares_xyz = self._squares[..., 0, :], self._squares[..., 1, :], self._squares[..., 2, :]

    def set_obstacles(self, obstacles: np.ndarray) -> None:
        """New obstacle centres (as many, same leading shape) for the next builds."""
        self._obstacles[...] = np.swapaxes(np.asarray(obstacles, dtype=np.float64), -1, -2)

    def build(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        targets: np.ndarray,
        *,
        present: np.ndarray | None = None,
    ) -> NeighbourGraph:
        """The graph of the egos; arguments as in build_neighbour_graph."""
        p = np.asarray(positions, dtype=np.float64)
        v = np.asarray(velocities, dtype=np.float64)
        tgt = np.asarray(targets, dtype=np.float64)
        if p.shape != self._positions_shape:
            raise ValueError(f"positions have shape {p.shape}, this graph builder expects {self._positions_shape}")
        n, kk, k = self.n_uavs, self._kk, self.k
        pT = p.swapaxes(-1, -2)
        self._uav_position[...] = pT
        self._uav_velocity[...] = v.swapaxes(-1, -2)
        self._target[...] = tgt.swapaxes(-1, -2)
        np.subtract(self._target, pT, out=self._uav_to_target)
        ego_motion = self._uav_motion if self._all_egos else self._uav_motion[..., self._ego_index]  # (..., 6, A)

        # Every entity seen from each ego, then the walls' offsets on their axes only.
        np.subtract(self._motion, ego_motion.swapaxes(-1, -2)[..., None], out=self._table_motion)
        self._table_to_target[...] = self._uav_to_target_seen
        np.multiply(self._table_walls, self._wall_axis, out=self._table_walls)
        # |rel| as squared_norm computes it, into the distance row
        sq, (x2, y2, z2), d2, dist = self._squares, self._squares_xyz, self._distance_sq, self._table_distance
        np.square(self._table_relative, out=sq)
        np.add(x2, y2, out=d2)
        np.add(d2, z2, out=d2)
        np.sqrt(d2, out=dist)

        # Nearest first; what the ego does not see sorts last (key inf) and is masked out.
        seen = dist <= self._range
        if present is not None:  # a UAV that left the world is no one's neighbour
            gone = ~np.asarray(present, dtype=bool)
            if gone.any():
                seen[..., :n] &= ~gone[..., None, :]
        # One full sort per ego: at some 60 keys np.argpartition alone costs as much, before ordering the K it keeps
        # (5 x 57 keys: argsort 8.7 us, argpartition 9.3 us, and 13 us more to sort and gather the K on a busy core).
        order = np.where(seen, dist, np.inf).argsort(axis=-1)[..., :kk]
        mask = self._slots < seen.sum(axis=-1)[..., None]
        order = np.where(mask, order, self._empty_column)
        node = self._flat_table.take(order[..., None] + self._feature_start).astype(np.float32)
        if kk < k:  # fewer entities than slots: pad with empty slots
            node = np.concatenate([node, np.zeros(node.shape[:-2] + (k - kk, NODE_DIM), dtype=np.float32)], axis=-2)
            mask = np.concatenate([mask, np.zeros(mask.shape[:-1] + (k - kk,), dtype=bool)], axis=-1)
        edge = node.take(_EDGE_COLUMNS, axis=-1)
        # self features [p_target_i - p_i, v_i]: the egos' own columns of the entity table
        rows = self._entities.take(_SELF_ROWS, axis=-2)[..., :n]
        if not self._all_egos:
            rows = rows.take(self._ego_index, axis=-1)
        self_feat = rows.swapaxes(-1, -2).astype(np.float32)
        return NeighbourGraph(self_feat, node, edge, mask)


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
    obs = np.asarray(obstacles, dtype=np.float64)
    ego_key = None if ego is None else tuple(np.atleast_1d(ego).tolist())
    size = arena_size_m if type(arena_size_m) is tuple else tuple(np.asarray(arena_size_m, dtype=np.float64).tolist())
    key = (p.shape, obs.shape, size, k, sensor_range_m, ego_key)
    try:
        cache = _BUILDERS.by_layout
    except AttributeError:
        cache = _BUILDERS.by_layout = {}
    builder = cache.get(key)
    if builder is None:
        if len(cache) >= _MAX_CACHED_BUILDERS:
            cache.clear()
        builder = cache[key] = NeighbourGraphBuilder(p.shape[-2], obs, size, k=k, sensor_range_m=sensor_range_m, ego=ego_key)
    else:
        builder.set_obstacles(obs)
    return builder.build(p, velocities, targets, present=present)
