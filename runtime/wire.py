"""The Zenoh wire contract: key expressions and the versioned, compact payloads.

Keys (``<vehicle>`` is the MAVLink system id)::

    swarmnav/<swarm>/<vehicle>/telemetry   bridge -> runtime   Telemetry
    swarmnav/<swarm>/<vehicle>/setpoint    runtime -> bridge   Setpoint (congestion control BLOCK)
    swarmnav/<swarm>/<vehicle>/state       bridge -> anyone    LinkState
    swarmnav/<swarm>/<vehicle>/alive       liveliness token of a live vehicle (held by its bridge)
    swarmnav/<swarm>/mission               anyone -> runtime  JSON mission (swarmnav.mission/1) to fly from now on
    swarmnav/<swarm>/runtime/<name>/mission_ack   runtime -> anyone   the swapped-in mission's "scenario" object
    swarmnav/<swarm>/runtime/<name>/counters   runtime -> anyone   JSON counters

Payloads are little-endian structs behind a 4-byte header ``b"SN" kind version``; a
receiver rejects (and counts) a payload of the wrong length, kind or version, and any
non-finite or physically absurd value, before anything reaches the model. Positions,
velocities and accelerations are in the world frame (x, y horizontal, z up: ENU; the
bridge converts from MAVLink NED in bridge/frames.py). Timestamps: ``t_wall_ns`` is the
sender's ``time.time_ns()`` when it published (staleness and latency across processes);
``t_boot_ms`` is the vehicle's MAVLink time_boot_ms of the message it came from, which
setpoints echo back so a vehicle can match each setpoint to the telemetry that caused it.

Every payload declares its schema as its Zenoh encoding (``ENCODING_*`` below, e.g.
``application/octet-stream;swarmnav.telemetry/1``). A receiver rejects a payload that declares another one; one that
declares none (Zenoh's default, ``zenoh/bytes``) is still taken, from senders built before encodings were declared.
docs/WIRE.md gives every layout, byte by byte, with an example of each.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import NamedTuple

from swarmnav.runtime.errors import SwarmnavError

WIRE_VERSION = 1
_MAGIC = b"SN"
KIND_TELEMETRY, KIND_SETPOINT, KIND_STATE = 1, 2, 3
_HEADER = struct.Struct("<2sBB")
# vehicle, seq, t_wall_ns, t_boot_ms, position[3], velocity[3], roll, pitch, yaw, armed, landed_state,
# custom_mode, battery_pct (-1 unknown), lat_e7, lon_e7, alt_mm
_TELEMETRY = struct.Struct("<HIqI3f3f3fBBIbiii")
# vehicle, seq, t_wall_ns, t_boot_ms (echo of the source telemetry), acceleration[3], flags
_SETPOINT = struct.Struct("<HIqI3fB")
# vehicle, t_wall_ns, link_up, armed, custom_mode, heartbeat_age_ms, offboard
_STATE = struct.Struct("<HqBBIIB")

# Zenoh encodings: the MIME type and the payload's schema, name and version
ENCODING_TELEMETRY = f"application/octet-stream;swarmnav.telemetry/{WIRE_VERSION}"
ENCODING_SETPOINT = f"application/octet-stream;swarmnav.setpoint/{WIRE_VERSION}"
ENCODING_STATE = f"application/octet-stream;swarmnav.state/{WIRE_VERSION}"
ENCODING_MISSION = "application/json;swarmnav.mission/1"  # runtime/mission.py MISSION_FORMAT
ENCODING_MISSION_ACK = "application/json;swarmnav.mission_ack/1"  # the swapped-in mission's "scenario" object
ENCODING_COUNTERS = "application/json;swarmnav.counters/1"  # a flat JSON object of counter names and values
ENCODING_UNDECLARED = "zenoh/bytes"  # what Zenoh reports for a payload published without an encoding

MAX_ABS_POSITION_M = 10_000.0
MAX_ABS_VELOCITY_MPS = 100.0
MAX_ABS_ACCELERATION_MPS2 = 100.0

# Setpoint flags: why the runtime sent what it sent.
FLAG_POLICY = 0
FLAG_HOLD_STALE_SELF = 1  # own telemetry too old: brake and hold
FLAG_HOLD_BAD_OUTPUT = 2  # the model's output was not finite: brake and hold
FLAG_GEOFENCE = 4  # the policy's setpoint was changed by the geofence
FLAG_CLAMPED = 8  # the policy's setpoint exceeded a_max and was clamped
FLAG_HOLD_BAD_SELF = 16  # own telemetry rejected (NaN / absurd): brake and hold on the last good state
FLAG_SHIELD = 32  # the policy's setpoint was changed by the safety shield (runtime/shield.py)


class WireError(SwarmnavError):
    """A payload that is not a valid swarmnav message of the expected kind and version."""


def key(swarm: str, vehicle: int | str, topic: str) -> str:
    return f"swarmnav/{swarm}/{vehicle}/{topic}"


def runtime_name(vehicle: int | None) -> str:
    """The name a runtime's counters and mission acks go under: ``vehicle<id>`` onboard, ``swarm`` for `fly --swarm`."""
    return "swarm" if vehicle is None else f"vehicle{vehicle}"


def counters_key(swarm: str, name: str) -> str:
    return f"swarmnav/{swarm}/runtime/{name}/counters"


def mission_key(swarm: str) -> str:
    """The swarm's current mission (JSON, swarmnav.mission/1): a runtime swaps it in when it changes."""
    return f"swarmnav/{swarm}/mission"


def mission_ack_key(swarm: str, name: str) -> str:
    """A runtime acknowledges each mission it swapped in with the mission's `scenario` object (JSON)."""
    return f"swarmnav/{swarm}/runtime/{name}/mission_ack"


def encoding_accepted(declared: str, expected: str) -> bool:
    """A payload's declared Zenoh encoding is its schema's, or none at all (an older sender)."""
    return declared in (expected, ENCODING_UNDECLARED)


def vehicle_from_key(key_expr: str) -> int:
    parts = str(key_expr).split("/")
    try:
        return int(parts[2])
    except (IndexError, ValueError):
        raise WireError(f"key {key_expr!r} names no vehicle") from None


@dataclass(frozen=True)
class Telemetry:
    vehicle: int
    seq: int
    t_wall_ns: int
    t_boot_ms: int
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    attitude_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    armed: bool = False
    landed_state: int = 0
    custom_mode: int = 0
    battery_pct: int = -1
    lat_e7: int = 0
    lon_e7: int = 0
    alt_mm: int = 0


class Setpoint(NamedTuple):
    """A setpoint (an immutable named tuple: the runtime makes one per ego per tick, and a tuple costs a third of a
    frozen dataclass to make)."""

    vehicle: int
    seq: int
    t_wall_ns: int
    t_boot_ms: int
    acceleration: tuple[float, float, float]
    flags: int = FLAG_POLICY


@dataclass(frozen=True)
class LinkState:
    vehicle: int
    t_wall_ns: int
    link_up: bool
    armed: bool
    custom_mode: int
    heartbeat_age_ms: int
    offboard: bool


def _header(kind: int) -> bytes:
    return _HEADER.pack(_MAGIC, kind, WIRE_VERSION)


def _check_header(data: bytes, kind: int, body: struct.Struct, what: str) -> None:
    if len(data) < _HEADER.size:
        raise WireError(f"{what}: {len(data)} bytes is shorter than the header")
    magic, got_kind, version = _HEADER.unpack_from(data)
    if magic != _MAGIC:
        raise WireError(f"{what}: not a swarmnav payload")
    if got_kind != kind:
        raise WireError(f"{what}: payload kind {got_kind}, expected {kind}")
    if version != WIRE_VERSION:
        raise WireError(f"{what}: wire version {version}, this build speaks {WIRE_VERSION}")
    if len(data) != _HEADER.size + body.size:
        raise WireError(f"{what}: {len(data)} bytes, expected {_HEADER.size + body.size}")


def _finite_bounded(values, limit: float, what: str) -> None:
    for v in values:
        if not math.isfinite(v):
            raise WireError(f"{what} is not finite")
        if abs(v) > limit:
            raise WireError(f"{what} {v:g} is physically absurd (|x| > {limit:g})")


def encode_telemetry(t: Telemetry) -> bytes:
    return _header(KIND_TELEMETRY) + _TELEMETRY.pack(
        t.vehicle, t.seq & 0xFFFFFFFF, t.t_wall_ns, t.t_boot_ms & 0xFFFFFFFF, *t.position, *t.velocity, *t.attitude_rpy,
        int(t.armed), t.landed_state, t.custom_mode, t.battery_pct, t.lat_e7, t.lon_e7, t.alt_mm,
    )  # fmt: skip


def decode_telemetry(data: bytes) -> Telemetry:
    """Decode and validate; raises WireError for anything not a sane telemetry record."""
    data = bytes(data)
    _check_header(data, KIND_TELEMETRY, _TELEMETRY, "telemetry")
    f = _TELEMETRY.unpack_from(data, _HEADER.size)
    position, velocity, attitude = f[4:7], f[7:10], f[10:13]
    _finite_bounded(position, MAX_ABS_POSITION_M, "telemetry position")
    _finite_bounded(velocity, MAX_ABS_VELOCITY_MPS, "telemetry velocity")
    _finite_bounded(attitude, 10.0, "telemetry attitude")
    return Telemetry(
        vehicle=f[0], seq=f[1], t_wall_ns=f[2], t_boot_ms=f[3], position=position, velocity=velocity,
        attitude_rpy=attitude, armed=bool(f[13]), landed_state=f[14], custom_mode=f[15], battery_pct=f[16],
        lat_e7=f[17], lon_e7=f[18], alt_mm=f[19],
    )  # fmt: skip


def encode_setpoint(s: Setpoint) -> bytes:
    return _header(KIND_SETPOINT) + _SETPOINT.pack(
        s.vehicle, s.seq & 0xFFFFFFFF, s.t_wall_ns, s.t_boot_ms & 0xFFFFFFFF, *s.acceleration, s.flags
    )


def decode_setpoint(data: bytes) -> Setpoint:
    data = bytes(data)
    _check_header(data, KIND_SETPOINT, _SETPOINT, "setpoint")
    f = _SETPOINT.unpack_from(data, _HEADER.size)
    _finite_bounded(f[4:7], MAX_ABS_ACCELERATION_MPS2, "setpoint acceleration")
    return Setpoint(vehicle=f[0], seq=f[1], t_wall_ns=f[2], t_boot_ms=f[3], acceleration=f[4:7], flags=f[7])


def encode_state(s: LinkState) -> bytes:
    return _header(KIND_STATE) + _STATE.pack(
        s.vehicle, s.t_wall_ns, int(s.link_up), int(s.armed), s.custom_mode, min(s.heartbeat_age_ms, 0xFFFFFFFF),
        int(s.offboard),
    )  # fmt: skip


def decode_state(data: bytes) -> LinkState:
    data = bytes(data)
    _check_header(data, KIND_STATE, _STATE, "state")
    f = _STATE.unpack_from(data, _HEADER.size)
    return LinkState(vehicle=f[0], t_wall_ns=f[1], link_up=bool(f[2]), armed=bool(f[3]), custom_mode=f[4],
                     heartbeat_age_ms=f[5], offboard=bool(f[6]))  # fmt: skip
