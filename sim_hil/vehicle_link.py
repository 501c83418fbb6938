"""One simulated PX4 vehicle's MAVLink side: its UDP link, streams, commands, parameters, missions and setpoints.

A `VehicleLink` speaks MAVLink 2 as system `index + 1`, component 1 (MAV_COMP_ID_AUTOPILOT1), on one
UDP socket, as PX4 SITL's onboard link does (bridge/px4.py has PX4's contract: modes, masks, ports,
parameter names, stream rates). Its `Autopilot` (sim_hil/autopilot.py) decides; this module only
translates: MAVLink in -> commands and setpoints, state -> MAVLink out. It knows nothing about
episodes or clocks: `SimulatedSwarm` (sim_hil/vehicles.py) owns the world, tells each link the
vehicle's state and time, and asks it for the acceleration to fly at every world step.
docs/VEHICLES.md describes the behaviour.
"""

from __future__ import annotations

import math
import socket
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from swarmnav.bridge import px4
from swarmnav.bridge.frames import ned_to_world, world_position_to_local_ned, world_to_ned
from swarmnav.bridge.mavlink_signing import codec_class, enable_signing, parse_frame, refusal
from swarmnav.sim_hil.arena_frame import ArenaFrame
from swarmnav.sim_hil.autopilot import ACCEPTED, DENIED, UNSUPPORTED, Autopilot, CommandResult
from swarmnav.sim_hil.flight_control import TrajectorySetpoint, body_to_ned
from swarmnav.sim_hil.vehicle_mission import MissionServer
from swarmnav.sim_hil.vehicle_params import ParameterStore

_ID = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in px4.ONBOARD_STREAM_RATES_HZ}
# Sent together after every lockstep world step (LOCAL_POSITION_NED last: the flyer answers it). The other
# streams keep their schedules whatever the clock.
STEP_MESSAGES = (_ID["ATTITUDE"], _ID["GLOBAL_POSITION_INT"], _ID["LOCAL_POSITION_NED"])

# Everything present, enabled and healthy, the pre-arm check included (MAVSDK: health all ok, armable).
SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_PREARM_CHECK | mavlink.MAV_SYS_STATUS_GEOFENCE
)  # fmt: skip
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
)  # fmt: skip
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reported as PX4 v1.15.0 release
BATTERY_CELL_MV = 4050  # 4S, 16.2 V
STATUSTEXT_REPEAT_S = 5.0  # the same complaint (an unsupported setpoint at 20 Hz) at most this often
_ON_REQUEST = (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
               mavlink.MAVLINK_MSG_ID_MISSION_CURRENT)  # fmt: skip
# HEARTBEAT base_mode bits besides CUSTOM_MODE_ENABLED and SAFETY_ARMED, as PX4 sets them (pymavlink's px4_map agrees)
_BASE_MODE_AUTO = (mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                   | mavlink.MAV_MODE_FLAG_AUTO_ENABLED)  # fmt: skip


@dataclass
class VehicleStats:
    """Counters of one vehicle's link, for reports and tests."""

    messages_received: int = 0
    messages_refused: int = 0  # valid frames whose content could not be handled (a STATUSTEXT says why)
    messages_sent: int = 0
    send_errors: int = 0
    commands_received: int = 0
    setpoints_received: int = 0  # for this system, any content
    setpoints_ignored: int = 0  # valid, but arrived while disarmed or not in OFFBOARD (still a live stream for OFFBOARD)
    setpoints_unsupported: int = 0  # a frame, mask or value this vehicle does not fly (a STATUSTEXT says why)
    setpoints_echoed: int = 0  # echoed the time_boot_ms of the latest LOCAL_POSITION_NED (lockstep)
    attitude_targets_refused: int = 0  # SET_ATTITUDE_TARGET: a point mass has no attitude to fly
    offboard_losses: int = 0  # the COM_OBL_RC_ACT failsafe after COM_OF_LOSS_T without setpoints
    envelope_interventions: int = 0  # accelerations the limits file changed (clamp, speed, fence, brake)
    crashes: int = 0
    # with a signing key (PX4 with a key and MAV_SIGN_CFG 2, docs/SECURITY.md): frames refused before they were read
    unsigned_rejected: int = 0  # unsigned (or MAVLink 1), and not on PX4's whitelist
    signature_rejected: int = 0  # signed, but with another key or a timestamp already seen (a replay)
    # setpoint latency (docs/BENCHMARKS.md, e2e): the setpoints that answered a state, and the sum of the time each
    # waited in the vehicle's socket before this host read it (one thread reads every vehicle of the host)
    setpoints_timed: int = 0
    setpoint_read_delay_us: int = 0


@dataclass(frozen=True)
class VehicleStatus:
    system_id: int
    armed: bool
    mode: str  # a bridge/px4.py mode name: HOLD, OFFBOARD, TAKEOFF, LAND, RTL, MISSION, ...
    custom_mode: int
    landed_state: int  # MAV_LANDED_STATE
    crashed: str | None  # what it collided with, until the next episode


@dataclass
class _Stream:
    interval_s: float | None  # None = off
    next_due_s: float = 0.0


_MAX_BATCH_BYTES = 1200  # below any loopback or Ethernet MTU
# Linux's SO_TIMESTAMPNS (Python's socket module does not name it): each datagram carries the wall time the kernel
# received it, so a setpoint's arrival at the vehicle is not the moment the one thread serving every simulated
# vehicle of the host gets round to reading it.
_SO_TIMESTAMPNS = 35 if sys.platform.startswith("linux") else None
_TIMESPEC = struct.Struct("@qq")
_ANCILLARY_BYTES = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0


def next_phase_s(now_s: float, interval_s: float) -> float:
    """When a stream that restarts at now_s next sends: the next multiple of its interval on the monotonic clock, at
    least half an interval away. Every vehicle of a process then sends a stream of one rate at the same instants, so
    one pass of the swarm's loop serves them all (50 vehicles woke it thousands of times a second when each kept the
    phase of its own request), and a round of states leaves together; a stream's rate and order are unchanged, and
    its phase is nothing a client can rely on (PX4's is when the stream was asked for)."""
    due = (math.floor(now_s / interval_s) + 1) * interval_s
    return due + interval_s if due - now_s < 0.5 * interval_s else due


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
        self.state_ms: int | None = None  # the LOCAL_POSITION_NED in `pending`: its send time is taken when it leaves

    def state_written(self, time_boot_ms: int) -> None:
        """A LOCAL_POSITION_NED was just written: time its send when its datagram leaves (now, if not batching)."""
        if self.pending is None:
            self.link.state_left(time_boot_ms)
        else:
            self.state_ms = time_boot_ms

    def begin(self) -> None:
        self.pending, self.pending_bytes, self.state_ms = [], 0, None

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
        if self.state_ms is not None and self.pending is not None:  # the state is in this datagram
            link.state_left(self.state_ms)
            self.state_ms = None


def _float_of_int(value: int) -> float:
    """PX4 sends integer parameters bytewise: the int32's bytes in PARAM_VALUE's float field."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def _int_of_float(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


class VehicleLink:
    """One simulated PX4 vehicle's MAVLink endpoint.

    clock_ms() is the vehicle's boot clock (time_boot_ms): wall time since boot in realtime,
    simulated time in lockstep; `now_s` arguments are wall times (the link's stream schedules).
    The peer starts as `remote` (PX4 SITL's 14540 + i) and follows whoever spoke last, as PX4 does.
    """

    def __init__(
        self,
        index: int,
        sock: socket.socket,
        remote: tuple[str, int],
        frame: ArenaFrame,
        *,
        clock_ms: Callable[[], int],
        position_rate_hz: float,
        start_position: np.ndarray,
        in_air: bool,
        armed: bool,
        origin_ned=(0.0, 0.0, 0.0),
        speed_factor: float = 1.0,
        signing_key: bytes | None = None,
    ) -> None:
        self.index = index
        self.speed_factor = speed_factor  # vehicle seconds per wall second (PX4_SIM_SPEED_FACTOR)
        self.system_id = index + 1
        self.sock = sock
        self.peer = remote
        self._peer_spoke = False  # nobody has spoken from `peer` yet
        self.frame = frame
        self.config = frame.config
        self.clock_ms = clock_ms
        self.origin_ned = np.asarray(origin_ned, dtype=np.float64)
        self._origin_ned_floats = tuple(float(x) for x in self.origin_ned)
        self.stats = VehicleStats()
        self._writer = _DatagramWriter(self)
        self.mav = codec_class(mavlink.MAVLink)(self._writer, srcSystem=self.system_id,
                                                srcComponent=px4.AUTOPILOT_COMPONENT_ID)  # fmt: skip
        self.mav.robust_parsing = True
        self.signed = signing_key is not None
        if self.signed:
            enable_signing(self.mav, signing_key, px4.SIGNING_LINK_ID_ONBOARD)
        self.params = ParameterStore(frame.limits, self.system_id)
        self.mission = MissionServer(self.mav, self.system_id, self.mav.send, self.say, self._on_new_mission)
        self.autopilot = Autopilot(self.system_id, frame, self.params, lambda: self.mission.items, start_position,
                                   in_air=in_air, armed=armed)  # fmt: skip
        self.set_state(np.asarray(start_position, dtype=np.float64).copy(), np.zeros(3))
        self.step_setpoint: TrajectorySetpoint | None = None  # the one echoing state_time_ms (lockstep)
        self.state_time_ms: int | None = None  # time_boot_ms of the latest LOCAL_POSITION_NED sent
        # Setpoint latency: the wall time each recent LOCAL_POSITION_NED's datagram left, and, per setpoint that echoes
        # one, the time from that send to the setpoint's arrival in the vehicle's socket (first echo only).
        self._state_sent_s: dict[int, float] = {}
        self.latencies_s: list[float] = []
        self._arrived_s = 0.0  # wall time the datagram being handled arrived (the kernel's stamp where there is one)
        self._kernel_stamps = False
        if _SO_TIMESTAMPNS is not None and _ANCILLARY_BYTES:
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._kernel_stamps = True
            except OSError:
                pass
        self._last_setpoint_s: float | None = None  # wall time of the latest valid setpoint
        self._said_at: dict[str, float] = {}
        self._statustext_id = 0
        self._default_hz = {_ID[name]: hz for name, hz in px4.ONBOARD_STREAM_RATES_HZ.items()}
        self._default_hz[_ID["LOCAL_POSITION_NED"]] = position_rate_hz
        self.streams = {m: _Stream(1.0 / hz if hz > 0 else None) for m, hz in self._default_hz.items()}
        self._senders = {
            _ID["HEARTBEAT"]: self._heartbeat, _ID["SYS_STATUS"]: self._sys_status,
            _ID["EXTENDED_SYS_STATE"]: self._extended_sys_state, _ID["ATTITUDE"]: self._attitude,
            _ID["ATTITUDE_QUATERNION"]: self._attitude_quaternion, _ID["LOCAL_POSITION_NED"]: self._local_position_ned,
            _ID["GLOBAL_POSITION_INT"]: self._global_position_int, _ID["ODOMETRY"]: self._odometry,
            _ID["GPS_RAW_INT"]: self._gps_raw_int, _ID["BATTERY_STATUS"]: self._battery_status,
            _ID["HOME_POSITION"]: self._home_position, _ID["TIMESYNC"]: self._timesync_request,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_global_origin,
            mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current,
        }  # fmt: skip
        self._mission_current_due_s = 0.0
        # The earliest stream, MISSION_CURRENT or mission timer, with and without the step messages: send_due and
        # next_due_s cost one comparison until then (the swarm asks all its links on every pass of its loop). What can
        # move a deadline earlier (a received message, a restored vehicle) forgets them.
        self._due_s = self._due_without_step_s = self._due_step_s = -math.inf
        self._reported = self._state_signature()

    # -- state -------------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self.autopilot.armed

    @property
    def mode(self) -> str:
        return self.autopilot.mode.name

    @property
    def flying_offboard(self) -> bool:
        return self.autopilot.flying_offboard and self.autopilot.state.crashed is None

    @property
    def custom_mode(self) -> int:
        return self.autopilot.mode.custom_mode

    def status(self) -> VehicleStatus:
        ap = self.autopilot
        return VehicleStatus(self.system_id, ap.armed, ap.mode.name, ap.mode.custom_mode, ap.landed_state(), ap.state.crashed)

    def say(self, severity: int, text: str) -> None:
        """A STATUSTEXT to the peer; the same text at most every STATUSTEXT_REPEAT_S. A text longer than one
        message's 50 characters goes in chunks of one id (MAVLink 2's STATUSTEXT id / chunk_seq, as PX4 sends them)."""
        now = time.monotonic()
        if now - self._said_at.get(text, -math.inf) < STATUSTEXT_REPEAT_S:
            return
        self._said_at[text] = now
        data = text.encode()
        if len(data) < 50:
            self._send(self.mav.statustext_encode(severity, data))
            return
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        chunks = [data[i : i + 50] for i in range(0, len(data), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")  # the terminating chunk: shorter than 50
        for seq, chunk in enumerate(chunks):
            self._send(self.mav.statustext_encode(severity, chunk, self._statustext_id, seq))

    def _state_signature(self) -> tuple:
        ap = self.autopilot
        return ap.armed, ap.mode, ap.landed_state()

    def _report_changes(self) -> None:
        """STATUSTEXTs the autopilot queued, and at once a HEARTBEAT / EXTENDED_SYS_STATE when its state changed."""
        ap = self.autopilot
        for severity, text in ap.messages:
            self.say(severity, text)
        ap.messages.clear()
        self.stats.offboard_losses = ap.offboard_losses
        self.stats.envelope_interventions = ap.envelope_interventions
        signature = self._state_signature()
        if ap.changed or signature != self._reported:
            ap.changed = False
            self._reported = signature
            self.send_message(_ID["HEARTBEAT"])  # tell the change now, not in up to 1 s
            self.send_message(_ID["EXTENDED_SYS_STATE"])

    def check_offboard_loss(self) -> bool:
        """OFFBOARD without a setpoint for COM_OF_LOSS_T on the vehicle clock: the failsafe. True if it acted."""
        acted = self.autopilot.check_offboard_loss(self.clock_ms())
        if acted:
            self._report_changes()
        return acted

    def offboard_loss_due_s(self) -> float | None:
        """Wall time of the next possible offboard loss when the clock is the wall clock."""
        if not self.autopilot.flying_offboard or self._last_setpoint_s is None:
            return None
        # past the millisecond truncation of clock_ms
        return self._last_setpoint_s + self.params["COM_OF_LOSS_T"] / self.speed_factor + 2e-3

    # -- the world -----------------------------------------------------------------------------
    def action(self, position: np.ndarray, velocity: np.ndarray, *, lockstep: bool) -> np.ndarray:
        """The world's normalised action u in [-1, 1]^3 for the next step."""
        offboard = self.step_setpoint if lockstep and self.step_setpoint is not None else None
        a = self.autopilot.acceleration(position, velocity, self.config.dt_s, offboard)
        return np.clip(a / self.config.a_max_mps2, -1.0, 1.0)

    def set_state(self, position: np.ndarray, velocity: np.ndarray) -> None:
        """The vehicle's current world-frame state, used by every state message sent after this call."""
        self._position, self._velocity = position, velocity
        self._state_messages_fields = None  # what the state messages say of it: worked out once, when first sent

    def _state_fields(self) -> tuple[tuple, tuple, tuple, list]:
        """(local NED position, NED velocity, (lat, lon, alt AMSL), NED velocity in cm/s) of the current state, as
        Python numbers: the state changes once a world step and its messages go out at up to 100 Hz."""
        if self._state_messages_fields is None:
            v_ned = world_to_ned(self._velocity)
            v_cm = np.clip(np.round(v_ned * 100), -32767, 32767).astype(int)
            self._state_messages_fields = (tuple(world_position_to_local_ned(self._position, self.origin_ned).tolist()),
                                           tuple(v_ned.tolist()), self.frame.origin.global_from_world(self._position),
                                           v_cm.tolist())  # fmt: skip
        return self._state_messages_fields

    def after_step(self, position: np.ndarray, velocity: np.ndarray) -> None:
        """After a world step: the land detector, auto-disarm, mission progress; then tell what changed."""
        self.set_state(position, velocity)
        for event in self.autopilot.after_step(position, velocity, self.clock_ms()):
            if event.kind == "mission_reached":
                self._send(self.mav.mission_item_reached_encode(event.seq))
                self.send_message(mavlink.MAVLINK_MSG_ID_MISSION_CURRENT)
            elif event.kind in ("mission_current", "mission_done"):
                self.send_message(mavlink.MAVLINK_MSG_ID_MISSION_CURRENT)
        self._report_changes()

    def crash(self, kind: str) -> None:
        if self.autopilot.state.crashed is None:
            self.stats.crashes += 1
        self.autopilot.crash(kind)
        self._report_changes()

    def restore(self, position: np.ndarray, *, armed: bool) -> None:
        """The harness starts an episode with this vehicle at `position` (in the air)."""
        self._forget_due()
        self.set_state(position, np.zeros(3))
        self.autopilot.restore(position, self.clock_ms(), armed=armed)
        if self.autopilot.flying_offboard:
            self._last_setpoint_s = time.monotonic()
        self._report_changes()

    # -- receiving ---------------------------------------------------------------------------
    def receive(self, now_s: float) -> None:
        """Read every datagram waiting on the socket and handle its messages."""
        mav = self.mav
        while True:
            try:
                if self._kernel_stamps:
                    data, ancillary, _, addr = self.sock.recvmsg(65535, _ANCILLARY_BYTES)
                else:
                    data, addr = self.sock.recvfrom(65535)
                    ancillary = ()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self._arrived_s = time.time()
            for level, kind, stamp in ancillary:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(stamp) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(stamp)
                    self._arrived_s = sec + nsec * 1e-9
            # Each datagram parses from a clean state: a truncated frame cannot swallow the next datagram's.
            mav.buf, mav.buf_index, mav.expected_length = bytearray(), 0, mavlink.HEADER_LEN_V1 + 2
            mav.have_prefix_error = False
            good, chunk = [], data
            for _ in range(len(data) + 1):  # every message consumes at least one byte
                msg, chunk = parse_frame(mav, chunk), b""
                if msg is None:
                    break
                refused = refusal(msg)
                if refused is not None:
                    self.stats.signature_rejected += refused == "signature"
                    self.stats.unsigned_rejected += refused != "signature"
                elif msg.get_type() not in ("BAD_DATA", "UNKNOWN"):
                    good.append(msg)
            speaks = [m for m in good if m.get_signed()] if self.signed else good
            if speaks and (addr != self.peer or not self._peer_spoke):
                self.peer, self._peer_spoke = addr, True  # reply to whoever spoke last, like PX4
                self.send_message(_ID["HEARTBEAT"])  # a new peer knows us at once, not in up to 1 s
            for msg in good:
                self.stats.messages_received += 1
                try:
                    self._handle(msg, now_s)
                except Exception as exc:  # a frame with a valid CRC and absurd content must not stop the vehicle
                    self.stats.messages_refused += 1
                    self.say(mavlink.MAV_SEVERITY_WARNING, f"{msg.get_type()} not handled: {exc}")
            self._report_changes()
            self._forget_due()

    def _for_me(self, msg, component: bool = True) -> bool:
        if getattr(msg, "target_system", None) not in (0, self.system_id):
            return False  # another system's, or a message with no target (another vehicle's MISSION_CURRENT, ...)
        return not component or getattr(msg, "target_component", 0) in (0, px4.AUTOPILOT_COMPONENT_ID)

    def _handle(self, msg, now_s: float) -> None:
        kind = msg.get_type()
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_me(msg, component=False):
                self._on_setpoint(msg, now_s, self._decode_local_setpoint(msg))
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
            if self._for_me(msg, component=False):
                self._on_setpoint(msg, now_s, self._decode_global_setpoint(msg))
        elif kind == "SET_ATTITUDE_TARGET":
            if self._for_me(msg, component=False):
                self.stats.attitude_targets_refused += 1
                self.say(mavlink.MAV_SEVERITY_WARNING, "SET_ATTITUDE_TARGET refused: no attitude to fly here")
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_me(msg):
                self.stats.commands_received += 1
                result = self._on_command(msg, kind == "COMMAND_INT")
                self._send(self.mav.command_ack_encode(msg.command, result.result, 0, 0, sender[0], sender[1]))
                if result.text:
                    self.say(result.severity, result.text)
                self._after_ack(msg, result.result)
        elif kind == "SET_MODE":  # the old message: PX4 turns it into DO_SET_MODE and acknowledges that
            if msg.target_system == self.system_id:
                result = self._set_mode(msg.base_mode, msg.custom_mode)
                self._send(self.mav.command_ack_encode(mavlink.MAV_CMD_DO_SET_MODE, result.result, 0, 0, *sender))
                if result.text:
                    self.say(result.severity, result.text)
        elif kind.startswith("PARAM_"):
            if self._for_me(msg):
                self._on_param(msg, kind)
        elif kind.startswith("MISSION_"):
            if kind == "MISSION_SET_CURRENT":
                if self._for_me(msg):
                    result = self._set_mission_current(int(msg.seq))
                    if result.text:
                        self.say(mavlink.MAV_SEVERITY_WARNING, result.text)
            elif self._for_me(msg):
                self.mission.handle(msg, sender, now_s)
        elif kind == "PING" and msg.target_system == 0 and msg.target_component == 0:
            self._send(self.mav.ping_encode(msg.time_usec, msg.seq, sender[0], sender[1]))
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            self._send(self.mav.timesync_encode(self.clock_ms() * 1_000_000, msg.ts1))
        elif kind == "SETUP_SIGNING" and self._for_me(msg):
            # PX4 takes a new key from SETUP_SIGNING; here the key is the keys folder's (swarmnav keys init), so that
            # no MAVLink sender can switch signing off or on
            self.stats.messages_refused += 1
            self.say(mavlink.MAV_SEVERITY_WARNING, "SETUP_SIGNING refused: the signing key comes from the keys folder")

    def _on_new_mission(self) -> None:
        self.autopilot.mission_changed()
        self.send_message(mavlink.MAVLINK_MSG_ID_MISSION_CURRENT)

    def _set_mission_current(self, seq: int) -> CommandResult:
        if self.autopilot.navigator.set_current(seq):
            self.send_message(mavlink.MAVLINK_MSG_ID_MISSION_CURRENT)
            return CommandResult(ACCEPTED)
        return CommandResult(DENIED, f"Mission item {seq} does not exist ({len(self.mission.items)} items)")

    # -- setpoints ---------------------------------------------------------------------------
    def _unsupported(self, why: str) -> None:
        self.stats.setpoints_unsupported += 1
        self.say(mavlink.MAV_SEVERITY_WARNING, f"Setpoint refused: {why}")

    @staticmethod
    def _masked(mask: int, bits: tuple[int, int, int], values) -> tuple[float, float, float] | None:
        """Three fields, NaN where the type_mask ignores them; None if a used one is infinite."""
        out = tuple(math.nan if mask & bit else float(v) for bit, v in zip(bits, values))
        return None if math.isinf(out[0]) or math.isinf(out[1]) or math.isinf(out[2]) else out

    def _decode_local_setpoint(self, msg) -> TrajectorySetpoint | str:
        """A SET_POSITION_TARGET_LOCAL_NED as PX4 reads it (mavlink_receiver.cpp), or why it is not flown."""
        mask, frame = int(msg.type_mask), int(msg.coordinate_frame)
        if frame not in px4.LOCAL_SETPOINT_FRAMES:
            return f"frame {frame}: PX4 flies LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED"
        if mask & px4.FORCE_SETPOINT:
            return "force setpoints are not supported"
        p = self._masked(mask, (px4.IGNORE_PX, px4.IGNORE_PY, px4.IGNORE_PZ), (msg.x, msg.y, msg.z))
        v = self._masked(mask, (px4.IGNORE_VX, px4.IGNORE_VY, px4.IGNORE_VZ), (msg.vx, msg.vy, msg.vz))
        a = self._masked(mask, (px4.IGNORE_AX, px4.IGNORE_AY, px4.IGNORE_AZ), (msg.afx, msg.afy, msg.afz))
        if p is None or v is None or a is None:
            return "a setpoint value is infinite"
        if frame == px4.FRAME_LOCAL_NED:
            # What every offboard client sends, at the swarm's rate: NED -> world (north, east, down -> east, north,
            # up) in Python floats, ned_to_world's very operations (its NaNs bit for bit too); numpy's per-call
            # overhead on three-vectors was most of a setpoint's cost at 50 vehicles (docs/BENCHMARKS.md, e2e).
            o = self._origin_ned_floats
            position = (p[1] + o[1], p[0] + o[0], (p[2] + o[2]) * -1.0)
            return self._trajectory(msg, position, (v[1], v[0], v[2] * -1.0), (a[1], a[0], a[2] * -1.0), mask)
        p, v, a = np.array(p), np.array(v), np.array(a)
        yaw = self.autopilot.state.yaw_rad
        if frame in (px4.FRAME_LOCAL_OFFSET_NED, px4.FRAME_BODY_OFFSET_NED):
            here_ned = np.array(self._state_fields()[0])  # the local NED position the state messages give
        if frame in (px4.FRAME_BODY_NED, px4.FRAME_BODY_OFFSET_NED):  # velocity and acceleration are body-frame
            v, a = body_to_ned(v, yaw), body_to_ned(a, yaw)
        if frame == px4.FRAME_LOCAL_OFFSET_NED:
            p = here_ned + np.nan_to_num(p) + np.where(np.isnan(p), np.nan, 0.0)
        elif frame == px4.FRAME_BODY_OFFSET_NED:
            offset = body_to_ned(p, yaw)
            p = here_ned + np.nan_to_num(offset) + np.where(np.isnan(offset), np.nan, 0.0)
        position = ned_to_world(p + self.origin_ned)
        return self._trajectory(msg, position, ned_to_world(v), ned_to_world(a), mask)

    def _decode_global_setpoint(self, msg) -> TrajectorySetpoint | str:
        mask, frame = int(msg.type_mask), int(msg.coordinate_frame)
        if frame not in px4.GLOBAL_SETPOINT_FRAMES:
            return f"frame {frame}: PX4 flies GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT and GLOBAL_TERRAIN_ALT_INT"
        if mask & px4.FORCE_SETPOINT:
            return "force setpoints are not supported"
        v = self._masked(mask, (px4.IGNORE_VX, px4.IGNORE_VY, px4.IGNORE_VZ), (msg.vx, msg.vy, msg.vz))
        a = self._masked(mask, (px4.IGNORE_AX, px4.IGNORE_AY, px4.IGNORE_AZ), (msg.afx, msg.afy, msg.afz))
        if v is None or a is None or math.isinf(msg.alt):
            return "a setpoint value is infinite"
        altitude = float(msg.alt)
        if frame != px4.FRAME_GLOBAL_INT:
            altitude += self.frame.origin.altitude_m + self.autopilot.state.home[2]
        position = self.frame.origin.world_from_global(msg.lat_int * 1e-7, msg.lon_int * 1e-7, altitude)
        if mask & px4.IGNORE_PX or mask & px4.IGNORE_PY:
            position[:2] = math.nan
        if mask & px4.IGNORE_PZ:
            position[2] = math.nan
        return self._trajectory(msg, position, ned_to_world(v), ned_to_world(a), mask)

    @staticmethod
    def _trajectory(msg, position, velocity, acceleration, mask: int) -> TrajectorySetpoint | str:
        """The setpoint from world-frame three-vectors (arrays or tuples of floats), or why it is not flown."""
        if not any(math.isfinite(x) for vector in (position, velocity, acceleration) for x in vector):
            return "it gives none of position, velocity and acceleration"
        yaw = math.nan if mask & px4.IGNORE_YAW else float(msg.yaw)
        rate = math.nan if mask & px4.IGNORE_YAW_RATE else float(msg.yaw_rate)
        return TrajectorySetpoint(np.array(position, dtype=np.float64), np.array(velocity, dtype=np.float64),
                                  np.array(acceleration, dtype=np.float64), yaw, rate, int(msg.time_boot_ms))  # fmt: skip

    def _on_setpoint(self, msg, now_s: float, sp: TrajectorySetpoint | str) -> None:
        self.stats.setpoints_received += 1
        if isinstance(sp, str):
            self._unsupported(sp)
            return
        self._last_setpoint_s = now_s
        self.autopilot.on_offboard_setpoint(sp, self.clock_ms())
        sent = self._state_sent_s.pop(sp.time_boot_ms, None)
        if sent is not None:
            self.latencies_s.append(self._arrived_s - sent)
            self.stats.setpoints_timed += 1
            self.stats.setpoint_read_delay_us += max(0, round((time.time() - self._arrived_s) * 1e6))
        if sp.time_boot_ms == self.state_time_ms:
            self.step_setpoint = sp
            self.stats.setpoints_echoed += 1
        if not self.autopilot.flying_offboard:
            self.stats.setpoints_ignored += 1

    # -- commands ----------------------------------------------------------------------------
    def _set_mode(self, base_mode: float, custom_mode: int) -> CommandResult:
        if not int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return CommandResult(DENIED, "Mode change refused: only PX4 custom modes (base_mode bit 1) are supported")
        return self.autopilot.set_mode(px4.mode_of(custom_mode), self.clock_ms(), px4.mode_name(custom_mode))

    def _on_command(self, msg, is_int: bool) -> CommandResult:
        ap, now_ms = self.autopilot, self.clock_ms()
        cmd = int(msg.command)
        p1, p2, p3, p4 = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
        if is_int:  # x, y: latitude and longitude * 1e7; z: altitude
            lat, lon, alt = msg.x * 1e-7, msg.y * 1e-7, float(msg.z)
            frame = int(msg.frame)
        else:
            lat, lon, alt = float(msg.param5), float(msg.param6), float(msg.param7)
            frame = mavlink.MAV_FRAME_GLOBAL
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = math.isfinite(p2) and round(p2) == px4.ARM_DISARM_FORCE_MAGIC
            if p1 == 1.0:
                return ap.arm(force, now_ms)
            if p1 == 0.0:
                return ap.disarm(force, now_ms)
            return CommandResult(UNSUPPORTED, f"Unsupported ARM_DISARM param: {p1:.3f}")
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            return self._set_mode(p1, px4.encode_custom_mode(int(p2), int(p3)) if math.isfinite(p2 + p3) else 0)
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            return ap.takeoff(alt, p4, now_ms)
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            return ap.land(p4)
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.return_to_launch()
        if cmd == mavlink.MAV_CMD_DO_REPOSITION:
            if frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                alt += self.frame.origin.altitude_m + ap.state.home[2]
            change_mode = math.isfinite(p2) and int(p2) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
            return ap.reposition(lat, lon, alt, p4, p1, bool(change_mode))
        if cmd == mavlink.MAV_CMD_MISSION_START:
            if math.isfinite(p1) and 0 < p1 < 65536 and not ap.navigator.set_current(int(p1)):
                return CommandResult(DENIED, f"Mission item {int(p1)} does not exist")
            return ap.set_mode(px4.MISSION, now_ms)
        if cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            return self._set_mission_current(int(p1) if math.isfinite(p1) and abs(p1) < 65536 else -1)
        if cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if not (math.isfinite(p2) and p2 > 0):
                return CommandResult(DENIED, "DO_CHANGE_SPEED needs a positive speed (param2)")
            ap.navigator.cruise_mps = p2
            return CommandResult(ACCEPTED)
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return CommandResult(ACCEPTED if math.isfinite(p1) and self._can_send(int(p1)) else DENIED)
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return CommandResult(ACCEPTED if p1 == 1 else DENIED)
        if cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            return CommandResult(ACCEPTED)
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not (math.isfinite(p1) and math.isfinite(p2)):
                return CommandResult(DENIED, "SET_MESSAGE_INTERVAL needs a message id and an interval (us)")
            return self._set_interval(int(p1), p2)
        if cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            return CommandResult(ACCEPTED)
        return CommandResult(UNSUPPORTED)

    def _set_interval(self, msg_id: int, interval_us: float) -> CommandResult:
        if msg_id not in self.streams:
            return CommandResult(DENIED, f"No stream of message {msg_id} on this vehicle")
        stream = self.streams[msg_id]
        if interval_us < 0:
            stream.interval_s = None
        elif interval_us == 0:
            hz = self._default_hz[msg_id]
            stream.interval_s = 1.0 / hz if hz > 0 else None
        else:
            stream.interval_s = interval_us * 1e-6
        stream.next_due_s = 0.0
        self._forget_due()
        return CommandResult(ACCEPTED)

    def _after_ack(self, msg, result: int) -> None:
        """Messages a command asked for go out after its COMMAND_ACK, as PX4 sends them."""
        if result != ACCEPTED:
            return
        cmd = int(msg.command)
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            self.send_message(int(msg.param1))
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.send_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        elif cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            self.send_message(_ID["HOME_POSITION"])
        elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL and math.isfinite(msg.param1):
            msg_id = int(msg.param1)
            stream = self.streams.get(msg_id)
            interval_us = 0 if stream is None else (-1 if stream.interval_s is None else round(stream.interval_s * 1e6))
            self._send(self.mav.message_interval_encode(msg_id, interval_us))

    # -- parameters (src/modules/mavlink/mavlink_parameters.cpp) ------------------------------------
    def _on_param(self, msg, kind: str) -> None:
        params = self.params
        if kind == "PARAM_REQUEST_LIST":
            for name in params.names:
                self._send_param(name)
        elif kind == "PARAM_REQUEST_READ":
            if 0 <= msg.param_index < len(params.names):
                self._send_param(params.names[msg.param_index])
                return
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
            if name in params:
                self._send_param(name)
            else:  # PX4 sends no PARAM_VALUE for a name it does not have: the client's read times out
                self.say(mavlink.MAV_SEVERITY_INFO, f"[pm] unknown param: {name}")
        elif kind == "PARAM_SET":
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
            if name not in params:
                self.say(mavlink.MAV_SEVERITY_INFO, f"[pm] unknown param: {name}")
                return
            value = float(_int_of_float(msg.param_value)) if msg.param_type == mavlink.MAV_PARAM_TYPE_INT32 else msg.param_value
            refused = params.set(name, value)
            if refused:
                self.say(mavlink.MAV_SEVERITY_WARNING, f"[pm] {refused}")
            self._send_param(name)  # the new value, or the unchanged one: the protocol's answer either way

    def _send_param(self, name: str) -> None:
        params = self.params
        value = params[name]
        if params.kind(name) == "int":
            kind, field = mavlink.MAV_PARAM_TYPE_INT32, _float_of_int(int(value))
        else:
            kind, field = mavlink.MAV_PARAM_TYPE_REAL32, float(value)
        self._send(self.mav.param_value_encode(name.encode(), field, kind, len(params.names), params.index(name)))

    # -- sending -----------------------------------------------------------------------------
    def _send(self, msg) -> None:
        self.mav.send(msg)

    def _can_send(self, msg_id: int) -> bool:
        return msg_id in self.streams or msg_id in _ON_REQUEST

    def send_message(self, msg_id: int) -> None:
        """Send one message now (a stream's tick or a request)."""
        sender = self._senders.get(msg_id)
        if sender is not None:
            sender()

    def _heartbeat(self) -> None:
        ap = self.autopilot
        base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _BASE_MODE_AUTO
        if ap.armed:
            base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_ACTIVE if ap.armed else mavlink.MAV_STATE_STANDBY
        self._send(self.mav.heartbeat_encode(int(self.params["MAV_TYPE"]), px4.MAV_AUTOPILOT_PX4, base_mode,
                                             ap.mode.custom_mode, status))  # fmt: skip

    def _sys_status(self) -> None:
        self._send(self.mav.sys_status_encode(SENSORS, SENSORS, SENSORS, 100, 16_200, -1, 100, 0, 0, 0, 0, 0, 0))

    def _extended_sys_state(self) -> None:
        self._send(self.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, self.autopilot.landed_state()))

    def _attitude(self) -> None:
        s = self.autopilot.state  # level (a sphere), facing its heading
        self._send(self.mav.attitude_encode(self.clock_ms(), 0.0, 0.0, s.yaw_rad, 0.0, 0.0, s.yaw_rate_rad_s))

    def _attitude_quaternion(self) -> None:
        s = self.autopilot.state
        half = s.yaw_rad / 2
        self._send(self.mav.attitude_quaternion_encode(self.clock_ms(), math.cos(half), 0.0, 0.0, math.sin(half), 0.0, 0.0,
                                                       s.yaw_rate_rad_s))  # fmt: skip

    def _global_position_int(self) -> None:
        _, _, (lat, lon, alt), v_cm = self._state_fields()
        relative_mm = round((float(self._position[2]) - float(self.autopilot.state.home[2])) * 1000)
        heading = round(math.degrees(self.autopilot.state.yaw_rad) * 100) % 36000
        self._send(self.mav.global_position_int_encode(self.clock_ms(), round(lat * 1e7), round(lon * 1e7),
                                                       round(alt * 1000), relative_mm, *v_cm, heading))  # fmt: skip

    def _gps_raw_int(self) -> None:
        _, v, (lat, lon, alt), _ = self._state_fields()
        ground_cm_s = round(math.hypot(v[0], v[1]) * 100)
        cog = round(math.degrees(math.atan2(v[1], v[0])) * 100) % 36000 if ground_cm_s else 65535
        self._send(self.mav.gps_raw_int_encode(self.clock_ms() * 1000, mavlink.GPS_FIX_TYPE_3D_FIX, round(lat * 1e7),
                                               round(lon * 1e7), round(alt * 1000), 70, 100, ground_cm_s, cog, 16))  # fmt: skip

    def _local_position_ned(self) -> None:
        t = self.clock_ms()
        if t != self.state_time_ms:
            self.step_setpoint = None  # a new state asks for a new echo
        self.state_time_ms = t
        ned, v, _, _ = self._state_fields()
        self._send(self.mav.local_position_ned_encode(t, *ned, *v))
        self._writer.state_written(t)

    def state_left(self, time_boot_ms: int) -> None:
        """The datagram with the LOCAL_POSITION_NED of ``time_boot_ms`` has just been sent: its latency starts now
        (the first time that state is sent)."""
        if time_boot_ms not in self._state_sent_s:
            self._state_sent_s[time_boot_ms] = time.time()
            if len(self._state_sent_s) > 512:  # forget states nobody answered
                del self._state_sent_s[next(iter(self._state_sent_s))]

    def _odometry(self) -> None:
        s = self.autopilot.state
        ned, v, _, _ = self._state_fields()
        c, si = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
        v_body = (c * v[0] + si * v[1], -si * v[0] + c * v[1], v[2])  # PX4 sends the velocity in the body frame
        half = s.yaw_rad / 2
        unknown = [math.nan] + [0.0] * 20
        self._send(self.mav.odometry_encode(self.clock_ms() * 1000, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                                            *ned, (math.cos(half), 0.0, 0.0, math.sin(half)), *v_body, 0.0, 0.0,
                                            s.yaw_rate_rad_s, unknown, unknown, 0, mavlink.MAV_ESTIMATOR_TYPE_NAIVE))  # fmt: skip

    def _battery_status(self) -> None:
        cells = [BATTERY_CELL_MV] * 4 + [65535] * 6
        self._send(self.mav.battery_status_encode(0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767,
                                                  cells, -1, -1, -1, 100, 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK))  # fmt: skip

    def _home_position(self) -> None:
        home = self.autopilot.state.home
        lat, lon, alt = self.frame.origin.global_from_world(home)
        ned = world_position_to_local_ned(home, self.origin_ned)
        self._send(self.mav.home_position_encode(round(lat * 1e7), round(lon * 1e7), round(alt * 1000), *ned.tolist(),
                                                 (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, self.clock_ms() * 1000))  # fmt: skip

    def _gps_global_origin(self) -> None:
        o = self.frame.origin
        self._send(self.mav.gps_global_origin_encode(round(o.latitude_deg * 1e7), round(o.longitude_deg * 1e7),
                                                     round(o.altitude_m * 1000)))  # fmt: skip

    def _autopilot_version(self) -> None:
        uid = 0x5357_4E00 + self.system_id  # "SWN" + system id: unique per vehicle
        self._send(self.mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                     0, 0, uid))  # fmt: skip

    def _timesync_request(self) -> None:  # PX4's onboard link asks its peer for the time (tc1 = 0)
        self._send(self.mav.timesync_encode(0, self.clock_ms() * 1_000_000))

    def _mission_current(self) -> None:
        nav = self.autopilot.navigator
        total = len(self.mission.items)
        self._send(self.mav.mission_current_encode(nav.current_seq if total else 0, total, nav.mission_state))

    def send_state(self) -> None:
        """The step messages that are on, now, in one datagram (lockstep: after each step). LOCAL_POSITION_NED goes last."""
        self._writer.begin()
        for msg_id in STEP_MESSAGES:
            if self.streams[msg_id].interval_s is not None:
                self.send_message(msg_id)
        self._writer.flush()

    def send_state_due(self, now_s: float) -> None:
        """Send the step messages whose tick is due, together, LOCAL_POSITION_NED last: what a swarm host sends every
        vehicle first, so that a round of states leaves before the rest of the streams (send_due sends them)."""
        if now_s < self.next_state_due_s():
            return
        self._writer.begin()
        for msg_id in STEP_MESSAGES:
            stream = self.streams[msg_id]
            if stream.interval_s is not None and now_s >= stream.next_due_s:
                self._send_stream(msg_id, stream, now_s)
        self._writer.flush()
        self._forget_due()

    def _send_stream(self, msg_id: int, stream: _Stream, now_s: float) -> None:
        self.send_message(msg_id)
        stream.next_due_s += stream.interval_s
        if stream.next_due_s <= now_s:  # late (or first tick): restart the schedule, no burst
            stream.next_due_s = next_phase_s(now_s, stream.interval_s)

    def send_due(self, now_s: float, *, state_messages: bool) -> None:
        """Send the streams whose tick is due, together (the step messages only if state_messages); MISSION_CURRENT
        every second while there is a mission (PX4's mission manager)."""
        if now_s < self.next_due_s(state_messages=state_messages):
            return
        self._writer.begin()
        for msg_id, stream in self.streams.items():
            if stream.interval_s is None or now_s < stream.next_due_s:
                continue
            if not state_messages and msg_id in STEP_MESSAGES:
                continue
            self._send_stream(msg_id, stream, now_s)
        if self.mission.items and now_s >= self._mission_current_due_s:
            self._mission_current_due_s = now_s + 1.0
            self.send_message(mavlink.MAVLINK_MSG_ID_MISSION_CURRENT)
        self._writer.flush()
        self.mission.tick(now_s)
        self._forget_due()

    def next_state_due_s(self) -> float:
        """When the next step message is due (what send_state_due sends)."""
        self.next_due_s(state_messages=True)
        return self._due_step_s

    def next_due_s(self, *, state_messages: bool) -> float:
        if self._due_s == -math.inf:
            due = without_step = step = math.inf
            for msg_id, stream in self.streams.items():
                if stream.interval_s is not None:
                    due = min(due, stream.next_due_s)
                    if msg_id not in STEP_MESSAGES:
                        without_step = min(without_step, stream.next_due_s)
                    else:
                        step = min(step, stream.next_due_s)
            self._due_step_s = step
            others = [self._mission_current_due_s] if self.mission.items else []
            mission_due = self.mission.next_due_s()
            if mission_due is not None:
                others.append(mission_due)
            self._due_s, self._due_without_step_s = min([due, *others]), min([without_step, *others])
        return self._due_s if state_messages else self._due_without_step_s

    def _forget_due(self) -> None:
        self._due_s = self._due_without_step_s = -math.inf
