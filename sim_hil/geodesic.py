"""The way around the obstacles: a detour field for the progress reward (WorldConfig.progress_reward "geodesic").

The paper's move and orientation terms pull each UAV straight at its target (the Euclidean distance d). In front of
an obstacle cluster that pull points into the cluster, and the UAVs that time out on hard are those whose way is
longer than the straight line (docs/WORLD.md). With "geodesic" the progress is measured along a way around the
obstacles instead:

    phi(p) = d(p) + detour(p)

where detour(p) >= 0 is how much longer that way from p to the target is than the straight line. It is computed once
per scenario, for each UAV's target, on a grid of CELL_M over the space of the UAV's centre (inside the walls):

- the way: Dijkstra over the 26-connected grid from the target, each edge's length scaled by the cost of its two
  nodes, 1 where the UAV's sphere keeps MARGIN_M (the paper's d_safe) from every obstacle and wall, more where it
  falls short, and much more where it would touch one (so a tight gap costs more rather than being shut);
- its length: metres outside the obstacles, weighted by the contact cost inside them, so that progress pays the
  same per metre in a tight place as in the open, and a point inside an obstacle lies uphill of the way around it;
- minus the same grid's distance in an empty world, so that the grid's own metric error cancels: wherever the way
  keeps the margin, and everywhere in an empty world away from its walls, the detour is 0 and phi is the paper's d.

Between the nodes the detour is interpolated trilinearly; its gradient gives the direction the orientation term
rewards (-grad phi). Training only: nothing observed changes, every metric is the same.
"""

from __future__ import annotations

import itertools

import numpy as np
import scipy.sparse
from scipy.sparse.csgraph import dijkstra

CELL_M = 0.2  # grid spacing (m)
MARGIN_M = 0.4  # the clearance from every obstacle and wall at which a node costs 1: the paper's d_safe
SHORTFALL_COST_PER_M = 5.0  # a node's cost is 1 + this x how far its clearance falls short of MARGIN_M (m) ...
CONTACT_COST_PER_M = 50.0  # ... + this x how far the UAV's sphere would reach into an obstacle or a wall (m)
_CORNERS = np.array(list(itertools.product((0, 1), repeat=3)))  # (8, 3) the corners of a grid cell


class DetourField:
    """The grid of one world configuration, reused for every scenario of it."""

    def __init__(
        self, arena_size_m: tuple[float, float, float], uav_radius_m: float, cell_m: float = CELL_M,
        margin_m: float = MARGIN_M,
    ) -> None:  # fmt: skip
        self.cell = float(cell_m)
        self.margin = float(margin_m)
        self.low = np.full(3, float(uav_radius_m))
        span = np.asarray(arena_size_m, dtype=np.float64) - 2 * uav_radius_m
        if (span <= 0).any():
            raise ValueError(f"the arena {arena_size_m} leaves no room for a UAV of radius {uav_radius_m}")
        self.shape = tuple(int(s) for s in np.ceil(span / self.cell - 1e-9).astype(int) + 1)
        self.axes = [self.low[a] + self.cell * np.arange(self.shape[a]) for a in range(3)]
        self.nodes = np.stack(np.meshgrid(*self.axes, indexing="ij"), axis=-1).reshape(-1, 3)
        # the walls' shortfall: how far each node's clearance from the nearest wall falls short of MARGIN_M (nodes
        # past the far walls, where the span is not a whole number of cells, fall short by more)
        wall_clearance = np.minimum(self.nodes - self.low, self.low + span - self.nodes).min(-1)
        self._wall_shortfall = np.maximum(0.0, self.margin - wall_clearance)
        n = len(self.nodes)
        index = np.arange(n).reshape(self.shape)
        rows, cols, lengths = [], [], []
        for step in itertools.product((-1, 0, 1), repeat=3):
            if step == (0, 0, 0):
                continue
            src = tuple(slice(max(0, -s), dim - max(0, s)) for s, dim in zip(step, self.shape, strict=True))
            dst = tuple(slice(max(0, s), dim - max(0, -s)) for s, dim in zip(step, self.shape, strict=True))
            rows.append(index[src].ravel())
            cols.append(index[dst].ravel())
            lengths.append(np.full(rows[-1].size, self.cell * np.sqrt(np.abs(step).sum())))
        # Row n + i holds the 8 edges from target i (a virtual node) to the corners of its cell; they are rewritten
        # for every scenario, so the structure is built once with room for them.
        self._max_targets = 0
        self._grid_edges = (np.concatenate(rows), np.concatenate(cols), np.concatenate(lengths))
        self._graph: scipy.sparse.csr_matrix | None = None

    def _build(self, n_targets: int) -> None:
        """The CSR graph: the grid's edges sorted by row, then row n + i with 8 slots for target i's first hops."""
        n = len(self.nodes)
        rows, cols, lengths = self._grid_edges
        order = np.argsort(rows, kind="stable")
        grid_nnz = len(rows)
        indptr = np.zeros(n + n_targets + 1, dtype=np.int64)
        indptr[1 : n + 1] = np.cumsum(np.bincount(rows, minlength=n))
        indptr[n + 1 :] = grid_nnz + 8 * np.arange(1, n_targets + 1)
        indices = np.concatenate([cols[order], np.tile(np.arange(8), n_targets)]).astype(np.int32)
        data = np.concatenate([lengths[order], np.ones(8 * n_targets)])
        self._graph = scipy.sparse.csr_matrix((data, indices, indptr), shape=(n + n_targets, n + n_targets))
        self._edge_rows = rows[order]
        self._edge_length = lengths[order]
        self._max_targets = n_targets

    def _cell_of(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lower corner index (..., 3) and the fraction within the cell (..., 3) of points (..., 3)."""
        x = (np.asarray(points, dtype=np.float64) - self.low) / self.cell
        hi = np.asarray(self.shape) - 2
        corner = np.clip(np.floor(x).astype(np.int64), 0, hi)
        return corner, np.clip(x - corner, 0.0, 1.0)

    def compute(self, obstacles: np.ndarray, obstacle_radius_m: float, uav_radius_m: float, targets: np.ndarray) -> np.ndarray:
        """The detour (m) at every grid node for each target: (n_targets, *shape), float32."""
        targets = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
        t = len(targets)
        if self._graph is None or t != self._max_targets:
            self._build(t)
        n = len(self.nodes)
        reach = obstacle_radius_m + uav_radius_m + self.margin
        depth = self._wall_shortfall.copy()
        obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)
        if len(obstacles):
            # the grid is a product of its axes, so squared distances are sums of per-axis squares: (M, *shape)
            ax, ay, az = ((self.axes[a][None, :] - obstacles[:, a, None]) ** 2 for a in range(3))
            nearest2 = (ax[:, :, None, None] + ay[:, None, :, None] + az[:, None, None, :]).min(0).ravel()
            depth = np.maximum(depth, reach - np.sqrt(nearest2))
        contact = 1.0 + CONTACT_COST_PER_M * np.maximum(depth - self.margin, 0.0)
        cost = contact + SHORTFALL_COST_PER_M * np.minimum(depth, self.margin)
        graph = self._graph
        grid_nnz = len(self._edge_length)
        graph.data[:grid_nnz] = self._edge_length * 0.5 * (cost[self._edge_rows] + cost[graph.indices[:grid_nnz]])
        corner, _ = self._cell_of(targets)
        corners = corner[:, None, :] + _CORNERS[None]  # (t, 8, 3)
        flat = np.ravel_multi_index(corners.reshape(-1, 3).T, self.shape).reshape(t, 8)
        first_hop = np.linalg.norm(self.nodes[flat] - targets[:, None, :], axis=-1)  # (t, 8)
        graph.indices[grid_nnz:] = flat.ravel()
        graph.data[grid_nnz:] = (first_hop * 0.5 * (1.0 + cost[flat])).ravel()
        _, predecessors = dijkstra(graph, directed=True, indices=n + np.arange(t), return_predecessors=True)
        way = self._way_lengths(predecessors, np.concatenate([self.nodes, targets]), np.concatenate([contact, np.ones(t)]))
        way = way[:, :n]
        return np.maximum(way - self._empty_way(targets, first_hop, corners), 0.0).reshape((t, *self.shape)).astype(np.float32)

    @staticmethod
    def _way_lengths(predecessors: np.ndarray, points: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """The length of each node's cheapest way to the target, (t, nodes), from Dijkstra's predecessor tree: each
        node's hop to its predecessor, in metres times the mean weight of its two nodes, summed up the tree by pointer
        jumping (every round doubles the hops summed; about 13 rounds for this grid).

        The full cost chooses the way, but the length counts only the contact part of it (weight 1 outside the
        obstacles): so the move term pays the same per metre of progress everywhere outside them (the full cost paid up
        to 3x as much per metre in the tight places, and the UAVs rushed through them: docs/TRAINING.md, session 14),
        and a node inside an obstacle still lies uphill of the way around it."""
        t, m = predecessors.shape
        rows = np.arange(t)[:, None]
        up = np.where(predecessors < 0, np.arange(m)[None, :], predecessors)  # the roots point at themselves
        length = np.linalg.norm(points[None, :, :] - points[up], axis=-1) * 0.5 * (weight[None, :] + weight[up])
        while True:
            length = length + length[rows, up]
            jumped = up[rows, up]
            if np.array_equal(jumped, up):
                return length
            up = jumped

    def _empty_way(self, targets: np.ndarray, first_hop: np.ndarray, corners: np.ndarray) -> np.ndarray:
        """The same grid distance in a world without obstacles, (t, nodes): the first hop to a corner of the target's
        cell, then the 26-connected grid's exact shortest path (offsets a >= b >= c cells: c diagonal steps of sqrt 3,
        b - c of sqrt 2, a - b straight)."""
        axes = [np.arange(dim) for dim in self.shape]
        best = np.full((len(targets), *self.shape), np.inf)
        r2, r3 = np.sqrt(2.0), np.sqrt(3.0)
        for k in range(8):
            ox, oy, oz = (np.abs(axes[a][None, :] - corners[:, k, a, None]) for a in range(3))  # (t, dim) each
            ox, oy, oz = ox[:, :, None, None], oy[:, None, :, None], oz[:, None, None, :]
            high = np.maximum(np.maximum(ox, oy), oz)
            low = np.minimum(np.minimum(ox, oy), oz)
            mid = ox + oy + oz - high - low
            grid = self.cell * (low * r3 + (mid - low) * r2 + (high - mid))
            best = np.minimum(best, first_hop[:, k, None, None, None] + grid)
        return best.reshape(len(targets), -1)

    def detour(self, fields: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The detour at points and its gradient, trilinear between the nodes.

        fields: (..., *shape) one field per point (the leading axes match points'); points: (..., 3).
        Returns (...,) metres and (..., 3) metres per metre."""
        lead = points.shape[:-1]
        flat_fields = fields.reshape(-1, len(self.nodes))
        corner, f = self._cell_of(points.reshape(-1, 3))
        rows = np.arange(len(corner))
        base = np.ravel_multi_index(corner.T, self.shape)
        strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1])
        weights = np.stack([1.0 - f, f], axis=1)  # (m, 2, 3): the weight of the low and the high node on each axis
        value = np.zeros(len(corner))
        grad = np.zeros((len(corner), 3))
        for cx, cy, cz in _CORNERS:
            v = flat_fields[rows, base + cx * strides[0] + cy * strides[1] + cz * strides[2]].astype(np.float64)
            wx, wy, wz = weights[:, cx, 0], weights[:, cy, 1], weights[:, cz, 2]
            value += v * wx * wy * wz
            grad[:, 0] += v * (2 * cx - 1) * wy * wz
            grad[:, 1] += v * (2 * cy - 1) * wx * wz
            grad[:, 2] += v * (2 * cz - 1) * wx * wy
        return value.reshape(lead), (grad / self.cell).reshape((*lead, 3))
