"""One simulated PX4 autopilot's MAVLink side: its UDP link, streams, commands, flight modes and setpoints.

A `VehicleLink` speaks MAVLink 2 as system `index + 1`, component 1 (MAV_COMP_ID_AUTOPILOT1),
on one UDP socket. It knows nothing about episodes or clocks: `SimulatedSwarm`
(sim_hil/vehicles.py) owns the world, tells each link the vehicle's state and time, and asks it
for the acceleration to fly at every world step. docs/VEHICLES.md describes the behaviour.
"""

from __future__ import annotations

import math
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from swarmnav.bridge.frames import local_ned_to_world_position, ned_to_world, world_position_to_local_ned, world_to_ned
from swarmnav.sim_hil.scenario import WorldConfig

# PX4 custom modes: custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h).
PX4_MAIN_MODE_AUTO = 4
PX4_MAIN_MODE_OFFBOARD = 6
PX4_SUB_MODE_AUTO_LOITER = 3


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    return (main_mode << 16) | (sub_mode << 24)


HOLD = "HOLD"
OFFBOARD = "OFFBOARD"
CUSTOM_MODES = {HOLD: px4_custom_mode(PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_LOITER), OFFBOARD: px4_custom_mode(6)}
assert CUSTOM_MODES == {HOLD: 50593792, OFFBOARD: 393216}

# PX4's offboard rules: setpoints at >= 2 Hz for more than 1 s before entering; COM_OF_LOSS_T = 1.0 s.
OFFBOARD_MAX_SETPOINT_GAP_S = 0.5
OFFBOARD_MIN_STREAM_S = 1.0
OFFBOARD_LOSS_S = 1.0

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (set = ignore that field).
_IGNORE_POSITION, _IGNORE_VELOCITY, _IGNORE_ACCELERATION = 0b111, 0b111 << 3, 0b111 << 6
_FORCE_SETPOINT = 1 << 9
TYPE_MASK_ACCELERATION = 3135  # what MAVSDK set_acceleration_ned and mavros setpoint_accel send
TYPE_MASK_POSITION_VELOCITY = 2496  # MAVSDK set_position_velocity_ned

# Tracking controller for position/velocity setpoints: critically damped, natural frequency 2 rad/s.
TRACKING_KP = 4.0
TRACKING_KD = 4.0

EARTH_RADIUS_M = 6_378_137.0


@dataclass(frozen=True)
class Home:
    """The geodetic position of the local NED origin: the arena's corner, on its floor."""

    latitude_deg: float = 47.397742  # PX4 SITL's default home (PX4_HOME_LAT/LON/ALT), Zurich
    longitude_deg: float = 8.545594
    altitude_m: float = 488.0  # AMSL

    def global_from_ned(self, ned: np.ndarray) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) of a NED offset from home: flat earth, fine over an arena of metres."""
        lat = self.latitude_deg + math.degrees(float(ned[0]) / EARTH_RADIUS_M)
        lon = self.longitude_deg + math.degrees(float(ned[1]) / (EARTH_RADIUS_M * math.cos(math.radians(self.latitude_deg))))
        return lat, lon, self.altitude_m - float(ned[2])


PX4_SITL_HOME = Home()

# Streams: message id -> default rate in Hz (0 = off). The position-rate ones are the "state messages".
STATE_MESSAGES = (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                  mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)  # fmt: skip
SLOW_STREAMS_HZ = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}

# Everything present, enabled and healthy, the pre-arm check included (MAVSDK: health all ok, armable).
SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)  # fmt: skip

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
)  # fmt: skip
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reported as PX4 v1.15.0 release

ACCEPTED, DENIED, UNSUPPORTED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_UNSUPPORTED


@dataclass(frozen=True)
class Setpoint:
    """A decoded SET_POSITION_TARGET_LOCAL_NED, in the world frame; None = that field is ignored."""

    time_boot_ms: int
    position: np.ndarray | None
    velocity: np.ndarray | None
    acceleration: np.ndarray | None


def decode_setpoint(msg, origin_ned: np.ndarray) -> Setpoint | None:
    """The setpoint of a SET_POSITION_TARGET_LOCAL_NED, or None if this vehicle cannot fly it.

    Flown: MAV_FRAME_LOCAL_NED, each of position / velocity / acceleration used as a whole
    (all three axes) or ignored, not a force setpoint. Yaw and yaw rate are ignored: the UAV is a sphere.
    """
    mask = int(msg.type_mask)
    if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED or mask & _FORCE_SETPOINT:
        return None
    fields = []
    for bits, values in ((_IGNORE_POSITION, (msg.x, msg.y, msg.z)), (_IGNORE_VELOCITY, (msg.vx, msg.vy, msg.vz)),
                         (_IGNORE_ACCELERATION, (msg.afx, msg.afy, msg.afz))):  # fmt: skip
        if mask & bits == bits:
            fields.append(None)
        elif mask & bits == 0 and all(math.isfinite(x) for x in values):
            fields.append(np.asarray(values, dtype=np.float64))
        else:
            return None  # partly used, or not finite
    position, velocity, acceleration = fields
    if position is None and velocity is None and acceleration is None:
        return None
    return Setpoint(
        time_boot_ms=int(msg.time_boot_ms),
        position=None if position is None else local_ned_to_world_position(position, origin_ned),
        velocity=None if velocity is None else ned_to_world(velocity),
        acceleration=None if acceleration is None else ned_to_world(acceleration),
    )


def _limit_norm(a: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.sqrt((a * a).sum()))
    return a * (limit / norm) if norm > limit else a


def braking_acceleration(velocity: np.ndarray, config: WorldConfig) -> np.ndarray:
    """Stop as fast as a_max allows, then stay: the hover of a point mass without gravity."""
    return _limit_norm(-np.asarray(velocity, dtype=np.float64) / config.dt_s, config.a_max_mps2)


def setpoint_acceleration(sp: Setpoint, position: np.ndarray, velocity: np.ndarray, config: WorldConfig) -> np.ndarray:
    """World-frame acceleration (m/s^2) that flies a setpoint from the current state.

    Acceleration only: the setpoint itself (the world clips it per axis like a policy action).
    Position (+ velocity, + acceleration feed-forward): PD tracking; velocity only: reach it in one
    step. Tracking output is limited to a_max in norm.
    """
    if sp.position is None and sp.velocity is None:
        return sp.acceleration
    a = np.zeros(3) if sp.acceleration is None else sp.acceleration.copy()
    if sp.position is not None:
        v_target = np.zeros(3) if sp.velocity is None else sp.velocity
        a += TRACKING_KP * (sp.position - position) + TRACKING_KD * (v_target - velocity)
    else:
        a += (sp.velocity - velocity) / config.dt_s
    return _limit_norm(a, config.a_max_mps2)


@dataclass
class VehicleStats:
    """Counters of one vehicle's link, for reports and tests."""

    messages_received: int = 0
    messages_sent: int = 0
    send_errors: int = 0
    commands_received: int = 0
    setpoints_received: int = 0  # for this system, any content
    setpoints_ignored: int = 0  # arrived while disarmed or not in OFFBOARD (still count as a live stream)
    setpoints_unsupported: int = 0  # a frame or type_mask this vehicle does not fly
    setpoints_echoed: int = 0  # echoed the time_boot_ms of the latest LOCAL_POSITION_NED (lockstep)
    offboard_losses: int = 0  # OFFBOARD -> HOLD after COM_OF_LOSS_T without setpoints


@dataclass(frozen=True)
class VehicleStatus:
    system_id: int
    armed: bool
    mode: str  # HOLD or OFFBOARD
    custom_mode: int


@dataclass
class _Stream:
    interval_s: float | None  # None = off
    next_due_s: float = 0.0


_MAX_BATCH_BYTES = 1200  # below any loopback or Ethernet MTU


class _DatagramWriter:
    """The file pymavlink's MAVLink.send writes to, sending to the current peer.

    Between begin() and flush() messages are packed into shared datagrams, as PX4 does: a step's
    state messages cost one sendto() per vehicle instead of three (every MAVLink parser reads
    several frames from one datagram).
    """

    def __init__(self, link: VehicleLink) -> None:
        self.link = link
        self.pending: list[bytes] | None = None
        self.pending_bytes = 0

    def begin(self) -> None:
        self.pending, self.pending_bytes = [], 0

    def write(self, buf: bytes) -> None:
        self.link.stats.messages_sent += 1
        if self.pending is None:
            self._sendto(buf)
            return
        if self.pending_bytes + len(buf) > _MAX_BATCH_BYTES:
            self._sendto(b"".join(self.pending))
            self.pending, self.pending_bytes = [], 0
        self.pending.append(buf)
        self.pending_bytes += len(buf)

    def flush(self) -> None:
        if self.pending:
            self._sendto(b"".join(self.pending))
        self.pending, self.pending_bytes = None, 0

    def _sendto(self, datagram: bytes) -> None:
        link = self.link
        try:
            link.sock.sendto(datagram, link.peer)
        except OSError:
            link.stats.send_errors += 1


class VehicleLink:
    """One simulated PX4 vehicle's MAVLink endpoint.

    clock_ms() is the vehicle's boot clock (time_boot_ms): wall time since boot in realtime,
    simulated time in lockstep. Arrival times for the offboard-entry rule are wall times (`now_s`).
    The peer starts as `remote` (PX4 SITL's 14540 + i) and follows whoever spoke last, as PX4 does.
    """

    def __init__(
        self,
        index: int,
        sock: socket.socket,
        remote: tuple[str, int],
        config: WorldConfig,
        *,
        clock_ms: Callable[[], int],
        position_rate_hz: float,
        home: Home = PX4_SITL_HOME,
        origin_ned=(0.0, 0.0, 0.0),
    ) -> None:
        self.index = index
        self.system_id = index + 1
        self.sock = sock
        self.peer = remote
        self.config = config
        self.clock_ms = clock_ms
        self.home = home
        self.origin_ned = np.asarray(origin_ned, dtype=np.float64)
        self.stats = VehicleStats()
        self._writer = _DatagramWriter(self)
        self.mav = mavlink.MAVLink(self._writer, srcSystem=self.system_id, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
        self.mav.robust_parsing = True
        self.armed = False
        self.mode = HOLD
        self.latest_setpoint: Setpoint | None = None  # kept in every mode, flown only armed in OFFBOARD (as PX4)
        self.step_setpoint: Setpoint | None = None  # the one echoing state_time_ms (lockstep)
        self.state_time_ms: int | None = None  # time_boot_ms of the latest LOCAL_POSITION_NED sent
        # Setpoint latency: when each recent LOCAL_POSITION_NED left, and, per setpoint that echoes one,
        # the time from that send to the setpoint's arrival (first echo only).
        self._state_sent_s: dict[int, float] = {}
        self.latencies_s: list[float] = []
        self._position, self._velocity = np.zeros(3), np.zeros(3)  # world frame, set by set_state
        self._stream_start_s: float | None = None
        self._last_setpoint_s: float | None = None  # wall
        self._last_setpoint_ms: int | None = None  # vehicle clock
        self._default_hz = {**SLOW_STREAMS_HZ, **{m: position_rate_hz for m in STATE_MESSAGES}}
        self.streams = {m: _Stream(1.0 / hz if hz > 0 else None) for m, hz in self._default_hz.items()}
        self._params = [("COM_OF_LOSS_T", OFFBOARD_LOSS_S, mavlink.MAV_PARAM_TYPE_REAL32),
                        ("MAV_COMP_ID", 1, mavlink.MAV_PARAM_TYPE_INT32),
                        ("MAV_SYS_ID", self.system_id, mavlink.MAV_PARAM_TYPE_INT32)]  # fmt: skip

    # -- state -------------------------------------------------------------------------------
    @property
    def flying_offboard(self) -> bool:
        return self.armed and self.mode == OFFBOARD

    @property
    def custom_mode(self) -> int:
        return CUSTOM_MODES[self.mode]

    def status(self) -> VehicleStatus:
        return VehicleStatus(self.system_id, self.armed, self.mode, self.custom_mode)

    def offboard_signal_ok(self, now_s: float) -> bool:
        """PX4's entry rule: setpoints arriving at >= 2 Hz, without a gap, for more than 1 s."""
        if self._last_setpoint_s is None or now_s - self._last_setpoint_s > OFFBOARD_MAX_SETPOINT_GAP_S:
            return False
        return self._last_setpoint_s - self._stream_start_s > OFFBOARD_MIN_STREAM_S

    def check_offboard_loss(self) -> bool:
        """OFFBOARD without a setpoint for COM_OF_LOSS_T on the vehicle clock -> HOLD. True if it switched."""
        if self.mode != OFFBOARD:
            return False
        if self._last_setpoint_ms is not None and self.clock_ms() - self._last_setpoint_ms <= OFFBOARD_LOSS_S * 1000:
            return False
        self.mode = HOLD
        self.stats.offboard_losses += 1
        self.send_message(mavlink.MAVLINK_MSG_ID_HEARTBEAT)
        return True

    def offboard_loss_due_s(self) -> float | None:
        """Wall time of the next possible offboard loss when the clock is the wall clock."""
        if self.mode != OFFBOARD or self._last_setpoint_s is None:
            return None
        return self._last_setpoint_s + OFFBOARD_LOSS_S + 2e-3  # past the millisecond truncation of clock_ms

    def action(self, position: np.ndarray, velocity: np.ndarray, *, lockstep: bool) -> np.ndarray:
        """The world's normalised action u in [-1, 1]^3 for the next step."""
        sp = self.latest_setpoint
        if lockstep and self.step_setpoint is not None:
            sp = self.step_setpoint
        if self.flying_offboard and sp is not None:
            a = setpoint_acceleration(sp, position, velocity, self.config)
        else:
            a = braking_acceleration(velocity, self.config)
        return np.clip(a / self.config.a_max_mps2, -1.0, 1.0)

    # -- receiving ---------------------------------------------------------------------------
    def receive(self, now_s: float) -> None:
        """Read every datagram waiting on the socket and handle its messages."""
        mav = self.mav
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            # Each datagram parses from a clean state: a truncated frame cannot swallow the next datagram's.
            mav.buf, mav.buf_index, mav.expected_length = bytearray(), 0, mavlink.HEADER_LEN_V1 + 2
            mav.have_prefix_error = False
            msgs = mav.parse_buffer(data) or []
            good = [m for m in msgs if m.get_type() != "BAD_DATA"]
            if good and addr != self.peer:
                self.peer = addr  # reply to whoever spoke last, like PX4
                self.send_message(mavlink.MAVLINK_MSG_ID_HEARTBEAT)  # a new peer knows us at once, not in up to 1 s
            for msg in good:
                self.stats.messages_received += 1
                self._handle(msg, now_s)

    def _handle(self, msg, now_s: float) -> None:
        kind = msg.get_type()
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system in (0, self.system_id):
                self._on_setpoint(msg, now_s)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_system in (0, self.system_id) and msg.target_component in (0, mavlink.MAV_COMP_ID_AUTOPILOT1):
                self.stats.commands_received += 1
                before = (self.armed, self.mode)
                result = self._on_command(msg, now_s)
                self._send(self.mav.command_ack_encode(msg.command, result, 0, 0, sender[0], sender[1]))
                self._after_ack(msg, result, sender)
                if (self.armed, self.mode) != before:
                    self.send_message(mavlink.MAVLINK_MSG_ID_HEARTBEAT)  # tell the change now, not in up to 1 s
        elif kind == "PARAM_REQUEST_LIST" and msg.target_system in (0, self.system_id):
            for i in range(len(self._params)):
                self._send_param(i)
        elif kind == "PARAM_REQUEST_READ" and msg.target_system in (0, self.system_id):
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
            names = [p[0] for p in self._params]
            index = msg.param_index if 0 <= msg.param_index < len(names) else (names.index(name) if name in names else -1)
            if index >= 0:
                self._send_param(index)
        elif kind == "PARAM_SET" and msg.target_system in (0, self.system_id):
            names = [p[0] for p in self._params]
            name = msg.param_id.rstrip("\x00")
            if name in names:  # read-only: answer with the unchanged value (the protocol's refusal)
                self._send_param(names.index(name))
        elif kind == "MISSION_REQUEST_LIST" and msg.target_system in (0, self.system_id):
            self._send(self.mav.mission_count_encode(sender[0], sender[1], 0, msg.mission_type))
        elif kind == "PING" and msg.target_system == 0 and msg.target_component == 0:
            self._send(self.mav.ping_encode(msg.time_usec, msg.seq, sender[0], sender[1]))
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            self._send(self.mav.timesync_encode(self.clock_ms() * 1_000_000, msg.ts1))

    def _on_setpoint(self, msg, now_s: float) -> None:
        self.stats.setpoints_received += 1
        sp = decode_setpoint(msg, self.origin_ned)
        if sp is None:
            self.stats.setpoints_unsupported += 1
            return
        if self._last_setpoint_s is None or now_s - self._last_setpoint_s > OFFBOARD_MAX_SETPOINT_GAP_S:
            self._stream_start_s = now_s
        self._last_setpoint_s = now_s
        self._last_setpoint_ms = self.clock_ms()
        self.latest_setpoint = sp
        sent = self._state_sent_s.pop(sp.time_boot_ms, None)
        if sent is not None:
            self.latencies_s.append(now_s - sent)
        if sp.time_boot_ms == self.state_time_ms:
            self.step_setpoint = sp
            self.stats.setpoints_echoed += 1
        if not self.flying_offboard:
            self.stats.setpoints_ignored += 1

    def _on_command(self, msg, now_s: float) -> int:
        cmd, p1, p2, p3 = int(msg.command), float(msg.param1), float(msg.param2), float(msg.param3)
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p1 not in (0.0, 1.0):
                return DENIED
            self.armed = p1 == 1.0  # disarming in flight is accepted (a point mass cannot fall)
            return ACCEPTED
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return DENIED
            if int(p2) == PX4_MAIN_MODE_OFFBOARD:
                if not self.offboard_signal_ok(now_s):
                    return DENIED
                self.mode = OFFBOARD
                return ACCEPTED
            if int(p2) == PX4_MAIN_MODE_AUTO and int(p3) == PX4_SUB_MODE_AUTO_LOITER:
                self.mode = HOLD
                return ACCEPTED
            return DENIED  # a mode this vehicle does not fly
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                return DENIED
            self.mode = HOLD  # already at altitude: PX4 ends a takeoff in HOLD
            return ACCEPTED
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return ACCEPTED if self._can_send(int(p1)) else DENIED
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return ACCEPTED if int(p1) == 1 else DENIED
        if cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            return ACCEPTED
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p1), p2
            if msg_id not in self.streams:
                return DENIED
            if interval_us < 0:
                self.streams[msg_id].interval_s = None
            elif interval_us == 0:
                hz = self._default_hz[msg_id]
                self.streams[msg_id].interval_s = 1.0 / hz if hz > 0 else None
            else:
                self.streams[msg_id].interval_s = interval_us * 1e-6
            self.streams[msg_id].next_due_s = 0.0
            return ACCEPTED
        if cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            return ACCEPTED
        return UNSUPPORTED

    def _after_ack(self, msg, result: int, sender: tuple[int, int]) -> None:
        """Messages a command asked for go out after its COMMAND_ACK, as PX4 sends them."""
        if result != ACCEPTED:
            return
        cmd = int(msg.command)
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            self.send_message(int(msg.param1))
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.send_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        elif cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            self.send_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(msg.param1)
            stream = self.streams.get(msg_id)
            interval_us = 0 if stream is None else (-1 if stream.interval_s is None else round(stream.interval_s * 1e6))
            self._send(self.mav.message_interval_encode(msg_id, interval_us))

    def _send_param(self, index: int) -> None:
        name, value, kind = self._params[index]
        if kind == mavlink.MAV_PARAM_TYPE_INT32:  # PX4 encodes integers bytewise in the float field
            value = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        self._send(self.mav.param_value_encode(name.encode(), float(value), kind, len(self._params), index))

    # -- sending -----------------------------------------------------------------------------
    def _send(self, msg) -> None:
        self.mav.send(msg)

    _ON_REQUEST = (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)

    def _can_send(self, msg_id: int) -> bool:
        return msg_id in self.streams or msg_id in self._ON_REQUEST

    def set_state(self, position: np.ndarray, velocity: np.ndarray) -> None:
        """The vehicle's current world-frame state, used by every state message sent after this call."""
        self._position, self._velocity = position, velocity

    def send_message(self, msg_id: int) -> None:
        """Send one message now (a stream's tick or a request)."""
        mav = self.mav
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
            self._send(mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base_mode,
                                            self.custom_mode, status))  # fmt: skip
        elif msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            self._send(mav.sys_status_encode(SENSORS, SENSORS, SENSORS, 100, 16_200, -1, 100, 0, 0, 0, 0, 0, 0))
        elif msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR if self.armed else mavlink.MAV_LANDED_STATE_ON_GROUND
            self._send(mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, landed))
        elif msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            h = self.home  # the arena's corner, at -origin_ned in this vehicle's local frame
            self._send(mav.home_position_encode(round(h.latitude_deg * 1e7), round(h.longitude_deg * 1e7),
                                                round(h.altitude_m * 1000), *(-self.origin_ned).tolist(),
                                                (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0))  # fmt: skip
        elif msg_id == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            h = self.home
            self._send(mav.gps_global_origin_encode(round(h.latitude_deg * 1e7), round(h.longitude_deg * 1e7),
                                                    round(h.altitude_m * 1000)))  # fmt: skip
        elif msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            uid = 0x5357_4E00 + self.system_id  # "SWN" + system id: unique per vehicle
            self._send(mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                    0, 0, uid))  # fmt: skip
        elif msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            self._send(mav.attitude_encode(self.clock_ms(), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # level, facing north
        elif msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            from_home = world_to_ned(self._position)  # home is the arena's corner
            v_cm = np.clip(np.round(world_to_ned(self._velocity) * 100), -32767, 32767).astype(int)
            lat, lon, alt = self.home.global_from_ned(from_home)
            relative_mm = round(-float(from_home[2]) * 1000)
            self._send(mav.global_position_int_encode(self.clock_ms(), round(lat * 1e7), round(lon * 1e7),
                                                      round(alt * 1000), relative_mm, *v_cm.tolist(), 0))  # fmt: skip
        elif msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            t = self.clock_ms()
            if t != self.state_time_ms:
                self.step_setpoint = None  # a new state asks for a new echo
            self.state_time_ms = t
            if t not in self._state_sent_s:
                self._state_sent_s[t] = time.monotonic()
                if len(self._state_sent_s) > 512:  # forget states nobody answered
                    del self._state_sent_s[next(iter(self._state_sent_s))]
            ned = world_position_to_local_ned(self._position, self.origin_ned)
            v = world_to_ned(self._velocity)
            self._send(mav.local_position_ned_encode(t, *ned.tolist(), *v.tolist()))

    def send_state(self) -> None:
        """The state messages that are on, now, in one datagram (lockstep: after each step). LOCAL_POSITION_NED goes last."""
        self._writer.begin()
        for msg_id in STATE_MESSAGES:
            if self.streams[msg_id].interval_s is not None:
                self.send_message(msg_id)
        self._writer.flush()

    def send_due(self, now_s: float, *, state_messages: bool) -> None:
        """Send the streams whose tick is due, together (the state messages only if state_messages)."""
        self._writer.begin()
        for msg_id, stream in self.streams.items():
            if stream.interval_s is None or now_s < stream.next_due_s:
                continue
            if not state_messages and msg_id in STATE_MESSAGES:
                continue
            self.send_message(msg_id)
            stream.next_due_s += stream.interval_s
            if stream.next_due_s <= now_s:  # late (or first tick): restart the schedule, no burst
                stream.next_due_s = now_s + stream.interval_s
        self._writer.flush()

    def next_due_s(self, *, state_messages: bool) -> float:
        due = [s.next_due_s for m, s in self.streams.items()
               if s.interval_s is not None and (state_messages or m not in STATE_MESSAGES)]  # fmt: skip
        return min(due, default=math.inf)
