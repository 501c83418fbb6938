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
from dataclasses import dataclass, field, replace

import numpy as np

from swarmnav.runtime import kernels as _kernels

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
    # the named inputs, made once, of a graph whose arrays are refilled in place (a reusing builder's)
    inputs: dict[str, np.ndarray] | None = field(default=None, compare=False, repr=False)

    def as_inputs(self) -> dict[str, np.ndarray]:
        """The graph as the exported model's named inputs (agents flattened into the batch)."""
        if self.inputs is not None:
            return self.inputs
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
_NEVER_M2 = 1e300  # a squared distance beyond any sensor range: what an ego never sees
_BUILDERS = threading.local()  # per thread: build_neighbour_graph's builders, one per layout (scratch is not shared)
_MAX_CACHED_BUILDERS = 32


class NeighbourGraphBuilder:
    """`build_neighbour_graph` for one layout (N UAVs, M obstacles, the arena, K, the range, the egos), prepared once:
    the obstacles, the walls, the entity types and every scratch array live in buffers that each `build` refills.

    The onboard runtime keeps one per mission (its obstacles and targets never move); build_neighbour_graph keeps one
    per layout and thread and copies the obstacles in. Not thread-safe: a builder's scratch belongs to one caller at
    a time. The graphs it returns are fresh arrays, never its buffers, unless it was made with ``reuse=True`` (the
    runtime's tick, which is done with a graph before it builds the next): then, on the compiled path, every build
    refills and returns the same graph, its model inputs made once.

    How (the cost of a build is the number of numpy operations, not their size, so a build is 17 of them, each over
    whole contiguous rows): every entity is a column of a feature-major float64 table of absolute values (6, ..., C):
    the UAVs, the obstacles, every UAV's target and a point of each wall plane. Seen from all egos at once that is
    one subtraction, entity minus ego, into the node table (14, ..., A, C); a wall's offset is then kept on its axis
    only. The squared distances are summed with a fourth row that puts what an ego never sees (itself, the other
    UAVs' targets) beyond any range; one sort of each ego's keys, and the K nearest columns of every feature row
    gathered at once, out-of-range slots zeroed and rounded to float32 once. Each feature is the float64 operation
    the first builder did, so a graph is value for value the one it built (tests/test_graph.py keeps that builder
    and checks); the slot order of two entities at exactly the same distance may differ (both are nearest first),
    and so may the sign of a zero.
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
        kernels: str | None = None,
        reuse: bool = False,
    ) -> None:
        obs = np.asarray(obstacles, dtype=np.float64)
        n, m = int(n_uavs), obs.shape[-2]
        lead = obs.shape[:-2]
        ego_key = tuple(range(n)) if ego is None else tuple(int(i) for i in np.atleast_1d(ego))
        if any(not -n <= i < n for i in ego_key):
            raise IndexError(f"ego indices {list(ego_key)} out of range for {n} UAVs")
        self.ego = tuple(i % n for i in ego_key)
        self._all_egos = self.ego == tuple(range(n))
        egos = self._ego_index = np.array(self.ego, dtype=np.int64)
        a, nm = len(self.ego), n + m
        walls = nm + n  # the first wall's column
        c = walls + N_WALLS  # columns: UAVs, obstacles, the UAVs' targets, walls
        self.n_uavs, self.k, self.sensor_range_m, self.lead = n, int(k), float(sensor_range_m), lead
        kk = self._kk = min(int(k), nm + 1 + N_WALLS)  # what each ego may see: everything but itself, others' targets
        self._positions_shape = lead + (n, 3)
        self._feature_first = (len(lead) + 1,) + tuple(range(len(lead) + 1))  # (..., N, 3) -> (3, ..., N)
        rows = int(np.prod(lead, dtype=np.int64))
        # One float64 buffer: the entities (6, ..., C), then the node table seen from the egos (14, ..., A, C)
        ent_size = 6 * rows * c
        self._flat = np.zeros(ent_size + NODE_DIM * rows * a * c)
        entities = self._flat[:ent_size].reshape((6,) + lead + (c,))
        table = self._flat[ent_size:].reshape((NODE_DIM,) + lead + (a, c))
        self._table_rows = table.reshape(NODE_DIM, -1)  # feature f of ego row r, column j: [f, r * C + j]
        wall_points = (_WALL_HIGH * np.asarray(arena_size_m, dtype=np.float64)).T
        entities[0:3, ..., walls:] = wall_points.reshape((3,) + (1,) * len(lead) + (N_WALLS,))
        for kind, (lo, hi) in enumerate(((0, n), (n, nm), (nm, walls), (walls, c))):
            table[10 + kind, ..., lo:hi] = 1.0
        # the squares of an ego's offsets, and a fourth row: 0, or beyond any range where the ego never sees
        self._squares = np.zeros((4,) + lead + (a, c))
        never = self._squares[3]
        never[..., nm:walls] = _NEVER_M2
        never[..., np.arange(a), egos] = _NEVER_M2
        never[..., np.arange(a), nm + egos] = 0.0
        self._distance_sq = np.empty(lead + (a, c))
        # the gather: slot s of ego row r is column order[r, s] + r * C of every feature row
        ego_rows = np.arange(rows * a).reshape(lead + (a,))
        self._row_start = (ego_rows * c)[..., None]
        self._columns = np.empty(lead + (a, kk), dtype=np.int64)
        # self features [p_target - p, v]: the table's offset to the ego's own target, its velocity in the entities
        world = (ego_rows // a)[..., None]
        own_target = ent_size + np.arange(3) * (rows * a * c) + (ego_rows * c + nm + egos)[..., None]
        velocity = (3 + np.arange(3)) * (rows * c) + world * c + egos[:, None]
        self._self_index = np.concatenate([own_target, velocity], axis=-1)
        # views into the buffers, made once (slicing costs as much as a small operation)
        self._uav_position, self._uav_velocity = entities[0:3, ..., :n], entities[3:6, ..., :n]
        self._target, self._obstacles = entities[0:3, ..., nm:walls], entities[0:3, ..., n:nm]
        self._motion, self._uav_motion = entities[..., None, :], entities[..., :n]
        self._table_motion = table[0:6]
        self._table_to_target = table[6:9, ..., :n]
        self._target_seen, self._uav_position_seen = entities[0:3, ..., None, nm:walls], entities[0:3, ..., None, :n]
        self._table_walls = table[0:3, ..., walls:]
        self._wall_axis = np.ascontiguousarray(_WALL_AXIS_SELECT.T).reshape((3,) + (1,) * (len(lead) + 1) + (N_WALLS,))
        self._table_relative, self._table_distance = table[0:3], table[9]
        self._node_axes = tuple(range(1, len(lead) + 3)) + (0,)  # (14, ..., A, K) -> (..., A, K, 14)
        self._node_shape = lead + (a, int(k), NODE_DIM)
        # One world (the runtime's build) may run as one compiled kernel (runtime/kernels.py): the same values.
        # Batches of worlds (training's) stay numpy: there each call already covers many rows.
        if kernels is not None and kernels not in _kernels.KERNEL_CHOICES:
            _kernels.resolve(kernels)  # refused in one line
        self.kernels = "numpy" if lead else _kernels.resolve(kernels)
        self._kernel = _kernels.kernel("graph") if self.kernels == "numba" else None
        self._wall_rows = np.ascontiguousarray(wall_points.T)  # (6, 3)
        self._nobody_gone = np.zeros(n, dtype=np.bool_)
        self._target_rows = np.zeros((n, 3))
        self._reused = self._new_graph(inputs=True) if reuse and self._kernel is not None else None
        self.set_obstacles(obs)

    def _new_graph(self, inputs: bool = False) -> NeighbourGraph:
        """Arrays for the compiled kernel to fill (every element), and with inputs, their model inputs made once."""
        a, k = len(self.ego), self.k
        graph = NeighbourGraph(np.empty((a, SELF_DIM), np.float32), np.empty((a, k, NODE_DIM), np.float32),
                               np.empty((a, k, EDGE_DIM), np.float32), np.empty((a, k), np.bool_))  # fmt: skip
        return replace(graph, inputs=graph.as_inputs()) if inputs else graph

    def set_obstacles(self, obstacles: np.ndarray) -> None:
        """New obstacle centres (as many, same leading shape) for the next builds."""
        obs = np.asarray(obstacles, dtype=np.float64)
        self._obstacles[...] = obs.transpose(self._feature_first)
        if self._kernel is not None:  # the compiled build reads them row by row
            self._obstacle_rows = np.array(obs, dtype=np.float64, order="C").reshape(-1, 3)

    def set_targets(self, targets: np.ndarray) -> None:
        """The UAVs' targets (..., N, 3) for the next builds that are given none (a mission's targets do not move)."""
        t = np.asarray(targets, dtype=np.float64)
        self._target[...] = t.transpose(self._feature_first)
        if self._kernel is not None:
            self._target_rows = np.array(t, dtype=np.float64, order="C").reshape(-1, 3)

    def build(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        targets: np.ndarray | None,
        *,
        present: np.ndarray | None = None,
    ) -> NeighbourGraph:
        """The graph of the egos; arguments as in build_neighbour_graph (targets None: those set before)."""
        p = np.asarray(positions, dtype=np.float64)
        if p.shape != self._positions_shape:
            raise ValueError(f"positions have shape {p.shape}, this graph builder expects {self._positions_shape}")
        if targets is not None:
            self.set_targets(targets)
        if self._kernel is not None:
            return self._build_compiled(p, velocities, present)
        n, kk, k = self.n_uavs, self._kk, self.k
        self._uav_position[...] = p.transpose(self._feature_first)
        self._uav_velocity[...] = np.asarray(velocities, dtype=np.float64).transpose(self._feature_first)
        ego_motion = self._uav_motion if self._all_egos else self._uav_motion[..., self._ego_index]  # (6, ..., A)

        # Every entity seen from each ego, the UAVs' offsets to their targets, the walls' offsets on their axes only.
        np.subtract(self._motion, ego_motion[..., None], out=self._table_motion)
        np.subtract(self._target_seen, self._uav_position_seen, out=self._table_to_target)
        np.multiply(self._table_walls, self._wall_axis, out=self._table_walls)
        # x^2 + y^2 + z^2 in squared_norm's order, then the row of what is never seen; reduced over the first axis,
        # numpy adds row by row in that order
        d2 = self._distance_sq
        np.square(self._table_relative, out=self._squares[0:3])
        np.add.reduce(self._squares, axis=0, out=d2)
        if present is not None:  # a UAV that left the world is no one's neighbour
            gone = ~np.asarray(present, dtype=bool)
            if gone.any():
                d2[..., :n] += np.where(gone, _NEVER_M2, 0.0)[..., None, :]
        np.sqrt(d2, out=self._table_distance)

        # Nearest first (by the squared distance: the same order), every feature of the K nearest gathered at once;
        # what is out of range or never seen is masked and zeroed. One full sort per ego: at some 60 keys
        # np.argpartition alone costs as much, before ordering the K it keeps.
        order = d2.argsort(axis=-1)[..., :kk]
        np.add(order, self._row_start, out=self._columns)
        slots = self._table_rows.take(self._columns, axis=1)  # (14, ..., A, kk)
        seen = slots[9] <= self.sensor_range_m
        np.multiply(slots, seen, out=slots)
        if kk == k:
            node, mask = slots.transpose(self._node_axes).astype(np.float32), seen
        else:  # fewer entities than slots: the rest are empty
            node = np.zeros(self._node_shape, dtype=np.float32)
            node[..., :kk, :] = slots.transpose(self._node_axes)
            mask = np.zeros(self._node_shape[:-1], dtype=bool)
            mask[..., :kk] = seen
        edge = node.take(_EDGE_COLUMNS, axis=-1)
        self_feat = self._flat[self._self_index].astype(np.float32)  # indexing: faster than take here
        return NeighbourGraph(self_feat, node, edge, mask)

    def _build_compiled(self, p: np.ndarray, velocities: np.ndarray, present: np.ndarray | None) -> NeighbourGraph:
        """`build` for one world as one call of the compiled kernel (row-major float64 inputs, as it was compiled for)."""
        if not p.flags.c_contiguous:
            p = np.ascontiguousarray(p)
        v = np.asarray(velocities, dtype=np.float64)
        if v.shape != p.shape:
            v = np.broadcast_to(v, p.shape)
        if not v.flags.c_contiguous:
            v = np.ascontiguousarray(v)
        gone = self._nobody_gone if present is None else ~np.asarray(present, dtype=np.bool_).reshape(self.n_uavs)
        graph = self._new_graph() if self._reused is None else self._reused
        self._kernel(p, v, self._target_rows, self._obstacle_rows, self._wall_rows, self._ego_index, gone, self._kk,
                     self.sensor_range_m, graph.self_features, graph.node_features, graph.edge_features, graph.mask)  # fmt: skip
        return graph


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
    kernels: str | None = None,
) -> NeighbourGraph:
    """Build the neighbour graph of every agent (or of the ``ego`` agents only).

    positions, velocities, targets: (..., N, 3) for the N UAVs of each world.
    obstacles: (..., M, 3) obstacle centres (M may be 0).
    arena_size_m: the arena spans [0, size] on each axis.
    ego: indices of the agents whose graphs to build (default: all N).
    present: (..., N) bool, False for a UAV that has left the world (crashed): it is in no other agent's graph.
    kernels: runtime/kernels.py's choice for one world (None: $SWARMNAV_KERNELS, else auto); the same graph either way.
    """
    p = np.asarray(positions, dtype=np.float64)
    obs = np.asarray(obstacles, dtype=np.float64)
    ego_key = None if ego is None else tuple(np.atleast_1d(ego).tolist())
    size = arena_size_m if type(arena_size_m) is tuple else tuple(np.asarray(arena_size_m, dtype=np.float64).tolist())
    key = (p.shape, obs.shape, size, k, sensor_range_m, ego_key, kernels)
    try:
        cache = _BUILDERS.by_layout
    except AttributeError:
        cache = _BUILDERS.by_layout = {}
    builder = cache.get(key)
    if builder is None:
        if len(cache) >= _MAX_CACHED_BUILDERS:
            cache.clear()
        builder = cache[key] = NeighbourGraphBuilder(
            p.shape[-2], obs, size, k=k, sensor_range_m=sensor_range_m, ego=ego_key, kernels=kernels
        )
    else:
        builder.set_obstacles(obs)
    return builder.build(p, velocities, targets, present=present)
