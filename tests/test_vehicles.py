"""Simulated PX4 vehicles: real MAVLink 2 over loopback UDP from pymavlink, checked against PX4's behaviour.

MAVSDK's own example flows run in tests/test_mavsdk_flows.py; the bridge against these vehicles in
tests/test_bridge.py. Flights run on the realtime clock sped up (PX4_SIM_SPEED_FACTOR), so the
vehicle's clock (time_boot_ms, COM_OF_LOSS_T, auto-disarm) runs faster than the wall clock.
"""

from __future__ import annotations

import itertools
import math
import os
import select
import socket
import struct
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from swarmnav.bridge import px4
from swarmnav.bridge.frames import ned_to_world, world_to_ned
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.limits import VehicleLimits
from swarmnav.runtime.mission import parse_mission
from swarmnav.sim_hil.arena_frame import PX4_SITL_ORIGIN
from swarmnav.sim_hil.scenario import generate_scenario, scenario_config
from swarmnav.sim_hil.vehicles import SimulatedSwarm
from swarmnav.sim_hil.world import BatchedWorld

CFG = scenario_config("easy", uavs=2, obstacles=0)
ONE = scenario_config("easy", uavs=1, obstacles=0)
SPEED = 5.0  # simulated seconds per wall second in the flight tests
HOLD_MODE, OFFBOARD_MODE = px4.HOLD.custom_mode, px4.OFFBOARD.custom_mode
assert (HOLD_MODE, OFFBOARD_MODE) == (50593792, 393216)
ARM, SET_MODE = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE
ACCEPTED, REJECTED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED
ON_GROUND, IN_AIR = mavlink.MAV_LANDED_STATE_ON_GROUND, mavlink.MAV_LANDED_STATE_IN_AIR
NAN = math.nan
WIDE = VehicleLimits(geofence_min_m=(-100.0, -100.0, -100.0), geofence_max_m=(100.0, 100.0, 100.0), min_altitude_m=-100.0)
_next_base = itertools.count(20_000 + 10 * (os.getpid() * 7919 % 3000), 10)  # processes in parallel start apart


def free_port_base(n: int) -> int:
    """n consecutive free UDP ports on loopback, never handed out twice in this process."""
    for base in _next_base:
        socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
        try:
            for i, s in enumerate(socks):
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise AssertionError("no free UDP ports")


def make_swarm(config=CFG, **kw) -> SimulatedSwarm:
    return SimulatedSwarm(config, vehicle_port_base=free_port_base(config.n_uavs),
                          gcs_port_base=free_port_base(config.n_uavs), **kw)  # fmt: skip


class Gcs:
    """A pymavlink ground station bound where PX4 SITL vehicle `system_id` streams to (its gcs port), or on `port`
    (0: any), where the vehicle streams once the station has spoken (PX4 streams to its last sender)."""

    def __init__(self, swarm: SimulatedSwarm, system_id: int = 1, port: int | None = None) -> None:
        self.system_id = system_id
        self.vehicle = ("127.0.0.1", swarm.vehicle_ports[system_id - 1])
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", swarm.gcs_ports[system_id - 1] if port is None else port))
        self.mav = mavlink.MAVLink(self, srcSystem=245, srcComponent=190)
        self.parser = mavlink.MAVLink(None)
        self.texts: list[str] = []
        self._chunks: dict[int, list[str]] = {}

    def write(self, buf: bytes) -> None:  # pymavlink's file interface
        self.sock.sendto(buf, self.vehicle)

    def close(self) -> None:
        self.sock.close()

    def receive(self, timeout_s: float) -> list:
        msgs = []
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            if not select.select([self.sock], [], [], left)[0]:
                break
            msgs.extend(self.parser.parse_buffer(self.sock.recv(65535)) or [])
            if msgs:
                break
        for m in msgs:
            if m.get_type() == "STATUSTEXT":  # MAVLink 2 chunks (id != 0) are joined until the one shorter than 50
                self._chunks.setdefault(m.id, []).append(m.text)
                if not m.id or len(m.text) < 50:
                    self.texts.append("".join(self._chunks.pop(m.id)))
        return msgs

    def collect(self, seconds: float) -> list:
        msgs, end = [], time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            msgs.extend(self.receive(left))
        return msgs

    def wait_for(self, kind: str, timeout_s: float = 3.0, cond=lambda m: True, on_wait=None):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if on_wait is not None:
                on_wait()
            for m in self.receive(0.02):
                if m.get_type() == kind and cond(m):
                    return m
        raise AssertionError(f"no {kind} from vehicle {self.system_id} within {timeout_s} s")

    def drain(self) -> None:
        """Drop the datagrams waiting in the socket unread. A ground station reads its link all the time; a test that
        waited without reading has a socket full of old telemetry, and the kernel drops what comes next (an ACK)."""
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recv(65535)
        except BlockingIOError:
            pass
        finally:
            self.sock.setblocking(True)

    def command(self, command: int, *params: float, on_wait=None, int_frame: int | None = None, xyz=None) -> int:
        self.drain()  # the ACK below must find room in the socket
        p = list(params) + [0.0] * (7 - len(params))
        if int_frame is None:
            self.mav.send(self.mav.command_long_encode(self.system_id, 1, command, 0, *p))
        else:
            self.mav.send(self.mav.command_int_encode(self.system_id, 1, int_frame, command, 0, 0, *p[:4], *xyz))
        ack = self.wait_for("COMMAND_ACK", 2.0, lambda m: m.command == command, on_wait)
        assert (ack.target_system, ack.target_component) == (245, 190), "COMMAND_ACK must go back to its sender"
        return ack.result

    def said(self, words: str, timeout_s: float = 1.0) -> bool:
        end = time.monotonic() + timeout_s
        while not any(words in t for t in self.texts) and time.monotonic() < end:
            self.receive(0.05)
        return any(words in t for t in self.texts)

    def setpoint(self, mask: int, frame: int = mavlink.MAV_FRAME_LOCAL_NED, p=(0, 0, 0), v=(0, 0, 0), a=(0, 0, 0),
                 yaw=0.0, yaw_rate=0.0, time_boot_ms: int = 0) -> None:  # fmt: skip
        self.mav.send(self.mav.set_position_target_local_ned_encode(time_boot_ms, self.system_id, 1, frame, mask, *p, *v, *a,
                                                                    yaw, yaw_rate))  # fmt: skip

    def accel_setpoint(self, accel_ned, time_boot_ms: int = 0) -> None:
        self.setpoint(px4.TYPE_MASK_ACCELERATION, a=accel_ned, time_boot_ms=time_boot_ms)

    def stream(self, send, seconds: float, rate_hz: float = 20.0) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            send()
            self.collect(1.0 / rate_hz)

    def param(self, name: str, value: float | None = None, kind: int = mavlink.MAV_PARAM_TYPE_REAL32):
        if value is None:
            self.mav.send(self.mav.param_request_read_encode(self.system_id, 1, name.encode(), -1))
        else:
            if kind == mavlink.MAV_PARAM_TYPE_INT32:
                value = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            self.mav.send(self.mav.param_set_encode(self.system_id, 1, name.encode(), value, kind))
        return self.wait_for("PARAM_VALUE", 2.0, lambda m: m.param_id == name)

    def heartbeat(self, timeout_s: float = 3.0, cond=lambda m: True):
        return self.wait_for("HEARTBEAT", timeout_s, lambda m: m.get_srcSystem() == self.system_id and cond(m))


def wait_until(predicate, timeout_s: float, what: str, on_wait=None) -> float:
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"{what} did not happen within {timeout_s} s")
        if on_wait is not None:
            on_wait()
        time.sleep(0.01)
    return time.monotonic() - start


@pytest.fixture
def flying(request):
    """One vehicle in free flight, sped up, on the ground and disarmed, and a ground station on its port."""
    kw = getattr(request, "param", {})
    swarm = make_swarm(ONE, speed_factor=SPEED, **kw).start()
    gcs = Gcs(swarm)
    gcs.mav.send(gcs.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    gcs.heartbeat()  # a new peer hears one at once
    try:
        yield swarm, gcs
    finally:
        gcs.close()
        swarm.close()


def status(swarm, i: int = 0):
    return swarm.vehicle_status()[i]


# -- streams, identity, requests ---------------------------------------------------------------------------------------
def test_streams_identity_and_requests_follow_px4_sitls_onboard_link():
    with make_swarm() as swarm:
        swarm.start()
        gcs = Gcs(swarm, system_id=2)  # PX4 SITL: the vehicle streams to its gcs port before anyone speaks
        try:
            hb = gcs.heartbeat()
            assert (hb.get_srcSystem(), hb.get_srcComponent()) == (2, mavlink.MAV_COMP_ID_AUTOPILOT1)
            assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # free flight: on the ground, disarmed
            assert hb.custom_mode == HOLD_MODE and hb.system_status == mavlink.MAV_STATE_STANDBY
            msgs = gcs.collect(1.2)
            counts = {k: sum(m.get_type() == k for m in msgs) / 1.2 for k in px4.ONBOARD_STREAM_RATES_HZ}
            for name, hz in px4.ONBOARD_STREAM_RATES_HZ.items():  # PX4's onboard rates (mavlink_main.cpp)
                if hz >= 5:
                    assert 0.6 * hz <= counts[name] <= 1.4 * hz + 1, (name, counts[name], hz)
            assert all(m.get_srcSystem() == 2 for m in msgs)
            ess = next(m for m in msgs if m.get_type() == "EXTENDED_SYS_STATE")
            assert ess.landed_state == ON_GROUND
            pad = swarm.positions()[1]
            assert pad[2] == pytest.approx(CFG.uav_radius_m, abs=2e-3)  # on the floor, below its scenario start
            np.testing.assert_allclose(pad[:2], swarm.scenario.starts[1][:2])
            local = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
            times = [m.time_boot_ms for m in local]
            assert times == sorted(times) and times[-1] - times[0] >= 800
            np.testing.assert_allclose(ned_to_world([local[-1].x, local[-1].y, local[-1].z]), pad, atol=1e-5)
            glob = next(m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT")
            north, east, down = world_to_ned(pad)
            assert glob.lat == pytest.approx((PX4_SITL_ORIGIN.latitude_deg + math.degrees(north / 6378137.0)) * 1e7, abs=2)
            assert glob.relative_alt == 0 and glob.alt == round((PX4_SITL_ORIGIN.altitude_m - down) * 1000)
            gps = next(m for m in msgs if m.get_type() == "GPS_RAW_INT")
            assert gps.fix_type == mavlink.GPS_FIX_TYPE_3D_FIX and gps.satellites_visible >= 10 and gps.lat == glob.lat
            assert next(m for m in msgs if m.get_type() == "ATTITUDE_QUATERNION").q1 == pytest.approx(1.0)
            assert next(m for m in msgs if m.get_type() == "TIMESYNC").tc1 == 0  # PX4 asks its peer for the time

            assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == ACCEPTED
            version = gcs.wait_for("AUTOPILOT_VERSION")
            for cap in ("MAVLINK2", "MISSION_INT", "COMMAND_INT", "PARAM_ENCODE_BYTEWISE", "SET_POSITION_TARGET_LOCAL_NED",
                        "SET_POSITION_TARGET_GLOBAL_INT"):  # fmt: skip
                assert version.capabilities & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{cap}"), cap
            assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242) == ACCEPTED
            home = gcs.wait_for("HOME_POSITION")  # home is where it stands (PX4 sets it there), the origin the corner
            np.testing.assert_allclose([home.x, home.y, home.z], world_to_ned(pad), atol=1e-5)
            assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 49) == ACCEPTED
            assert gcs.wait_for("GPS_GLOBAL_ORIGIN").latitude == round(PX4_SITL_ORIGIN.latitude_deg * 1e7)
            for name in ("BATTERY_STATUS", "ODOMETRY", "GPS_RAW_INT"):
                assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, getattr(mavlink, f"MAVLINK_MSG_ID_{name}")) == ACCEPTED
                gcs.wait_for(name)
            assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999) == mavlink.MAV_RESULT_DENIED

            # 511: BATTERY_STATUS to 10 Hz and LOCAL_POSITION_NED off; 510 reads an interval back; 0 = the default
            assert gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 147, 100_000) == ACCEPTED
            assert gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, -1) == ACCEPTED
            gcs.collect(0.15)
            msgs = gcs.collect(0.5)
            assert 3 <= sum(m.get_type() == "BATTERY_STATUS" for m in msgs) <= 8
            assert not any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs)
            assert gcs.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 147) == ACCEPTED
            assert gcs.wait_for("MESSAGE_INTERVAL", cond=lambda m: m.message_id == 147).interval_us == 100_000
            assert gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 0) == ACCEPTED
            gcs.collect(0.1)
            assert sum(m.get_type() == "LOCAL_POSITION_NED" for m in gcs.collect(0.5)) >= 10
        finally:
            gcs.close()


# -- commander: arming, modes, takeoff, landing ----------------------------------------------------------------------
@pytest.mark.parametrize("flying", [{"limits": VehicleLimits()}], indirect=True)
def test_arming_offboard_entry_and_disarming_follow_px4s_commander(flying):
    swarm, gcs = flying
    assert gcs.command(SET_MODE, 1.0, 6.0) == REJECTED  # OFFBOARD needs a setpoint younger than COM_OF_LOSS_T
    assert gcs.said("Switching to OFFBOARD is currently not possible")
    assert gcs.command(SET_MODE, 1.0, 3.0) == REJECTED and gcs.said("no manual control input")  # POSCTL: no RC
    assert gcs.command(SET_MODE, 1.0, 4.0, 6.0) == ACCEPTED  # LAND: accepted, and no arming in it
    assert gcs.command(ARM, 1) == REJECTED and gcs.said("Arming denied: LAND mode")
    assert gcs.command(ARM, 2) == mavlink.MAV_RESULT_UNSUPPORTED  # neither arm (1) nor disarm (0)
    assert gcs.command(SET_MODE, 1.0, 4.0, 3.0) == ACCEPTED
    # MAVSDK's offboard example: arm, one setpoint, start at once (offboardCheck.cpp: the last one is fresh enough)
    assert gcs.command(ARM, 1) == ACCEPTED
    hb = gcs.heartbeat(cond=lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)  # sent at once on the change
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE
    gcs.setpoint(px4.TYPE_MASK_VELOCITY, v=(0.0, 0.0, -0.5))
    assert gcs.command(SET_MODE, 1.0, 6.0) == ACCEPTED
    assert gcs.heartbeat(cond=lambda m: m.custom_mode == OFFBOARD_MODE)
    climb = lambda: gcs.setpoint(px4.TYPE_MASK_VELOCITY, v=(0.0, 0.0, -0.5))  # noqa: E731
    wait_until(lambda: status(swarm).landed_state == IN_AIR, 3.0, "takeoff in OFFBOARD", climb)
    assert gcs.command(ARM, 0, on_wait=climb) == REJECTED and gcs.said("Disarming denied: not landed")
    # the offboard-loss failsafe: no setpoint for COM_OF_LOSS_T -> COM_OBL_RC_ACT (default from the limits: Hold)
    wait_until(lambda: status(swarm).mode == "HOLD", 1.0, "offboard loss -> HOLD")
    assert gcs.said("Failsafe: no offboard setpoint") and swarm.vehicle_stats()[0].offboard_losses == 1
    wait_until(lambda: not swarm.velocities()[0].any(), 2.0, "braking to a hover in HOLD")
    assert gcs.command(ARM, 0, px4.ARM_DISARM_FORCE_MAGIC) == ACCEPTED  # forced: the kill switch
    wait_until(lambda: status(swarm).landed_state == ON_GROUND, 3.0, "a disarmed vehicle comes down")


def test_takeoff_hold_land_and_auto_disarm(flying):
    swarm, gcs = flying
    assert gcs.param("COM_DISARM_PRFLT", 1.0).param_value == 1.0
    assert gcs.command(ARM, 1) == ACCEPTED
    wait_until(lambda: not status(swarm).armed, 1.0, "auto preflight disarm after COM_DISARM_PRFLT")
    assert gcs.said("Disarmed by auto preflight disarming")
    assert gcs.param("MIS_TAKEOFF_ALT", 0.7).param_value == pytest.approx(0.7)
    home = swarm.positions()[0]
    assert gcs.command(ARM, 1) == ACCEPTED
    assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN) == ACCEPTED
    assert gcs.heartbeat(cond=lambda m: m.custom_mode == px4.TAKEOFF.custom_mode)
    wait_until(lambda: status(swarm).mode == "HOLD", 3.0, "takeoff done, then HOLD (AUTO.LOITER)")
    p = swarm.positions()[0]
    assert p[2] - home[2] == pytest.approx(0.7, abs=0.06) and np.allclose(p[:2], home[:2], atol=1e-6)
    assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN) == ACCEPTED
    assert gcs.said("Already higher than takeoff altitude")
    assert gcs.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, NAN) == ACCEPTED
    wait_until(lambda: status(swarm).landed_state == ON_GROUND, 3.0, "landed")
    assert gcs.said("Landing detected")
    wait_until(lambda: not status(swarm).armed, 1.5, "auto disarm after COM_DISARM_LAND")
    assert status(swarm).mode == "HOLD"  # after an auto mode that ends on the ground, back to Hold (armable)
    assert swarm.positions()[0][2] >= CFG.uav_radius_m and swarm.vehicle_stats()[0].crashes == 0


def test_return_to_launch_and_reposition(flying):
    swarm, gcs = flying
    home = swarm.positions()[0].copy()
    assert gcs.command(mavlink.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, NAN, NAN, NAN) == REJECTED  # disarmed
    assert gcs.command(ARM, 1) == ACCEPTED
    # DO_REPOSITION from the ground (as COMMAND_INT, MAVSDK's goto_location): climbs, then flies there; a target beyond
    # the geofence is flown to the nearest point inside it
    lat, lon, alt = PX4_SITL_ORIGIN.global_from_world((1.0, 1.0, 50.0))
    xyz = (round(lat * 1e7), round(lon * 1e7), alt)
    assert gcs.command(mavlink.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, int_frame=mavlink.MAV_FRAME_GLOBAL_INT, xyz=xyz) == ACCEPTED
    assert gcs.said("outside the geofence")
    top = VehicleLimits().fence_high[2]
    wait_until(lambda: np.linalg.norm(swarm.positions()[0] - [1.0, 1.0, top]) < 0.05, 8.0, "reposition")
    assert gcs.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ACCEPTED
    assert gcs.heartbeat(cond=lambda m: m.custom_mode == px4.RTL.custom_mode)
    wait_until(lambda: status(swarm).landed_state == ON_GROUND, 12.0, "return and land at home")
    np.testing.assert_allclose(swarm.positions()[0][:2], home[:2], atol=0.15)
    wait_until(lambda: not status(swarm).armed, 1.5, "auto disarm after landing")
    assert swarm.vehicle_stats()[0].crashes == 0


# -- setpoints ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("flying", [{"start": "air"}], indirect=True)
def test_setpoint_frames_masks_and_refusals_as_px4_reads_them(flying):
    swarm, gcs = flying  # in the air, armed in HOLD
    start = swarm.positions()[0].copy()
    assert status(swarm).armed and status(swarm).landed_state == IN_AIR
    inward = np.sign(np.asarray(CFG.arena_size_m) / 2 - start)  # every move below heads towards the middle
    facing = math.pi / 2 * inward[0]  # east (+90 deg) or west (-90 deg)
    # per-axis masks: north by position, east by velocity, down by acceleration (0: stay), yaw to face east or west
    mask = px4.IGNORE_PY | px4.IGNORE_PZ | px4.IGNORE_VX | px4.IGNORE_VZ | px4.IGNORE_AX | px4.IGNORE_AY | px4.IGNORE_YAW_RATE
    target_north = world_to_ned(start)[0] + 0.3 * inward[1]
    east = 0.4 * inward[0]
    mixed = lambda: gcs.setpoint(mask, p=(target_north, 0, 0), v=(0, east, 0), a=(0, 0, 0), yaw=facing)  # noqa: E731
    mixed()
    assert gcs.command(SET_MODE, 1.0, 6.0, on_wait=mixed) == ACCEPTED
    gcs.stream(mixed, 0.4)
    p, v = swarm.positions()[0], swarm.velocities()[0]
    assert abs(ned_to_world([target_north, 0, 0])[1] - p[1]) < 0.1 and v[0] == pytest.approx(east, abs=0.05)  # north, east
    assert p[2] == pytest.approx(start[2], abs=0.02)
    att = gcs.wait_for("ATTITUDE")
    assert att.yaw == pytest.approx(facing, abs=0.15)
    # BODY_NED velocity: forward is where the vehicle faces (east or west now)
    body = lambda: gcs.setpoint(px4.TYPE_MASK_VELOCITY_BODY, frame=mavlink.MAV_FRAME_BODY_NED, v=(0.5, 0, 0))  # noqa: E731
    gcs.stream(body, 0.3)
    v = swarm.velocities()[0]
    assert v[0] == pytest.approx(0.5 * inward[0], abs=0.07) and abs(v[1]) < 0.07  # world x is east
    # LOCAL_OFFSET_NED position: 0.3 m up from where it is when the setpoint arrives
    here = swarm.positions()[0].copy()
    gcs.setpoint(px4.TYPE_MASK_POSITION, frame=mavlink.MAV_FRAME_LOCAL_OFFSET_NED, p=(0, 0, -0.3), yaw=facing)
    offset_target = here + [0, 0, 0.3]
    hold_it = lambda: gcs.setpoint(px4.TYPE_MASK_POSITION, p=tuple(world_to_ned(offset_target)), yaw=facing)  # noqa: E731
    gcs.stream(hold_it, 0.8)
    assert swarm.positions()[0][2] == pytest.approx(offset_target[2], abs=0.03)
    # SET_POSITION_TARGET_GLOBAL_INT, altitude above home
    lat, lon, _ = PX4_SITL_ORIGIN.global_from_world(start)
    glob = lambda: gcs.mav.send(gcs.mav.set_position_target_global_int_encode(  # noqa: E731
        0, 1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, px4.TYPE_MASK_POSITION, round(lat * 1e7), round(lon * 1e7),
        0.5, 0, 0, 0, 0, 0, 0, 0, 0))  # fmt: skip
    gcs.stream(glob, 1.0)
    home_z = CFG.uav_radius_m + 1e-3  # home is on the floor below the start
    np.testing.assert_allclose(swarm.positions()[0], [start[0], start[1], home_z + 0.5], atol=0.05)
    # refused, each with a STATUSTEXT that says why: a force setpoint, a frame PX4 does not fly, an infinite value
    before = swarm.vehicle_stats()[0].setpoints_unsupported
    gcs.setpoint(px4.TYPE_MASK_ACCELERATION | px4.FORCE_SETPOINT)
    gcs.setpoint(px4.TYPE_MASK_ACCELERATION, frame=mavlink.MAV_FRAME_GLOBAL)
    gcs.setpoint(px4.TYPE_MASK_VELOCITY, v=(math.inf, 0, 0))
    gcs.mav.send(gcs.mav.set_attitude_target_encode(0, 1, 1, 0, (1, 0, 0, 0), 0, 0, 0, 0.5))
    assert gcs.said("force setpoints") and gcs.said("frame 0") and gcs.said("infinite") and gcs.said("SET_ATTITUDE_TARGET")
    stats = swarm.vehicle_stats()[0]
    assert stats.setpoints_unsupported == before + 3 and stats.attitude_targets_refused == 1


@pytest.mark.parametrize("flying", [{"start": "air", "limits": VehicleLimits(v_max_mps=1.0)}], indirect=True)
def test_the_vehicles_own_envelope_caps_speed_and_brakes_at_the_fence(flying):
    swarm, gcs = flying
    limits = VehicleLimits(v_max_mps=1.0)
    assert gcs.param("MPC_XY_VEL_MAX").param_value == 1.0  # PX4's speed parameters default from the limits file
    up = lambda: gcs.setpoint(px4.TYPE_MASK_ACCELERATION, a=(0, 0, -2.0))  # noqa: E731  full acceleration at the ceiling
    up()
    assert gcs.command(SET_MODE, 1.0, 6.0, on_wait=up) == ACCEPTED
    gcs.stream(up, 1.2)
    p = swarm.positions()[0]
    assert p[2] <= limits.fence_high[2] and p[2] == pytest.approx(limits.fence_high[2], abs=0.02)  # stopped at it
    assert swarm.vehicle_stats()[0].crashes == 0 and swarm.vehicle_stats()[0].envelope_interventions > 0
    assert gcs.param("MPC_XY_VEL_MAX", 0.5).param_value == 0.5  # a parameter write changes the behaviour
    east = lambda: gcs.setpoint(px4.TYPE_MASK_VELOCITY, v=(0, 2.0, 0))  # noqa: E731
    gcs.stream(east, 0.5)
    assert swarm.velocities()[0][0] == pytest.approx(0.5, abs=0.02)


# -- parameters and missions -------------------------------------------------------------------------------------------
def test_parameters_read_write_and_refuse_as_px4s_parameter_protocol(flying):
    _, gcs = flying
    gcs.mav.send(gcs.mav.param_request_list_encode(1, 1))
    values = {m.param_id: m for m in gcs.collect(0.3) if m.get_type() == "PARAM_VALUE"}
    for name in ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MIS_TAKEOFF_ALT", "RTL_RETURN_ALT", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP",
                 "MPC_ACC_HOR", "NAV_ACC_RAD", "MAV_SYS_ID", "COM_DISARM_LAND"):  # fmt: skip
        assert name in values, name
    assert len(values) == values["MAV_SYS_ID"].param_count and {m.param_index for m in values.values()} == set(range(len(values)))
    as_int = lambda m: struct.unpack("<i", struct.pack("<f", m.param_value))[0]  # noqa: E731 (PX4: integers bytewise)
    assert values["MAV_SYS_ID"].param_type == mavlink.MAV_PARAM_TYPE_INT32 and as_int(values["MAV_SYS_ID"]) == 1
    assert as_int(gcs.param("COM_OBL_RC_ACT", 4, mavlink.MAV_PARAM_TYPE_INT32)) == 4
    assert gcs.param("RTL_RETURN_ALT", 1.5).param_value == 1.5
    assert gcs.param("RTL_RETURN_ALT", NAN).param_value == 1.5 and gcs.said("not a finite number")  # refused: unchanged
    assert gcs.param("MPC_XY_VEL_MAX", -3).param_value != -3 and gcs.said("must be in")
    gcs.mav.send(gcs.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert gcs.said("unknown param: NO_SUCH_PARAM")
    gcs.mav.send(gcs.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1))
    assert not any(m.get_type() == "PARAM_VALUE" for m in gcs.collect(0.3))  # PX4 does not answer an unknown name


def test_mission_upload_download_clear_and_refusals(flying):
    swarm, gcs = flying
    lat, lon, _ = PX4_SITL_ORIGIN.global_from_world((2.0, 2.0, 0.0))

    def upload(items: list[tuple], mission_type=mavlink.MAV_MISSION_TYPE_MISSION) -> int:
        """MISSION_COUNT, then each item the vehicle asks for, until its MISSION_ACK (returned)."""
        gcs.mav.send(gcs.mav.mission_count_encode(1, 1, len(items), mission_type))
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            for m in gcs.receive(0.05):
                if m.get_type() == "MISSION_ACK":
                    return m.type
                if m.get_type() == "MISSION_REQUEST_INT":
                    frame, command, *params, z = items[m.seq]
                    gcs.mav.send(gcs.mav.mission_item_int_encode(1, 1, m.seq, frame, command, 0, 1, *params,
                                                                 round(lat * 1e7), round(lon * 1e7), z))  # fmt: skip
        raise AssertionError("no MISSION_ACK")

    rel = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    items = [(rel, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, NAN, 1.0), (mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_DO_CHANGE_SPEED,
             1, 0.5, -1, 0, 0), (mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0)]  # fmt: skip
    assert upload(items) == mavlink.MAV_MISSION_ACCEPTED
    gcs.mav.send(gcs.mav.mission_request_list_encode(1, 1))
    assert gcs.wait_for("MISSION_COUNT").count == 3
    gcs.mav.send(gcs.mav.mission_request_int_encode(1, 1, 1))
    item = gcs.wait_for("MISSION_ITEM_INT")
    assert (item.seq, item.command, item.param2) == (1, mavlink.MAV_CMD_DO_CHANGE_SPEED, 0.5)
    assert gcs.wait_for("MISSION_CURRENT", 2.0).total == 3
    assert upload([(mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0, 1.0)]) == (
        mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    )
    assert gcs.said("Mission rejected")
    assert upload(items[:1], mavlink.MAV_MISSION_TYPE_FENCE) == mavlink.MAV_MISSION_UNSUPPORTED
    gcs.mav.send(gcs.mav.mission_request_list_encode(1, 1))
    assert gcs.wait_for("MISSION_COUNT").count == 3  # the refused uploads changed nothing
    gcs.mav.send(gcs.mav.mission_clear_all_encode(1, 1))
    assert gcs.wait_for("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
    gcs.mav.send(gcs.mav.mission_request_list_encode(1, 1))
    assert gcs.wait_for("MISSION_COUNT").count == 0
    assert gcs.command(SET_MODE, 1.0, 4.0, 4.0) == REJECTED and gcs.said("no mission uploaded")


# -- crashes -------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("flying", [{"start": "air", "limits": WIDE}], indirect=True)
def test_a_crash_disarms_says_so_reports_on_ground_and_refuses_to_arm(flying):
    swarm, gcs = flying  # limits without a fence, so that nothing stops it before the wall
    west = lambda: gcs.accel_setpoint((0.0, -2.0, 0.0))  # noqa: E731
    west()
    assert gcs.command(SET_MODE, 1.0, 6.0, on_wait=west) == ACCEPTED
    wait_until(lambda: status(swarm).crashed is not None, 5.0, "a crash into the west wall", west)
    assert status(swarm).crashed == "wall" and not status(swarm).armed and status(swarm).landed_state == ON_GROUND
    assert gcs.heartbeat(cond=lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    assert gcs.wait_for("EXTENDED_SYS_STATE").landed_state == ON_GROUND
    assert gcs.said("Crash detected: collision with a wall")
    assert gcs.command(ARM, 1) == REJECTED and gcs.said("Arming denied: crashed into a wall")
    assert swarm.vehicle_stats()[0].crashes == 1 and swarm.crashes[0][1:] == (1, "wall")


# -- the harness: lockstep episodes, restores, determinism ------------------------------------------------------------
class EchoingSwarmClient(threading.Thread):
    """Answers every LOCAL_POSITION_NED with an acceleration setpoint that echoes its time_boot_ms.

    The acceleration is a PD law towards the vehicle's target of the current episode (from the
    swarm's on_episode_start missions), computed from the received float32 state only; `aim` overrides
    the target of a vehicle (a point beyond a wall crashes it).
    """

    def __init__(self, swarm: SimulatedSwarm, aim: dict | None = None) -> None:
        super().__init__(daemon=True)
        self.swarm = swarm
        self.aim = aim or {}
        self.targets = {}  # system id -> NED target
        self.gcs = [Gcs(swarm, i + 1) for i in range(swarm.config.n_uavs)]
        self.states = {g.system_id: {} for g in self.gcs}  # system id -> {time_boot_ms: world position}
        self.sent = {g.system_id: {} for g in self.gcs}  # system id -> {time_boot_ms: world acceleration}
        self.heartbeats = {g.system_id: [] for g in self.gcs}
        self.done = threading.Event()

    def on_episode_start(self, start) -> None:
        mission = parse_mission(start.mission)
        for vid, target in zip(mission.vehicle_ids, mission.targets):
            self.targets[vid] = world_to_ned(self.aim.get(vid, target))

    def run(self) -> None:
        next_command_s = time.monotonic() + 0.3  # after a few echoes (PX4 needs one fresh setpoint)
        flying = dict.fromkeys(self.states, False)
        socks = {g.sock: g for g in self.gcs}
        while not self.done.is_set():
            if time.monotonic() > next_command_s:  # OFFBOARD (already armed in the air), again until done
                for g in self.gcs:
                    if not flying[g.system_id]:
                        g.mav.send(g.mav.command_long_encode(g.system_id, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
                        g.mav.send(g.mav.command_long_encode(g.system_id, 1, SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
                next_command_s += 0.5
            for sock in select.select(list(socks), [], [], 0.05)[0]:
                g = socks[sock]
                for m in g.parser.parse_buffer(sock.recv(65535)) or []:
                    if m.get_type() == "HEARTBEAT":
                        armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                        flying[g.system_id] = armed and m.custom_mode == OFFBOARD_MODE
                        self.heartbeats[g.system_id].append(armed)
                    if m.get_type() == "LOCAL_POSITION_NED" and g.system_id in self.targets:
                        p, v = np.array([m.x, m.y, m.z]), np.array([m.vx, m.vy, m.vz])
                        self.states[g.system_id][m.time_boot_ms] = ned_to_world(p)
                        accel = 1.5 * (self.targets[g.system_id] - p) - 1.2 * v
                        self.sent[g.system_id][m.time_boot_ms] = ned_to_world(accel.astype(np.float32))  # as on the wire
                        g.accel_setpoint(tuple(accel.tolist()), m.time_boot_ms)

    def close(self) -> None:
        self.done.set()
        self.join(2.0)
        for g in self.gcs:
            g.close()


def fly_lockstep(seed: int, limits: VehicleLimits = WIDE, aim: dict | None = None, episodes: int = 2, obstacles: int = 4):
    config = scenario_config("easy", uavs=2, obstacles=obstacles)
    swarm = make_swarm(config, seed=seed, clock="lockstep", episodes=episodes, lockstep_timeout_s=10.0, limits=limits,
                       start_when_offboard=True)  # fmt: skip
    client = EchoingSwarmClient(swarm, aim)
    swarm.on_episode_start = client.on_episode_start
    try:
        client.start()
        swarm.start()
        assert swarm.wait(60.0), "the lockstep episodes did not finish"
        time.sleep(0.2)  # the client reads the last state
        return swarm, client
    finally:
        client.close()
        swarm.close()


def test_lockstep_steps_once_per_echoed_setpoint_round_and_is_deterministic():
    swarm, client = fly_lockstep(seed=7)
    results, trajectories = swarm.results, swarm.trajectories
    assert swarm.lockstep_timeouts == 0 and len(results) == 2
    steps = [r.steps for r in results]
    assert swarm.sim_step == sum(steps) and [len(t) for t in trajectories] == [s + 1 for s in steps]
    dt_ms = round(CFG.dt_s * 1000)
    for vid, states in client.states.items():
        # One LOCAL_POSITION_NED time per world step, none skipped: the world waited for every round.
        assert sorted(states) == [k * dt_ms for k in range(swarm.sim_step + 1)]
        assert swarm.vehicle_stats()[vid - 1].setpoints_echoed >= swarm.sim_step
        # The state sent after step k is the world's: episode 0, then (teleported) episode 1's start.
        seen = np.array([states[k * dt_ms] for k in range(swarm.sim_step + 1)])
        world = np.concatenate([trajectories[0][:-1, vid - 1], trajectories[1][:, vid - 1]])
        np.testing.assert_allclose(seen, world, atol=1e-5)
    assert results[0].seed == 7 and results[1].seed == 8

    # Replaying the answers in a bare world gives the swarm's episodes exactly: step k flew the
    # setpoint that echoed state k (NED -> world, / a_max), and the world's own code scored it.
    config, k = swarm.config, 0
    for episode, (result, trajectory) in enumerate(zip(results, trajectories)):
        world = BatchedWorld(config, 1)
        world.load_scenario(0, generate_scenario(config, 7 + episode))
        for row in range(1, result.steps + 1):
            accel = np.stack([client.sent[vid][k * dt_ms] for vid in (1, 2)])
            replay = world.step(np.clip(accel / config.a_max_mps2, -1.0, 1.0)[None])
            np.testing.assert_array_equal(world.positions[0], trajectory[row])
            k += 1
        assert replay.finished[0][1].to_json() == result.to_json()
        world.close()

    again, _ = fly_lockstep(seed=7)
    assert again.lockstep_timeouts == 0
    for a, b in zip(trajectories, again.trajectories, strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(results, again.results, strict=True):
        assert a.to_json() == b.to_json()


def test_a_crashed_vehicle_flies_again_only_in_the_harness_next_episode():
    """Both vehicles aimed through the walls: each crashes (disarmed, counted once by the world), the episode ends
    when both have, and the next one starts with both restored, armed in OFFBOARD at their new starts."""
    swarm, client = fly_lockstep(seed=3, aim={1: np.array([-5.0, 3.0, 1.0]), 2: np.array([3.0, 11.0, 1.0])}, obstacles=0)
    first, second = swarm.results
    assert first.collisions.tolist() == [1, 1] and first.collision_kinds[:, 2].tolist() == [1, 1]  # one wall crash each
    assert first.steps < 100 and swarm.lockstep_timeouts == 0  # ended by the crashes, no vehicle left waiting
    assert sorted(c[1:] for c in swarm.crashes) == [(1, "wall"), (1, "wall"), (2, "wall"), (2, "wall")]
    for armed in client.heartbeats.values():  # disarmed at the crash, armed again at the next episode's start
        assert False in armed and True in armed[armed.index(False) :]
    assert second.collisions.tolist() == [1, 1]  # flown again, into the walls again
    assert [s.crashes for s in swarm.vehicle_stats()] == [2, 2]


# -- ports and the command line -----------------------------------------------------------------------------------------
def test_bad_settings_and_a_port_in_use_are_one_clear_error():
    with make_swarm() as swarm:
        with pytest.raises(SwarmnavError, match="cannot bind UDP .* for vehicle 1"):
            SimulatedSwarm(CFG, vehicle_port_base=swarm.vehicle_ports[0], gcs_port_base=free_port_base(2))
    with pytest.raises(SwarmnavError, match="--episodes needs --start air"):
        make_swarm(episodes=2, start="ground")
    with pytest.raises(SwarmnavError, match="speed-factor"):
        make_swarm(speed_factor=0.0)


def test_run_vehicles_serves_the_px4_sitl_ports_and_exits_cleanly(capsys):
    from swarmnav.sim_hil.vehicles import VEHICLE_PORT_BASE, run_vehicles

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind(("127.0.0.1", VEHICLE_PORT_BASE))
    except OSError:
        pytest.skip("UDP 14580 is in use (PX4 SITL or swarmnav vehicles running)")
    finally:
        probe.close()
    rc = run_vehicles("easy", 3, 1, 2, "realtime", 30.0, duration_s=0.3, episodes=None)
    out = capsys.readouterr().out
    assert rc == 0
    assert "vehicle 1: udp 127.0.0.1:14580 -> 127.0.0.1:14540" in out and "free flight" in out and "start ground" in out


def _setpoint_frame(mav, time_boot_ms: int, mask: int = px4.TYPE_MASK_ACCELERATION, frame=mavlink.MAV_FRAME_LOCAL_NED,
                    values=(0.0,) * 9) -> bytes:  # fmt: skip
    msg = mav.set_position_target_local_ned_encode(time_boot_ms, 1, 1, frame, mask, *values, 0.0, 0.0)
    return bytes(msg.pack(mav))


def test_a_local_ned_setpoint_is_read_value_for_value_as_ned_to_world_reads_it():
    swarm = make_swarm(ONE, start="air")
    try:
        link = swarm.links[0]
        rng = np.random.default_rng(3)
        masks = (px4.TYPE_MASK_ACCELERATION, px4.TYPE_MASK_POSITION, px4.TYPE_MASK_VELOCITY, 0)
        for mask in masks:
            for values in (rng.normal(size=9), np.zeros(9), -np.zeros(9)):
                msg = mavlink.MAVLink_set_position_target_local_ned_message(7, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                                             *values, 0.0, 0.0)  # fmt: skip
                sp = link._decode_local_setpoint(msg)
                for field, bits, vector in (
                    ("position", (px4.IGNORE_PX, px4.IGNORE_PY, px4.IGNORE_PZ), values[:3]),
                    ("velocity", (px4.IGNORE_VX, px4.IGNORE_VY, px4.IGNORE_VZ), values[3:6]),
                    ("acceleration", (px4.IGNORE_AX, px4.IGNORE_AY, px4.IGNORE_AZ), values[6:]),
                ):
                    ned = np.array([math.nan if mask & bit else float(x) for bit, x in zip(bits, vector)])
                    want = ned_to_world(ned + link.origin_ned) if field == "position" else ned_to_world(ned)
                    assert getattr(sp, field).tobytes() == want.tobytes(), (mask, field)  # bit for bit, NaNs too
        nothing = mavlink.MAVLink_set_position_target_local_ned_message(7, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x01FF,
                                                                         *([0.0] * 11))  # fmt: skip
        assert "none of position" in link._decode_local_setpoint(nothing)
    finally:
        swarm.close()


def test_setpoint_latency_ends_when_the_setpoint_reaches_the_vehicle_not_when_its_host_reads_it():
    swarm = make_swarm(ONE, start="air")
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        gcs.bind(("127.0.0.1", swarm.gcs_ports[0]))
        link = swarm.links[0]
        link.send_state()  # the state (LOCAL_POSITION_NED) leaves now
        sent_ms = link.state_time_ms
        answer = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
        gcs.sendto(_setpoint_frame(answer, sent_ms), ("127.0.0.1", swarm.vehicle_ports[0]))
        time.sleep(0.3)  # the host is busy elsewhere: the setpoint waits in the vehicle's socket
        link.receive(time.monotonic())
        assert link.stats.setpoints_timed == 1 and len(link.latencies_s) == 1
        assert 0 <= link.latencies_s[0] < 0.15  # from the state's send to the setpoint's arrival
        assert link.stats.setpoint_read_delay_us >= 250_000  # the wait for the host, counted apart
    finally:
        gcs.close()
        swarm.close()


def test_a_pass_sends_every_vehicles_state_before_any_vehicles_other_streams():
    swarm = make_swarm(scenario_config("easy", uavs=3, obstacles=0), start="air")
    try:
        sent: list[tuple[int, bool]] = []  # (system id, the datagram holds a LOCAL_POSITION_NED)
        for link in swarm.links:

            def sendto(datagram, peer, link=link, real=link.sock.sendto):
                parser = mavlink.MAVLink(None)
                kinds = [m.get_type() for m in parser.parse_buffer(datagram) or []]
                sent.append((link.system_id, "LOCAL_POSITION_NED" in kinds))
                return real(datagram, peer)

            link.sock = _Socket(link.sock, sendto)
        swarm._started = True  # the world steps on its realtime schedule
        swarm._next_step_s = math.inf
        swarm._tick(1e6)  # every stream is due
        states = [i for i, (_, state) in enumerate(sent) if state]
        assert sorted(vid for vid, state in sent if state) == [1, 2, 3]
        assert max(states) < min(i for i, (_, state) in enumerate(sent) if not state)
    finally:
        for link in swarm.links:
            link.sock = getattr(link.sock, "inner", link.sock)
        swarm.close()


class _Socket:
    """A socket whose sendto is watched."""

    def __init__(self, inner, sendto) -> None:
        self.inner, self.sendto = inner, sendto

    def __getattr__(self, name):
        return getattr(self.inner, name)
