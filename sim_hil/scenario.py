"""Scenarios of the paper's world: the physical constants, the presets and seeded placement.

A scenario (obstacles, starts, targets) is a pure function of its configuration and
seed: numpy's PCG64 generator gives the same numbers on every machine.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import squared_norm

SCENARIO_OBSTACLES = {"easy": 15, "medium": 30, "hard": 45}
OBSTACLE_PLACEMENTS = ("box", "separated", "uniform")
DEFAULT_PLACEMENT = "box"  # the paper's words; see WorldConfig.obstacle_placement and docs/WORLD.md
# Evaluation JSONs and training checkpoints written before the placement was recorded flew this one (the first default).
LEGACY_PLACEMENT = "separated"
# When the collision term's -100 is paid: "event" once when a contact begins (per thing touched), "contact" for
# every step in contact (per thing touched). Evaluation counts events either way (docs/WORLD.md).
COLLISION_REWARDS = ("event", "contact")
# What a collision does to the UAV (docs/WORLD.md). "crash", the paper's world: at its first collision a UAV is out
# for the rest of the episode (it stops, leaves every other agent's graph, gets no reward after its one penalty), so
# every collided UAV has exactly one collision event, as the paper's Table 2 implies (collision frequency / rate = 2.0
# in all 20 cells, counted once per UAV of a pair). "fly-on": the UAV flies on through what it touched and a
# collision is counted whenever a contact begins (the world before crash semantics, kept for comparison).
COLLISION_MODELS = ("crash", "fly-on")
# What the arena's walls are: "collision" (touching one is a collision like an obstacle, crash or fly-on) or "stop"
# (the UAV is stopped at the wall, position clamped and the velocity into it zeroed, no penalty, not counted: the
# paper never mentions walls).
BOUNDARIES = ("collision", "stop")
# What the safety term's d_other measures: "centre" the paper's d_ij between centres (the default: the gate's
# +1.3 points on hard, p = 0.03, docs/GATE.md), "surface" the gap between the UAV's sphere and the nearest obstacle
# or UAV sphere. Reward only.
D_OTHER_MEASURES = ("surface", "centre")
EVALUATION_SEED_START = 1_000_000  # scenario seeds at or above this are held out for evaluation
_POOL_SIZE = 256
_MAX_CANDIDATES = 256 * 40


class ScenarioError(SwarmnavError, ValueError):
    """A scenario that cannot be built (too dense, bad counts)."""


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines the world. Defaults are the paper's where it gives them.

    dt_s, a_max_mps2 and v_max_mps are ours (the paper leaves them open): with dt 0.1 s
    an episode of 100 steps lasts 10 s; at 1.5 m/s a UAV covers 15 m, about twice the
    arena's diagonal (8.7 m), and a_max 2.0 m/s^2 brakes from full speed in 0.75 s
    (0.56 m), inside the 2 m sensor range. See docs/WORLD.md.
    """

    scenario: str = "hard"
    n_uavs: int = 5
    n_obstacles: int = 45
    arena_size_m: tuple[float, float, float] = (6.0, 6.0, 2.0)
    uav_radius_m: float = 0.2
    obstacle_radius_m: float = 0.4
    sensor_range_m: float = 2.0
    dt_s: float = 0.1
    a_max_mps2: float = 2.0
    v_max_mps: float = 1.5
    max_steps: int = 100
    d_min_m: float = 0.1
    d_safe_m: float = 0.4
    min_target_distance_m: float = 2.0
    clearance_m: float = 0.2  # extra free space around starts and targets
    # How obstacles are placed. The paper: "randomly placed in a 3D bounding box of size 6 x 6 x 2". "box" (the
    # default) reads it literally: every centre drawn uniformly anywhere in the box, so obstacles may
    # overlap and an obstacle near a wall, the floor or the ceiling reaches through it. "uniform" keeps every
    # obstacle fully inside the arena (overlaps allowed); "separated" (the first default) also never lets two
    # overlap (random sequential addition, the densest reading). docs/WORLD.md.
    obstacle_placement: str = DEFAULT_PLACEMENT
    # w = [arrival, move, orientation, time, hold, collision, safety] (paper section 2.3)
    reward_weights: tuple[float, ...] = field(default=(1.0, 10.0, 0.5, 1.0, 1.0, 1.0, 2.5))
    collision_reward: str = "event"  # COLLISION_REWARDS; only the reward depends on it, never the metrics
    collision_model: str = "crash"  # COLLISION_MODELS: what a collision does to the UAV (and so the metrics)
    boundary: str = "collision"  # BOUNDARIES: what touching the arena's walls is
    d_other: str = "centre"  # D_OTHER_MEASURES: the safety term's distance (reward only; docs/GATE.md)

    def __post_init__(self) -> None:
        if self.n_uavs < 1:
            raise ScenarioError(f"--uavs must be at least 1, got {self.n_uavs}")
        if self.n_obstacles < 0:
            raise ScenarioError(f"--obstacles must be at least 0, got {self.n_obstacles}")
        if self.max_steps < 1:
            raise ScenarioError(f"--max-steps must be at least 1, got {self.max_steps}")
        if self.obstacle_placement not in OBSTACLE_PLACEMENTS:
            raise ScenarioError(
                f"unknown obstacle placement {self.obstacle_placement!r}: choose one of {', '.join(OBSTACLE_PLACEMENTS)}"
            )
        if self.collision_reward not in COLLISION_REWARDS:
            raise ScenarioError(
                f"unknown collision reward {self.collision_reward!r}: choose one of {', '.join(COLLISION_REWARDS)}"
            )
        for name, allowed in (("collision_model", COLLISION_MODELS), ("boundary", BOUNDARIES),
                              ("d_other", D_OTHER_MEASURES)):  # fmt: skip
            if getattr(self, name) not in allowed:
                raise ScenarioError(f"unknown {name} {getattr(self, name)!r}: choose one of {', '.join(allowed)}")
        if len(self.reward_weights) != 7:
            raise ScenarioError("reward_weights needs the paper's 7 weights")


def scenario_config(
    scenario: str = "hard", uavs: int | None = None, obstacles: int | None = None, placement: str | None = None
) -> WorldConfig:
    """The preset `easy`, `medium` or `hard`, with optional overrides of the counts and the obstacle placement."""
    if scenario not in SCENARIO_OBSTACLES:
        raise ScenarioError(f"unknown scenario {scenario!r}: choose one of {', '.join(SCENARIO_OBSTACLES)}")
    config = WorldConfig(scenario=scenario, n_obstacles=SCENARIO_OBSTACLES[scenario])
    if placement is not None:
        config = replace(config, obstacle_placement=placement)
    if uavs is not None:
        config = replace(config, n_uavs=uavs)
    if obstacles is not None:
        config = replace(config, n_obstacles=obstacles)
    return config


@dataclass(frozen=True)
class Scenario:
    seed: int
    obstacles: np.ndarray  # (M, 3) centres
    starts: np.ndarray  # (N, 3)
    targets: np.ndarray  # (N, 3)


def _sequential_fill(
    rng: np.random.Generator,
    count: int,
    low: np.ndarray,
    high: np.ndarray,
    min_gap: float,
    is_free,
    what: str,
) -> np.ndarray:
    """Random sequential addition: draw a pool, accept each candidate that keeps min_gap from
    those already accepted (and passes is_free), until count are placed.

    Bounded: after _MAX_CANDIDATES candidates an impossible request fails instead of hanging.
    """
    placed = np.zeros((0, 3))
    drawn = 0
    gap2 = min_gap * min_gap
    while len(placed) < count:
        if drawn >= _MAX_CANDIDATES:
            raise ScenarioError(
                f"could not place {what}: only {len(placed)} of {count} fit after {drawn} tries (the scenario is too dense)"
            )
        pool_size = min(_POOL_SIZE, max(16, 2 * (count - len(placed))))
        pool = rng.uniform(low, high, size=(pool_size, 3))
        drawn += pool_size
        pool = pool[is_free(pool)]
        if len(placed):
            pool = pool[(squared_norm(pool[:, None, :] - placed[None, :, :]) >= gap2).all(axis=1)]
        if gap2 == 0.0:  # no candidate excludes another: the first live ones, in draw order
            placed = np.vstack([placed, pool[: count - len(placed)]])
            continue
        # Greedy in draw order: take the first live candidate, kill those too close to it.
        alive = np.ones(len(pool), dtype=bool)
        close = squared_norm(pool[:, None, :] - pool[None, :, :]) < gap2
        accepted: list[int] = []
        while alive.any() and len(placed) + len(accepted) < count:
            c = int(np.argmax(alive))
            accepted.append(c)
            alive &= ~close[c]
        placed = np.vstack([placed, pool[accepted]])
    return placed


def _far_from(candidates: np.ndarray, points: np.ndarray, min_distance: float) -> np.ndarray:
    if len(points) == 0:
        return np.ones(len(candidates), dtype=bool)
    d2 = squared_norm(candidates[:, None, :] - points[None, :, :])
    return (d2 >= min_distance**2).all(axis=1)


def generate_scenario(config: WorldConfig, seed: int) -> Scenario:
    """Obstacles (placed as ``config.obstacle_placement`` says), then a start and a target per UAV."""
    if seed < 0:
        raise ScenarioError(f"scenario seeds are non-negative, got {seed}")
    rng = np.random.default_rng(seed)
    size = np.asarray(config.arena_size_m)
    r_o, r_u = config.obstacle_radius_m, config.uav_radius_m
    if np.any(size <= 2 * r_o) and config.n_obstacles:
        raise ScenarioError("the arena is too small for an obstacle")

    where = f"in a {size[0]:g}x{size[1]:g}x{size[2]:g} arena"
    if config.obstacle_placement == "uniform":  # independent centres, fully inside the arena; overlaps allowed
        obstacles = rng.uniform(np.full(3, r_o), size - r_o, size=(config.n_obstacles, 3))
    elif config.obstacle_placement == "box":  # independent centres anywhere in the box; overlaps allowed
        obstacles = rng.uniform(np.zeros(3), size, size=(config.n_obstacles, 3))
    else:
        obstacles = _sequential_fill(
            rng, config.n_obstacles, np.full(3, r_o), size - r_o, 2 * r_o,
            lambda pool: np.ones(len(pool), dtype=bool), f"{config.n_obstacles} obstacles {where}",
        )  # fmt: skip
    margin = r_u + config.clearance_m
    low, high = np.full(3, margin), size - margin
    obstacle_gap = r_o + r_u + config.clearance_m
    uav_gap = 2 * r_u + config.clearance_m
    among = f"{where} with {config.n_obstacles} obstacles"
    starts = _sequential_fill(
        rng, config.n_uavs, low, high, uav_gap,
        lambda pool: _far_from(pool, obstacles, obstacle_gap), f"the starts of {config.n_uavs} UAVs {among}",
    )  # fmt: skip
    # Targets: free of obstacles, apart from each other and from the other UAVs' starts, and
    # at least min_target_distance from their own UAV's start (placed one UAV at a time).
    targets = np.zeros((0, 3))
    for i in range(config.n_uavs):
        # Every constraint on UAV i's target is a minimum distance to a point: test them in one pass.
        points = np.concatenate([obstacles, np.delete(starts, i, axis=0), targets, starts[i : i + 1]])
        gaps = [obstacle_gap] * len(obstacles) + [uav_gap] * (config.n_uavs - 1 + len(targets))
        min_d2 = np.square(np.array(gaps + [config.min_target_distance_m]))

        def free(pool: np.ndarray, points: np.ndarray = points, min_d2: np.ndarray = min_d2) -> np.ndarray:
            return (squared_norm(pool[:, None, :] - points[None, :, :]) >= min_d2).all(axis=1)

        targets = np.vstack([targets, _sequential_fill(rng, 1, low, high, 0.0, free, f"the target of UAV {i + 1} {among}")])
    return Scenario(seed=seed, obstacles=obstacles, starts=starts, targets=targets)
