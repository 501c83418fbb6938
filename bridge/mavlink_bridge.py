"""The per-vehicle MAVLink <-> Zenoh bridge: telemetry out, acceleration setpoints in, the flight, link state.

One bridge owns one vehicle's MAVLink link (bridge/mavlink_link.py) and one Zenoh session. Everything
MAVLink happens on the bridge's own loop (one thread, ``select`` with the next deadline as timeout, so
an idle bridge sleeps); the Zenoh setpoint callback (the setpoint intake) only checks and queues the payload and
wakes the loop. The
flight (arm, take off, OFFBOARD, HOLD, land) is bridge/flight.py's state machine; every setpoint is put
inside the operator's limits (runtime/limits.py) before it becomes MAVLink; PX4's contract is bridge/px4.py.

Keys (``swarmnav/<swarm>/<vehicle>/...``, wire.py has the payloads):
    telemetry        out: one Telemetry per LOCAL_POSITION_NED (congestion control DROP, express)
    setpoint         in:  Setpoint -> SET_POSITION_TARGET_LOCAL_NED, acceleration only (type_mask 3135), once its
                          encoding, its vehicle and the replay filter (runtime/replay.py) let it through
    state            out: LinkState at 2 Hz and on every change (congestion control BLOCK)
    alive            liveliness token, held while the vehicle's heartbeat is fresh
    bridge_counters  out: JSON counters every second

See docs/BRIDGE.md for running it against PX4 SITL and for the choices made here.
"""

from __future__ import annotations

import collections
import json
import math
import select
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from swarmnav.bridge import px4
from swarmnav.bridge.flight import Command, Flight, FlightState
from swarmnav.bridge.frames import local_ned_to_world_position, ned_to_world, world_to_ned
from swarmnav.bridge.loop_thread import LoopThread
from swarmnav.bridge.mavlink_link import (
    AUTOPILOT_COMPONENT_ID,
    DEFAULT_BIND_HOST,
    VehicleLink,
    dialect,
    to_pymavlink_connection,
)
from swarmnav.runtime import wire
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.limits import VehicleLimits, enforce_acceleration, enforce_envelope
from swarmnav.runtime.replay import SetpointFilter
from swarmnav.runtime.stopping import stop_on_signals
from swarmnav.runtime.zenoh_session import open_session

TYPE_MASK_ACCELERATION = px4.TYPE_MASK_ACCELERATION  # 0x0C3F: ignore position, velocity, yaw, yaw rate; use afx, afy, afz
MIN_SETPOINT_RATE_HZ = 10.0
HEARTBEAT_TIMEOUT_S = 3.0  # no HEARTBEAT for this long: link down
SETPOINT_MAX_AGE_S = 1.0  # an older setpoint is not re-streamed: the vehicle's offboard-loss failsafe takes over
RUNTIME_SILENCE_S = 0.3  # in OFFBOARD with no new setpoint this long (3 runtime ticks): command HOLD
# Both ages above are the smaller of wall time and the vehicle's own clock (time_boot_ms of LOCAL_POSITION_NED)
# since the setpoint arrived, as PX4 measures COM_OF_LOSS_T: in lockstep simulation the vehicle's clock stops
# while the world waits for the runtime, and a slow runtime round is not a silent runtime. The vehicle's clock
# counts only while its LOCAL_POSITION_NED keeps coming (a waiting lockstep vehicle re-sends its state every
# 0.5 s): a vehicle whose telemetry stopped has no clock we can see, and wall time alone decides.
VEHICLE_CLOCK_FRESH_S = 1.0
# time_boot_ms of the priming setpoints (sent only to enter OFFBOARD): they answer no telemetry, so they must not
# echo any real time_boot_ms (a lockstep vehicle would take one for the answer to its state); 49.7 days of uptime
PRIMING_T_BOOT_MS = 0xFFFFFFFF
ENVELOPE_LOOKAHEAD_S = 0.1  # the limits' geofence brakes so that the vehicle can stop within this control period
STREAM_CHECK_S = 2.0  # after the streams were requested, how long to measure that they arrive
STREAM_SHORT_FRACTION = 0.5  # a stream arriving at less than this share of its requested rate is reported
STATE_PERIOD_S = 0.5
COUNTERS_PERIOD_S = 1.0
OWN_HEARTBEAT_PERIOD_S = 1.0
LAND_ON_EXIT_WAIT_S = 2.5  # how long a stopping bridge waits for its LAND to be acknowledged
ON_EXIT = ("land", "hold")
_BEFORE_STREAMS = (FlightState.WAITING_FOR_VEHICLE, FlightState.CONFIGURING_STREAMS, FlightState.REFUSED)
_WARN_EVERY_S = 5.0

COUNTER_NAMES = (
    "telemetry_published", "setpoints_received", "setpoints_rejected", "setpoints_sent", "mavlink_bad_data",
    "mavlink_wrong_system", "mavlink_other_component", "telemetry_rejected", "commands_acked", "commands_failed",
    "heartbeat_losses", "setpoints_clamped", "setpoints_speed_limited", "setpoints_fenced", "setpoints_braked",
    "streams_short", "streams_refused", "holds_commanded", "offboard_reentries", "holds_respected",
    "link_loss_resumes", "link_loss_holds_kept", "disarms_respected", "landings_commanded",
    "mavlink_other_endpoint", "mavlink_before_heartbeat", "mavlink1_rejected", "mavlink_unsigned_rejected",
    "mavlink_signature_rejected", "setpoints_wrong_encoding", "setpoints_wrong_vehicle", "setpoints_replayed",
    "setpoints_stale", "setpoints_future", "setpoints_sender_restarts",
)  # fmt: skip


# What _handle_message acts on (a kind handled there belongs here too): the link skips every other message unparsed
# (bridge/mavlink_link.py), about half of what a PX4 onboard link streams.
READ_MESSAGES = frozenset(getattr(dialect, f"MAVLINK_MSG_ID_{name}") for name in (
    "LOCAL_POSITION_NED", "HEARTBEAT", "ATTITUDE", "GLOBAL_POSITION_INT", "SYS_STATUS", "EXTENDED_SYS_STATE",
    "COMMAND_ACK", "STATUSTEXT", "TIMESYNC",
))  # fmt: skip


def is_offboard(custom_mode: int) -> bool:
    """PX4 custom_mode = main_mode << 16 | sub_mode << 24; OFFBOARD is main mode 6."""
    return px4.is_offboard(custom_mode)


def _print_to_stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


class MavlinkBridge(LoopThread):
    """Bridge one vehicle (MAVLink system id ``vehicle``) to the swarm's Zenoh keys.

    The constructor validates its arguments and opens the MAVLink link and the Zenoh session (raising
    SwarmnavError with the reason); ``run()`` loops until ``stop()`` or ``duration_s`` and then closes
    everything; ``start()`` runs it in a background thread, ``join()`` waits for it (bridge/loop_thread.py). ``limits`` is the
    operator's envelope (runtime/limits.py), enforced on every setpoint before it becomes MAVLink. ``keys`` (a
    `swarmnav keys init` folder) makes the bridge the node bridge-<vehicle> on Zenoh and signs its MAVLink with the
    vehicle link's key; ``mavlink_bind`` is where a UDP link listens when ``mavlink`` names no host (loopback);
    ``accept_mavlink1`` reads MAVLink 1 frames too (refused and counted otherwise).

    ``session`` and ``wake`` are for a host serving many vehicles (bridge/host_bridge.py): the bridge declares its
    keys on that Zenoh session (opened, and closed, by the host, as its node) and its setpoint intake calls ``wake``
    instead of waking a loop of its own; the host's loop then calls ``service`` and ``next_deadline``.
    """

    def __init__(self, vehicle: int, mavlink: str | None = None, swarm: str = "swarm0", zenoh_config=None,
                 zenoh_port: int | None = None, setpoint_rate_hz: float = 20.0, origin_ned=(0.0, 0.0, 0.0),
                 arm_and_offboard: bool = True, log: Callable[[str], None] | None = None,
                 limits: VehicleLimits | None = None, resume_after_link_loss: bool = False,
                 telemetry_rate_hz: float = 50.0, on_exit: str = "land", keys=None, mavlink_bind: str = DEFAULT_BIND_HOST,
                 accept_mavlink1: bool = False, session=None, wake: Callable[[], None] | None = None) -> None:  # fmt: skip
        if isinstance(vehicle, bool) or not isinstance(vehicle, int) or not 1 <= vehicle <= 254:
            raise SwarmnavError(f"vehicle {vehicle!r}: a MAVLink system id is an integer from 1 to 254")
        if not (math.isfinite(setpoint_rate_hz) and setpoint_rate_hz >= MIN_SETPOINT_RATE_HZ):
            raise SwarmnavError(f"setpoint rate {setpoint_rate_hz} Hz: PX4 offboard needs a steady stream, "
                                f"use at least {MIN_SETPOINT_RATE_HZ:g} Hz")  # fmt: skip
        if not (math.isfinite(telemetry_rate_hz) and 1.0 <= telemetry_rate_hz <= 250.0):
            raise SwarmnavError(f"telemetry rate {telemetry_rate_hz} Hz: ask for 1 to 250 Hz of LOCAL_POSITION_NED")
        if on_exit not in ON_EXIT:
            raise SwarmnavError(f"on exit {on_exit!r}: choose land or hold")
        try:
            origin_ned = tuple(float(x) for x in origin_ned)
        except (TypeError, ValueError):
            origin_ned = ()
        if len(origin_ned) != 3 or not all(math.isfinite(x) for x in origin_ned):
            raise SwarmnavError(f"origin_ned {origin_ned}: expected three finite numbers (north, east, down in m)")
        if not swarm or any(c in swarm for c in "/*$?#"):
            raise SwarmnavError(f"swarm {swarm!r}: a swarm name is one Zenoh key segment (no / * $ ? #)")
        self.vehicle = vehicle
        self.thread_name = f"bridge {vehicle}"
        self.swarm = swarm
        node, signing_key = None, None
        if keys is not None:  # the swarm's keys (runtime/keys.py): join as bridge-<vehicle>, docs/SECURITY.md
            from swarmnav.runtime.keys import SwarmKeys, bridge_node

            keys, node = SwarmKeys.load(keys), bridge_node(vehicle)
            keys.check_swarm(swarm)
            if session is None:  # on a host's session the host is the node (its own, checked there)
                keys.node_dir(node)
            signing_key = keys.signing_key(vehicle)
        self.signed = signing_key is not None
        if self.signed and accept_mavlink1:
            raise SwarmnavError("--accept-mavlink1 with --keys: MAVLink 1 frames cannot be signed, so a signed link "
                                "refuses them anyway; leave one out")  # fmt: skip
        self.origin_ned = origin_ned
        self.setpoint_period_s = 1.0 / setpoint_rate_hz
        self.arm_and_offboard = arm_and_offboard
        self.limits = limits or VehicleLimits()
        self.on_exit = on_exit
        self.connection = to_pymavlink_connection(mavlink, vehicle, mavlink_bind)
        self._log_line = log or _print_to_stderr

        self._counters = dict.fromkeys(COUNTER_NAMES, 0)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.error: BaseException | None = None
        # The streams the runtime's telemetry is made of, at the rates it needs (SET_MESSAGE_INTERVAL).
        self._stream_requests = [
            ("LOCAL_POSITION_NED", dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED, telemetry_rate_hz),
            ("ATTITUDE", dialect.MAVLINK_MSG_ID_ATTITUDE, telemetry_rate_hz),
            ("GLOBAL_POSITION_INT", dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, min(10.0, telemetry_rate_hz)),
            ("EXTENDED_SYS_STATE", dialect.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
            ("SYS_STATUS", dialect.MAVLINK_MSG_ID_SYS_STATUS, 1.0),
        ]
        self.flight = Flight(fly=arm_and_offboard, resume_after_link_loss=resume_after_link_loss,
                             stream_requests=self._stream_requests, send_command=self._send_command, log=self._log)  # fmt: skip
        # vehicle state, from its messages
        self._first_heartbeat_at: float | None = None
        self._last_heartbeat_at: float | None = None
        self._link_up = False
        self._armed = False
        self._custom_mode = 0
        self._attitude = (0.0, 0.0, 0.0)
        self._landed_state = 0
        self._battery_pct = -1
        self._global = (0, 0, 0)
        self._position: np.ndarray | None = None  # world frame, from the latest valid LOCAL_POSITION_NED
        self._velocity: np.ndarray | None = None
        self._telemetry_seq = 0
        self._published_state: tuple | None = None
        self._statustext_chunks: dict[int, list[str]] = {}
        # the streams' arrival, checked once after they were requested
        self._arrivals: collections.Counter[int] = collections.Counter()
        self._stream_check_at: float | None = None
        self._streams_checked = False
        # setpoints
        # What the setpoint intake (the Zenoh callback) let through, or why it refused it (wire.WireError)
        self._inbox: collections.deque[wire.Setpoint | wire.WireError] = collections.deque(maxlen=1024)
        self._replay_filter = SetpointFilter()
        self._intake_counters = {"setpoints_wrong_encoding": 0, "setpoints_wrong_vehicle": 0}  # the intake's thread only
        self._latest_setpoint: wire.Setpoint | None = None
        self._latest_setpoint_at = -math.inf
        self._vehicle_ms: int | None = None  # the vehicle's clock: time_boot_ms of its latest LOCAL_POSITION_NED
        self._vehicle_ms_at = -math.inf  # when that arrived (wall)
        self._latest_setpoint_vehicle_ms: int | None = None  # that clock when the latest setpoint arrived
        self._brake_instead = False  # the runtime sent a setpoint that failed validation: brake until a valid one
        self._streaming_fresh = False
        self._offboard_since: tuple[float, int | None] | None = None  # entering OFFBOARD restarts the silence clock
        self._warned_at: dict[str, float] = {}

        # The Zenoh callback wakes the loop through this pair (or the host's ``wake``), so it exists before the
        # subscriber does.
        self._host_wake = wake
        self._wake_r = self._wake_w = None
        if wake is None:
            self._wake_r, self._wake_w = socket.socketpair()
            self._wake_r.setblocking(False)
            self._wake_w.setblocking(False)
        self._link: VehicleLink | None = None
        self._own_session = session is None
        self._session = session
        try:
            self._link = VehicleLink(self.connection, vehicle, signing_key=signing_key, accept_mavlink1=accept_mavlink1,
                                     read_messages=READ_MESSAGES)  # fmt: skip
            self._open_zenoh(zenoh_config, zenoh_port, keys, node)
        except BaseException:
            for opened in (self._session if self._own_session else None, self._link, self._wake_r, self._wake_w):
                if opened is not None:
                    opened.close()
            raise

    def _open_zenoh(self, zenoh_config, zenoh_port, keys=None, node=None) -> None:
        if self._own_session:
            self._session = open_session(zenoh_config, zenoh_port, keys=keys, node=node)
        k = lambda topic: wire.key(self.swarm, self.vehicle, topic)  # noqa: E731
        self.alive_key = k("alive")
        # Telemetry: DROP, because a fresher record is always on its way and a slow subscriber must not stall
        # the loop that forwards setpoints; express, because batching would only add latency at 50 Hz.
        self._telemetry_pub = self._session.declare_publisher(
            k("telemetry"), congestion_control=zenoh.CongestionControl.DROP, express=True, encoding=wire.ENCODING_TELEMETRY
        )
        # State is rare and a lost "link down" matters: BLOCK. Counters are diagnostics: DROP.
        self._state_pub = self._session.declare_publisher(
            k("state"), congestion_control=zenoh.CongestionControl.BLOCK, encoding=wire.ENCODING_STATE
        )
        self._counters_pub = self._session.declare_publisher(
            k("bridge_counters"), congestion_control=zenoh.CongestionControl.DROP, encoding=wire.ENCODING_COUNTERS
        )
        self._token = None
        self._setpoint_sub = self._session.declare_subscriber(k("setpoint"), self._on_setpoint_sample)

    # -- public --------------------------------------------------------------------------------
    @property
    def counters(self) -> dict[str, int]:
        counters = dict(self._counters)
        counters["mavlink_bad_data"] = self._link.bad_data
        counters["mavlink_wrong_system"] = self._link.wrong_system
        counters["mavlink_other_component"] = self._link.other_component
        counters["mavlink_other_endpoint"] = self._link.other_endpoint
        counters["mavlink_before_heartbeat"] = self._link.before_heartbeat
        counters["mavlink1_rejected"] = self._link.mavlink1
        counters["mavlink_unsigned_rejected"] = self._link.unsigned
        counters["mavlink_signature_rejected"] = self._link.bad_signature
        counters.update(self._intake_counters)
        f = self._replay_filter.counters
        counters.update(setpoints_replayed=f.replayed, setpoints_stale=f.stale, setpoints_future=f.future,
                        setpoints_sender_restarts=f.sender_restarts)  # fmt: skip
        counters["commands_acked"] = self.flight.commands_acked
        counters["commands_failed"] = self.flight.commands_failed
        counters["streams_refused"] = len(self.flight.streams_refused)
        counters.update(self.flight.decisions)
        return counters

    def report(self) -> dict:
        """The counters, with the flight's state and its transitions (what the bridge prints and publishes)."""
        return {**self.counters, "flight": {"state": self.flight.state.value, "transitions": dict(self.flight.transitions)}}

    @property
    def mavlink_address(self) -> tuple | None:
        """The (host, port) the bridge's UDP link is bound to (None for other links)."""
        return self._link.local_address

    def state(self) -> wire.LinkState:
        now = time.monotonic()
        age_ms = 0xFFFFFFFF if self._last_heartbeat_at is None else int((now - self._last_heartbeat_at) * 1000)
        return wire.LinkState(
            vehicle=self.vehicle, t_wall_ns=time.time_ns(), link_up=self._link_up, armed=self._armed,
            custom_mode=self._custom_mode, heartbeat_age_ms=age_ms, offboard=is_offboard(self._custom_mode),
        )  # fmt: skip

    def stop(self) -> None:
        """Ask the loop to finish (thread- and signal-safe); it closes everything on its way out."""
        self._stop.set()
        self._wake()

    def run(self, duration_s: float | None = None) -> dict[str, int]:
        """Bridge until ``stop()`` (or SIGINT/SIGTERM in run_bridge) or ``duration_s``; returns the counters."""
        if self._closed:
            raise SwarmnavError(f"bridge {self.vehicle} is closed: make a new MavlinkBridge to run again")
        if self._wake_r is None:
            raise SwarmnavError(f"bridge {self.vehicle} runs on its host's loop (bridge/host_bridge.py), not its own")
        end = math.inf if duration_s is None else time.monotonic() + duration_s
        self.begin()
        try:
            while not self._stop.is_set() and time.monotonic() < end:
                self._loop_once(end)
                self.check_refused()
            if self.begin_stop():
                deadline = time.monotonic() + LAND_ON_EXIT_WAIT_S
                while time.monotonic() < deadline and not self.stopped_flying():
                    self._loop_once(deadline)
        finally:
            self.close()
        return self.counters

    # -- the loop, in pieces a host serving many vehicles calls too (bridge/host_bridge.py) -----
    def begin(self) -> None:
        """Start the timers: the loop's first pass sends the bridge's own HEARTBEAT and state at once."""
        now = time.monotonic()
        self._next_state_at = now
        self._next_counters_at = now + COUNTERS_PERIOD_S
        self._next_own_heartbeat_at = now
        self._next_stream_at = now

    def check_refused(self) -> None:
        if self.flight.refused:
            raise SwarmnavError(f"vehicle {self.vehicle} is not a PX4 autopilot (HEARTBEAT autopilot "
                                f"{self.flight.vehicle.autopilot}); the bridge flies PX4 only and stopped "
                                "without commanding it")  # fmt: skip

    def begin_stop(self) -> bool:
        """The bridge is stopping: True when it commanded a landing and should keep serving until it is down."""
        return self.flight.on_stop(self.on_exit == "land", time.monotonic())

    def stopped_flying(self) -> bool:
        """After `begin_stop`: landed (or nothing left to wait for)."""
        return self.flight.stop_after_landing or not self._link_up

    def link_fileno(self) -> int:
        return self._link.fileno()

    def has_setpoints(self) -> bool:
        return bool(self._inbox)

    def next_deadline(self, now: float) -> float:
        """When the loop must next run this bridge's timers (monotonic seconds)."""
        return self._next_deadline(now)

    def service(self, link_readable: bool, now: float) -> None:
        """One pass: the queued setpoints, what the link has (if ``link_readable``), the timers."""
        self._handle_setpoints(now)
        if link_readable:
            for message in self._link.receive():
                try:
                    self._handle_message(message, now)
                except Exception as exc:  # one odd message must not take the bridge down
                    self._warn_throttled("message", f"{message.get_type()} not handled: {exc!r}", now)
        self._on_timers(time.monotonic())

    def _loop_once(self, end: float) -> None:
        now = time.monotonic()
        timeout = max(0.0, min(self._next_deadline(now), end) - now)
        link_fd, wake_fd = self._link.fileno(), self._wake_r.fileno()
        readable, _, _ = select.select([link_fd, wake_fd], [], [], timeout)
        if wake_fd in readable:
            self._drain_wake()
        self.service(link_fd in readable, time.monotonic())

    def close(self) -> None:
        """Undeclare everything, close the session and the link (idempotent; run() does it on exit)."""
        if self._closed:
            return
        self._closed = True
        steps = (
            self._setpoint_sub.undeclare,
            self._drop_token,
            lambda: self._publish_state(link_up=False),  # consumers: this bridge no longer reaches the vehicle
            self._publish_counters,
            self._telemetry_pub.undeclare,
            self._state_pub.undeclare,
            self._counters_pub.undeclare,
            self._session.close if self._own_session else None,
            self._link.close,
            self._wake_r.close if self._wake_r is not None else None,
            self._wake_w.close if self._wake_w is not None else None,
        )
        for step in steps:
            if step is None:
                continue
            try:
                step()
            except Exception as exc:  # keep closing the rest
                self._log(f"while closing: {exc}")

    # -- the loop's pieces ---------------------------------------------------------------------
    def _log(self, message: str) -> None:
        self._log_line(f"bridge {self.vehicle}: {message}")

    def _warn_throttled(self, what: str, message: str, now: float) -> None:
        if now - self._warned_at.get(what, -math.inf) >= _WARN_EVERY_S:
            self._warned_at[what] = now
            self._log(message)

    def _wake(self) -> None:
        if self._host_wake is not None:
            self._host_wake()
            return
        try:
            self._wake_w.send(b"\0")
        except OSError:  # full (the loop is already awake) or closed (the bridge is gone)
            pass

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except OSError:
            pass

    def _on_setpoint_sample(self, sample) -> None:
        """The setpoint intake, on Zenoh's thread: the checks the runtime makes of telemetry (the declared encoding,
        the payload, the vehicle it names), then the replay filter (runtime/replay.py: replayed, reordered, stale and
        future-dated setpoints dropped and counted). What passes, or why it failed, is queued for the loop."""
        received_ns = time.time_ns()
        encoding = str(sample.encoding)
        try:
            if not wire.encoding_accepted(encoding, wire.ENCODING_SETPOINT):
                self._intake_counters["setpoints_wrong_encoding"] += 1
                raise wire.WireError(f"a setpoint declaring encoding {encoding!r}, not {wire.ENCODING_SETPOINT!r}")
            setpoint = wire.decode_setpoint(sample.payload.to_bytes())
            if setpoint.vehicle != self.vehicle:
                self._intake_counters["setpoints_wrong_vehicle"] += 1
                raise wire.WireError(f"setpoint for vehicle {setpoint.vehicle} on vehicle {self.vehicle}'s key")
        except wire.WireError as exc:
            self._inbox.append(exc)
        else:
            if not self._replay_filter.accept(setpoint, received_ns):
                return  # a copy of one already flown, or overtaken, or too old: nothing a live runtime sends now
            self._inbox.append(setpoint)
        self._wake()

    def _next_deadline(self, now: float) -> float:
        deadlines = [self._next_state_at, self._next_counters_at, self._next_own_heartbeat_at, self.flight.next_deadline()]
        if self._link_up:
            deadlines.append(self._last_heartbeat_at + HEARTBEAT_TIMEOUT_S)
        if self._setpoint_to_stream(now) is not None or self.flight.state == FlightState.OFFBOARD:
            deadlines.append(self._next_stream_at)
        if self._stream_check_at is not None:
            deadlines.append(self._stream_check_at)
        return min(deadlines)

    def _on_timers(self, now: float) -> None:
        if self._link_up and now - self._last_heartbeat_at > HEARTBEAT_TIMEOUT_S:
            self._on_link_down(now)
        before = self.flight.state
        self.flight.tick(now, telemetry_seen=self._vehicle_ms is not None, link_up=self._link_up)
        self._after_flight_change(before, now)
        if not self._streams_checked and self.flight.state not in _BEFORE_STREAMS:
            self._streams_checked = True  # the requests are answered: measure what arrives from now on
            self._arrivals.clear()
            self._stream_check_at = now + STREAM_CHECK_S
        elif self._stream_check_at is not None and now >= self._stream_check_at:
            self._check_streams()
        if now >= self._next_stream_at:
            self._stream(now)
        if now >= self._next_state_at:
            self._publish_state()
        if now >= self._next_counters_at:
            self._next_counters_at = now + COUNTERS_PERIOD_S
            self._publish_counters()
        if now >= self._next_own_heartbeat_at:
            self._next_own_heartbeat_at = now + OWN_HEARTBEAT_PERIOD_S
            self._link.send(self._link.codec.heartbeat_encode(
                dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID, 0, 0, dialect.MAV_STATE_ACTIVE
            ))  # fmt: skip

    def _after_flight_change(self, before: FlightState, now: float) -> None:
        if self.flight.state == FlightState.OFFBOARD and before != FlightState.OFFBOARD:
            self._offboard_since = (now, self._vehicle_ms)  # the silence rule counts from here at the earliest

    def _check_streams(self) -> None:
        """Say which requested streams do not arrive at their rate (once, STREAM_CHECK_S after the request)."""
        self._stream_check_at = None
        short = []
        for name, msg_id, hz in self._stream_requests:
            got_hz = self._arrivals[msg_id] / STREAM_CHECK_S
            if got_hz < STREAM_SHORT_FRACTION * hz:
                short.append(f"{name} {got_hz:.1f} Hz of {hz:g}")
        self._counters["streams_short"] = len(short)
        if short:
            self._log(f"streams below the requested rate (SET_MESSAGE_INTERVAL): {', '.join(short)}")

    def _send_command(self, command: Command) -> None:
        self._link.send(self._link.codec.command_long_encode(
            self.vehicle, AUTOPILOT_COMPONENT_ID, command.command, min(command.attempt, 255), *command.params
        ))  # fmt: skip

    # -- from the vehicle ----------------------------------------------------------------------
    def _handle_message(self, m, now: float) -> None:
        kind = m.get_type()  # every kind handled here is in READ_MESSAGES
        self._arrivals[m.get_msgId()] += 1
        if kind == "LOCAL_POSITION_NED":
            self._publish_telemetry(m, now)
        elif kind == "HEARTBEAT":
            self._on_heartbeat(m, now)
        elif kind == "ATTITUDE":
            attitude = (m.roll, m.pitch, m.yaw)
            if all(math.isfinite(a) and abs(a) <= 10.0 for a in attitude):
                self._attitude = attitude
            else:
                self._counters["telemetry_rejected"] += 1
        elif kind == "GLOBAL_POSITION_INT":
            self._global = (m.lat, m.lon, m.alt)
        elif kind == "SYS_STATUS":
            self._battery_pct = m.battery_remaining
        elif kind == "EXTENDED_SYS_STATE":
            if m.landed_state != self._landed_state:
                self._landed_state = m.landed_state
            self.flight.on_landed_state(m.landed_state)
        elif kind == "COMMAND_ACK":
            if m.target_system in (0, self._link.codec.srcSystem) and m.target_component in (0, self._link.codec.srcComponent):
                result = dialect.enums["MAV_RESULT"].get(m.result)
                before = self.flight.state
                self.flight.on_command_ack(m.command, m.result, result.name if result else f"result {m.result}", now)
                self._after_flight_change(before, now)
        elif kind == "STATUSTEXT":
            self._on_statustext(m)
        elif kind == "TIMESYNC" and m.tc1 == 0:  # PX4 asks its onboard peer for the time: answer as a companion does
            self._link.send(self._link.codec.timesync_encode(time.monotonic_ns(), m.ts1))

    def _on_statustext(self, m) -> None:
        """Log the vehicle's warnings (reassembling MAVLink 2 chunks) and let the flight hear every text."""
        text = m.text if isinstance(m.text, str) else bytes(m.text).decode(errors="replace")
        text = text.rstrip("\x00")
        chunk_id = getattr(m, "id", 0)
        if chunk_id:
            chunks = self._statustext_chunks.setdefault(chunk_id, [])
            chunks.append(text)
            if len(text) >= 50:
                return  # more to come
            text = "".join(self._statustext_chunks.pop(chunk_id))
        self.flight.on_statustext(text)
        if m.severity <= dialect.MAV_SEVERITY_WARNING:
            self._log(f"vehicle says: {text}")

    def _on_heartbeat(self, m, now: float) -> None:
        if m.autopilot == dialect.MAV_AUTOPILOT_INVALID or m.type == dialect.MAV_TYPE_GCS:
            return  # a ground station or companion sharing the system id: not the autopilot's state
        if self._first_heartbeat_at is None:
            self._first_heartbeat_at = now
            self._next_stream_at = now
        self._last_heartbeat_at = now
        self._armed = bool(m.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED)
        self._custom_mode = m.custom_mode
        if not self._link_up:
            self._on_link_up(now)
        before = self.flight.state
        self.flight.on_heartbeat(m.autopilot, self._armed, self._custom_mode, now)
        self._after_flight_change(before, now)
        self._publish_state_if_changed()

    def _on_link_up(self, now: float) -> None:
        self._link_up = True
        self._log(f"link up (HEARTBEAT from system {self.vehicle})")
        try:
            self._token = self._session.liveliness().declare_token(self.alive_key)
        except Exception as exc:
            self._log(f"cannot declare liveliness token {self.alive_key}: {exc}")

    def _on_link_down(self, now: float) -> None:
        self._link_up = False
        self._counters["heartbeat_losses"] += 1
        self._log(f"link down: no HEARTBEAT for {HEARTBEAT_TIMEOUT_S:g} s")
        self._drop_token()
        self.flight.on_link_down(now)
        self._publish_state_if_changed()

    def _drop_token(self) -> None:
        token, self._token = self._token, None
        if token is not None:
            token.undeclare()

    def _publish_telemetry(self, m, now: float) -> None:
        if self._vehicle_ms is not None and m.time_boot_ms < self._vehicle_ms:  # the vehicle rebooted
            self._latest_setpoint_vehicle_ms = None
        self._vehicle_ms, self._vehicle_ms_at = m.time_boot_ms, now
        position = local_ned_to_world_position((m.x, m.y, m.z), self.origin_ned)
        velocity = ned_to_world((m.vx, m.vy, m.vz))
        lat, lon, alt = self._global
        record = wire.Telemetry(
            vehicle=self.vehicle, seq=self._telemetry_seq, t_wall_ns=time.time_ns(), t_boot_ms=m.time_boot_ms,
            position=tuple(float(x) for x in position), velocity=tuple(float(x) for x in velocity),
            attitude_rpy=self._attitude, armed=self._armed, landed_state=self._landed_state,
            custom_mode=self._custom_mode, battery_pct=self._battery_pct, lat_e7=lat, lon_e7=lon, alt_mm=alt,
        )  # fmt: skip
        try:
            payload = wire.encode_telemetry(record)
            wire.decode_telemetry(payload)  # the receiver's own limits: what it would reject is never sent
        except (wire.WireError, struct.error, OverflowError) as exc:
            self._counters["telemetry_rejected"] += 1
            self._warn_throttled("telemetry", f"LOCAL_POSITION_NED rejected: {exc}", now)
            return
        self._position, self._velocity = position, velocity
        self._telemetry_pub.put(payload)
        self._telemetry_seq += 1
        self._counters["telemetry_published"] += 1

    # -- setpoints -----------------------------------------------------------------------------
    def _handle_setpoints(self, now: float) -> None:
        while self._inbox:
            setpoint = self._inbox.popleft()
            if isinstance(setpoint, wire.WireError):
                exc = setpoint
                self._counters["setpoints_rejected"] += 1
                self._warn_throttled("setpoint", f"setpoint rejected: {exc}", now)
                if self._setpoint_age_s(now) <= SETPOINT_MAX_AGE_S:
                    self._brake_instead = True  # a live runtime sent garbage: brake rather than replay its last one
                continue
            self._counters["setpoints_received"] += 1
            self._brake_instead = False
            self._latest_setpoint, self._latest_setpoint_at = setpoint, now
            self._latest_setpoint_vehicle_ms = self._vehicle_ms
            before = self.flight.state
            self.flight.on_runtime_back(now)
            self._after_flight_change(before, now)
            if not self._streaming_fresh:
                self._streaming_fresh = True
                self._log("setpoints arriving: streaming them to the vehicle")
            if self.flight.streaming():
                self._send_setpoint(setpoint)
            self._next_stream_at = now + self.setpoint_period_s

    def _setpoint_age_s(self, now: float) -> float:
        """Time since the latest setpoint arrived: the smaller of wall time and the vehicle's clock."""
        wall = now - self._latest_setpoint_at
        if self._latest_setpoint_vehicle_ms is None or now - self._vehicle_ms_at > VEHICLE_CLOCK_FRESH_S:
            return wall
        return min(wall, (self._vehicle_ms - self._latest_setpoint_vehicle_ms) / 1000.0)

    def _silence_s(self, now: float) -> float:
        """How long the runtime has been silent in OFFBOARD: since its latest setpoint, or since the vehicle entered
        OFFBOARD if that is later (a vehicle handed back in OFFBOARD gets the runtime's first answer's time)."""
        age = self._setpoint_age_s(now)
        if self._offboard_since is not None:
            since_wall, since_ms = self._offboard_since
            entered = now - since_wall
            if since_ms is not None and self._vehicle_ms is not None and now - self._vehicle_ms_at <= VEHICLE_CLOCK_FRESH_S:
                entered = min(entered, (self._vehicle_ms - since_ms) / 1000.0)
            age = min(age, entered)
        return age

    def _setpoint_to_stream(self, now: float) -> wire.Setpoint | None:
        if not self.flight.streaming():
            return None
        if self._setpoint_age_s(now) <= SETPOINT_MAX_AGE_S:
            return self._latest_setpoint
        if self.flight.priming() and self._first_heartbeat_at is not None:
            return wire.Setpoint(self.vehicle, 0, 0, PRIMING_T_BOOT_MS, (math.nan, math.nan, math.nan))  # brake
        return None

    def _stream(self, now: float) -> None:
        self._next_stream_at += self.setpoint_period_s
        if self._next_stream_at < now:  # we were late (a burst, a loaded machine): no catch-up burst
            self._next_stream_at = now + self.setpoint_period_s
        if self.flight.state == FlightState.OFFBOARD and self._silence_s(now) > RUNTIME_SILENCE_S:
            # The runtime went quiet mid-flight: stop replaying its last acceleration and put the vehicle in
            # HOLD now, rather than let it fly on for PX4's offboard-loss timeout.
            before = self.flight.state
            if self.flight.on_runtime_silent(RUNTIME_SILENCE_S, now):
                self._streaming_fresh = False
                self._latest_setpoint_at, self._latest_setpoint_vehicle_ms = -math.inf, None
            self._after_flight_change(before, now)
        elif self._streaming_fresh and self._setpoint_age_s(now) > SETPOINT_MAX_AGE_S:
            self._streaming_fresh = False
            self._log(f"no setpoint for {SETPOINT_MAX_AGE_S:g} s: stopped streaming (the vehicle's failsafe takes over)")
        setpoint = self._setpoint_to_stream(now)
        if setpoint is not None:
            self._send_setpoint(setpoint)

    def _send_setpoint(self, setpoint: wire.Setpoint) -> None:
        """The last hop: every setpoint is put inside the operator's envelope before it becomes MAVLink."""
        priming = setpoint.t_boot_ms == PRIMING_T_BOOT_MS
        wanted = (math.nan, math.nan, math.nan) if self._brake_instead and not priming else setpoint.acceleration
        if self._position is not None:
            result = enforce_envelope(self.limits, self._position, self._velocity, wanted, lookahead_s=ENVELOPE_LOOKAHEAD_S)
            acceleration = result.acceleration
            self._counters["setpoints_braked"] += result.braked and not priming
            self._counters["setpoints_clamped"] += result.clamped
            self._counters["setpoints_speed_limited"] += result.speed_limited
            self._counters["setpoints_fenced"] += result.fenced
        else:  # no state yet to brake or fence against: the acceleration limits alone, nothing if not finite
            a = np.asarray(wanted, dtype=np.float64)
            acceleration, changed = enforce_acceleration(self.limits, a)
            self._counters["setpoints_clamped"] += bool(changed) and bool(np.isfinite(a).all())
            self._counters["setpoints_braked"] += not np.isfinite(a).all() and not priming
        afx, afy, afz = (float(a) for a in world_to_ned(acceleration))
        message = self._link.codec.set_position_target_local_ned_encode(
            setpoint.t_boot_ms, self.vehicle, AUTOPILOT_COMPONENT_ID, dialect.MAV_FRAME_LOCAL_NED, TYPE_MASK_ACCELERATION,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, afx, afy, afz, 0.0, 0.0,
        )  # fmt: skip
        if self._link.send(message):
            self._counters["setpoints_sent"] += 1
            self.flight.setpoint_sent()

    # -- to Zenoh ------------------------------------------------------------------------------
    def _publish_state(self, link_up: bool | None = None) -> None:
        state = self.state()
        if link_up is not None:
            state = wire.LinkState(state.vehicle, state.t_wall_ns, link_up, state.armed, state.custom_mode,
                                   state.heartbeat_age_ms, state.offboard)  # fmt: skip
        self._state_pub.put(wire.encode_state(state))
        self._published_state = (state.link_up, state.armed, state.custom_mode)
        self._next_state_at = time.monotonic() + STATE_PERIOD_S

    def _publish_state_if_changed(self) -> None:
        if (self._link_up, self._armed, self._custom_mode) != self._published_state:
            self._publish_state()

    def _publish_counters(self) -> None:
        self._counters_pub.put(json.dumps(self.report()).encode())


def _loopback_only(connection: str) -> bool:
    """A UDP or TCP link whose host is a loopback address (serial links are their own wire: counted as local)."""
    kind, _, rest = connection.partition(":")
    if kind not in ("udpin", "udpout", "udp", "tcp", "tcpin"):
        return True
    host = rest.rpartition(":")[0]
    return host in ("localhost", "::1") or host.startswith("127.")


def run_bridge(vehicle: int, mavlink: str | None, swarm: str, zenoh_config, zenoh_port, setpoint_rate_hz: float,
               origin_ned: tuple, arm_and_offboard: bool, duration_s: float | None, limits_path: str | None = None,
               resume_after_link_loss: bool = False, telemetry_rate_hz: float = 50.0, on_exit: str = "land",
               keys=None, mavlink_bind: str = DEFAULT_BIND_HOST, accept_mavlink1: bool = False) -> int:  # fmt: skip
    """`swarmnav bridge`: run one vehicle's bridge until SIGINT/SIGTERM or ``duration_s``; print the counters."""
    from swarmnav.runtime.limits import load_limits

    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise SwarmnavError(f"--duration {duration_s}: give a positive number of seconds (or leave it out)")
    limits = load_limits(limits_path)
    bridge = MavlinkBridge(
        vehicle, mavlink=mavlink, swarm=swarm, zenoh_config=zenoh_config, zenoh_port=zenoh_port,
        setpoint_rate_hz=setpoint_rate_hz, origin_ned=origin_ned, arm_and_offboard=arm_and_offboard, limits=limits,
        resume_after_link_loss=resume_after_link_loss, telemetry_rate_hz=telemetry_rate_hz, on_exit=on_exit, keys=keys,
        mavlink_bind=mavlink_bind, accept_mavlink1=accept_mavlink1,
    )  # fmt: skip
    mode = "arm, take off, offboard" if arm_and_offboard else "monitor only (no arming)"
    resume = ", resumes OFFBOARD after a link loss" if resume_after_link_loss else ""
    signing = "signed with the vehicle link's key" if bridge.signed else "unsigned"
    _print_to_stderr(f"bridge {vehicle}: MAVLink {bridge.connection} ({signing}) <-> Zenoh {wire.key(swarm, vehicle, '*')}, "
                     f"{mode}{resume}; limits {limits.source}; on exit: {on_exit}")  # fmt: skip
    if not bridge.signed and not _loopback_only(bridge.connection):
        _print_to_stderr(f"warning: MAVLink {bridge.connection} is unsigned and reachable from other hosts: give --keys "
                         "to sign it (docs/SECURITY.md)")  # fmt: skip
    # SIGINT and SIGTERM alike: the bridge lands (--on-exit land) and closes, the counters are printed, and the exit
    # code says which signal stopped it (128 + its number)
    with stop_on_signals(bridge.stop) as stopped:
        try:
            bridge.run(duration_s)
        finally:
            print(f"bridge {vehicle} counters: {json.dumps(bridge.report())}", flush=True)
    if stopped.stopped:
        _print_to_stderr(f"bridge {vehicle}: stopped by {stopped.name}")
    return stopped.exit_code()
