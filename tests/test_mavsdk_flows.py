"""MAVSDK-Python's own example flows against the simulated vehicles, only the connection string changed.

Each test replays one of MAVSDK-Python's examples (examples/takeoff_and_land.py, offboard_velocity_ned.py,
offboard_position_ned.py, offboard_velocity_body.py, goto.py, mission.py, telemetry.py, the param calls and
action.return_to_launch()) through MAVSDK 4.x, the native binding, against `swarmnav vehicles --uavs 1
--obstacles 0` (PX4 SITL's empty world has no obstacles either). The examples fly tens of metres; the
arena is 6 x 6 x 2 m, so every move ends at the geofence (the limits file's box), where the vehicle brakes
as its own envelope says. One vehicle and one MAVSDK connection serve every flow; each flow starts with the
vehicle on the ground, disarmed, and ends so again. The clock runs SPEED times faster than the wall clock,
so the examples' sleeps are divided by SPEED.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from test_vehicles import free_port_base

from swarmnav.runtime.limits import VehicleLimits
from swarmnav.sim_hil.arena_frame import PX4_SITL_ORIGIN
from swarmnav.sim_hil.scenario import scenario_config
from swarmnav.sim_hil.vehicles import SimulatedSwarm

mavsdk = pytest.importorskip("mavsdk", minversion="4")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan  # noqa: E402
from mavsdk.plugins.offboard import Offboard, PositionNedYaw, VelocityBodyYawspeed, VelocityNedYaw  # noqa: E402
from mavsdk.plugins.param import Param  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402

SPEED = 5.0
CONFIG = scenario_config("easy", uavs=1, obstacles=0)
FENCE_LOW, FENCE_HIGH = VehicleLimits().fence_low, VehicleLimits().fence_high


class Drone:
    """One MAVSDK ground station on the vehicle's PX4 SITL port, with the examples' plugins."""

    def __init__(self, swarm: SimulatedSwarm) -> None:
        self.swarm = swarm
        self.sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        self.sdk.add_any_connection_with_handle(f"udpin://127.0.0.1:{swarm.gcs_ports[0]}")  # the only change
        system = self.sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot"
        self.telemetry, self.action, self.offboard = Telemetry(system), Action(system), Offboard(system)
        self.mission, self.param = Mission(system), Param(system)
        self.texts: list[str] = []
        self._text_handle = self.telemetry.subscribe_status_text(lambda text, *_: self.texts.append(text.text))

    def wait(self, read, ok, what: str, timeout_s: float = 10.0):
        end, value = time.monotonic() + timeout_s, None
        while time.monotonic() < end:
            value = read()
            if ok(value):
                return value
            time.sleep(0.02)
        raise AssertionError(f"MAVSDK: {what} not reported within {timeout_s} s (last: {value})")

    def sleep(self, seconds: float) -> None:
        """An example's asyncio.sleep, on the vehicle's (faster) clock."""
        time.sleep(seconds / SPEED)

    def position(self) -> np.ndarray:
        return self.swarm.positions()[0]

    def wait_landed_and_disarmed(self, timeout_s: float = 10.0) -> None:
        self.wait(self.telemetry.in_air, lambda v: not v, "on the ground", timeout_s)
        self.wait(self.telemetry.armed, lambda v: not v, "disarmed", timeout_s)

    def wait_for_position_estimate(self) -> None:  # what every example does first
        self.wait(self.telemetry.health, lambda h: h.is_global_position_ok and h.is_home_position_ok, "position estimate")

    def close(self) -> None:
        self.sdk.destroy()


@pytest.fixture(scope="module")
def drone():
    swarm = SimulatedSwarm(CONFIG, seed=2, speed_factor=SPEED, vehicle_port_base=free_port_base(1),
                           gcs_port_base=free_port_base(1)).start()  # fmt: skip
    d = Drone(swarm)
    try:
        yield d
    finally:
        d.close()
        swarm.close()


@pytest.fixture
def flight(drone):
    """Each flow starts with the vehicle on the ground, disarmed, uncrashed, and ends so (landing it if the example
    leaves it in the air)."""
    drone.wait_landed_and_disarmed()
    yield drone
    if drone.telemetry.in_air():
        drone.action.land()
    drone.wait_landed_and_disarmed(15.0)
    assert drone.swarm.vehicle_stats()[0].crashes == 0 and drone.swarm.crashes == []


def test_telemetry_example_battery_gps_in_air_and_position(flight):
    t = flight.telemetry
    battery = flight.wait(t.battery, lambda b: b.remaining_percent > 0, "battery")
    assert battery.remaining_percent == pytest.approx(100.0) and battery.voltage_v == pytest.approx(16.2)
    gps = flight.wait(t.gps_info, lambda g: g.num_satellites > 0, "gps info")
    assert gps.num_satellites >= 10 and gps.fix_type.name == "FIX_3D"
    assert t.in_air() is False
    pos = flight.wait(t.position, lambda p: p.latitude_deg != 0, "position")
    lat, lon, alt = PX4_SITL_ORIGIN.global_from_world(flight.position())
    assert pos.latitude_deg == pytest.approx(lat, abs=1e-6) and pos.longitude_deg == pytest.approx(lon, abs=1e-6)
    assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.01) and pos.absolute_altitude_m == pytest.approx(alt, abs=0.01)


def test_param_get_and_set_change_the_behaviour(flight):
    p = flight.param
    assert p.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(1.0)
    assert p.get_param_int("MAV_SYS_ID") == 1
    p.set_param_float("MIS_TAKEOFF_ALT", 0.6)
    assert p.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(0.6)
    with pytest.raises(mavsdk.MavsdkError):  # PX4 does not answer for a parameter it does not have
        p.get_param_float("NO_SUCH_PARAM")
    ground = flight.position()[2]
    flight.action.arm()
    flight.action.takeoff()
    flight.wait(flight.telemetry.flight_mode, lambda m: m == FlightMode.HOLD and flight.telemetry.in_air(), "takeoff")
    assert flight.position()[2] - ground == pytest.approx(0.6, abs=0.06)  # the new takeoff altitude was flown
    p.set_param_float("MIS_TAKEOFF_ALT", 1.0)


def test_takeoff_and_land_example(flight):
    flight.wait_for_position_estimate()
    ground = flight.position()[2]
    flight.action.arm()
    flight.action.takeoff()
    flight.sleep(10)
    assert flight.telemetry.in_air() and flight.telemetry.flight_mode() == FlightMode.HOLD  # takeoff ends in Hold
    assert flight.position()[2] - ground == pytest.approx(1.0, abs=0.06)  # MIS_TAKEOFF_ALT
    flight.action.land()
    flight.wait(flight.telemetry.in_air, lambda v: not v, "landed")
    flight.wait(flight.telemetry.armed, lambda v: not v, "auto-disarmed after landing")  # COM_DISARM_LAND
    assert any("Landing detected" in text for text in flight.texts)


def test_offboard_velocity_ned_example(flight):
    flight.wait_for_position_estimate()
    flight.action.arm()
    flight.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    flight.offboard.start()  # one setpoint is enough (offboardCheck.cpp)
    assert flight.wait(flight.telemetry.flight_mode, lambda m: m == FlightMode.OFFBOARD, "OFFBOARD")
    flight.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -2.0, 0.0))  # "Go up 2 m/s"
    flight.sleep(4)
    assert flight.position()[2] == pytest.approx(FENCE_HIGH[2], abs=0.02)  # up to the geofence's ceiling, stopped
    flight.offboard.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 90.0))  # "Go North 2 m/s, turn to face East"
    flight.sleep(4)
    assert flight.position()[1] == pytest.approx(FENCE_HIGH[1], abs=0.02)
    assert flight.telemetry.attitude_euler().yaw_deg == pytest.approx(90.0, abs=5.0)
    for velocity, seconds in (
        ((-2.0, 0.0, 0.0, 270.0), 4),
        ((0.0, -2.0, 0.0, 90.0), 4),
        ((0.0, 2.0, 0.0, 90.0), 4),
        ((0.0, 0.0, 0.0, 180.0), 2),
    ):  # fmt: skip  south, west, east, turn to face south
        flight.offboard.set_velocity_ned(VelocityNedYaw(*velocity))
        flight.sleep(seconds)
    assert flight.position()[:2] == pytest.approx([FENCE_HIGH[0], FENCE_LOW[1]], abs=0.02)
    assert abs(flight.telemetry.attitude_euler().yaw_deg) == pytest.approx(180.0, abs=8.0)  # 45 deg/s (MPC_YAWRAUTO_MAX)
    flight.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 1.0, 0.0))  # "Go down 1 m/s"
    flight.sleep(4)
    flight.offboard.stop()  # MAVSDK stops streaming and asks for HOLD
    assert flight.wait(flight.telemetry.flight_mode, lambda m: m == FlightMode.HOLD, "HOLD after offboard.stop()")


def test_offboard_position_ned_example(flight):
    flight.action.arm()
    flight.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 0.0))
    flight.offboard.start()
    # The example's positions are in the local frame, whose origin is the arena's corner: each is flown to the
    # nearest point inside the geofence. Each step ends when the vehicle stops there (or after the example's time).
    for (north, east, down, yaw), seconds in (((0.0, 0.0, -5.0, 0.0), 10), ((5.0, 0.0, -5.0, 90.0), 10),
                                              ((5.0, 10.0, -5.0, 90.0), 15)):  # fmt: skip
        flight.offboard.set_position_ned(PositionNedYaw(north, east, down, yaw))
        expected = np.clip([east, north, -down], FENCE_LOW, FENCE_HIGH)
        flight.wait(flight.position, lambda p, e=expected: np.linalg.norm(p - e) < 0.05, f"at {expected}", seconds / SPEED + 3)
    assert flight.telemetry.attitude_euler().yaw_deg == pytest.approx(90.0, abs=5.0)
    flight.offboard.set_position_ned(PositionNedYaw(0.0, 10.0, 0.0, 180.0))  # down to the ground at the far corner
    flight.wait(flight.telemetry.in_air, lambda v: not v, "on the ground", 10.0 / SPEED + 3)
    flight.offboard.stop()
    assert flight.wait(flight.telemetry.flight_mode, lambda m: m == FlightMode.HOLD, "HOLD")


def test_offboard_velocity_body_example(flight):
    flight.action.arm()
    flight.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
    flight.offboard.start()
    flight.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, -1.0, 60.0))  # "Turn clock-wise and climb"
    yaw_before = flight.telemetry.attitude_euler().yaw_deg
    flight.sleep(1)
    turned = (flight.telemetry.attitude_euler().yaw_deg - yaw_before) % 360
    assert 30 <= turned <= 90 and flight.telemetry.in_air()  # about 60 deg in 1 s, clockwise
    flight.sleep(4)
    flight.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, -60.0))  # "Turn back anti-clockwise"
    flight.sleep(5)
    flight.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))  # "Wait for a bit"
    flight.sleep(2)
    yaw = math.radians(flight.telemetry.attitude_euler().yaw_deg)
    flight.offboard.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))  # forward is where it faces
    flight.sleep(1)
    heading = np.array([math.sin(yaw), math.cos(yaw)])  # world x east, y north
    p = flight.position()[:2]
    held = ((p <= FENCE_LOW[:2] + 0.05) & (heading < 0)) | ((p >= FENCE_HIGH[:2] - 0.05) & (heading > 0))
    np.testing.assert_allclose(flight.swarm.velocities()[0][:2], np.where(held, 0.0, heading), atol=0.15)  # but at the fence
    # "Fly a circle", "Fly a circle sideways", "Wait for a bit": 5 s each rather than the example's 15, 15 and 8 s (a third
    # of a turn at 30 deg/s shows the same; the fence bounds the circles either way)
    flight.offboard.set_velocity_body(VelocityBodyYawspeed(5.0, 0.0, 0.0, 30.0))
    flight.sleep(5)
    flight.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, -5.0, 0.0, 30.0))
    flight.sleep(5)
    flight.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
    flight.sleep(2)
    flight.offboard.stop()
    assert flight.wait(flight.telemetry.flight_mode, lambda m: m == FlightMode.HOLD, "HOLD")


def test_goto_example(flight):
    flight.wait_for_position_estimate()
    home = flight.telemetry.home()
    flight.action.arm()
    flight.action.takeoff()
    flight.sleep(1)
    flight.action.goto_location(47.397606, 8.543060, home.absolute_altitude_m + 20.0, 0)  # 15 m south, 190 m west, 20 m up
    corner = np.array([FENCE_LOW[0], FENCE_LOW[1], FENCE_HIGH[2]])  # the nearest point inside the fence
    flight.wait(flight.position, lambda p: np.linalg.norm(p - corner) < 0.05, "at the fence's south-west corner", 10.0)
    assert flight.telemetry.flight_mode() == FlightMode.HOLD and any("geofence" in text for text in flight.texts)


def test_mission_example_with_return_after_it(flight):
    flight.mission.set_return_to_launch_after_mission(True)
    items = [MissionItem(lat, lon, 25, 10, True, math.nan, math.nan, MissionItem.CameraAction.NONE, math.nan, math.nan,
                         math.nan, math.nan, math.nan, MissionItem.VehicleAction.NONE)
             for lat, lon in ((47.398039859999997, 8.5455725400000002), (47.398036222362471, 8.5450146439425509),
                              (47.397825620791885, 8.5450092830163271))]  # fmt: skip
    flight.mission.upload_mission(MissionPlan(items))
    flight.wait_for_position_estimate()
    home = flight.position().copy()
    flight.action.arm()
    flight.mission.start_mission()
    flight.wait(flight.telemetry.in_air, bool, "in the air")
    flight.wait(flight.telemetry.in_air, lambda v: not v, "landed after the mission and the return", 20.0)
    progress = flight.mission.mission_progress()
    assert (progress.current, progress.total) == (3, 3) and flight.mission.is_mission_finished()
    np.testing.assert_allclose(flight.position()[:2], home[:2], atol=0.15)  # returned home and landed there
    flight.mission.clear_mission()


def test_return_to_launch(flight):
    home = flight.position().copy()
    flight.action.arm()
    flight.action.takeoff()
    flight.wait(flight.telemetry.flight_mode, lambda m: m == FlightMode.HOLD and flight.telemetry.in_air(), "takeoff")
    away = PX4_SITL_ORIGIN.global_from_world((3.0, 3.0, 1.5))
    flight.action.goto_location(away[0], away[1], away[2], 0)
    flight.wait(flight.position, lambda p: np.linalg.norm(p - [3.0, 3.0, 1.5]) < 0.1, "away from home", 10.0)
    flight.action.return_to_launch()
    assert flight.wait(flight.telemetry.flight_mode, lambda m: m == FlightMode.RETURN_TO_LAUNCH, "RETURN_TO_LAUNCH")
    flight.wait(flight.telemetry.in_air, lambda v: not v, "landed at home", 15.0)
    np.testing.assert_allclose(flight.position()[:2], home[:2], atol=0.15)
