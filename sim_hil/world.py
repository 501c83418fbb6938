"""The paper's multi-UAV world: point-mass dynamics, PyBullet collisions, the seven-term reward.

One class, `BatchedWorld`, steps B independent worlds at once (B = 1 is the single
world). All worlds live in one PyBullet DIRECT client, laid out on a grid far apart,
so one collision query answers for all of them. Each UAV is one PyBullet body: its sphere
(radius 0.2) grown by d_safe. A contact of that grown sphere gives the surface distance of
the UAV itself (the contact's distance + d_safe, or + 2 d_safe between two UAVs), so one
query answers both the collisions (surface distance < 0) and d_other (the nearest surface
within d_safe).

Walls: the arena is a closed box. A UAV whose sphere would cross a wall is stopped
at the wall (position clamped, the velocity into the wall zeroed); touching a wall is
a collision, like touching an obstacle. A collision is counted once when a contact
begins (per UAV and per thing touched); the UAV is not removed. The reward's -100 is paid
per event too, or, with WorldConfig.collision_reward "contact", for every step in contact.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pybullet

from swarmnav.runtime.graph import (
    DEFAULT_K,
    NeighbourGraph,
    build_neighbour_graph,
    squared_norm,
)  # fmt: skip
from swarmnav.sim_hil.metrics import COLLISION_KINDS, EpisodeResult
from swarmnav.sim_hil.scenario import Scenario, WorldConfig, generate_scenario

REWARD_TERMS = ("arrival", "move", "orientation", "time", "hold", "collision", "safety")
ARRIVAL_REWARD = 50.0
TIME_PENALTY = -0.05
HOLD_REWARD = 2.5
COLLISION_PENALTY = -100.0
_WORLD_SPACING_M = 20.0
_PARKING_DEPTH_M = 100.0  # where crashed UAVs' bodies go: far below every world, 2 m apart (grown radius 0.6)
_GRID_COLUMNS = 16
_UAV, _OBSTACLE = 0, 1
_GROUP_UAV, _GROUP_OBSTACLE = 1, 2


def reward_terms(
    d_prev: np.ndarray,
    d: np.ndarray,
    velocity: np.ndarray,
    to_target: np.ndarray,
    new_collisions: np.ndarray,
    d_other: np.ndarray,
    first_arrival: np.ndarray,
    config: WorldConfig,
) -> np.ndarray:
    """The paper's seven reward terms, unweighted, stacked on the last axis (REWARD_TERMS order).

    d_prev, d: distance to target before and after the step; velocity, to_target: (..., 3)
    after the step; new_collisions: the collisions this step pays for (events, or contacts under
    config.collision_reward "contact"); d_other: surface distance
    to the nearest obstacle or other UAV (inf if none within d_safe); first_arrival: bool.
    The orientation term is 0 at zero speed or at the target, where the angle is undefined.
    """
    away = d > config.d_min_m
    speed = np.sqrt(squared_norm(velocity))
    denom = speed * np.sqrt(squared_norm(to_target))
    dot = (velocity * to_target).sum(-1)
    cos = np.divide(dot, denom, out=np.zeros_like(dot), where=denom > 1e-9)
    terms = np.empty(d.shape + (7,))
    terms[..., 0] = ARRIVAL_REWARD * first_arrival
    terms[..., 1] = (d_prev - d) * away
    terms[..., 2] = cos
    terms[..., 3] = TIME_PENALTY * away
    terms[..., 4] = HOLD_REWARD * ~away
    terms[..., 5] = COLLISION_PENALTY * new_collisions
    terms[..., 6] = np.where(d_other <= config.d_safe_m, d_other - config.d_safe_m, 0.0)
    return terms


@dataclass
class StepResult:
    graph: NeighbourGraph | None  # observation after the step (of the new episode where one was reset)
    rewards: np.ndarray  # (B, N)
    done: np.ndarray  # (B,) bool: the world's episode ended at this step
    finished: list[tuple[int, EpisodeResult]]  # (world index, result) of the episodes that ended
    alive: np.ndarray | None = None  # (B, N) bool: the UAVs flying in the observed state (False once crashed)


class BatchedWorld:
    """B worlds of the same configuration, stepped together.

    seed_source(world_index) gives the scenario seed of the next episode of a world when
    its episode ends; returning None (or no seed_source) parks the world (it stops moving and
    reports nothing) until load_scenario starts it again. first_world places these worlds on the
    PyBullet grid as worlds first_world, first_world + 1, ... of a larger batch, so that a batch
    split into parts (ParallelWorld) computes exactly what the whole batch does.
    """

    def __init__(
        self,
        config: WorldConfig,
        n_worlds: int = 1,
        *,
        k: int = DEFAULT_K,
        seed_source: Callable[[int], int | None] | None = None,
        first_world: int = 0,
    ) -> None:
        if n_worlds < 1:
            raise ValueError(f"n_worlds must be at least 1, got {n_worlds}")
        self.config = config
        self.n_worlds = n_worlds
        self.k = k
        self.seed_source = seed_source
        b, n, m = n_worlds, config.n_uavs, config.n_obstacles
        self._arena = np.asarray(config.arena_size_m, dtype=np.float64)
        self._wall_low = np.full(3, config.uav_radius_m)
        self._wall_high = self._arena - config.uav_radius_m
        grid = np.arange(first_world, first_world + b)
        col, row = grid % _GRID_COLUMNS, grid // _GRID_COLUMNS
        self._offsets = np.stack([col, row, np.zeros(b)], axis=-1) * _WORLD_SPACING_M
        self._parking = np.stack([np.zeros(n), np.zeros(n), -_PARKING_DEPTH_M - 2.0 * np.arange(n)], axis=-1)

        self.positions = np.zeros((b, n, 3))
        self.velocities = np.zeros((b, n, 3))
        self.targets = np.zeros((b, n, 3))
        self.obstacles = np.zeros((b, m, 3))
        self.seeds = np.full(b, -1, dtype=np.int64)
        self.steps = np.zeros(b, dtype=np.int64)
        self.active = np.zeros(b, dtype=bool)
        self._distance = np.zeros((b, n))
        self._arrived = np.zeros((b, n), dtype=bool)
        self._crashed = np.zeros((b, n), dtype=bool)  # collision_model "crash": out for the rest of the episode
        self._contacts = np.zeros((b, n, n + m + 1), dtype=bool)  # entities: UAVs, obstacles, wall
        self._returns = np.zeros((b, n))
        self._collisions = np.zeros((b, n), dtype=np.int64)
        self._collision_kinds = np.zeros((b, n, len(COLLISION_KINDS)), dtype=np.int64)  # obstacle, uav, wall
        self._build_bodies()

    # -- PyBullet -----------------------------------------------------------------------------
    def _build_bodies(self) -> None:
        c = self.config
        self._client = pybullet.connect(pybullet.DIRECT)
        cid = self._client
        # The UAV's sphere grown by d_safe: every contact it reports is within d_safe of the UAV's own sphere.
        uav_shape = pybullet.createCollisionShape(pybullet.GEOM_SPHERE, radius=c.uav_radius_m + c.d_safe_m, physicsClientId=cid)
        obstacle_shape = pybullet.createCollisionShape(pybullet.GEOM_SPHERE, radius=c.obstacle_radius_m, physicsClientId=cid)
        kinds, worlds, indices = [], [], []

        def body(shape: int, mass: float, group: int, mask: int, kind: int, world: int, index: int) -> int:
            far = [0.0, 0.0, -1000.0 - 10 * len(kinds)]
            uid = pybullet.createMultiBody(mass, shape, -1, far, physicsClientId=cid)
            pybullet.setCollisionFilterGroupMask(uid, -1, group, mask, physicsClientId=cid)
            assert uid == len(kinds)
            kinds.append(kind)
            worlds.append(world)
            indices.append(index)
            return uid

        self._uav_ids = np.zeros((self.n_worlds, c.n_uavs), dtype=np.int64)
        self._obstacle_ids = np.zeros((self.n_worlds, c.n_obstacles), dtype=np.int64)
        for w in range(self.n_worlds):
            for i in range(c.n_uavs):
                self._uav_ids[w, i] = body(uav_shape, 1.0, _GROUP_UAV, _GROUP_UAV | _GROUP_OBSTACLE, _UAV, w, i)
            for j in range(c.n_obstacles):
                self._obstacle_ids[w, j] = body(obstacle_shape, 0.0, _GROUP_OBSTACLE, _GROUP_UAV, _OBSTACLE, w, j)
        self._body_kind = np.asarray(kinds)
        self._body_world = np.asarray(worlds)
        self._body_index = np.asarray(indices)

    def _place_uavs(self, worlds: np.ndarray | None = None) -> None:
        cid = self._client
        q = (0.0, 0.0, 0.0, 1.0)
        reset = pybullet.resetBasePositionAndOrientation
        rows = range(self.n_worlds) if worlds is None else worlds
        for w in rows:
            xyz = self.positions[w] + self._offsets[w]
            if self._crashed[w].any():  # a crashed UAV leaves the physics: parked below its world, apart from the others
                xyz[self._crashed[w]] = self._parking[self._crashed[w]] + self._offsets[w]
            for uid, point in zip(self._uav_ids[w].tolist(), xyz.tolist(), strict=True):
                reset(uid, point, q, physicsClientId=cid)

    def _query_contacts(self) -> tuple[np.ndarray, np.ndarray]:
        """UAV contact matrix (B, N, N+M) and d_other (B, N) from one PyBullet collision pass."""
        b, n, m = self.n_worlds, self.config.n_uavs, self.config.n_obstacles
        pybullet.performCollisionDetection(physicsClientId=self._client)
        points = pybullet.getContactPoints(physicsClientId=self._client)
        contact = np.zeros((b, n, n + m), dtype=bool)
        d_other = np.full((b, n), np.inf)
        if not points:
            return contact, d_other
        arr = np.array([(cp[1], cp[2], cp[8]) for cp in points])
        body_a, body_b = arr[:, 0].astype(np.int64), arr[:, 1].astype(np.int64)
        # Put the UAV first in every pair; obstacles never touch obstacles.
        swap = self._body_kind[body_b] < self._body_kind[body_a]
        body_a, body_b = np.where(swap, body_b, body_a), np.where(swap, body_a, body_b)
        world = self._body_world[body_a]
        ia, ib = self._body_index[body_a], self._body_index[body_b]
        both_uavs = self._body_kind[body_b] == _UAV
        # Back from the grown spheres to the UAVs' own: each UAV in the pair was grown by d_safe.
        surface = arr[:, 2] + np.where(both_uavs, 2.0, 1.0) * self.config.d_safe_m
        entity_b = np.where(both_uavs, ib, n + ib)

        hit = surface < 0.0
        contact[world[hit], ia[hit], entity_b[hit]] = True
        hit_uavs = hit & both_uavs
        contact[world[hit_uavs], ib[hit_uavs], ia[hit_uavs]] = True

        near = surface < self.config.d_safe_m  # d_other counts what is within d_safe; two grown UAVs reach 2 d_safe
        c = self.config
        if c.d_other == "centre":  # the paper's d_ij between centres: the surface gap plus both radii
            surface = surface + c.uav_radius_m + np.where(both_uavs, c.uav_radius_m, c.obstacle_radius_m)
        np.minimum.at(d_other, (world[near], ia[near]), surface[near])
        near_uavs = near & both_uavs
        np.minimum.at(d_other, (world[near_uavs], ib[near_uavs]), surface[near_uavs])
        return contact, d_other

    # -- episodes -----------------------------------------------------------------------------
    def reset(self, seeds: list[int] | np.ndarray) -> NeighbourGraph:
        """Start a fresh episode in every world; seeds[w] is world w's scenario seed."""
        if len(seeds) != self.n_worlds:
            raise ValueError(f"need {self.n_worlds} seeds, got {len(seeds)}")
        for w, seed in enumerate(seeds):
            self._start_episode(w, generate_scenario(self.config, int(seed)))
        return self.observe()

    def load_scenario(self, world: int, scenario: Scenario) -> None:
        """Start an episode from an explicit scenario (used by the SIL vehicles)."""
        self._start_episode(world, scenario)

    def _start_episode(self, w: int, scenario: Scenario) -> None:
        cid = self._client
        q = (0.0, 0.0, 0.0, 1.0)
        if scenario.obstacles.shape != (self.config.n_obstacles, 3) or scenario.starts.shape != (
            self.config.n_uavs,
            3,
        ):
            raise ValueError("scenario does not match the world's UAV and obstacle counts")
        self.obstacles[w] = scenario.obstacles
        for uid, xyz in zip(self._obstacle_ids[w].tolist(), (scenario.obstacles + self._offsets[w]).tolist()):
            pybullet.resetBasePositionAndOrientation(uid, xyz, q, physicsClientId=cid)
        self.positions[w] = scenario.starts
        self.velocities[w] = 0.0
        self.targets[w] = scenario.targets
        self.seeds[w] = scenario.seed
        self.steps[w] = 0
        self.active[w] = True
        self._distance[w] = np.linalg.norm(scenario.targets - scenario.starts, axis=-1)
        self._arrived[w] = False
        self._crashed[w] = False
        self._contacts[w] = False
        self._returns[w] = 0.0
        self._collisions[w] = 0
        self._collision_kinds[w] = 0
        self._place_uavs([w])

    def observe(self) -> NeighbourGraph:
        c = self.config
        return build_neighbour_graph(
            self.positions, self.velocities, self.targets, self.obstacles, c.arena_size_m,
            k=self.k, sensor_range_m=c.sensor_range_m,
            present=self.alive,
        )  # fmt: skip

    def step(self, actions: np.ndarray, observe: bool = True) -> StepResult:
        """Apply actions u in [-1, 1]^3 (B, N, 3) as accelerations u * a_max for one dt.

        observe=False skips building the graph (StepResult.graph is None): for callers that only
        need the physics, such as the simulated MAVLink vehicles. The actions of crashed UAVs are ignored."""
        c = self.config
        u = np.asarray(actions, dtype=np.float64).reshape(self.positions.shape)
        if not np.isfinite(u).all():
            raise ValueError("actions contain NaN or inf")
        active = self.active
        frozen = ~active
        still = self._crashed | frozen[:, None]  # UAVs that do not move: crashed ones, every UAV of a parked world
        accel = np.clip(u, -1.0, 1.0) * c.a_max_mps2
        v = self.velocities + accel * c.dt_s
        speed = np.sqrt(squared_norm(v))[..., None]
        v *= np.minimum(1.0, c.v_max_mps / np.maximum(speed, 1e-12))
        p = self.positions + v * c.dt_s
        # The walls stop the UAV; touching one is a collision unless config.boundary is "stop".
        outside = (p < self._wall_low) | (p > self._wall_high)
        p = np.clip(p, self._wall_low, self._wall_high)
        v[outside] = 0.0
        if still.any():
            p[still], v[still] = self.positions[still], self.velocities[still]
            outside[still] = False
        self.positions, self.velocities = p, v
        self._place_uavs()

        contact, d_other = self._query_contacts()
        wall = outside.any(-1) if c.boundary == "collision" else np.zeros(still.shape, dtype=bool)
        contact = np.concatenate([contact, wall[..., None]], axis=-1)  # (B, N, N + M + 1): UAVs, obstacles, the walls
        contact[still] = False
        n = c.n_uavs
        if c.collision_model == "crash":  # the first contact is the UAV's one collision: it is out from now on
            crashing = contact.any(-1)
            began = contact & crashing[..., None]
            new_collisions = crashing.astype(np.int64)
            kinds = np.stack([began[..., n:-1].any(-1), began[..., :n].any(-1), began[..., -1]], axis=-1)
            kinds &= np.cumsum(kinds, axis=-1) == 1  # one kind per crash: the first of COLLISION_KINDS it touched
            kinds = kinds.astype(np.int64)
            penalised = new_collisions
        else:
            crashing = np.zeros(still.shape, dtype=bool)
            began = contact & ~self._contacts
            new_collisions = began.sum(-1)
            kinds = np.stack([began[..., n:-1].sum(-1), began[..., :n].sum(-1), began[..., -1]], axis=-1)
            penalised = new_collisions if c.collision_reward == "event" else contact.sum(-1)
        self._contacts = contact
        to_target = self.targets - p
        d = np.sqrt(squared_norm(to_target))
        at_target = d <= c.d_min_m
        can_arrive = ~(still | crashing)  # a UAV that crashes on reaching its target has not arrived
        first_arrival = at_target & ~self._arrived & can_arrive
        terms = reward_terms(self._distance, d, v, to_target, penalised, d_other, first_arrival, c)
        rewards = terms @ np.asarray(c.reward_weights)
        rewards[still] = 0.0  # nothing after the one collision penalty, nothing in a parked world
        self._collision_kinds += kinds
        self._distance = d
        if crashing.any():  # it stops where it crashed and leaves the physics
            self.velocities[crashing] = 0.0
            self._crashed |= crashing  # its body is parked at the next step's placement
        self._arrived |= at_target & can_arrive
        self._returns += rewards
        self._collisions += new_collisions
        self.steps += active

        done = active & ((self._arrived | self._crashed).all(-1) | (self.steps >= c.max_steps))
        finished = []
        for w in np.flatnonzero(done).tolist():
            finished.append(
                (
                    w,
                    EpisodeResult(
                        seed=int(self.seeds[w]),
                        returns=self._returns[w].copy(),
                        arrived=self._arrived[w].copy(),
                        collisions=self._collisions[w].copy(),
                        steps=int(self.steps[w]),
                        collision_kinds=self._collision_kinds[w].copy(),
                    ),
                )
            )
            seed = self.seed_source(w) if self.seed_source is not None else None
            if seed is None:
                self.active[w] = False
            else:
                self._start_episode(w, generate_scenario(c, int(seed)))
        return StepResult(self.observe() if observe else None, rewards, done, finished, self.alive)

    @property
    def alive(self) -> np.ndarray:
        """(B, N) bool: the UAVs still flying in each world's current episode (False once crashed)."""
        return ~self._crashed

    @property
    def episode_collisions(self) -> np.ndarray:
        """Collision events of each UAV so far in each world's current episode, (B, N)."""
        return self._collisions.copy()

    _STATE = ("positions", "velocities", "targets", "obstacles", "seeds", "steps", "active",
              "_distance", "_arrived", "_contacts", "_returns", "_collisions", "_collision_kinds",
              "_crashed")  # fmt: skip

    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything needed to continue every episode exactly (for resumable training)."""
        return {name: getattr(self, name).copy() for name in self._STATE}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        state = dict(state)
        if "_collision_kinds" not in state:  # written before kinds were recorded: count them from here on
            state["_collision_kinds"] = np.zeros_like(self._collision_kinds)
        if "_crashed" not in state:  # written before crash semantics: nothing had crashed
            state["_crashed"] = np.zeros_like(self._crashed)
        state.pop("_closest", None)  # the stall memory's clocks (gone; checkpoints written with it hold them)
        state.pop("_stall_s", None)
        for name in self._STATE:
            current = getattr(self, name)
            if state[name].shape != current.shape:
                raise ValueError(f"world state {name} has shape {state[name].shape}, expected {current.shape}")
            setattr(self, name, np.array(state[name], dtype=current.dtype))
        q = (0.0, 0.0, 0.0, 1.0)
        for w in range(self.n_worlds):
            for uid, xyz in zip(self._obstacle_ids[w].tolist(), (self.obstacles[w] + self._offsets[w]).tolist()):
                pybullet.resetBasePositionAndOrientation(uid, xyz, q, physicsClientId=self._client)
        self._place_uavs()

    def close(self) -> None:
        if self._client is not None and pybullet.isConnected(self._client):
            pybullet.disconnect(self._client)
        self._client = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
