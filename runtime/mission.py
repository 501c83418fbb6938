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
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.limits import VehicleLimits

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
    """Write a mission file atomically (a temporary file, then a rename): a reader never sees half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(mission, indent=2) + "\n")
    tmp.replace(path)


class MissionError(SwarmnavError, ValueError):
    """A mission (file or update) that cannot be flown, with the field that is wrong."""


MAX_OBSTACLES = 1000  # the hard scenario has 45; each obstacle costs every ego a distance per tick
MAX_MISSION_BYTES = 1 << 20  # a mission of MAX_OBSTACLES obstacles is about 100 kB of JSON
MAX_ARENA_M = 10_000.0  # the limits file's largest geofence
SENSOR_RANGE_TOLERANCE_M = 1e-6
_KEYS = {"format": str, "swarm": str, "arena_size_m": list, "uav_radius_m": (int, float), "sensor_range_m": (int, float),
         "vehicles": list, "obstacles": list, "scenario": dict}  # fmt: skip
_REQUIRED = ("format", "vehicles")
_VEHICLE_KEYS = {"id", "start", "target"}
_OBSTACLE_KEYS = {"center", "radius_m"}
_KEY_SEGMENT_FORBIDDEN = "/*$?# "


def _number(value, what: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MissionError(f"{where}: {what} must be a number, got {_show(value)}")
    value = float(value)
    if not math.isfinite(value):
        raise MissionError(f"{where}: {what} must be finite, got {value}")
    return value


def _positive(value, what: str, where: str, upper: float) -> float:
    value = _number(value, what, where)
    if not 0.0 < value <= upper:
        raise MissionError(f"{where}: {what} must be in (0, {upper:g}], got {value:g}")
    return value


def _vec3(value, what: str, where: str) -> list[float]:
    if not (isinstance(value, list) and len(value) == 3):
        raise MissionError(f"{where}: {what} must be a list of three numbers, got {_show(value)}")
    return [_number(x, what, where) for x in value]


def _show(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _inside(points: np.ndarray, low, high) -> np.ndarray:
    return np.all((points >= np.asarray(low) - 1e-9) & (points <= np.asarray(high) + 1e-9), axis=-1)


def parse_mission(
    data: object, source: str = "mission", *, sensor_range_m: float | None = None, limits: VehicleLimits | None = None
) -> Mission:
    """The one validator of a mission, from a file or an update on Zenoh; every problem is one line naming the field.

    Checked: known keys with their types; unique MAVLink system ids; finite, positive radii and arena; starts,
    targets and obstacle centres inside the arena; at most MAX_OBSTACLES obstacles of one radius; and, when given,
    the model's sensor range (within SENSOR_RANGE_TOLERANCE_M) and the vehicle's limits, whose geofence the mission's
    arena must lie inside (a mission may narrow the fence, never widen it). Nothing is returned half-checked."""
    if not isinstance(data, dict):
        raise MissionError(f"{source}: a mission is a JSON object, got {type(data).__name__}")
    if data.get("format") != MISSION_FORMAT:
        raise MissionError(f"{source}: not a {MISSION_FORMAT} mission (format is {_show(data.get('format'))})")
    unknown = sorted(str(k) for k in data if k not in _KEYS)
    if unknown:
        raise MissionError(f"{source}: unknown key(s) {', '.join(map(_show, unknown))}; known: {', '.join(_KEYS)}")
    for name in _REQUIRED:
        if name not in data:
            raise MissionError(f"{source}: the mission lacks {name!r}")
    for name, kind in _KEYS.items():
        if name in data and (isinstance(data[name], bool) or not isinstance(data[name], kind)):
            wanted = "a number" if kind == (int, float) else f"a JSON {kind.__name__}"
            raise MissionError(f"{source}: {name} must be {wanted}, got {_show(data[name])}")
    swarm = data.get("swarm", "swarm0")
    if not swarm or len(swarm) > 64 or any(c in swarm for c in _KEY_SEGMENT_FORBIDDEN):
        raise MissionError(f"{source}: swarm {_show(swarm)} must be one Zenoh key segment of 1-64 characters "
                           f"(no {' '.join(_KEY_SEGMENT_FORBIDDEN.strip())} or space)")  # fmt: skip
    arena = tuple(_positive(x, "arena_size_m", source, MAX_ARENA_M) for x in _vec3(data.get("arena_size_m", [6, 6, 2]),
                                                                                  "arena_size_m", source))  # fmt: skip
    uav_radius = _positive(data.get("uav_radius_m", 0.2), "uav_radius_m", source, 0.5 * min(arena))
    if not uav_radius < 0.5 * min(arena):
        raise MissionError(f"{source}: uav_radius_m {uav_radius:g} leaves the UAV no room in the arena {list(arena)}")
    sensor = _positive(data.get("sensor_range_m", 2.0), "sensor_range_m", source, MAX_ARENA_M)
    if sensor_range_m is not None and abs(sensor - sensor_range_m) > SENSOR_RANGE_TOLERANCE_M:
        raise MissionError(f"{source}: sensor_range_m {sensor:g} differs from the model's {sensor_range_m:g} m")

    vehicles = data["vehicles"]
    if not vehicles:
        raise MissionError(f"{source}: the mission has no vehicles")
    if len(vehicles) > 254:
        raise MissionError(f"{source}: {len(vehicles)} vehicles; MAVLink system ids allow 254")
    ids, starts, targets = [], [], []
    for i, v in enumerate(vehicles):
        where = f"{source}: vehicles[{i}]"
        if not isinstance(v, dict):
            raise MissionError(f"{where} must be an object with id, start and target, got {_show(v)}")
        if set(v) != _VEHICLE_KEYS:
            raise MissionError(f"{where} must have exactly the keys id, start, target, got {sorted(map(str, v))}")
        vid = v["id"]
        if isinstance(vid, bool) or not isinstance(vid, int) or not 1 <= vid <= 254:
            raise MissionError(f"{where}: id must be a MAVLink system id (an integer 1-254), got {_show(vid)}")
        ids.append(vid)
        starts.append(_vec3(v["start"], f"vehicle {vid} start", source))
        targets.append(_vec3(v["target"], f"vehicle {vid} target", source))
    if len(set(ids)) != len(ids):
        raise MissionError(f"{source}: vehicle ids must be unique, got {ids}")
    obstacles_in = data.get("obstacles", [])
    if len(obstacles_in) > MAX_OBSTACLES:
        raise MissionError(f"{source}: {len(obstacles_in)} obstacles; a mission holds at most {MAX_OBSTACLES}")
    centres, radii = [], set()
    for i, o in enumerate(obstacles_in):
        if not (isinstance(o, dict) and "center" in o and set(o) <= _OBSTACLE_KEYS):
            raise MissionError(f"{source}: obstacles[{i}] must be an object with center (and radius_m), got {_show(o)}")
        centres.append(_vec3(o["center"], f"obstacles[{i}] center", source))
        radii.add(_positive(o.get("radius_m", 0.4), f"obstacles[{i}] radius_m", source, 0.5 * max(arena)))
    if len(radii) > 1:
        raise MissionError(f"{source}: all obstacles must share one radius (the graph contract), got {sorted(radii)}")
    starts_a, targets_a = np.array(starts).reshape(-1, 3), np.array(targets).reshape(-1, 3)
    obstacles = np.array(centres, dtype=np.float64).reshape(-1, 3)
    for what, points, names in (("start", starts_a, ids), ("target", targets_a, ids),
                                ("obstacle centre", obstacles, range(len(obstacles)))):  # fmt: skip
        outside = ~_inside(points, np.zeros(3), arena)
        if outside.any():
            i = int(np.argmax(outside))
            label = f"vehicle {names[i]}'s {what}" if what != "obstacle centre" else f"obstacles[{i}] centre"
            raise MissionError(f"{source}: {label} {points[i].tolist()} lies outside the arena (0 to {list(arena)} m)")
    scenario = data.get("scenario", {})
    try:
        scenario_size = len(json.dumps(scenario))
    except (TypeError, ValueError, RecursionError):
        raise MissionError(f"{source}: scenario is not plain JSON") from None
    if scenario_size > 4096:
        raise MissionError(f"{source}: scenario is {scenario_size} bytes; it names the mission in at most 4096")
    mission = Mission(
        swarm=swarm, vehicle_ids=tuple(ids), starts=starts_a, targets=targets_a, obstacles=obstacles,
        obstacle_radius_m=radii.pop() if radii else 0.4, arena_size_m=arena,  # type: ignore[arg-type]
        uav_radius_m=uav_radius, sensor_range_m=sensor, scenario=scenario,
    )  # fmt: skip
    if limits is not None:
        check_mission_within_limits(mission, limits, source)
    return mission


def mission_fence(mission: Mission) -> tuple[np.ndarray, np.ndarray]:
    """The box the mission allows each UAV's centre: the arena, less the UAV's radius from every wall."""
    r = mission.uav_radius_m
    return np.full(3, r), np.asarray(mission.arena_size_m, dtype=np.float64) - r


def check_mission_within_limits(mission: Mission, limits: VehicleLimits, source: str = "mission") -> None:
    """A mission may narrow the vehicle's geofence, never widen it: its arena (less the UAV radius) must lie
    inside the limits' box."""
    low, high = mission_fence(mission)
    if not limits.contains_box(low, high):
        fence = f"{list(limits.geofence_min_m)} - {list(limits.geofence_max_m)} ({limits.source})"
        raise MissionError(f"{source}: the mission's arena {list(mission.arena_size_m)} (UAV centres in "
                           f"{np.round(low, 3).tolist()} - {np.round(high, 3).tolist()}) reaches beyond the vehicle's "
                           f"geofence {fence}")  # fmt: skip


def parse_mission_bytes(payload: bytes, source: str = "mission", **checks) -> Mission:
    """A mission from raw JSON bytes (a file or a Zenoh payload): size-bounded, decoded, then `parse_mission`."""
    if len(payload) > MAX_MISSION_BYTES:
        raise MissionError(f"{source}: {len(payload)} bytes; a mission is at most {MAX_MISSION_BYTES} bytes")
    try:
        data = json.loads(payload)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeDecodeError, nesting too deep
        raise MissionError(f"{source}: not valid JSON ({str(exc)[:120]})") from None
    return parse_mission(data, source, **checks)


def load_mission(path: str | Path, **checks) -> Mission:
    path = Path(path)
    try:
        payload = path.read_bytes()
    except FileNotFoundError:
        raise MissionError(f"{path}: no such mission file") from None
    except OSError as exc:
        raise MissionError(f"{path}: cannot read the mission file ({exc.strerror or exc})") from None
    return parse_mission_bytes(payload, str(path), **checks)
