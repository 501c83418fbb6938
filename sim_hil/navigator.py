"""The simulated vehicle's navigator: what the auto modes fly (takeoff, land, return, hold and reposition, missions).

It follows PX4's navigator (src/modules/navigator/: takeoff.cpp, land.cpp, rtl*.cpp, loiter.cpp,
mission.cpp, navigator_main.cpp for DO_REPOSITION), scaled to the arena: every target is moved inside
the vehicle's fence (sim_hil/arena_frame.py), so a mission planned at 25 m flies to the fence and
counts its waypoints reached there. Each step it gives the position controller a
`TrajectorySetpoint` and its speed limits, and says what happened (a takeoff done, a waypoint
reached, a mission finished); the commander (sim_hil/autopilot.py) switches modes on that.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from swarmnav.bridge import px4
from swarmnav.sim_hil.arena_frame import ArenaFrame
from swarmnav.sim_hil.flight_control import ControlLimits, TrajectorySetpoint
from swarmnav.sim_hil.vehicle_mission import AMSL_FRAMES, MissionItem
from swarmnav.sim_hil.vehicle_params import ParameterStore

ALTITUDE_REACHED_M = 0.05  # PX4's NAV_MC_ALT_RAD is 0.8 m; the arena is 2 m high
LAND_SLOWDOWN_HEIGHT_M = 0.5  # below this height above the ground a landing descends at MPC_LAND_SPEED
MISSION_NO_MISSION, MISSION_NOT_STARTED, MISSION_ACTIVE, MISSION_PAUSED, MISSION_COMPLETE = 1, 2, 3, 4, 5


@dataclass(frozen=True)
class NavigatorEvent:
    """Something the commander or the ground station hears about: kind, mission sequence number, text."""

    kind: str  # "takeoff_done", "reposition_done", "mission_reached", "mission_current", "mission_done", "say"
    seq: int = -1
    text: str = ""


class Navigator:
    """The targets of one vehicle's auto modes. `home` is the vehicle's home (world frame, on the ground)."""

    def __init__(self, frame: ArenaFrame, params: ParameterStore, mission_items) -> None:
        self.frame = frame
        self.params = params
        self.mission_items = mission_items  # () -> list[MissionItem], the stored mission
        self.home = np.zeros(3)
        self.target: np.ndarray | None = None  # where HOLD, TAKEOFF, LAND and a reposition fly to
        self.cruise_mps: float | None = None  # a reposition's or a mission's speed; None: MPC_XY_CRUISE
        self.yaw_rad = math.nan
        self.rtl_phase = ""  # "climb", "return", "land"
        self.reposition_climb = False  # a reposition from the ground climbs first
        # the mission being flown
        self.current_seq = 0
        self.mission_state = MISSION_NO_MISSION
        self.mission_phase = ""  # "climb" (a start from the ground), "fly", "wait", "land", "rtl"
        self.wait_until_ms = 0

    # -- activation (the commander calls these as it enters a mode) --------------------------------------
    def start_hold(self, position: np.ndarray, target: np.ndarray | None = None, speed_mps: float | None = None,
                   yaw_rad: float = math.nan, climb_first: bool = False) -> None:  # fmt: skip
        self.target = None if target is None else self.frame.clamp_target(target)
        self.cruise_mps = speed_mps
        self.yaw_rad = yaw_rad
        self.reposition_climb = climb_first and target is not None

    def start_takeoff(self, position: np.ndarray, altitude_amsl_m: float, yaw_rad: float = math.nan) -> str:
        """Climb straight up to `altitude_amsl_m`, at least MIS_TAKEOFF_ALT above home (NaN: that minimum), as PX4's
        takeoff.cpp does. Returns a note for the pilot, or ''."""
        home_z = self.home[2]
        minimum = home_z + self.params["MIS_TAKEOFF_ALT"]
        z, note = minimum, ""
        if math.isfinite(altitude_amsl_m):
            z = altitude_amsl_m - self.frame.origin.altitude_m
            if z < minimum:
                z, note = minimum, f"Using minimum takeoff altitude: {minimum - home_z:.2f} m"
        target = np.array([position[0], position[1], z])
        clamped = self.frame.clamp_target(target)
        self.target, self.yaw_rad, self.cruise_mps = clamped, yaw_rad, None
        if clamped[2] < z - 1e-6:
            return f"Takeoff altitude {z - home_z:.2f} m is above the geofence: climbing to {clamped[2] - home_z:.2f} m"
        return note

    def start_land(self, position: np.ndarray, yaw_rad: float = math.nan) -> None:
        self.target = np.array([position[0], position[1], self.frame.ground_z_m])
        self.yaw_rad, self.cruise_mps = yaw_rad, None

    def start_rtl(self, position: np.ndarray) -> None:
        self.rtl_phase = "climb"
        self.target, self.cruise_mps, self.yaw_rad = None, None, math.nan

    def start_mission(self, position: np.ndarray, landed: bool) -> None:
        items = self.mission_items()
        if not items:
            return
        if self.mission_state in (MISSION_COMPLETE, MISSION_NO_MISSION):
            self.current_seq = 0
        self.mission_state = MISSION_ACTIVE
        self.cruise_mps = None
        self.mission_phase = "climb" if landed and items[self.current_seq].command != mavlink.MAV_CMD_NAV_TAKEOFF else ""
        self.target = None

    def pause_mission(self) -> None:
        if self.mission_state == MISSION_ACTIVE:
            self.mission_state = MISSION_PAUSED

    def on_new_mission(self) -> None:
        self.current_seq = 0
        self.mission_state = MISSION_NOT_STARTED if self.mission_items() else MISSION_NO_MISSION
        self.mission_phase = ""

    def set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.mission_items()):
            return False
        self.current_seq = seq
        self.mission_phase, self.target = "", None
        if self.mission_state == MISSION_COMPLETE:
            self.mission_state = MISSION_NOT_STARTED
        return True

    # -- positions of mission items ----------------------------------------------------------------------
    def item_position(self, item: MissionItem, position: np.ndarray) -> np.ndarray:
        """An item's world position; a missing latitude/longitude (0 or NaN) or altitude keeps the vehicle's."""
        lat, lon = item.x * 1e-7, item.y * 1e-7
        has_xy = item.x != 0 or item.y != 0
        if item.frame in AMSL_FRAMES:
            altitude = item.z
        else:  # above home; above terrain counts as above home on the flat floor
            altitude = self.frame.origin.altitude_m + self.home[2] + item.z
        world = self.frame.origin.world_from_global(lat, lon, altitude)
        if not has_xy:
            world[:2] = position[:2]
        if not math.isfinite(item.z):
            world[2] = position[2]
        return world

    # -- every step ---------------------------------------------------------------------------------------
    def limits(self, base: ControlLimits, mode: px4.Px4Mode, position: np.ndarray) -> ControlLimits:
        """The controller's limits in this mode: the cruise speed, a takeoff's climb rate, a landing's descent."""
        p = self.params
        xy = min(self.cruise_mps if self.cruise_mps is not None else p["MPC_XY_CRUISE"], base.xy_speed_mps)
        out = replace(base, xy_speed_mps=xy)
        if mode == px4.TAKEOFF or (mode == px4.MISSION and self.mission_phase == "climb") or self.reposition_climb:
            out = replace(out, up_speed_mps=min(p["MPC_TKO_SPEED"], base.up_speed_mps))
        if self._landing(mode):
            height = position[2] - self.frame.ground_z_m
            down = p["MPC_LAND_SPEED"] if height < LAND_SLOWDOWN_HEIGHT_M else base.down_speed_mps
            out = replace(out, down_speed_mps=min(down, base.down_speed_mps))
        return out

    def _landing(self, mode: px4.Px4Mode) -> bool:
        if mode == px4.LAND or (mode == px4.RTL and self.rtl_phase == "land"):
            return True
        if mode != px4.MISSION:
            return False
        return self.mission_phase == "land" or (self.mission_phase == "rtl" and self.rtl_phase == "land")

    def landing(self, mode: px4.Px4Mode) -> bool:
        """Descending to the ground (the fence's floor is then the ground)."""
        return self._landing(mode)

    def setpoint(self, mode: px4.Px4Mode, position: np.ndarray) -> TrajectorySetpoint | None:
        """What the position controller flies now; None: brake and stay (HOLD without a target)."""
        if mode == px4.RTL or (mode == px4.MISSION and self.mission_phase == "rtl"):
            return self._rtl_setpoint(position)
        if mode == px4.MISSION:
            return self._mission_setpoint(position)
        if self.target is None:
            return None
        target = self.target
        if mode == px4.HOLD and self.reposition_climb:  # straight up first, then across
            target = np.array([position[0], position[1], self.target[2]])
        return TrajectorySetpoint(position=target.copy(), yaw_rad=self.yaw_rad)

    def _rtl_setpoint(self, position: np.ndarray) -> TrajectorySetpoint:
        home = self.home
        return_z = max(position[2], home[2] + self.params["RTL_RETURN_ALT"])
        if self.rtl_phase == "climb":
            target = np.array([position[0], position[1], return_z])
        elif self.rtl_phase == "return":
            target = np.array([home[0], home[1], self.target[2] if self.target is not None else return_z])
        else:
            target = np.array([home[0], home[1], self.frame.ground_z_m])
        if self.target is None or self.rtl_phase != "return":
            self.target = self.frame.clamp_target(target, landing=self.rtl_phase == "land")
        return TrajectorySetpoint(position=self.target.copy())

    def _mission_setpoint(self, position: np.ndarray) -> TrajectorySetpoint | None:
        items = self.mission_items()
        if self.mission_state != MISSION_ACTIVE or not items:
            return None if self.target is None else TrajectorySetpoint(position=self.target.copy())
        if self.target is None:
            self.target = self._mission_target(items[self.current_seq], position)
        return TrajectorySetpoint(position=self.target.copy(), yaw_rad=self.yaw_rad)

    def _mission_target(self, item: MissionItem, position: np.ndarray) -> np.ndarray:
        if self.mission_phase == "climb":
            z = self.home[2] + self.params["MIS_TAKEOFF_ALT"]
            return self.frame.clamp_target(np.array([position[0], position[1], max(z, position[2])]))
        if self.mission_phase == "land":
            return self.frame.clamp_target(np.array([position[0], position[1], self.frame.ground_z_m]), landing=True)
        if item.command in (mavlink.MAV_CMD_NAV_DELAY,) or not item.is_navigation:
            return position.copy()
        where = self.item_position(item, position)
        if item.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            where[:2] = position[:2]  # PX4 takes off straight up
        if item.command == mavlink.MAV_CMD_NAV_LAND:
            where[2] = position[2]  # fly there at the current altitude, then land
        self.yaw_rad = item.param4 if item.command != mavlink.MAV_CMD_NAV_LAND and math.isfinite(item.param4) else math.nan
        return self.frame.clamp_target(where)

    def advance(self, mode: px4.Px4Mode, position: np.ndarray, velocity: np.ndarray, landed: bool,
                now_ms: int) -> list[NavigatorEvent]:  # fmt: skip
        """Progress of the auto modes after a world step."""
        if mode == px4.TAKEOFF and self.target is not None:
            if abs(position[2] - self.target[2]) <= ALTITUDE_REACHED_M and abs(velocity[2]) < 0.2:
                return [NavigatorEvent("takeoff_done")]
        elif mode == px4.HOLD and self.reposition_climb and self.target is not None:
            if abs(position[2] - self.target[2]) <= ALTITUDE_REACHED_M:
                self.reposition_climb = False
        elif mode == px4.RTL or (mode == px4.MISSION and self.mission_phase == "rtl"):
            self._advance_rtl(position)
        if mode == px4.MISSION and self.mission_state == MISSION_ACTIVE:
            return self._advance_mission(position, velocity, landed, now_ms)
        return []

    def _advance_rtl(self, position: np.ndarray) -> None:
        if self.target is None:
            return
        if self.rtl_phase == "climb" and abs(position[2] - self.target[2]) <= ALTITUDE_REACHED_M:
            self.rtl_phase, self.target = "return", np.array([self.home[0], self.home[1], self.target[2]])
            self.target = self.frame.clamp_target(self.target)
        elif self.rtl_phase == "return" and math.hypot(*(position[:2] - self.target[:2])) <= self.params["NAV_ACC_RAD"] / 2:
            self.rtl_phase, self.target = "land", None

    def _advance_mission(self, position, velocity, landed: bool, now_ms: int) -> list[NavigatorEvent]:
        items = self.mission_items()
        item = items[self.current_seq]
        target = self.target
        if self.mission_phase == "climb":
            if target is not None and abs(position[2] - target[2]) <= ALTITUDE_REACHED_M:
                self.mission_phase, self.target = "", None
            return []
        if self.mission_phase in ("land", "rtl"):
            if landed:
                return self._next_item(items, reached=True)
            if self.mission_phase == "land" and target is None:
                self.target = self._mission_target(item, position)
            return []
        if self.mission_phase == "wait":
            if now_ms >= self.wait_until_ms:
                return self._next_item(items, reached=True)
            return []
        command = item.command
        if command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if item.param2 > 0:
                self.cruise_mps = float(item.param2)
            return self._next_item(items, reached=False)
        if not item.is_navigation:
            return self._next_item(items, reached=False)  # camera, gimbal, ...: nothing to do in this world
        if command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self.mission_phase = "rtl"
            self.start_rtl(position)
            return []
        if command == mavlink.MAV_CMD_NAV_DELAY:
            self.mission_phase, self.wait_until_ms = "wait", now_ms + round(max(item.param1, 0.0) * 1000)
            return []
        if target is None:
            return []
        acceptance = item.param2 if command == mavlink.MAV_CMD_NAV_WAYPOINT and item.param2 > 0 else self.params["NAV_ACC_RAD"]
        horizontal = math.hypot(*(position[:2] - target[:2]))
        if horizontal > acceptance or abs(position[2] - target[2]) > max(ALTITUDE_REACHED_M, 0.1):
            return []
        if command == mavlink.MAV_CMD_NAV_LAND:
            self.mission_phase, self.target = "land", None
            return []
        hold_s = item.param1 if command in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_TIME) else 0.0
        if math.isfinite(hold_s) and hold_s > 0:
            self.mission_phase, self.wait_until_ms = "wait", now_ms + round(hold_s * 1000)
            return []
        return self._next_item(items, reached=True)

    def _next_item(self, items: list[MissionItem], reached: bool) -> list[NavigatorEvent]:
        events = [NavigatorEvent("mission_reached", self.current_seq)] if reached else []
        self.mission_phase, self.target, self.rtl_phase = "", None, ""
        if self.current_seq + 1 >= len(items):
            self.mission_state = MISSION_COMPLETE
            events.append(NavigatorEvent("mission_done", self.current_seq))
            return events
        self.current_seq += 1
        events.append(NavigatorEvent("mission_current", self.current_seq))
        return events
