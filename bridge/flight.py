"""The bridge's flight of one vehicle, as a state machine: arm -> take off -> OFFBOARD -> (the runtime flies) -> land.

Named states, every transition logged with its cause and counted. It speaks only through the
callbacks it is given (`send_command`, `log`); bridge/mavlink_bridge.py feeds it the vehicle's
HEARTBEAT, EXTENDED_SYS_STATE, COMMAND_ACKs and link events, and asks it whether to stream
setpoints. PX4's rules are bridge/px4.py's.

    WAITING_FOR_VEHICLE --heartbeat, PX4--> CONFIGURING_STREAMS --(requested rates acknowledged)-->
        disarmed: ARMING --armed--> on the ground: TAKING_OFF --in the air, HOLD--> STARTING_OFFBOARD
        armed in the air: STARTING_OFFBOARD --OFFBOARD--> OFFBOARD
    OFFBOARD --runtime silent 0.3 s: we command HOLD--> SILENCE_HOLD --setpoints again--> STARTING_OFFBOARD
    OFFBOARD --the vehicle left OFFBOARD (pilot, ground station, failsafe)--> HELD: never overridden
    any --no HEARTBEAT for 3 s--> LINK_LOST --back--> (in OFFBOARD still: OFFBOARD; a failsafe HOLD:
        STARTING_OFFBOARD with --resume-after-link-loss, else HELD)
    flying --the vehicle disarmed (landed, crashed, killed)--> DISARMED: the bridge does not arm it again
    any --the bridge stops, the vehicle armed in the air, --on-exit land--> LANDING
    WAITING_FOR_VEHICLE --not PX4--> REFUSED (the bridge stops: it never sends PX4 modes to another autopilot)
    --no-arm: CONFIGURING_STREAMS --> MONITORING
"""

from __future__ import annotations

import collections
import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

from swarmnav.bridge import px4

COMMAND_ACK_TIMEOUT_S = 0.5
COMMAND_RETRIES = 3  # after the first attempt, as MAVSDK does
COMMAND_ROUND_PAUSE_S = 2.0  # after a command failed every attempt: the slow pace of trying again
PRIMING_SETPOINTS = 2  # setpoints streamed before DO_SET_MODE OFFBOARD: PX4 wants one younger than COM_OF_LOSS_T
LANDED_STATE_WAIT_S = 2.0  # how long to wait for EXTENDED_SYS_STATE before judging on the ground / in the air by arming
TAKEOFF_TIMEOUT_S = 20.0  # a takeoff that has not finished by then is commanded again
CONFIRM_S = 1.5  # after an accepted command, how long to wait for the HEARTBEAT to show it (PX4 sends it at 1 Hz)
# A HEARTBEAT gap this long means the vehicle lost our setpoint stream too (PX4's COM_OF_LOSS_T default): a HOLD
# the vehicle chose after such a gap is the link-loss failsafe, not a pilot's.
LINK_GAP_FAILSAFE_S = 1.0
MAV_RESULT_ACCEPTED, MAV_RESULT_IN_PROGRESS = 0, 5
MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF, MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM = 21, 22, 176, 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
LANDED_ON_GROUND = 1  # MAV_LANDED_STATE_ON_GROUND; 0 is UNDEFINED, 2-4 IN_AIR, TAKEOFF, LANDING
_NAN = math.nan


class FlightState(enum.StrEnum):
    WAITING_FOR_VEHICLE = "WAITING_FOR_VEHICLE"
    CONFIGURING_STREAMS = "CONFIGURING_STREAMS"
    MONITORING = "MONITORING"
    ARMING = "ARMING"
    TAKING_OFF = "TAKING_OFF"
    STARTING_OFFBOARD = "STARTING_OFFBOARD"
    OFFBOARD = "OFFBOARD"
    SILENCE_HOLD = "SILENCE_HOLD"
    HELD = "HELD"
    LINK_LOST = "LINK_LOST"
    DISARMED = "DISARMED"
    LANDING = "LANDING"
    REFUSED = "REFUSED"


S = FlightState
# States in which the vehicle flies under the bridge (a mode change is then ours to judge).
_FLYING = (S.STARTING_OFFBOARD, S.OFFBOARD, S.SILENCE_HOLD)
# Setpoints are forwarded in every state but these: a vehicle PX4 ignores them on outside OFFBOARD (they only keep
# the offboard signal fresh, so that a ground station can hand OFFBOARD back).
_NOT_STREAMING = (S.WAITING_FOR_VEHICLE, S.REFUSED, S.LANDING)
DECISIONS = ("holds_commanded", "offboard_reentries", "holds_respected", "link_loss_resumes", "link_loss_holds_kept",
             "disarms_respected", "landings_commanded")  # fmt: skip


@dataclass
class Command:
    """One COMMAND_LONG in flight: retried with an incrementing `confirmation` until ACCEPTED."""

    name: str
    command: int
    params: tuple[float, float, float, float, float, float, float]
    attempt: int = 0
    deadline: float = 0.0
    retry_forever: bool = True  # arming and mode changes: again every 2 s; stream requests: give up after 4 attempts


def set_mode_command(mode: px4.Px4Mode) -> Command:
    return Command(mode.name, MAV_CMD_DO_SET_MODE, (1.0, float(mode.main_mode), float(mode.sub_mode), 0.0, 0.0, 0.0, 0.0))


@dataclass
class VehicleView:
    """What the bridge knows of the vehicle, from its messages."""

    armed: bool = False
    custom_mode: int = 0
    landed_state: int | None = None  # None until an EXTENDED_SYS_STATE arrived
    autopilot: int | None = None
    last_heartbeat_at: float | None = None
    was_in_air: bool = False  # in the air at some point while this bridge flew it

    @property
    def offboard(self) -> bool:
        return px4.is_offboard(self.custom_mode)

    def on_ground(self) -> bool:
        if self.landed_state is None or self.landed_state == 0:
            return not self.armed  # unknown: judge by arming, as a vehicle that reports nothing else would be
        return self.landed_state == LANDED_ON_GROUND


class Flight:
    """One vehicle's flight under the bridge. `send_command(name, command, params, confirmation)` sends a
    COMMAND_LONG; `log(line)` reports. With `fly` False the bridge only monitors (MONITORING, never commands)."""

    def __init__(self, *, fly: bool, resume_after_link_loss: bool, stream_requests: list[tuple[str, int, float]],
                 send_command: Callable[[Command], None], log: Callable[[str], None]) -> None:  # fmt: skip
        self.fly = fly
        self.resume_after_link_loss = resume_after_link_loss
        self.vehicle = VehicleView()
        self.state = S.WAITING_FOR_VEHICLE
        self.entered_at = 0.0
        self.transitions: collections.Counter[str] = collections.Counter()
        self.decisions = dict.fromkeys(DECISIONS, 0)
        self._send_command = send_command
        self._log = log
        self._stream_requests = list(stream_requests)  # (message name, message id, rate Hz)
        self.streams_refused: list[str] = []
        self._queue: list[Command] = []
        self.pending: Command | None = None
        self._not_before = 0.0
        self._before_link_loss: FlightState | None = None
        self._priming_sent = 0
        self._saw_takeoff = False  # the vehicle reported TAKEOFF (mode or landed state) since our NAV_TAKEOFF
        self._statustexts: collections.deque[str] = collections.deque(maxlen=8)
        self.commands_acked = 0
        self.commands_failed = 0
        self.stop_after_landing = False

    # -- states -------------------------------------------------------------------------------------------
    def go(self, new: FlightState, cause: str, now: float) -> None:
        if new == self.state:
            return
        self._log(f"{self.state.value} -> {new.value}: {cause}")
        self.transitions[f"{self.state.value}->{new.value}"] += 1
        self.state, self.entered_at = new, now
        self._queue, self._not_before, self._priming_sent, self._saw_takeoff = [], now, 0, False
        if self.pending is not None and self.pending.command != MAV_CMD_SET_MESSAGE_INTERVAL:
            self.pending = None  # a new state asks for its own commands; an ACK that still comes is ignored

    def streaming(self) -> bool:
        """Whether setpoints go to the vehicle now (the runtime's, or priming before OFFBOARD)."""
        return self.state not in _NOT_STREAMING

    def priming(self) -> bool:
        """Whether to stream a braking setpoint when the runtime has none: only to enter OFFBOARD."""
        return self.state == S.STARTING_OFFBOARD

    def setpoint_sent(self) -> None:
        self._priming_sent += 1

    @property
    def refused(self) -> bool:
        return self.state == S.REFUSED

    # -- from the vehicle -----------------------------------------------------------------------------------
    def on_heartbeat(self, autopilot: int, armed: bool, custom_mode: int, now: float) -> None:
        v = self.vehicle
        gap = math.inf if v.last_heartbeat_at is None else now - v.last_heartbeat_at
        was_offboard, was_armed = v.offboard, v.armed
        v.autopilot, v.armed, v.custom_mode, v.last_heartbeat_at = autopilot, armed, custom_mode, now
        if self.state == S.WAITING_FOR_VEHICLE:
            if autopilot != px4.MAV_AUTOPILOT_PX4:
                self.go(S.REFUSED, f"HEARTBEAT autopilot {autopilot} is not PX4 ({px4.MAV_AUTOPILOT_PX4}): this bridge "
                                   "speaks PX4's custom modes only and will not command it", now)  # fmt: skip
                return
            self.go(S.CONFIGURING_STREAMS, "PX4 autopilot found: requesting the telemetry streams", now)
            self._queue = [Command(f"{name} at {hz:g} Hz", MAV_CMD_SET_MESSAGE_INTERVAL,
                                   (float(msg_id), float(px4.interval_us(hz)), 0.0, 0.0, 0.0, 0.0, 0.0), retry_forever=False)
                           for name, msg_id, hz in self._stream_requests]  # fmt: skip
            return
        if self.state == S.LINK_LOST:
            self._on_link_back(now)
            return
        if not self.fly or self.state in (S.REFUSED, S.CONFIGURING_STREAMS, S.LANDING):
            return
        if was_armed and not armed and self.state not in (S.ARMING, S.DISARMED):
            self.decisions["disarms_respected"] += 1
            after_flight = v.was_in_air or self.state in _FLYING or self.state == S.HELD
            if after_flight:
                self.go(S.DISARMED, f"the vehicle disarmed ({self._vehicle_said()}); not arming it again", now)
            else:
                self.go(S.ARMING, f"the vehicle disarmed before takeoff ({self._vehicle_said()}); arming again", now)
            return
        if self.state in (S.DISARMED, S.HELD) and armed and v.offboard:
            self.go(S.OFFBOARD, "the vehicle is armed in OFFBOARD again (not by us): streaming the runtime's setpoints", now)
            return
        if self.state == S.DISARMED and armed and not was_armed:
            self.go(S.HELD, f"the vehicle was armed again by someone else, in {px4.mode_name(custom_mode)}: not ours", now)
            return
        if self.state == S.STARTING_OFFBOARD and v.offboard:
            self.go(S.OFFBOARD, "the vehicle is in OFFBOARD: the runtime flies it", now)
        elif self.state == S.OFFBOARD and was_offboard and not v.offboard:
            self._left_offboard(gap, now)
        elif self.state == S.SILENCE_HOLD and not v.offboard and not px4.is_hold(custom_mode):
            self.decisions["holds_respected"] += 1
            self.go(S.HELD, f"the vehicle went to {px4.mode_name(custom_mode)} during our HOLD (a pilot or ground "
                            "station): not overriding it", now)  # fmt: skip

    def _vehicle_said(self) -> str:
        return f"it said: {self._statustexts[-1]}" if self._statustexts else "no reason given"

    def _left_offboard(self, heartbeat_gap_s: float, now: float) -> None:
        mode = px4.mode_name(self.vehicle.custom_mode)
        if heartbeat_gap_s >= LINK_GAP_FAILSAFE_S:
            self._link_loss_failsafe(f"the vehicle switched to {mode} while its link was silent for {heartbeat_gap_s:.1f} s "
                                     "(its offboard-loss failsafe)", now)  # fmt: skip
            return
        said = [t for t in self._statustexts if "ailsafe" in t]
        cause = f"its failsafe: {said[-1]}" if said else "a pilot, ground station or vehicle failsafe"
        self.decisions["holds_respected"] += 1
        self.go(S.HELD, f"the vehicle left OFFBOARD for {mode} ({cause}); not overriding it", now)

    def _link_loss_failsafe(self, cause: str, now: float) -> None:
        if self.resume_after_link_loss:
            self.decisions["link_loss_resumes"] += 1
            self.go(S.STARTING_OFFBOARD, f"{cause}; --resume-after-link-loss: re-entering OFFBOARD", now)
        else:
            self.decisions["link_loss_holds_kept"] += 1
            self.go(S.HELD, f"{cause}; keeping it (run the bridge with --resume-after-link-loss to resume by itself, "
                            "or put the vehicle in OFFBOARD from a ground station)", now)  # fmt: skip

    def on_landed_state(self, landed_state: int) -> None:
        self.vehicle.landed_state = landed_state
        if landed_state == 3:  # MAV_LANDED_STATE_TAKEOFF
            self._saw_takeoff = True
        if landed_state not in (0, LANDED_ON_GROUND) and self.state in _FLYING + (S.TAKING_OFF,):
            self.vehicle.was_in_air = True

    def on_statustext(self, text: str) -> None:
        self._statustexts.append(text)

    def on_link_down(self, now: float) -> None:
        if self.state in (S.WAITING_FOR_VEHICLE, S.REFUSED, S.LINK_LOST):
            return
        self._before_link_loss = self.state
        self.go(S.LINK_LOST, "no HEARTBEAT for 3 s", now)

    def _on_link_back(self, now: float) -> None:
        before, v = self._before_link_loss or S.CONFIGURING_STREAMS, self.vehicle
        mode = px4.mode_name(v.custom_mode)
        if before == S.MONITORING or not self.fly:
            self.go(S.MONITORING, "link back", now)
        elif before in _FLYING:
            if not v.armed:
                self.go(S.DISARMED, f"link back: the vehicle disarmed meanwhile ({self._vehicle_said()})", now)
            elif v.offboard:
                self.go(S.OFFBOARD, "link back, the vehicle still in OFFBOARD", now)
            elif before == S.SILENCE_HOLD and px4.is_hold(v.custom_mode):
                self.go(S.SILENCE_HOLD, "link back, the vehicle still in our HOLD", now)
            else:
                self._link_loss_failsafe(f"link back, the vehicle in {mode}: its link-loss failsafe", now)
        elif before in (S.HELD, S.DISARMED):
            self.go(before, f"link back, the vehicle in {mode}", now)
        else:  # the flight had not started: start it again from the vehicle's state
            self.go(S.CONFIGURING_STREAMS, "link back: checking the vehicle again", now)

    # -- commands ---------------------------------------------------------------------------------------------
    def on_command_ack(self, command: int, result: int, result_name: str, now: float) -> None:
        pending = self.pending
        if pending is None or command != pending.command:
            return
        if result == MAV_RESULT_ACCEPTED:
            self.commands_acked += 1
            self._log(f"{pending.name} accepted")
            self.pending = None
            self._on_accepted(pending, now)
        elif result == MAV_RESULT_IN_PROGRESS:
            pending.deadline = now + COMMAND_ACK_TIMEOUT_S
        else:
            self._attempt_failed(result_name, now)

    def _send(self, command: Command, attempt: int, now: float) -> None:
        command.attempt, command.deadline = attempt, now + COMMAND_ACK_TIMEOUT_S
        self.pending = command
        self._send_command(command)

    def _attempt_failed(self, reason: str, now: float) -> None:
        pending = self.pending
        self.commands_failed += 1
        attempts = COMMAND_RETRIES + 1
        said = f" ({self._statustexts[-1]})" if self._statustexts and reason != "no COMMAND_ACK" else ""
        if pending.attempt + 1 < attempts:
            self._log(f"{pending.name} (MAV_CMD {pending.command}) attempt {pending.attempt + 1}/{attempts}: {reason}{said}; "
                      "retrying")  # fmt: skip
            self._send(pending, pending.attempt + 1, now)
            return
        self.pending = None
        if not pending.retry_forever:
            self._log(f"{pending.name} (MAV_CMD {pending.command}) failed {attempts} times, last: {reason}{said}; going on")
            if pending.command == MAV_CMD_SET_MESSAGE_INTERVAL:
                self.streams_refused.append(pending.name)
            return
        self._log(f"{pending.name} (MAV_CMD {pending.command}) failed {attempts} times, last: {reason}{said}; "
                  f"trying again in {COMMAND_ROUND_PAUSE_S:g} s")  # fmt: skip
        self._not_before = now + COMMAND_ROUND_PAUSE_S

    def _on_accepted(self, command: Command, now: float) -> None:
        if command.command == MAV_CMD_NAV_LAND and self.state == S.LANDING:
            self.stop_after_landing = True
        elif command.command != MAV_CMD_SET_MESSAGE_INTERVAL:
            self._not_before = now + CONFIRM_S  # give the HEARTBEAT time to show it before asking again

    # -- time -------------------------------------------------------------------------------------------------
    def next_deadline(self) -> float:
        if self.pending is not None:
            return self.pending.deadline
        return self._not_before if self.state not in (S.OFFBOARD, S.HELD, S.DISARMED, S.MONITORING) else math.inf

    def tick(self, now: float, *, telemetry_seen: bool, link_up: bool) -> None:
        """Drive the current state: send what it needs (one command at a time), move on when the vehicle did it."""
        if self.pending is not None:
            if now >= self.pending.deadline:
                self._attempt_failed("no COMMAND_ACK", now)
            return
        if not link_up or self.state in (S.WAITING_FOR_VEHICLE, S.REFUSED, S.LINK_LOST):
            return
        if self._queue and now >= self._not_before:
            self._send(self._queue.pop(0), 0, now)
            return
        v = self.vehicle
        if self.state == S.CONFIGURING_STREAMS:
            landed_known = v.landed_state is not None or now - self.entered_at >= LANDED_STATE_WAIT_S
            if telemetry_seen and landed_known:
                self._start_flight(now)
        elif self.state == S.ARMING:
            if v.armed:
                self._after_arming(now)
            elif now >= self._not_before:
                self._send(Command("ARM", MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)), 0, now)
        elif self.state == S.TAKING_OFF:
            self._saw_takeoff |= px4.mode_of(v.custom_mode) == px4.TAKEOFF
            if self._saw_takeoff and v.landed_state == 2 and px4.is_hold(v.custom_mode):  # IN_AIR, holding: done
                self.vehicle.was_in_air = True
                self.go(S.STARTING_OFFBOARD, "took off and holding: entering OFFBOARD", now)
            elif now >= self._not_before and (not self._saw_takeoff or now - self.entered_at > TAKEOFF_TIMEOUT_S):
                self.entered_at = now
                self._send(Command("TAKEOFF", MAV_CMD_NAV_TAKEOFF, (_NAN, 0.0, 0.0, _NAN, _NAN, _NAN, _NAN)), 0, now)
        elif self.state == S.STARTING_OFFBOARD:
            if v.offboard:
                self.go(S.OFFBOARD, "the vehicle is in OFFBOARD: the runtime flies it", now)
            elif self._priming_sent >= PRIMING_SETPOINTS and now >= self._not_before:
                self._send(set_mode_command(px4.OFFBOARD), 0, now)
        elif self.state == S.LANDING and not self.stop_after_landing:
            self.decisions["landings_commanded"] += 1
            self._send(Command("LAND", MAV_CMD_NAV_LAND, (_NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN), retry_forever=False), 0,
                       now)  # fmt: skip

    def _start_flight(self, now: float) -> None:
        v = self.vehicle
        if not self.fly:
            self.go(S.MONITORING, "streams requested; monitoring only (--no-arm): no commands", now)
        elif not v.armed:
            self.go(S.ARMING, "the vehicle is disarmed: arming", now)
        else:
            self._after_arming(now)

    def _after_arming(self, now: float) -> None:
        v = self.vehicle
        if v.on_ground():
            self.go(S.TAKING_OFF, "armed on the ground: taking off (MIS_TAKEOFF_ALT)", now)
        elif v.offboard:
            self.go(S.OFFBOARD, "armed in the air and already in OFFBOARD", now)
        else:
            self.go(S.STARTING_OFFBOARD, f"armed in the air ({px4.mode_name(v.custom_mode)}): entering OFFBOARD", now)

    # -- the runtime ------------------------------------------------------------------------------------------
    def on_runtime_silent(self, silence_s: float, now: float) -> bool:
        """The runtime sent nothing for `silence_s` while the vehicle flies OFFBOARD: command HOLD. True if commanded."""
        if self.state != S.OFFBOARD or not self.vehicle.offboard:
            return False
        self.decisions["holds_commanded"] += 1
        self.go(S.SILENCE_HOLD, f"no setpoint from the runtime for {silence_s:g} s: commanding HOLD", now)
        self._queue = [set_mode_command(px4.HOLD)]
        return True

    def on_runtime_back(self, now: float) -> None:
        if self.state == S.SILENCE_HOLD:
            self.decisions["offboard_reentries"] += 1
            self.go(S.STARTING_OFFBOARD, "setpoints from the runtime again after our own HOLD: re-entering OFFBOARD", now)

    def on_stop(self, land: bool, now: float) -> bool:
        """The bridge is stopping: land the vehicle if it flies under us. True if a landing was commanded."""
        v = self.vehicle
        if not (land and self.fly and v.armed and not v.on_ground()) or self.state not in _FLYING:
            return False
        self.go(S.LANDING, "the bridge is stopping (--on-exit land): landing the vehicle", now)
        return True
