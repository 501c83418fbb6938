"""Simulated PX4 vehicles: real MAVLink 2 over loopback UDP, from pymavlink and from MAVSDK 4.x."""

from __future__ import annotations

import itertools
import math
import os
import select
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from swarmnav.bridge.frames import ned_to_world, world_to_ned
from swarmnav.runtime.mission import parse_mission
from swarmnav.sim_hil.scenario import generate_scenario, scenario_config
from swarmnav.sim_hil.vehicle_link import CUSTOM_MODES, HOLD, OFFBOARD, PX4_SITL_HOME
from swarmnav.sim_hil.vehicles import SimulatedSwarm
from swarmnav.sim_hil.world import BatchedWorld

CFG = scenario_config("easy", uavs=2, obstacles=4)
HOLD_MODE, OFFBOARD_MODE = CUSTOM_MODES[HOLD], CUSTOM_MODES[OFFBOARD]
assert (HOLD_MODE, OFFBOARD_MODE) == (50593792, 393216)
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
    """A pymavlink ground station bound where PX4 SITL vehicle `system_id` streams to (its gcs port)."""

    def __init__(self, swarm: SimulatedSwarm, system_id: int = 1) -> None:
        self.system_id = system_id
        self.vehicle = ("127.0.0.1", swarm.vehicle_ports[system_id - 1])
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", swarm.gcs_ports[system_id - 1]))
        self.mav = mavlink.MAVLink(self, srcSystem=245, srcComponent=190)
        self.parser = mavlink.MAVLink(None)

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
            data = self.sock.recv(65535)
            msgs.extend(self.parser.parse_buffer(data) or [])
            if msgs:
                break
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

    def command(self, command: int, *params: float, on_wait=None) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.send(self.mav.command_long_encode(self.system_id, 1, command, 0, *p))
        ack = self.wait_for("COMMAND_ACK", 2.0, lambda m: m.command == command, on_wait)
        assert (ack.target_system, ack.target_component) == (245, 190), "COMMAND_ACK must go back to its sender"
        return ack.result

    def accel_setpoint(self, accel_ned, time_boot_ms: int = 0, system_id: int | None = None) -> None:
        self.mav.send(self.mav.set_position_target_local_ned_encode(
            time_boot_ms, system_id or self.system_id, 1, mavlink.MAV_FRAME_LOCAL_NED, 3135,
            0, 0, 0, 0, 0, 0, *accel_ned, 0, 0))  # fmt: skip

    def stream_accel(self, accel_ned, seconds: float, rate_hz: float = 20.0) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.accel_setpoint(accel_ned)
            self.collect(1.0 / rate_hz)

    def drain(self) -> None:
        """Forget what arrived while nobody was reading."""
        while select.select([self.sock], [], [], 0)[0]:
            self.sock.recv(65535)

    def heartbeat(self, timeout_s: float = 3.0):
        return self.wait_for("HEARTBEAT", timeout_s, lambda m: m.get_srcSystem() == self.system_id)


ARM, SET_MODE = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE
OFFBOARD_PARAMS = (1.0, 6.0, 0.0)  # custom mode enabled, PX4 main mode OFFBOARD
HOLD_PARAMS = (1.0, 4.0, 3.0)  # AUTO / LOITER


def away_from_walls(position: np.ndarray, config=CFG, magnitude: float = 0.5) -> np.ndarray:
    """A world acceleration whose every axis points towards the arena's centre (no wall within 1 s)."""
    return magnitude * np.sign(np.asarray(config.arena_size_m) / 2 - position)


def wait_until(predicate, timeout_s: float, what: str) -> float:
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"{what} did not happen within {timeout_s} s")
        time.sleep(0.01)
    return time.monotonic() - start


# -- streams ---------------------------------------------------------------------------------
def test_heartbeat_streams_and_positions_follow_px4_sitl():
    with make_swarm() as swarm:
        swarm.start()
        gcs = Gcs(swarm, system_id=2)  # PX4 SITL: the vehicle streams to its gcs port before anyone speaks
        try:
            hb = gcs.heartbeat()
            assert (hb.get_srcSystem(), hb.get_srcComponent()) == (2, mavlink.MAV_COMP_ID_AUTOPILOT1)
            assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert hb.custom_mode == HOLD_MODE and hb.system_status == mavlink.MAV_STATE_STANDBY
            # 1.5 s, not 1: the 1 Hz heartbeat just consumed above may be followed by the next one a little
            # more than 1 s later on a loaded machine (CI once saw none in a 1.0 s window)
            msgs = gcs.collect(1.5)
        finally:
            gcs.close()
        counts = {k: sum(m.get_type() == k for m in msgs) for k in
                  ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE", "HEARTBEAT", "SYS_STATUS")}  # fmt: skip
        assert counts["LOCAL_POSITION_NED"] >= 52 and counts["GLOBAL_POSITION_INT"] >= 52 and counts["ATTITUDE"] >= 52
        assert counts["LOCAL_POSITION_NED"] <= 90  # 50 Hz: 75 expected
        assert 1 <= counts["HEARTBEAT"] <= 2 and counts["SYS_STATUS"] >= 1
        assert all(m.get_srcSystem() == 2 for m in msgs)
        sys_status = next(m for m in msgs if m.get_type() == "SYS_STATUS")
        prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        assert sys_status.onboard_control_sensors_present & prearm
        assert sys_status.onboard_control_sensors_enabled & prearm and sys_status.onboard_control_sensors_health & prearm
        assert next(m for m in msgs if m.get_type() == "EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND

        start = swarm.scenario.starts[1]
        local = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
        times = [m.time_boot_ms for m in local]
        assert times == sorted(times) and times[-1] - times[0] >= 800  # the vehicle's boot clock, in ms
        np.testing.assert_allclose(ned_to_world([local[-1].x, local[-1].y, local[-1].z]), start, atol=1e-5)
        glob = next(m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT")
        north, east, down = world_to_ned(start)
        assert glob.lat == pytest.approx((PX4_SITL_HOME.latitude_deg + math.degrees(north / 6378137.0)) * 1e7, abs=2)
        coslat = math.cos(math.radians(PX4_SITL_HOME.latitude_deg))
        assert glob.lon == pytest.approx((PX4_SITL_HOME.longitude_deg + math.degrees(east / 6378137.0 / coslat)) * 1e7, abs=2)
        assert glob.relative_alt == round(-down * 1000) and glob.alt == round((PX4_SITL_HOME.altitude_m - down) * 1000)


def test_requests_and_message_intervals():
    with make_swarm() as swarm:
        swarm.start()
        gcs = Gcs(swarm)
        try:
            gcs.heartbeat()
            assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == mavlink.MAV_RESULT_ACCEPTED
            version = gcs.wait_for("AUTOPILOT_VERSION")
            assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            assert gcs.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == mavlink.MAV_RESULT_ACCEPTED
            gcs.wait_for("AUTOPILOT_VERSION")
            assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242) == mavlink.MAV_RESULT_ACCEPTED
            home = gcs.wait_for("HOME_POSITION")
            assert home.latitude == round(PX4_SITL_HOME.latitude_deg * 1e7) and (home.x, home.y, home.z) == (0, 0, 0)
            assert gcs.command(mavlink.MAV_CMD_NAV_LAND) == mavlink.MAV_RESULT_UNSUPPORTED
            assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999) == mavlink.MAV_RESULT_DENIED

            # 511: LOCAL_POSITION_NED to 10 Hz, the others stay at 50 Hz; 510 reads the interval back.
            assert gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 100_000) == mavlink.MAV_RESULT_ACCEPTED
            gcs.collect(0.2)
            msgs = gcs.collect(1.0)
            local = sum(m.get_type() == "LOCAL_POSITION_NED" for m in msgs)
            assert 6 <= local <= 14 and sum(m.get_type() == "GLOBAL_POSITION_INT" for m in msgs) >= 35
            assert gcs.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 32) == mavlink.MAV_RESULT_ACCEPTED
            assert gcs.wait_for("MESSAGE_INTERVAL", cond=lambda m: m.message_id == 32).interval_us == 100_000
            assert gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, -1) == mavlink.MAV_RESULT_ACCEPTED
            gcs.collect(0.2)
            assert not any(m.get_type() == "LOCAL_POSITION_NED" for m in gcs.collect(0.5))
            assert gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 0) == mavlink.MAV_RESULT_ACCEPTED  # default
            gcs.collect(0.2)
            assert sum(m.get_type() == "LOCAL_POSITION_NED" for m in gcs.collect(0.5)) >= 17
        finally:
            gcs.close()


# -- commands and modes ----------------------------------------------------------------------
def test_arming_and_offboard_entry_follow_px4_rules():
    with make_swarm() as swarm:
        swarm.start()
        gcs = Gcs(swarm)
        try:
            gcs.heartbeat()
            assert gcs.command(SET_MODE, *OFFBOARD_PARAMS) == mavlink.MAV_RESULT_DENIED  # no setpoints yet
            assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF) == mavlink.MAV_RESULT_DENIED  # disarmed
            assert gcs.command(ARM, 1) == mavlink.MAV_RESULT_ACCEPTED
            hb = gcs.heartbeat()  # sent at once on the change
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mavlink.MAV_STATE_ACTIVE
            gcs.stream_accel((0, 0, 0), 0.5)
            assert gcs.command(SET_MODE, *OFFBOARD_PARAMS) == mavlink.MAV_RESULT_DENIED  # streaming for only 0.5 s
            gcs.stream_accel((0, 0, 0), 0.8)
            keep_streaming = lambda: gcs.accel_setpoint((0, 0, 0))  # noqa: E731
            assert gcs.command(SET_MODE, *OFFBOARD_PARAMS, on_wait=keep_streaming) == mavlink.MAV_RESULT_ACCEPTED
            assert gcs.wait_for("HEARTBEAT", cond=lambda m: m.custom_mode == OFFBOARD_MODE, on_wait=keep_streaming)
            assert gcs.command(SET_MODE, *HOLD_PARAMS) == mavlink.MAV_RESULT_ACCEPTED
            assert gcs.heartbeat().custom_mode == HOLD_MODE
            assert gcs.command(SET_MODE, 1.0, 3.0) == mavlink.MAV_RESULT_DENIED  # POSCTL: not simulated
            assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF) == mavlink.MAV_RESULT_ACCEPTED  # already at altitude
            assert gcs.command(ARM, 0) == mavlink.MAV_RESULT_ACCEPTED
            assert not gcs.heartbeat().base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert swarm.vehicle_status()[0].armed is False
        finally:
            gcs.close()


def test_setpoints_fly_only_armed_in_offboard_and_offboard_loss_holds():
    with make_swarm(start_when_offboard=False) as swarm:  # the world steps from the start
        swarm.start()
        gcs = Gcs(swarm)
        try:
            gcs.heartbeat()
            start = swarm.positions()[0]
            accel_world = away_from_walls(start)
            accel_ned = tuple(world_to_ned(accel_world).tolist())
            for _ in range(5):
                gcs.accel_setpoint(accel_ned, system_id=2)  # another vehicle's: not ours to count or fly
            gcs.stream_accel(accel_ned, 0.6)  # disarmed, HOLD
            assert gcs.command(ARM, 1) == mavlink.MAV_RESULT_ACCEPTED
            gcs.stream_accel(accel_ned, 0.6)  # armed, HOLD
            assert gcs.command(ARM, 0) == mavlink.MAV_RESULT_ACCEPTED
            keep = lambda: gcs.accel_setpoint(accel_ned)  # noqa: E731
            assert gcs.command(SET_MODE, *OFFBOARD_PARAMS, on_wait=keep) == mavlink.MAV_RESULT_ACCEPTED
            gcs.stream_accel(accel_ned, 0.6)  # OFFBOARD, disarmed
            np.testing.assert_array_equal(swarm.positions()[0], start)
            stats = swarm.vehicle_stats()[0]
            assert stats.setpoints_ignored == stats.setpoints_received > 30
            assert swarm.vehicle_stats()[1].setpoints_received == 0

            assert gcs.command(ARM, 1, on_wait=keep) == mavlink.MAV_RESULT_ACCEPTED  # armed in OFFBOARD: it flies
            gcs.stream_accel(accel_ned, 1.0)
            moved = swarm.positions()[0] - start
            assert (np.sign(moved) == np.sign(accel_world)).all() and (np.abs(moved) > 0.1).all(), moved
            assert swarm.vehicle_stats()[0].setpoints_ignored == stats.setpoints_ignored

            # No setpoint for COM_OF_LOSS_T = 1 s: HOLD, brake to a stop, hover.
            gcs.accel_setpoint(accel_ned)
            waited = wait_until(lambda: swarm.vehicle_status()[0].mode == HOLD, 3.0, "offboard loss")
            assert 0.9 <= waited <= 1.6
            gcs.drain()
            assert gcs.heartbeat().custom_mode == HOLD_MODE
            assert swarm.vehicle_stats()[0].offboard_losses == 1
            wait_until(lambda: not swarm.velocities()[0].any(), 2.0, "braking to a stop")
            stopped = swarm.positions()[0]
            time.sleep(0.3)
            np.testing.assert_array_equal(swarm.positions()[0], stopped)
            np.testing.assert_array_equal(swarm.positions()[1], swarm.scenario.starts[1])  # never armed: hovered
        finally:
            gcs.close()


def test_position_velocity_setpoint_is_tracked():
    with make_swarm(scenario_config("easy", uavs=1, obstacles=0), start_when_offboard=False) as swarm:
        swarm.start()
        gcs = Gcs(swarm)
        try:
            gcs.heartbeat()
            start = swarm.positions()[0]
            goal = start + 0.25 * np.sign(np.asarray(CFG.arena_size_m) / 2 - start)
            n, e, d = world_to_ned(goal).tolist()

            def send():
                gcs.mav.send(gcs.mav.set_position_target_local_ned_encode(
                    0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 2496, n, e, d, 0, 0, 0, 0, 0, 0, 0, 0))  # fmt: skip

            end = time.monotonic() + 1.3
            while time.monotonic() < end:
                send()
                gcs.collect(0.05)
            assert gcs.command(ARM, 1, on_wait=send) == mavlink.MAV_RESULT_ACCEPTED
            assert gcs.command(SET_MODE, *OFFBOARD_PARAMS, on_wait=send) == mavlink.MAV_RESULT_ACCEPTED
            end = time.monotonic() + 4.0
            while time.monotonic() < end and np.linalg.norm(swarm.positions()[0] - goal) > 0.02:
                send()
                gcs.collect(0.05)
            np.testing.assert_allclose(swarm.positions()[0], goal, atol=0.02)
        finally:
            gcs.close()


def test_port_in_use_is_one_clear_error():
    with make_swarm() as swarm:
        with pytest.raises(Exception, match="cannot bind UDP .* for vehicle 1"):
            SimulatedSwarm(CFG, vehicle_port_base=swarm.vehicle_ports[0], gcs_port_base=free_port_base(2))


def test_run_vehicles_serves_the_px4_sitl_ports_and_exits_cleanly(capsys):
    from swarmnav.sim_hil.vehicles import VEHICLE_PORT_BASE, run_vehicles

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind(("127.0.0.1", VEHICLE_PORT_BASE))
    except OSError:
        pytest.skip("UDP 14580 is in use (PX4 SITL or swarmnav vehicles running)")
    finally:
        probe.close()
    rc = run_vehicles("easy", 3, 1, 2, "realtime", 50.0, duration_s=0.3, episodes=None)
    out = capsys.readouterr().out
    assert rc == 0
    assert "vehicle 1: udp 127.0.0.1:14580 -> 127.0.0.1:14540" in out and "no episode finished" in out


# -- lockstep --------------------------------------------------------------------------------
class EchoingSwarmClient(threading.Thread):
    """Answers every LOCAL_POSITION_NED with an acceleration setpoint that echoes its time_boot_ms.

    The acceleration is a PD law towards the vehicle's target of the current episode (from the
    swarm's on_episode_start missions), computed from the received float32 state only.
    """

    def __init__(self, swarm: SimulatedSwarm) -> None:
        super().__init__(daemon=True)
        self.swarm = swarm
        self.targets = {}  # system id -> NED target
        self.gcs = [Gcs(swarm, i + 1) for i in range(swarm.config.n_uavs)]
        self.states = {g.system_id: {} for g in self.gcs}  # system id -> {time_boot_ms: world position}
        self.sent = {g.system_id: {} for g in self.gcs}  # system id -> {time_boot_ms: world acceleration}
        self.done = threading.Event()

    def on_episode_start(self, start) -> None:
        mission = parse_mission(start.mission)
        for vid, target in zip(mission.vehicle_ids, mission.targets):
            self.targets[vid] = world_to_ned(target)

    def run(self) -> None:
        next_command_s = time.monotonic() + 1.3  # after > 1 s of echoes at the stream rate
        flying = dict.fromkeys(self.states, False)
        socks = {g.sock: g for g in self.gcs}
        while not self.done.is_set():
            if time.monotonic() > next_command_s:  # arm and OFFBOARD, again every second until done
                for g in self.gcs:
                    if not flying[g.system_id]:
                        g.mav.send(g.mav.command_long_encode(g.system_id, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
                        g.mav.send(g.mav.command_long_encode(g.system_id, 1, SET_MODE, 0, *OFFBOARD_PARAMS, 0, 0, 0, 0))
                next_command_s += 1.0
            for sock in select.select(list(socks), [], [], 0.05)[0]:
                g = socks[sock]
                for m in g.parser.parse_buffer(sock.recv(65535)) or []:
                    if m.get_type() == "HEARTBEAT":
                        armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                        flying[g.system_id] = armed and m.custom_mode == OFFBOARD_MODE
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


def fly_lockstep(seed: int):
    config = scenario_config("easy", uavs=2, obstacles=4)
    swarm = make_swarm(config, seed=seed, clock="lockstep", episodes=2, lockstep_timeout_s=10.0)
    client = EchoingSwarmClient(swarm)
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


# -- MAVSDK ----------------------------------------------------------------------------------
class MavsdkGroundStation:
    """MAVSDK 4.x (the native binding) as a ground station, with failures that say what was not seen."""

    def __init__(self, port: int) -> None:
        try:
            from mavsdk import ComponentType, Configuration, Mavsdk
            from mavsdk.plugins.action import Action
            from mavsdk.plugins.offboard import Offboard
            from mavsdk.plugins.telemetry import Telemetry
        except ImportError as exc:
            raise AssertionError(f"mavsdk 4.x is needed for this test (pip install 'mavsdk>=4'): {exc}") from exc
        self.mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        self.mavsdk.add_any_connection_with_handle(f"udpin://127.0.0.1:{port}")
        self.system = self.mavsdk.first_autopilot(10.0)
        if self.system is None:
            self.mavsdk.destroy()
            raise AssertionError(f"MAVSDK found no autopilot on udpin://127.0.0.1:{port} within 10 s")
        self.telemetry, self.action, self.offboard = Telemetry(self.system), Action(self.system), Offboard(self.system)

    def wait(self, read, ok, what: str, timeout_s: float = 5.0):
        """Poll read() until ok(value); fail naming what MAVSDK did not report, with its last value."""
        end, value = time.monotonic() + timeout_s, None
        while time.monotonic() < end:
            value = read()
            if ok(value):
                return value
            time.sleep(0.05)
        raise AssertionError(f"MAVSDK: {what} not reported within {timeout_s} s (last: {value})")

    def close(self) -> None:
        self.mavsdk.destroy()


def test_mavsdk_flies_an_acceleration_setpoint_in_offboard():
    from mavsdk.plugins.offboard import AccelerationNed
    from mavsdk.plugins.telemetry import FlightMode

    with make_swarm(scenario_config("easy", uavs=1, obstacles=3)) as swarm:
        swarm.start()
        gs = MavsdkGroundStation(swarm.gcs_ports[0])
        try:
            tel = gs.telemetry
            start_ned = world_to_ned(swarm.positions()[0])
            pos = lambda: tel.position_velocity_ned().position  # noqa: E731
            got = gs.wait(pos, lambda p: np.allclose([p.north_m, p.east_m, p.down_m], start_ned, atol=1e-4),
                          "the start position (LOCAL_POSITION_NED)")  # fmt: skip
            assert tel.position_velocity_ned().velocity.north_m_s == 0.0 and got.down_m < 0  # above the floor
            health = gs.wait(tel.health, lambda h: h.is_armable and h.is_local_position_ok and h.is_global_position_ok
                             and h.is_home_position_ok, "health all ok (SYS_STATUS, HOME_POSITION)")  # fmt: skip
            assert health.is_gyrometer_calibration_ok
            assert gs.wait(tel.home, lambda h: abs(h.latitude_deg - PX4_SITL_HOME.latitude_deg) < 1e-6, "home")

            gs.action.arm()
            gs.wait(tel.armed, bool, "armed")
            accel_world = away_from_walls(swarm.positions()[0])
            n, e, d = world_to_ned(accel_world).tolist()
            gs.offboard.set_acceleration_ned(AccelerationNed(n, e, d))  # MAVSDK streams it at 20 Hz from now on
            time.sleep(1.3)  # PX4 wants > 1 s of setpoints before OFFBOARD
            assert not swarm.started  # the world waits for every vehicle to be armed in OFFBOARD
            before = swarm.positions()[0]
            gs.offboard.start()
            gs.wait(tel.flight_mode, lambda m: m == FlightMode.OFFBOARD, "flight mode OFFBOARD")
            time.sleep(1.0)
            moved = swarm.positions()[0] - before
            assert (np.sign(moved) == np.sign(accel_world)).all() and (np.abs(moved) > 0.1).all(), moved

            gs.offboard.stop()  # MAVSDK stops streaming and asks for HOLD
            gs.wait(tel.flight_mode, lambda m: m == FlightMode.HOLD, "flight mode HOLD")
            assert swarm.vehicle_status()[0].custom_mode == HOLD_MODE
            wait_until(lambda: not swarm.velocities()[0].any(), 2.0, "braking to a stop in HOLD")
            assert swarm.vehicle_stats()[0].setpoints_received > 20
        finally:
            gs.close()
