"""Mission files: the swarm, each vehicle's target and the obstacle map, as JSON.

Format ``swarmnav.mission/1``; positions are in the world frame (x, y, z up, metres, the
arena's corner at the origin; bridge/frames.py converts to MAVLink NED)::

    {"format": "swarmnav.mission/1", "swarm": "swarm0",
     "arena_size_m": [6, 6, 2], "uav_radius_m": 0.2, "sensor_range_m": 2.0,
     "vehicles": [{"id": 1, "start": [x, y, z], "target": [x, y, z]}, ...],
     "obstacles": [{"center": [x, y, z], "radius_m": 0.4}, ...],
     "scenario": {"name": "hard", "seed": 3}}

Vehicle ids are MAVLink system ids (vehicle index + 1).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from swarmnav.runtime.errors import SwarmnavError

MISSION_FORMAT = "swarmnav.mission/1"


@dataclass(frozen=True)
class Mission:
    swarm: str
    vehicle_ids: tuple[int, ...]
    starts: np.ndarray  # (N, 3)
    targets: np.ndarray  # (N, 3)
    obstacles: np.ndarray  # (M, 3)
    obstacle_radius_m: float
    arena_size_m: tuple[float, float, float]
    uav_radius_m: float
    sensor_range_m: float
    scenario: dict

    def index_of(self, vehicle_id: int) -> int:
        if vehicle_id not in self.vehicle_ids:
            raise SwarmnavError(f"vehicle {vehicle_id} is not in the mission (vehicles: {list(self.vehicle_ids)})")
        return self.vehicle_ids.index(vehicle_id)


def make_mission(
    starts: np.ndarray,
    targets: np.ndarray,
    obstacles: np.ndarray,
    *,
    swarm: str = "swarm0",
    arena_size_m=(6.0, 6.0, 2.0),
    uav_radius_m: float = 0.2,
    obstacle_radius_m: float = 0.4,
    sensor_range_m: float = 2.0,
    scenario: dict | None = None,
) -> dict:
    return {
        "format": MISSION_FORMAT,
        "swarm": swarm,
        "arena_size_m": [float(x) for x in arena_size_m],
        "uav_radius_m": float(uav_radius_m),
        "sensor_range_m": float(sensor_range_m),
        "vehicles": [
            {"id": i + 1, "start": [float(x) for x in s], "target": [float(x) for x in t]}
            for i, (s, t) in enumerate(zip(np.asarray(starts), np.asarray(targets)))
        ],
        "obstacles": [{"center": [float(x) for x in c], "radius_m": float(obstacle_radius_m)} for c in np.asarray(obstacles)],
        "scenario": scenario or {},
    }


def write_mission(mission: dict, path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(mission, indent=2) + "\n")


def _vec3(value, what: str) -> list[float]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise SwarmnavError(f"mission: {what} must be three finite numbers, got {value!r}")
    return arr.tolist()


def parse_mission(data: dict, source: str = "mission") -> Mission:
    """Validate a mission dict; every problem is one clear line naming the bad field."""
    if not isinstance(data, dict) or data.get("format") != MISSION_FORMAT:
        raise SwarmnavError(f"{source}: not a {MISSION_FORMAT} file (format is {data.get('format')!r})")
    try:
        vehicles = data["vehicles"]
        ids = tuple(int(v["id"]) for v in vehicles)
        starts = np.array([_vec3(v["start"], f"vehicle {v['id']} start") for v in vehicles]).reshape(-1, 3)
        targets = np.array([_vec3(v["target"], f"vehicle {v['id']} target") for v in vehicles]).reshape(-1, 3)
        obstacles = np.array([_vec3(o["center"], "obstacle center") for o in data.get("obstacles", [])]).reshape(-1, 3)
        radii = {float(o.get("radius_m", 0.4)) for o in data.get("obstacles", [])}
        arena = tuple(_vec3(data.get("arena_size_m", [6, 6, 2]), "arena_size_m"))
    except (KeyError, TypeError, ValueError) as exc:
        raise SwarmnavError(f"{source}: malformed mission ({type(exc).__name__}: {exc})") from None
    if not ids:
        raise SwarmnavError(f"{source}: the mission has no vehicles")
    if len(set(ids)) != len(ids) or min(ids) < 1 or max(ids) > 254:
        raise SwarmnavError(f"{source}: vehicle ids must be unique MAVLink system ids 1-254, got {list(ids)}")
    if len(radii) > 1:
        raise SwarmnavError(f"{source}: all obstacles must share one radius (the graph contract), got {sorted(radii)}")
    return Mission(
        swarm=str(data.get("swarm", "swarm0")),
        vehicle_ids=ids,
        starts=starts,
        targets=targets,
        obstacles=obstacles,
        obstacle_radius_m=radii.pop() if radii else 0.4,
        arena_size_m=arena,  # type: ignore[arg-type]
        uav_radius_m=float(data.get("uav_radius_m", 0.2)),
        sensor_range_m=float(data.get("sensor_range_m", 2.0)),
        scenario=dict(data.get("scenario", {})),
    )


def load_mission(path: str | Path) -> Mission:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise SwarmnavError(f"{path}: no such mission file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SwarmnavError(f"{path}: not valid JSON ({exc})") from None
    return parse_mission(data, str(path))
