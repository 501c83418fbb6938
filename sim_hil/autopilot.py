"""The simulated vehicle's commander: arming, flight modes, failsafes, the land detector and crashes, without MAVLink.

It follows PX4's commander (src/modules/commander/Commander.cpp: arming and disarming, DO_SET_MODE,
NAV_TAKEOFF, auto-disarm after landing (COM_DISARM_LAND) and after a preflight without takeoff
(COM_DISARM_PRFLT); HealthAndArmingChecks/checks/offboardCheck.cpp: OFFBOARD needs a setpoint younger
than COM_OF_LOSS_T; the offboard-loss failsafe COM_OBL_RC_ACT), returning PX4's result codes and the
reason of every refusal as a STATUSTEXT. The navigator (sim_hil/navigator.py) flies the auto modes,
sim_hil/flight_control.py turns setpoints into accelerations, and every acceleration goes through the
operator's envelope (runtime/limits.py) before the world flies it. sim_hil/vehicle_link.py speaks
MAVLink for it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from swarmnav.bridge import px4
from swarmnav.runtime.limits import enforce_envelope
from swarmnav.sim_hil.arena_frame import ArenaFrame
from swarmnav.sim_hil.flight_control import ControlLimits, TrajectorySetpoint, brake, track, wrap_pi, yaw_rate
from swarmnav.sim_hil.navigator import MISSION_ACTIVE, Navigator, NavigatorEvent
from swarmnav.sim_hil.vehicle_params import ParameterStore

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED

LANDED_HEIGHT_M = 0.02  # the land detector: this close to the ground ...
LANDED_SPEED_MPS = 0.1  # ... this slow ...
LANDED_AFTER_MS = 300  # ... for this long (PX4's detector needs a few hundred ms of ground contact too)
TAKEOFF_HEIGHT_M = 0.05  # higher than this above the ground: in the air
CRASH_WORDS = {"obstacle": "an obstacle", "uav": "another UAV", "wall": "a wall"}
# Modes PX4 does not arm in (mode requirements "prevent arming").
_NO_ARMING_MODES = (px4.RTL, px4.LAND)


@dataclass
class CommandResult:
    result: int  # MAV_RESULT
    text: str = ""  # the STATUSTEXT that explains a refusal (or notes something), '' for none
    severity: int = mavlink.MAV_SEVERITY_CRITICAL


@dataclass
class AutopilotState:
    """What the commander knows about itself; the MAVLink side reports it."""

    armed: bool = False
    mode: px4.Px4Mode = px4.HOLD
    landed: bool = True
    crashed: str | None = None  # what it collided with, until the harness starts the next episode
    yaw_rad: float = 0.0  # heading, from north, clockwise (MAVLink's)
    yaw_rate_rad_s: float = 0.0
    home: np.ndarray = field(default_factory=lambda: np.zeros(3))  # world frame, set when arming on the ground
    took_off: bool = False  # since arming
    armed_at_ms: int = 0
    landed_at_ms: int = 0
    ground_contact_since_ms: int | None = None


class Autopilot:
    """One simulated PX4 flight stack. Times are the vehicle's clock (time_boot_ms) unless named `_s` (wall)."""

    def __init__(self, system_id: int, frame: ArenaFrame, params: ParameterStore, mission_items,
                 position: np.ndarray, *, in_air: bool, armed: bool) -> None:  # fmt: skip
        self.system_id = system_id
        self.frame = frame
        self.params = params
        self.navigator = Navigator(frame, params, mission_items)
        self.state = AutopilotState(armed=armed, landed=not in_air, took_off=in_air)
        self.position = np.asarray(position, dtype=np.float64).copy()
        self.velocity = np.zeros(3)
        self.set_home_below(self.position)
        self.offboard_setpoint: TrajectorySetpoint | None = None  # kept in every mode, flown only in OFFBOARD
        self.last_setpoint_ms: int | None = None  # vehicle clock of the latest valid offboard setpoint
        self.messages: list[tuple[int, str]] = []  # STATUSTEXTs to send (severity, text)
        self.changed = False  # armed / mode / landed state changed: the link says so at once
        self.offboard_losses = 0
        self.envelope_interventions = 0  # accelerations the limits file changed (clamp, speed, fence, brake)

    # -- state ---------------------------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self.state.armed

    @property
    def mode(self) -> px4.Px4Mode:
        return self.state.mode

    @property
    def flying_offboard(self) -> bool:
        return self.state.armed and self.state.mode == px4.OFFBOARD

    def say(self, severity: int, text: str) -> None:
        self.messages.append((severity, text))

    def set_home_below(self, position: np.ndarray) -> None:
        self.state.home = np.array([position[0], position[1], self.frame.ground_z_m])
        self.navigator.home = self.state.home

    def landed_state(self) -> int:
        """EXTENDED_SYS_STATE.landed_state, as PX4 reports it (src/modules/mavlink/streams/EXTENDED_SYS_STATE.hpp)."""
        if self.state.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        nav, mode = self.navigator, self.state.mode
        if mode == px4.TAKEOFF or (mode == px4.MISSION and nav.mission_phase == "climb"):
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if nav.landing(mode) or not self.state.armed:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _set_mode(self, mode: px4.Px4Mode) -> None:
        if mode == self.state.mode:
            return
        if self.state.mode == px4.MISSION:
            self.navigator.pause_mission()
        self.state.mode = mode
        self.changed = True

    def _enter_hold(self, target: np.ndarray | None = None, **kw) -> None:
        self._set_mode(px4.HOLD)
        self.navigator.start_hold(self.position, target, **kw)

    def offboard_signal_ok(self, now_ms: int) -> bool:
        """offboardCheck.cpp: the latest setpoint is younger than COM_OF_LOSS_T."""
        return self.last_setpoint_ms is not None and now_ms - self.last_setpoint_ms <= self.params["COM_OF_LOSS_T"] * 1000

    # -- commands -------------------------------------------------------------------------------------------
    def arm(self, force: bool, now_ms: int) -> CommandResult:
        s = self.state
        if s.armed:
            return CommandResult(ACCEPTED)
        if s.crashed is not None:
            return CommandResult(TEMPORARILY_REJECTED, f"Arming denied: crashed into {CRASH_WORDS.get(s.crashed, s.crashed)}; "
                                                       "it flies again in the next episode")  # fmt: skip
        if not force:
            refusal = self._prearm_failure(now_ms)
            if refusal:
                return CommandResult(TEMPORARILY_REJECTED, f"Arming denied: {refusal}")
        s.armed, s.armed_at_ms, s.took_off = True, now_ms, not s.landed
        if s.landed:
            self.set_home_below(self.position)  # PX4 sets home where it arms on the ground
        self.changed = True
        if s.mode == px4.MISSION:
            self.navigator.start_mission(self.position, s.landed)
        return CommandResult(ACCEPTED, "Armed by external command", mavlink.MAV_SEVERITY_INFO)

    def _prearm_failure(self, now_ms: int) -> str:
        mode = self.state.mode
        if mode in _NO_ARMING_MODES:
            return f"{mode.name} mode does not allow arming: switch to HOLD first"
        if mode == px4.OFFBOARD and not self.offboard_signal_ok(now_ms):
            return "no offboard setpoint (OFFBOARD needs one younger than COM_OF_LOSS_T)"
        if mode == px4.MISSION and not self.navigator.mission_items():
            return "no valid mission"
        low, high = self.frame.fence(near_ground=True)
        if not (np.all(self.position >= low - 1e-6) and np.all(self.position <= high + 1e-6)):
            return "the vehicle is outside the geofence"
        return ""

    def disarm(self, force: bool, now_ms: int, reason: str = "external command") -> CommandResult:
        s = self.state
        if not s.armed:
            return CommandResult(ACCEPTED)
        if not force and not s.landed:
            return CommandResult(TEMPORARILY_REJECTED, "Disarming denied: not landed")
        s.armed = False
        self.changed = True
        # PX4 returns to the pilot's mode after an auto mode that ends on the ground; here that is Hold.
        if s.mode in (px4.LAND, px4.RTL, px4.TAKEOFF, px4.MISSION):
            self._enter_hold()
        return CommandResult(ACCEPTED, f"Disarmed by {reason}", mavlink.MAV_SEVERITY_INFO)

    def set_mode(self, mode: px4.Px4Mode | None, now_ms: int, what: str = "") -> CommandResult:
        """DO_SET_MODE / SET_MODE to a PX4 mode (None: a custom mode PX4 does not have)."""
        if mode is None:
            return CommandResult(TEMPORARILY_REJECTED, f"Switching to {what or 'that mode'} is not possible: no such PX4 mode")
        if mode in px4.MANUAL_INPUT_MODES:
            return CommandResult(TEMPORARILY_REJECTED, f"Switching to {mode.name} is currently not possible: no manual "
                                                       "control input (the simulated vehicle has no RC)")  # fmt: skip
        if mode in (px4.READY, px4.FOLLOW_ME, px4.PRECLAND):
            return CommandResult(TEMPORARILY_REJECTED, f"Switching to {mode.name} is currently not possible: not simulated")
        if mode == px4.OFFBOARD and not self.offboard_signal_ok(now_ms):
            return CommandResult(TEMPORARILY_REJECTED, "Switching to OFFBOARD is currently not possible: no setpoint "
                                                       f"within COM_OF_LOSS_T ({self.params['COM_OF_LOSS_T']:g} s)")  # fmt: skip
        if mode == px4.MISSION and not self.navigator.mission_items():
            return CommandResult(TEMPORARILY_REJECTED, "Switching to MISSION is currently not possible: no mission uploaded")
        if mode == self.state.mode:
            return CommandResult(ACCEPTED)
        if mode == px4.TAKEOFF:
            return self.takeoff(math.nan, math.nan, now_ms)
        if mode == px4.HOLD:
            self._enter_hold()
        elif mode == px4.LAND:
            self._set_mode(px4.LAND)
            self.navigator.start_land(self.position)
        elif mode == px4.RTL:
            self._set_mode(px4.RTL)
            self.navigator.start_rtl(self.position)
        elif mode == px4.MISSION:
            self._set_mode(px4.MISSION)
            if self.state.armed:
                self.navigator.start_mission(self.position, self.state.landed)
        else:
            self._set_mode(mode)
        return CommandResult(ACCEPTED)

    def takeoff(self, altitude_amsl_m: float, yaw_rad: float, now_ms: int) -> CommandResult:
        s = self.state
        if s.crashed is not None:
            return CommandResult(TEMPORARILY_REJECTED, "Takeoff denied: the vehicle crashed")
        target_z = s.home[2] + self.params["MIS_TAKEOFF_ALT"]
        if math.isfinite(altitude_amsl_m):
            target_z = max(target_z, altitude_amsl_m - self.frame.origin.altitude_m)
        if not s.landed and self.position[2] >= target_z - 0.05:
            self._enter_hold()
            return CommandResult(ACCEPTED, "Already higher than takeoff altitude", mavlink.MAV_SEVERITY_WARNING)
        self._set_mode(px4.TAKEOFF)
        note = self.navigator.start_takeoff(self.position, altitude_amsl_m, yaw_rad)
        return CommandResult(ACCEPTED, note, mavlink.MAV_SEVERITY_WARNING)

    def land(self, yaw_rad: float) -> CommandResult:
        if self.state.crashed is not None:
            return CommandResult(TEMPORARILY_REJECTED, "Landing denied: the vehicle crashed")
        self._set_mode(px4.LAND)
        self.navigator.start_land(self.position, yaw_rad)
        return CommandResult(ACCEPTED)

    def return_to_launch(self) -> CommandResult:
        if self.state.crashed is not None:
            return CommandResult(TEMPORARILY_REJECTED, "Return denied: the vehicle crashed")
        self._set_mode(px4.RTL)
        self.navigator.start_rtl(self.position)
        return CommandResult(ACCEPTED)

    def reposition(self, latitude_deg: float, longitude_deg: float, altitude_amsl_m: float, yaw_rad: float,
                   speed_mps: float, change_mode: bool) -> CommandResult:  # fmt: skip
        """DO_REPOSITION (navigator_main.cpp): fly to a point and hold there; from the ground, climb first."""
        s = self.state
        if not s.armed or s.crashed is not None:
            return CommandResult(TEMPORARILY_REJECTED, "Reposition denied: the vehicle is not armed")
        if s.mode != px4.HOLD and not change_mode:
            return CommandResult(TEMPORARILY_REJECTED, "Reposition denied: outside HOLD it needs the CHANGE_MODE flag")
        target = self.frame.origin.world_from_global(latitude_deg, longitude_deg, altitude_amsl_m)
        target = np.where(np.isfinite(target), target, self.position)
        if not (math.isfinite(latitude_deg) and math.isfinite(longitude_deg)):
            target[:2] = self.position[:2]
        clamped = self.frame.clamp_target(target)
        note = ""
        if np.abs(clamped - target).max() > 1e-6:
            note = "Reposition target is outside the geofence: flying to the nearest point inside it"
        self._enter_hold(target, speed_mps=speed_mps if math.isfinite(speed_mps) and speed_mps > 0 else None,
                         yaw_rad=yaw_rad, climb_first=s.landed)  # fmt: skip
        return CommandResult(ACCEPTED, note, mavlink.MAV_SEVERITY_WARNING)

    def mission_changed(self) -> None:
        self.navigator.on_new_mission()
        if self.state.mode == px4.MISSION and self.state.armed and self.navigator.mission_items():
            self.navigator.start_mission(self.position, self.state.landed)

    # -- offboard setpoints ---------------------------------------------------------------------------------
    def on_offboard_setpoint(self, setpoint: TrajectorySetpoint, now_ms: int) -> None:
        self.offboard_setpoint = setpoint
        self.last_setpoint_ms = now_ms

    def check_offboard_loss(self, now_ms: int) -> bool:
        """OFFBOARD, armed, no setpoint for COM_OF_LOSS_T: the COM_OBL_RC_ACT failsafe. True if it acted."""
        if not self.flying_offboard or self.offboard_signal_ok(now_ms):
            return False
        self.offboard_losses += 1
        action = int(self.params["COM_OBL_RC_ACT"])
        timeout = self.params["COM_OF_LOSS_T"]
        if action == px4.OFFBOARD_LOSS_RETURN:
            what = "Return"
            self.return_to_launch()
        elif action == px4.OFFBOARD_LOSS_LAND:
            what = "Land"
            self.land(math.nan)
        elif action in (6, px4.OFFBOARD_LOSS_DISARM):
            what = "Disarm"
            self.disarm(True, now_ms, "failsafe")
        else:  # Hold, and the modes that need an RC this vehicle does not have
            what = "Hold"
            self._enter_hold()
        self.say(mavlink.MAV_SEVERITY_CRITICAL, f"Failsafe: no offboard setpoint for {timeout:g} s: {what} activated")
        return True

    # -- the world ------------------------------------------------------------------------------------------
    def control_limits(self) -> ControlLimits:
        p = self.params
        return ControlLimits(
            xy_speed_mps=p["MPC_XY_VEL_MAX"], up_speed_mps=p["MPC_Z_VEL_MAX_UP"], down_speed_mps=p["MPC_Z_VEL_MAX_DN"],
            horizontal_acc_mps2=p["MPC_ACC_HOR"], up_acc_mps2=p["MPC_ACC_UP_MAX"], down_acc_mps2=p["MPC_ACC_DOWN_MAX"],
            yaw_rate_rad_s=math.radians(p["MPC_YAWRAUTO_MAX"]),
        )  # fmt: skip

    def near_ground(self) -> bool:
        """Taking off, landing or landed: the fence's floor is the ground then."""
        s, nav = self.state, self.navigator
        if s.landed or not s.armed or nav.landing(s.mode) or s.mode == px4.TAKEOFF or nav.reposition_climb:
            return True
        if s.mode == px4.MISSION and nav.mission_phase == "climb":
            return True
        return self.position[2] < self.frame.limits.fence_low[2]  # on the way up from (or down to) the ground

    def acceleration(self, position: np.ndarray, velocity: np.ndarray, dt_s: float,
                     offboard: TrajectorySetpoint | None = None) -> np.ndarray:  # fmt: skip
        """The world acceleration for the next step (`offboard`: the setpoint to fly in OFFBOARD, default the latest)."""
        s = self.state
        self.position, self.velocity = np.asarray(position, dtype=np.float64), np.asarray(velocity, dtype=np.float64)
        if s.crashed is not None:
            return np.zeros(3)
        limits = self.control_limits()
        sp: TrajectorySetpoint | None = None  # None: brake to a stop (on the ground: the ground holds it)
        if not s.armed:
            if not s.landed:  # disarmed in the air (a forced disarm): nothing holds it up, it comes down to the ground
                sp = TrajectorySetpoint(position=np.array([position[0], position[1], self.frame.ground_z_m]))
        elif s.landed and not self._lifting_off(offboard):
            pass  # armed on the ground, idle
        elif s.mode == px4.OFFBOARD:
            sp = offboard if offboard is not None else self.offboard_setpoint
        else:
            sp = self.navigator.setpoint(s.mode, self.position)
            limits = self.navigator.limits(limits, s.mode, self.position)
        if sp is None:
            a = brake(velocity, self.frame.limits.a_max_mps2, dt_s)
            rate = 0.0
        else:
            a = track(sp, self.position, self.velocity, limits)
            rate = yaw_rate(sp.yaw_rad, sp.yaw_rate_rad_s, s.yaw_rad, limits)
        s.yaw_rate_rad_s = rate
        s.yaw_rad = wrap_pi(s.yaw_rad + rate * dt_s)
        low, high = self.frame.fence(self.near_ground())
        result = enforce_envelope(self.frame.limits, self.position, self.velocity, a, lookahead_s=dt_s, fence_low=low,
                                  fence_high=high, top_speed_mps=self.frame.config.v_max_mps)  # fmt: skip
        self.envelope_interventions += result.changed
        return result.acceleration

    def _lifting_off(self, offboard: TrajectorySetpoint | None) -> bool:
        """Whether an armed vehicle on the ground is flying its mode (rather than idling on the ground)."""
        s, nav = self.state, self.navigator
        if s.mode == px4.OFFBOARD:
            return (offboard or self.offboard_setpoint) is not None
        if s.mode == px4.TAKEOFF or (s.mode == px4.MISSION and nav.mission_state == MISSION_ACTIVE):
            return True
        return s.mode == px4.HOLD and nav.reposition_climb

    def after_step(self, position: np.ndarray, velocity: np.ndarray, now_ms: int) -> list[NavigatorEvent]:
        """The land detector, auto-disarm and the navigator's progress, after a world step."""
        s, p = self.state, self.params
        self.position, self.velocity = np.asarray(position, dtype=np.float64), np.asarray(velocity, dtype=np.float64)
        if s.crashed is not None:
            return []
        height = float(position[2]) - self.frame.ground_z_m
        speed = float(np.sqrt(self.velocity @ self.velocity))
        if s.landed:
            if height > TAKEOFF_HEIGHT_M:
                s.landed, s.took_off, s.ground_contact_since_ms = False, True, None
                self.changed = True
        elif height < LANDED_HEIGHT_M and speed < LANDED_SPEED_MPS:
            if s.ground_contact_since_ms is None:
                s.ground_contact_since_ms = now_ms
            elif now_ms - s.ground_contact_since_ms >= LANDED_AFTER_MS:
                s.landed, s.landed_at_ms, s.ground_contact_since_ms = True, now_ms, None
                self.changed = True
                self.say(mavlink.MAV_SEVERITY_INFO, "Landing detected")
        else:
            s.ground_contact_since_ms = None
        if s.armed and s.landed:
            if s.took_off and p["COM_DISARM_LAND"] >= 0 and now_ms - s.landed_at_ms >= p["COM_DISARM_LAND"] * 1000:
                self._say_result(self.disarm(False, now_ms, "auto disarm on land"))
            elif not s.took_off and p["COM_DISARM_PRFLT"] >= 0 and now_ms - s.armed_at_ms >= p["COM_DISARM_PRFLT"] * 1000:
                self._say_result(self.disarm(False, now_ms, "auto preflight disarming"))
        if not s.armed:
            return []
        events = self.navigator.advance(s.mode, self.position, self.velocity, s.landed, now_ms)
        for event in events:
            if event.kind == "takeoff_done" and s.mode == px4.TAKEOFF:
                self._enter_hold(self.navigator.target)
            elif event.kind == "mission_done" and s.mode == px4.MISSION and not s.landed:
                self._enter_hold(self.position.copy())
        return events

    def _say_result(self, result: CommandResult) -> None:
        if result.text:
            self.say(result.severity, result.text)

    # -- crashes and episodes ---------------------------------------------------------------------------------
    def crash(self, kind: str) -> None:
        """The world ended this UAV's flight at a collision: disarmed at once, on the ground, no arming until restored."""
        s = self.state
        if s.crashed is not None:
            return
        s.crashed, s.armed, s.landed, s.yaw_rate_rad_s = kind, False, True, 0.0
        self.changed = True
        self.say(mavlink.MAV_SEVERITY_EMERGENCY, f"Crash detected: collision with {CRASH_WORDS.get(kind, kind)}")

    def restore(self, position: np.ndarray, now_ms: int, *, armed: bool) -> None:
        """The harness starts a new episode at `position` (in the air): a crash is forgotten, the vehicle is armed
        as at the start, and the offboard stream counts as fresh (the runtime answers the first state)."""
        s = self.state
        was_crashed = s.crashed is not None
        self.position, self.velocity = np.asarray(position, dtype=np.float64).copy(), np.zeros(3)
        self.set_home_below(self.position)
        self.navigator.start_hold(self.position)
        if was_crashed:
            s.crashed = None
            s.armed = armed
            s.armed_at_ms = now_ms
        s.landed, s.took_off, s.ground_contact_since_ms, s.yaw_rad, s.yaw_rate_rad_s = False, True, None, 0.0, 0.0
        if s.mode == px4.OFFBOARD:
            self.last_setpoint_ms = now_ms
        self.changed = True
