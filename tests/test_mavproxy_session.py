"""A MAVProxy session against a simulated vehicle: MAVProxy itself, headless, where it is installed (pip MAVProxy),
and always its MAVLink exchange through pymavlink's mavfile, the link layer MAVProxy is built on.

The session a PX4 user types: fetch and set a parameter, arm, take off, land, list the mission, watching the
vehicle's STATUSTEXTs. MAVProxy 1.8.75's `mode NAME` sends pymavlink's PX4 mode tuple where a number belongs
and fails for PX4 in MAVProxy itself; `long DO_SET_MODE 1 4 3` is the working spelling (docs/VEHICLES.md).
"""

from __future__ import annotations

import importlib.util
import math
import queue
import subprocess
import sys
import threading
import time

import pytest
from pymavlink import mavutil
from test_vehicles import free_port_base

from swarmnav.sim_hil.scenario import scenario_config
from swarmnav.sim_hil.vehicles import SimulatedSwarm

SPEED = 4.0


@pytest.fixture
def vehicle():
    swarm = SimulatedSwarm(scenario_config("easy", uavs=1, obstacles=0), speed_factor=SPEED,
                           vehicle_port_base=free_port_base(1), gcs_port_base=free_port_base(1)).start()  # fmt: skip
    try:
        yield swarm
    finally:
        swarm.close()


def wait_until(predicate, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"{what} did not happen within {timeout_s} s")
        time.sleep(0.02)


@pytest.mark.skipif(importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy is not installed (pip install MAVProxy)")
def test_a_headless_mavproxy_session_arms_takes_off_and_lands(vehicle, tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{vehicle.gcs_ports[0]}", "--nowait",
         f"--state-basedir={tmp_path}", "--default-modules=cmdlong,param,mode,arm,wp"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
    )  # fmt: skip
    lines: queue.Queue[str] = queue.Queue()
    seen: list[str] = []
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()

    def expect(words: str, timeout_s: float = 10.0) -> None:
        end = time.monotonic() + timeout_s
        while not any(words in line for line in seen):
            left = end - time.monotonic()
            if left <= 0:
                raise AssertionError(f"MAVProxy never said {words!r}; it said:\n{''.join(seen)[-2000:]}")
            try:
                seen.append(lines.get(timeout=left))
            except queue.Empty:
                pass

    def type_in(command: str) -> None:
        proc.stdin.write(command + "\n")
        proc.stdin.flush()

    try:
        expect("online system 1")
        expect("Mode LOITER")  # PX4's Hold, in pymavlink's names
        type_in("param fetch MIS_TAKEOFF_ALT")
        expect("MIS_TAKEOFF_ALT = 1.0")
        type_in("param set MIS_TAKEOFF_ALT 0.8")
        wait_until(lambda: vehicle.links[0].params["MIS_TAKEOFF_ALT"] == pytest.approx(0.8), 5.0, "the parameter write")
        type_in("arm throttle")
        expect("COMPONENT_ARM_DISARM: ACCEPTED")
        ground = vehicle.positions()[0][2]
        type_in("takeoff 0.5")  # below the minimum (MIS_TAKEOFF_ALT above home), as PX4 says
        expect("Using minimum takeoff altitude")
        wait_until(lambda: vehicle.vehicle_status()[0].mode == "HOLD" and vehicle.positions()[0][2] > ground + 0.7, 5.0,
                   "the takeoff")  # fmt: skip
        type_in("long DO_SET_MODE 1 4 6")  # AUTO.LAND
        expect("Landing detected")
        expect("DISARMED")  # COM_DISARM_LAND
        type_in("wp list")
        expect("Requesting 0 waypoints")
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_mavproxys_mavlink_exchange_through_pymavlink(vehicle):
    """What MAVProxy sends, through the same library calls: HEARTBEAT, the parameter protocol, arming, PX4's
    DO_SET_MODE from pymavlink's mode table (set_mode('TAKEOFF')), the mission list, and the answers it reads."""
    master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{vehicle.gcs_ports[0]}", source_system=255)
    try:
        assert master.wait_heartbeat(timeout=5) is not None
        assert master.flightmode == "LOITER"  # PX4 Hold (AUTO.LOITER), as pymavlink names it
        master.param_fetch_one("MIS_TAKEOFF_ALT")
        value = master.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)
        assert value.param_id == "MIS_TAKEOFF_ALT" and value.param_value == pytest.approx(1.0)
        master.param_set_send("MIS_TAKEOFF_ALT", 0.8)
        assert master.recv_match(type="PARAM_VALUE", blocking=True, timeout=3).param_value == pytest.approx(0.8)
        master.arducopter_arm()
        assert master.recv_match(type="COMMAND_ACK", blocking=True, timeout=3).result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        master.motors_armed_wait()
        master.set_mode("TAKEOFF")  # pymavlink's PX4 table: base mode, main mode 4, sub mode 2
        assert master.recv_match(type="COMMAND_ACK", blocking=True, timeout=3).result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        wait_until(lambda: vehicle.vehicle_status()[0].mode == "HOLD" and vehicle.vehicle_status()[0].landed_state == 2, 5.0,
                   "takeoff, then Hold")  # fmt: skip
        master.set_mode("LAND")
        master.motors_disarmed_wait()
        assert vehicle.vehicle_status()[0].landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND
        master.waypoint_request_list_send()
        assert master.recv_match(type="MISSION_COUNT", blocking=True, timeout=3).count == 0
        assert not math.isnan(master.field("GLOBAL_POSITION_INT", "lat", math.nan))
    finally:
        master.close()
