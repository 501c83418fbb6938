"""PX4's side of the MAVLink contract, in one place, for both ends of the wire.

The bridge (bridge/mavlink_bridge.py) and the simulated vehicles (sim_hil/vehicle_link.py) import this
module rather than keeping a copy each: flight modes and their custom_mode encoding, the
SET_POSITION_TARGET_* type masks and frames, the SITL ports, the parameters the vehicles simulate,
the onboard link's stream rates and the magic numbers of commands. Each table names the PX4-Autopilot
source it follows; where PX4's documentation and its source differ, the source is followed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# -- identity ------------------------------------------------------------------------------------------
MAV_AUTOPILOT_PX4 = 12  # HEARTBEAT.autopilot of a PX4 autopilot (MAV_AUTOPILOT_PX4)
AUTOPILOT_COMPONENT_ID = 1  # MAV_COMP_ID_AUTOPILOT1: PX4's flight controller

# -- SITL ports (ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink) ----------------------------------------
# Instance i runs `mavlink start -u 14580+i -o 14540+i -m onboard`: it listens on 14580 + i and sends its
# onboard-mode streams to 14540 + i, where MAVSDK (`udpin://0.0.0.0:14540`) and mavros listen.
SITL_VEHICLE_PORT_BASE = 14580
SITL_OFFBOARD_PORT_BASE = 14540


def sitl_offboard_port(system_id: int) -> int:
    """Where PX4 SITL's vehicle with MAVLink system id `system_id` (instance system_id - 1) sends its streams."""
    return SITL_OFFBOARD_PORT_BASE + system_id - 1


# -- flight modes (src/modules/commander/px4_custom_mode.h) -----------------------------------------------
# custom_mode = main_mode << 16 | sub_mode << 24, with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in base_mode.
MAIN_MODE_MANUAL, MAIN_MODE_ALTCTL, MAIN_MODE_POSCTL, MAIN_MODE_AUTO = 1, 2, 3, 4
MAIN_MODE_ACRO, MAIN_MODE_OFFBOARD, MAIN_MODE_STABILIZED = 5, 6, 7
AUTO_SUB_MODE_READY, AUTO_SUB_MODE_TAKEOFF, AUTO_SUB_MODE_LOITER, AUTO_SUB_MODE_MISSION = 1, 2, 3, 4
AUTO_SUB_MODE_RTL, AUTO_SUB_MODE_LAND, AUTO_SUB_MODE_FOLLOW_TARGET, AUTO_SUB_MODE_PRECLAND = 5, 6, 8, 9


def encode_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    return (main_mode << 16) | (sub_mode << 24)


def main_mode_of(custom_mode: int) -> int:
    return (int(custom_mode) >> 16) & 0xFF


def sub_mode_of(custom_mode: int) -> int:
    return (int(custom_mode) >> 24) & 0xFF


@dataclass(frozen=True)
class Px4Mode:
    """A PX4 flight mode: its name here (MAVSDK's FlightMode names where they exist), main and sub mode."""

    name: str
    main_mode: int
    sub_mode: int = 0

    @property
    def custom_mode(self) -> int:
        return encode_custom_mode(self.main_mode, self.sub_mode)


HOLD = Px4Mode("HOLD", MAIN_MODE_AUTO, AUTO_SUB_MODE_LOITER)  # PX4's Hold is AUTO.LOITER
OFFBOARD = Px4Mode("OFFBOARD", MAIN_MODE_OFFBOARD)
TAKEOFF = Px4Mode("TAKEOFF", MAIN_MODE_AUTO, AUTO_SUB_MODE_TAKEOFF)
LAND = Px4Mode("LAND", MAIN_MODE_AUTO, AUTO_SUB_MODE_LAND)
RTL = Px4Mode("RTL", MAIN_MODE_AUTO, AUTO_SUB_MODE_RTL)
MISSION = Px4Mode("MISSION", MAIN_MODE_AUTO, AUTO_SUB_MODE_MISSION)
READY = Px4Mode("READY", MAIN_MODE_AUTO, AUTO_SUB_MODE_READY)
FOLLOW_ME = Px4Mode("FOLLOW_ME", MAIN_MODE_AUTO, AUTO_SUB_MODE_FOLLOW_TARGET)
PRECLAND = Px4Mode("PRECLAND", MAIN_MODE_AUTO, AUTO_SUB_MODE_PRECLAND)
MANUAL = Px4Mode("MANUAL", MAIN_MODE_MANUAL)
ALTCTL = Px4Mode("ALTCTL", MAIN_MODE_ALTCTL)
POSCTL = Px4Mode("POSCTL", MAIN_MODE_POSCTL)
ACRO = Px4Mode("ACRO", MAIN_MODE_ACRO)
STABILIZED = Px4Mode("STABILIZED", MAIN_MODE_STABILIZED)
MODES = (HOLD, OFFBOARD, TAKEOFF, LAND, RTL, MISSION, READY, FOLLOW_ME, PRECLAND, MANUAL, ALTCTL, POSCTL, ACRO, STABILIZED)
MODES_BY_NAME = {m.name: m for m in MODES}
# Modes that fly by a pilot's sticks: PX4 refuses them without manual control input (no RC is simulated).
MANUAL_INPUT_MODES = (MANUAL, ALTCTL, POSCTL, ACRO, STABILIZED)


def mode_of(custom_mode: int) -> Px4Mode | None:
    """The PX4 mode a HEARTBEAT's custom_mode names (None for an unknown one). The sub mode counts only in AUTO."""
    main = main_mode_of(custom_mode)
    sub = sub_mode_of(custom_mode) if main == MAIN_MODE_AUTO else 0
    for mode in MODES:
        if (mode.main_mode, mode.sub_mode) == (main, sub):
            return mode
    return None


def mode_name(custom_mode: int) -> str:
    mode = mode_of(custom_mode)
    return mode.name if mode is not None else f"custom_mode {int(custom_mode)}"


def is_offboard(custom_mode: int) -> bool:
    return main_mode_of(custom_mode) == MAIN_MODE_OFFBOARD


def is_hold(custom_mode: int) -> bool:
    return mode_of(custom_mode) == HOLD


# -- commands ----------------------------------------------------------------------------------------
# MAV_CMD_COMPONENT_ARM_DISARM param2: arm without the pre-arm checks, or disarm in the air (Commander.cpp)
ARM_DISARM_FORCE_MAGIC = 21196

# -- SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT (src/modules/mavlink/mavlink_receiver.cpp) ------------------
# type_mask: a set bit means "ignore this field". PX4 turns every ignored field into NaN, axis by axis, and
# flies each axis on the first of position, velocity and acceleration that is given.
IGNORE_PX, IGNORE_PY, IGNORE_PZ = 1 << 0, 1 << 1, 1 << 2
IGNORE_VX, IGNORE_VY, IGNORE_VZ = 1 << 3, 1 << 4, 1 << 5
IGNORE_AX, IGNORE_AY, IGNORE_AZ = 1 << 6, 1 << 7, 1 << 8
FORCE_SETPOINT = 1 << 9
IGNORE_YAW, IGNORE_YAW_RATE = 1 << 10, 1 << 11
IGNORE_POSITION = IGNORE_PX | IGNORE_PY | IGNORE_PZ
IGNORE_VELOCITY = IGNORE_VX | IGNORE_VY | IGNORE_VZ
IGNORE_ACCELERATION = IGNORE_AX | IGNORE_AY | IGNORE_AZ
# The masks MAVSDK's offboard plugin sends (src/mavsdk/plugins/offboard/offboard_impl.cpp) and mavros' setpoint_accel:
TYPE_MASK_ACCELERATION = IGNORE_POSITION | IGNORE_VELOCITY | IGNORE_YAW | IGNORE_YAW_RATE  # 3135, set_acceleration_ned
TYPE_MASK_POSITION_VELOCITY = IGNORE_ACCELERATION | IGNORE_YAW_RATE  # 2496, set_position_velocity_ned
TYPE_MASK_POSITION = IGNORE_VELOCITY | IGNORE_ACCELERATION | IGNORE_YAW_RATE  # 2552, set_position_ned
TYPE_MASK_VELOCITY = IGNORE_POSITION | IGNORE_ACCELERATION | IGNORE_YAW_RATE  # 2503, set_velocity_ned
TYPE_MASK_VELOCITY_BODY = IGNORE_POSITION | IGNORE_ACCELERATION | IGNORE_YAW  # 1479, set_velocity_body (BODY_NED)
# Frames PX4 flies in SET_POSITION_TARGET_LOCAL_NED: offsets are from the position when the setpoint
# arrives, BODY frames are rotated by the vehicle's yaw.
FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = 1, 7, 8, 9
LOCAL_SETPOINT_FRAMES = (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
# ... and in SET_POSITION_TARGET_GLOBAL_INT: altitude AMSL, above home, above terrain (flat here: above home).
FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_GLOBAL_TERRAIN_ALT_INT = 5, 6, 11
GLOBAL_SETPOINT_FRAMES = (FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_GLOBAL_TERRAIN_ALT_INT)


# -- parameters (names, types and PX4's own defaults from the modules' *_params.c / params.yaml) -------------
@dataclass(frozen=True)
class Px4Parameter:
    name: str
    kind: str  # "float" (MAV_PARAM_TYPE_REAL32) or "int" (MAV_PARAM_TYPE_INT32, sent bytewise as PX4 does)
    px4_default: float  # PX4's default, for the docs; the simulated vehicles may default differently (below)
    minimum: float
    maximum: float
    meaning: str


PARAMETERS = {p.name: p for p in (
    Px4Parameter("COM_OF_LOSS_T", "float", 1.0, 0.0, 60.0, "s without offboard setpoints before the failsafe"),
    Px4Parameter("COM_OBL_RC_ACT", "int", 0, 0, 7, "offboard-loss action: 0-2 need RC (Hold without), 3 Return, 4 Land, "
                 "5 Hold, 6 Terminate, 7 Disarm"),
    Px4Parameter("COM_DISARM_LAND", "float", 2.0, -1.0, 20.0, "s on the ground after landing before auto-disarm (<0: off)"),
    Px4Parameter("COM_DISARM_PRFLT", "float", 10.0, -1.0, 30.0, "s armed on the ground without taking off before "
                 "auto-disarm (<0: off)"),
    Px4Parameter("MIS_TAKEOFF_ALT", "float", 2.5, 0.0, 80.0, "m above home that a takeoff climbs to"),
    Px4Parameter("RTL_RETURN_ALT", "float", 60.0, 0.0, 150.0, "m above home that Return climbs to before flying home"),
    Px4Parameter("NAV_ACC_RAD", "float", 10.0, 0.05, 200.0, "m: a waypoint counts as reached within this radius"),
    Px4Parameter("MPC_XY_VEL_MAX", "float", 12.0, 0.0, 20.0, "m/s horizontal speed limit"),
    Px4Parameter("MPC_XY_CRUISE", "float", 5.0, 0.0, 20.0, "m/s horizontal speed in the auto modes"),
    Px4Parameter("MPC_Z_VEL_MAX_UP", "float", 3.0, 0.5, 8.0, "m/s climb rate limit"),
    Px4Parameter("MPC_Z_VEL_MAX_DN", "float", 1.5, 0.5, 4.0, "m/s descent rate limit"),
    Px4Parameter("MPC_TKO_SPEED", "float", 1.5, 1.0, 5.0, "m/s climb rate of a takeoff"),
    Px4Parameter("MPC_LAND_SPEED", "float", 0.7, 0.6, 4.0, "m/s descent rate of the final landing"),
    Px4Parameter("MPC_ACC_HOR", "float", 3.0, 2.0, 15.0, "m/s^2 horizontal acceleration of the auto modes"),
    Px4Parameter("MPC_ACC_UP_MAX", "float", 4.0, 2.0, 15.0, "m/s^2 upward acceleration limit"),
    Px4Parameter("MPC_ACC_DOWN_MAX", "float", 3.0, 2.0, 15.0, "m/s^2 downward acceleration limit"),
    Px4Parameter("MPC_YAWRAUTO_MAX", "float", 45.0, 5.0, 360.0, "deg/s yaw rate towards a yaw setpoint"),
    Px4Parameter("MAV_SYS_ID", "int", 1, 1, 250, "MAVLink system id"),
    Px4Parameter("MAV_COMP_ID", "int", 1, 1, 250, "MAVLink component id"),
    Px4Parameter("MAV_TYPE", "int", 2, 0, 22, "MAV_TYPE in the HEARTBEAT (2: quadrotor)"),
)}  # fmt: skip
# COM_OBL_RC_ACT values (src/modules/commander/commander_params.c)
OFFBOARD_LOSS_RETURN, OFFBOARD_LOSS_LAND, OFFBOARD_LOSS_HOLD, OFFBOARD_LOSS_DISARM = 3, 4, 5, 7

# -- the onboard link's streams (src/modules/mavlink/mavlink_main.cpp, configure_streams_to_default,
# MAVLINK_MODE_ONBOARD: what SITL's 14580 <-> 14540 link streams). Hz; HEARTBEAT is always 1 Hz.
# GPS_RAW_INT is "unlimited" there (one per GPS sample): one per world step here.
ONBOARD_STREAM_RATES_HZ = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "GLOBAL_POSITION_INT": 50.0,
    "ODOMETRY": 30.0,
    "GPS_RAW_INT": 10.0,
    "BATTERY_STATUS": 0.5,
    "HOME_POSITION": 0.5,
    "TIMESYNC": 10.0,
}


def interval_us(rate_hz: float) -> int:
    """MAV_CMD_SET_MESSAGE_INTERVAL's param2 for a rate: the interval in microseconds."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"a stream rate is a positive number of Hz, got {rate_hz}")
    return round(1e6 / rate_hz)


# -- MAVLink 2 signing (src/modules/mavlink/mavlink_sign_control.cpp and its MAV_SIGN_CFG parameter) ---------------
# MAV_SIGN_CFG: 0 signing off, every frame accepted (PX4's default); 1 unsigned frames accepted on USB only; 2 never.
# With a key, PX4 signs what it sends and, in modes 1 and 2 on a UDP link, accepts unsigned only these messages
# (mavlink_sign_control.cpp `unsigned_messages`, PX4 up to v1.17; v1.18 dropped MAV_SIGN_CFG and accepts HEARTBEAT and
# RADIO_STATUS unsigned, ADSB_VEHICLE and COLLISION only on a traffic receiver's link). docs/SECURITY.md has our choices.
MSG_ID_RADIO_STATUS, MSG_ID_ADSB_VEHICLE, MSG_ID_COLLISION = 109, 246, 247
SIGNING_ACCEPTED_UNSIGNED = (MSG_ID_RADIO_STATUS, MSG_ID_ADSB_VEHICLE, MSG_ID_COLLISION)
SIGN_CFG_OFF, SIGN_CFG_NON_USB, SIGN_CFG_ALWAYS = 0, 1, 2
# PX4 signs with its MAVLink instance as the link id; SITL's onboard link (14580 + i) is its second instance.
SIGNING_LINK_ID_ONBOARD = 1
