"""The MAVLink <-> Zenoh bridge over real loopback UDP and a real Zenoh session.

Its flight (arm, take off, OFFBOARD, HOLD, land) runs against the real simulated PX4 vehicles
(sim_hil/vehicles.py), sped up; its parsing, filtering and last-hop limits against a PX4-shaped fake
vehicle that does only what PX4 would (it enters OFFBOARD only with a fresh setpoint). Every test has
its own Zenoh hub port and its own MAVLink ports, so these tests can run alongside other swarmnav
processes on the same machine.
"""

import json
import math
import random
import select
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh
from pymavlink import mavutil
from test_vehicles import Gcs, free_port_base

from swarmnav.bridge import px4
from swarmnav.bridge.flight import FlightState
from swarmnav.bridge.mavlink_bridge import COUNTER_NAMES, PRIMING_T_BOOT_MS, TYPE_MASK_ACCELERATION, MavlinkBridge
from swarmnav.bridge.mavlink_link import dialect, to_pymavlink_connection
from swarmnav.cli import main
from swarmnav.runtime import wire
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.limits import VehicleLimits
from swarmnav.runtime.zenoh_session import open_session
from swarmnav.sim_hil.scenario import scenario_config
from swarmnav.sim_hil.vehicles import SimulatedSwarm

OFFBOARD = px4.OFFBOARD.custom_mode
HOLD = px4.HOLD.custom_mode
SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"
SPEED = 4.0  # the simulated vehicles' clock against the wall clock in the flight tests
LIMITS = VehicleLimits()
S = FlightState


# -- helpers -------------------------------------------------------------------------------------
def free_tcp_port() -> int:
    """A free loopback TCP port below the ephemeral range (so outgoing connections do not take it later)."""
    rng = random.Random()
    for _ in range(200):
        port = rng.randrange(20000, 32000)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        return port
    raise RuntimeError("no free TCP port in 20000-32000")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout_s: float = 5.0, interval_s: float = 0.005) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())


class FakeVehicle:
    """A PX4-shaped MAVLink vehicle on loopback: heartbeats, EXTENDED_SYS_STATE, answers COMMAND_LONG as PX4 does.

    It enters OFFBOARD only with a setpoint younger than 1 s (offboardCheck.cpp), else TEMPORARILY_REJECTED;
    ``answers[command]`` is a list of MAV_RESULT values (None: stay silent) used one per attempt before that. It
    records what it receives. ``autopilot`` and ``component`` make it something else than a PX4 autopilot.
    """

    def __init__(self, bridge_address, system_id: int = 1, heartbeat_hz: float = 10.0, answers=None, armed: bool = False,
                 custom_mode: int = HOLD, landed_state: int = dialect.MAV_LANDED_STATE_IN_AIR,
                 autopilot: int = dialect.MAV_AUTOPILOT_PX4, component: int = 1):  # fmt: skip
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.target = ("127.0.0.1", bridge_address[1])
        self.mav = dialect.MAVLink(None, srcSystem=system_id, srcComponent=component)
        self.lock = threading.Lock()
        self.heartbeat_period_s = 1.0 / heartbeat_hz
        self.heartbeats = True
        self.autopilot = autopilot
        self.answers = {k: list(v) for k, v in (answers or {}).items()}
        self.base_mode = dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (dialect.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.custom_mode = custom_mode
        self.landed_state = landed_state
        self.received: list = []  # (monotonic time, message)
        self._last_setpoint_at = -math.inf
        self._stop = threading.Event()
        # its first HEARTBEAT before anything else, as a vehicle shows itself: the bridge locks onto its endpoint then
        self.send(self.heartbeat())
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def frame(self, message) -> bytes:
        with self.lock:
            return message.pack(self.mav)

    def send(self, message) -> None:
        self.sock.sendto(self.frame(message), self.target)

    def heartbeat(self):
        return self.mav.heartbeat_encode(dialect.MAV_TYPE_QUADROTOR, self.autopilot, self.base_mode, self.custom_mode,
                                         dialect.MAV_STATE_ACTIVE)  # fmt: skip

    def local_position(self, t_boot_ms: int, p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0)):
        return self.mav.local_position_ned_encode(t_boot_ms, *p, *v)

    def messages(self, kind: str) -> list:
        return [(t, m) for t, m in list(self.received) if m.get_type() == kind]

    def commands(self, command: int | None = None) -> list:
        return [m for _, m in self.messages("COMMAND_LONG") if command is None or m.command == command]

    def _loop(self) -> None:
        next_heartbeat = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.heartbeats and now >= next_heartbeat:
                next_heartbeat = now + self.heartbeat_period_s
                self.send(self.heartbeat())
                self.send(self.mav.extended_sys_state_encode(0, self.landed_state))
            try:
                data, _ = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            parser = dialect.MAVLink(None)
            parser.robust_parsing = True
            for m in parser.parse_buffer(data) or []:
                if m.get_type() in ("BAD_DATA", "UNKNOWN"):
                    continue
                self.received.append((time.monotonic(), m))
                if m.get_type() == SETPOINT:
                    self._last_setpoint_at = time.monotonic()
                if m.get_type() == "COMMAND_LONG":
                    self._answer(m)

    def _answer(self, m) -> None:
        queue = self.answers.get(m.command, [])
        result = queue.pop(0) if queue else dialect.MAV_RESULT_ACCEPTED
        if result is None:
            return
        offboard = m.command == dialect.MAV_CMD_DO_SET_MODE and int(m.param2) == px4.MAIN_MODE_OFFBOARD
        if result == dialect.MAV_RESULT_ACCEPTED and offboard and time.monotonic() - self._last_setpoint_at > 1.0:
            result = dialect.MAV_RESULT_TEMPORARILY_REJECTED  # PX4: no fresh setpoint, no OFFBOARD
        if result == dialect.MAV_RESULT_ACCEPTED:
            if m.command == dialect.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 1:
                self.base_mode |= dialect.MAV_MODE_FLAG_SAFETY_ARMED
            elif m.command == dialect.MAV_CMD_DO_SET_MODE:
                self.custom_mode = px4.encode_custom_mode(int(m.param2), int(m.param3))
        self.send(self.mav.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))
        self.send(self.heartbeat())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


class Listener:
    """The swarm's side: a Zenoh session decoding the bridge's telemetry, state and counters."""

    def __init__(self, session, swarm: str, vehicle: int):
        self.telemetry: list[wire.Telemetry] = []
        self.states: list[tuple[float, wire.LinkState]] = []
        self.counters: list[dict] = []
        self.alive: list[tuple[float, zenoh.SampleKind]] = []
        k = lambda topic: wire.key(swarm, vehicle, topic)  # noqa: E731
        decoded = lambda decode, out: lambda s: out.append(decode(s.payload.to_bytes()))  # noqa: E731
        self._subs = [
            session.declare_subscriber(k("telemetry"), decoded(wire.decode_telemetry, self.telemetry)),
            session.declare_subscriber(k("state"), decoded(lambda b: (time.monotonic(), wire.decode_state(b)), self.states)),
            session.declare_subscriber(k("bridge_counters"), decoded(json.loads, self.counters)),
            session.liveliness().declare_subscriber(
                k("alive"), lambda s: self.alive.append((time.monotonic(), s.kind)), history=True
            ),
        ]
        self.setpoint_pub = session.declare_publisher(k("setpoint"), congestion_control=zenoh.CongestionControl.BLOCK)

    def last_state(self) -> wire.LinkState | None:
        return self.states[-1][1] if self.states else None

    def publish_setpoint(self, acceleration, t_boot_ms: int = 0, vehicle: int = 1, seq: int = 0) -> None:
        self.setpoint_pub.put(wire.encode_setpoint(wire.Setpoint(vehicle, seq, time.time_ns(), t_boot_ms, acceleration)))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.setpoint_pub.undeclare()


class Runtime(threading.Thread):
    """A runtime stand-in: publishes an acceleration setpoint at 10 Hz while `running` is set (None: nothing)."""

    def __init__(self, listener: Listener, acceleration=(0.0, 0.0, 0.0), vehicle: int = 1) -> None:
        super().__init__(daemon=True)
        self.listener, self.acceleration, self.vehicle = listener, acceleration, vehicle
        self.running, self.done = threading.Event(), threading.Event()
        self.running.set()
        self.start()

    def run(self) -> None:
        while not self.done.wait(0.1):
            if self.running.is_set():
                self.listener.publish_setpoint(self.acceleration, vehicle=self.vehicle)

    def close(self) -> None:
        self.done.set()
        self.join(2.0)


class LinkCutter(threading.Thread):
    """A UDP relay between a simulated vehicle (it streams to `gcs_port`) and a bridge: `cut` drops everything."""

    def __init__(self, vehicle_port: int, gcs_port: int) -> None:
        super().__init__(daemon=True)
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.facing_vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.facing_vehicle.bind(("127.0.0.1", gcs_port))
        self.facing_bridge = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.facing_bridge.bind(("127.0.0.1", 0))
        self.bridge_address = None
        self.cut, self.done = threading.Event(), threading.Event()
        self.start()

    def run(self) -> None:
        socks = [self.facing_vehicle, self.facing_bridge]
        while not self.done.is_set():
            for sock in select.select(socks, [], [], 0.05)[0]:
                try:
                    data, _ = sock.recvfrom(65535)
                except OSError:
                    continue
                if self.cut.is_set():
                    continue
                try:
                    if sock is self.facing_vehicle and self.bridge_address is not None:
                        self.facing_bridge.sendto(data, self.bridge_address)
                    elif sock is self.facing_bridge:
                        self.facing_vehicle.sendto(data, self.vehicle)
                except OSError:
                    pass

    def close(self) -> None:
        self.done.set()
        self.join(2.0)
        self.facing_vehicle.close()
        self.facing_bridge.close()


@pytest.fixture
def swarm(request):
    """(session, listener, make_bridge, logs): a test-private Zenoh hub port, the listener's session on it, and a
    factory for bridges on vehicle 1 of a swarm named after the test. Everything is closed afterwards."""
    port = free_tcp_port()
    name = request.node.name.replace("[", "_").replace("]", "")[:40]
    session = open_session(None, port)
    listener = Listener(session, name, 1)
    bridges, logs = [], []

    def make_bridge(vehicle: int = 1, **kwargs):
        kwargs = {"mavlink": "udpin:127.0.0.1:0", "arm_and_offboard": False, "log": logs.append, "on_exit": "hold", **kwargs}
        bridge = MavlinkBridge(vehicle, swarm=name, zenoh_port=port, **kwargs).start()
        bridges.append(bridge)
        if vehicle == 1:
            assert wait_until(lambda: listener.setpoint_pub.matching_status.matching, 5.0), "bridge never subscribed"
        return bridge

    try:
        yield session, listener, make_bridge, logs
    finally:
        try:
            for bridge in bridges:
                bridge.stop()
                bridge.join()
        finally:
            listener.close()
            session.close()


@pytest.fixture
def vehicles():
    """Simulated PX4 vehicles, sped up, and a factory (uavs, start, limits) -> the swarm; closed afterwards."""
    made = []

    def make(uavs: int = 1, **kw) -> SimulatedSwarm:
        config = scenario_config("easy", uavs=uavs, obstacles=0)
        kw = {"speed_factor": SPEED, **kw}
        s = SimulatedSwarm(config, seed=5, vehicle_port_base=free_port_base(uavs), gcs_port_base=free_port_base(uavs),
                           **kw).start()  # fmt: skip
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def gcs_link(swarm_: SimulatedSwarm, i: int = 0) -> str:
    return f"udpin:127.0.0.1:{swarm_.gcs_ports[i]}"


def status(swarm_: SimulatedSwarm, i: int = 0):
    return swarm_.vehicle_status()[i]


# -- the PX4 contract ----------------------------------------------------------------------------------------------
def test_the_px4_contract_agrees_with_pymavlinks_px4_mode_table():
    """bridge/px4.py's modes are pymavlink's (mavutil.px4_map: name -> base mode, main mode, sub mode), both ways."""
    names = {"HOLD": "LOITER", "FOLLOW_ME": "FOLLOWME"}
    for mode in px4.MODES:
        theirs = mavutil.px4_map.get(names.get(mode.name, mode.name))
        if theirs is None:  # READY and PRECLAND are not in pymavlink's table
            assert mode.name in ("READY", "PRECLAND"), mode
            continue
        assert (theirs[1], theirs[2]) == (mode.main_mode, mode.sub_mode), mode
        assert mavutil.interpret_px4_mode(theirs[0], mode.custom_mode) == names.get(mode.name, mode.name)
        assert px4.mode_of(mode.custom_mode) == mode
    for name, (_, main_mode, sub_mode) in mavutil.px4_map.items():
        if name not in ("RTGS", "RATTITUDE"):  # both gone from PX4 (px4_custom_mode.h)
            assert px4.mode_of(px4.encode_custom_mode(main_mode, sub_mode)) is not None, name
    assert (px4.HOLD.custom_mode, px4.OFFBOARD.custom_mode) == (50593792, 393216)
    assert (px4.TYPE_MASK_ACCELERATION, px4.TYPE_MASK_POSITION_VELOCITY) == (3135, 2496)
    assert px4.sitl_offboard_port(3) == 14542 and px4.SITL_VEHICLE_PORT_BASE == 14580
    assert px4.interval_us(50.0) == 20_000


# -- connection strings and argument checks -------------------------------------------------------
def test_connection_strings():
    assert to_pymavlink_connection(None, 1) == "udpin:127.0.0.1:14540"  # loopback unless told otherwise
    assert to_pymavlink_connection(None, 5) == "udpin:127.0.0.1:14544"
    assert to_pymavlink_connection(None, 5, "0.0.0.0") == "udpin:0.0.0.0:14544"
    assert to_pymavlink_connection("udpin://0.0.0.0:14541", 2) == "udpin:0.0.0.0:14541"
    assert to_pymavlink_connection("udp://:14540", 1) == "udpin:127.0.0.1:14540"
    assert to_pymavlink_connection("udp://:14540", 1, "192.168.1.7") == "udpin:192.168.1.7:14540"
    assert to_pymavlink_connection("udpout://10.0.0.2:14580", 1) == "udpout:10.0.0.2:14580"
    assert to_pymavlink_connection("tcp://127.0.0.1:5760", 1) == "tcp:127.0.0.1:5760"
    assert to_pymavlink_connection("serial:///dev/ttyACM0:57600", 1) == "/dev/ttyACM0,57600"
    assert to_pymavlink_connection("udpin:127.0.0.1:15000", 1) == "udpin:127.0.0.1:15000"
    for bad in ("udpin://nohost", "carrier-pigeon://a:1", "udpout://:14540", "serial:///dev/ttyACM0"):
        with pytest.raises(SwarmnavError):
            to_pymavlink_connection(bad, 1)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"setpoint_rate_hz": 5.0}, "10 Hz"),
        ({"setpoint_rate_hz": math.nan}, "10 Hz"),
        ({"telemetry_rate_hz": 0.0}, "1 to 250 Hz"),
        ({"on_exit": "crash"}, "land or hold"),
        ({"vehicle": 0}, "1 to 254"),
        ({"vehicle": 255}, "1 to 254"),
        ({"origin_ned": (0.0, math.inf, 0.0)}, "finite"),
        ({"swarm": "a/b"}, "segment"),
        ({"mavlink": "bogus://x:1"}, "scheme"),
        ({"mavlink": None, "mavlink_bind": "everywhere"}, "IPv4 address to listen on"),
    ],
)
def test_bad_arguments_are_refused_before_anything_opens(kwargs, words):
    kwargs = {"vehicle": 1, "mavlink": "udpin:127.0.0.1:0", "zenoh_port": free_tcp_port(), **kwargs}
    with pytest.raises(SwarmnavError, match=words):
        MavlinkBridge(**kwargs)


def test_cli_refuses_a_slow_setpoint_rate_and_a_bad_limits_file(capsys, tmp_path):
    assert main(["bridge", "--vehicle", "1", "--setpoint-rate", "5", "--zenoh-port", str(free_tcp_port())]) == 2
    assert "10 Hz" in capsys.readouterr().err
    bad = tmp_path / "limits.json"
    bad.write_text('{"a_max_mps2": "fast"}')
    assert main(["bridge", "--vehicle", "1", "--limits", str(bad), "--zenoh-port", str(free_tcp_port())]) == 2
    err = capsys.readouterr().err.strip()
    assert "a_max_mps2 must be a finite number" in err and "\n" not in err


def test_a_taken_mavlink_port_is_a_clear_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        with pytest.raises(SwarmnavError, match="cannot open MAVLink"):
            MavlinkBridge(1, mavlink=f"udpin://127.0.0.1:{port}", zenoh_port=free_tcp_port())


# -- telemetry out, setpoints in --------------------------------------------------------------------
def test_telemetry_in_the_world_frame_and_setpoints_out_as_ned_acceleration(swarm):
    session, listener, make_bridge, logs = swarm
    bridge = make_bridge(origin_ned=(1.0, 2.0, -1.0))
    vehicle = FakeVehicle(bridge.mavlink_address, armed=True, custom_mode=OFFBOARD)
    try:
        assert wait_until(lambda: listener.last_state() is not None and listener.last_state().link_up)
        vehicle.send(vehicle.mav.attitude_encode(1000, 0.1, -0.2, 1.5, 0.0, 0.0, 0.0))
        vehicle.send(vehicle.mav.global_position_int_encode(1000, 473977420, 85455940, 488000, 4000, 0, 0, 0, 0))
        vehicle.send(vehicle.mav.sys_status_encode(0, 0, 0, 0, 16000, 100, 87, 0, 0, 0, 0, 0, 0))
        # its landed state before the position, from this thread: the fake's own 10 Hz EXTENDED_SYS_STATE may not have
        # gone out yet on a loaded machine (the link is up from its first HEARTBEAT, sent before its thread starts)
        vehicle.send(vehicle.mav.extended_sys_state_encode(0, vehicle.landed_state))
        # 1 m north, 2 m east, 0.5 m up of the vehicle's origin; moving 0.5 north, 0.25 west, 0.1 down
        vehicle.send(vehicle.local_position(1234, (1.0, 2.0, -0.5), (0.5, -0.25, 0.1)))
        assert wait_until(lambda: listener.telemetry, 5.0), "no telemetry"
        t = listener.telemetry[0]
        assert t.vehicle == 1 and t.t_boot_ms == 1234 and t.seq == 0
        assert t.position == pytest.approx((4.0, 2.0, 1.5))  # origin (1 N, 2 E, 1 up) + (1 N, 2 E, 0.5 up)
        assert t.velocity == pytest.approx((-0.25, 0.5, -0.1))
        assert t.attitude_rpy == pytest.approx((0.1, -0.2, 1.5))
        assert t.armed and t.custom_mode == OFFBOARD and t.battery_pct == 87
        assert t.landed_state == dialect.MAV_LANDED_STATE_IN_AIR
        assert (t.lat_e7, t.lon_e7, t.alt_mm) == (473977420, 85455940, 488000)
        assert abs(t.t_wall_ns - time.time_ns()) < 60e9  # a wall clock in ns, not ms or s

        # a monitor-only bridge commands nothing but the stream rates it needs (SET_MESSAGE_INTERVAL)
        assert wait_until(lambda: len(vehicle.commands()) >= 5, 3.0)
        requested = {int(m.param1): m.param2 for m in vehicle.commands()}
        assert requested[32] == 20_000 and requested[30] == 20_000 and requested[245] == 200_000  # 50, 50, 5 Hz
        assert {m.command for m in vehicle.commands()} == {dialect.MAV_CMD_SET_MESSAGE_INTERVAL}
        assert wait_until(lambda: bridge.flight.state == S.MONITORING, 3.0)
        listener.publish_setpoint((1.0, 0.5, -1.5), t_boot_ms=1234)  # 1 east, 0.5 north, 1.5 down
        published_at = time.monotonic()
        assert wait_until(lambda: vehicle.messages(SETPOINT), 5.0), "the setpoint never reached the vehicle"
        first_at, sp = vehicle.messages(SETPOINT)[0]
        assert sp.get_srcSystem() == 245 and sp.get_srcComponent() == 191
        assert (sp.target_system, sp.target_component) == (1, 1)
        assert sp.coordinate_frame == dialect.MAV_FRAME_LOCAL_NED == 1
        assert sp.type_mask == TYPE_MASK_ACCELERATION == 3135
        assert (sp.afx, sp.afy, sp.afz) == pytest.approx((0.5, 1.0, 1.5))  # NED: 0.5 north, 1 east, 1.5 down
        assert sp.time_boot_ms == 1234  # echo of the telemetry it answers

        # re-streamed at the setpoint rate (20 Hz) while fresh, then dropped so the vehicle's failsafe acts
        time.sleep(1.0)
        in_first_second = [m for t_rx, m in vehicle.messages(SETPOINT) if t_rx <= first_at + 1.0]
        assert len(in_first_second) >= 8
        assert all(m.time_boot_ms == 1234 and m.type_mask == 3135 for m in in_first_second)
        time.sleep(max(0.0, published_at + 1.5 - time.monotonic()))
        count = len(vehicle.messages(SETPOINT))
        time.sleep(0.5)
        assert len(vehicle.messages(SETPOINT)) == count, "a setpoint older than 1 s was still streamed"

        # the bridge's own heartbeat, as an onboard controller
        heartbeats = [m for _, m in vehicle.messages("HEARTBEAT")]
        assert heartbeats and heartbeats[0].type == dialect.MAV_TYPE_ONBOARD_CONTROLLER
        assert wait_until(lambda: listener.counters and listener.counters[-1]["setpoints_sent"] >= 8, 3.0)
        assert set(listener.counters[-1]) - {"flight"} == set(COUNTER_NAMES)
        assert listener.counters[-1]["flight"]["state"] == "MONITORING"
        assert bridge.counters["setpoints_received"] == 1 and bridge.counters["telemetry_published"] == 1
        # the fake streams only its 10 Hz EXTENDED_SYS_STATE: every other requested stream is reported short
        assert bridge.counters["streams_short"] == len(requested) - 1
        assert any("LOCAL_POSITION_NED 0.0 Hz of 50" in line for line in logs)
    finally:
        vehicle.close()


def test_every_setpoint_is_put_inside_the_limits_at_the_last_hop(swarm):
    """Whatever the runtime sends, the vehicle receives accelerations inside the limits file's envelope: each axis
    and the norm clamped, braking before the geofence, braking (not the last setpoint) on a non-finite one."""
    _, listener, make_bridge, logs = swarm
    limits = VehicleLimits(a_max_axis_mps2=(1.0, 1.0, 1.0), a_max_mps2=1.5)
    bridge = make_bridge(limits=limits)
    vehicle = FakeVehicle(bridge.mavlink_address, armed=True, custom_mode=OFFBOARD)
    try:
        # in the middle of the arena, still: a x50 setpoint is clamped, per axis and in norm
        vehicle.send(vehicle.local_position(100, (3.0, 3.0, -1.0)))
        assert wait_until(lambda: listener.telemetry and bridge.flight.state == S.MONITORING, 5.0)
        listener.publish_setpoint((50.0, -50.0, 50.0), t_boot_ms=100)
        assert wait_until(lambda: vehicle.messages(SETPOINT), 3.0)
        sp = vehicle.messages(SETPOINT)[-1][1]
        a = np.array([sp.afx, sp.afy, sp.afz])
        assert np.abs(a).max() <= 1.0 + 1e-6 and np.linalg.norm(a) == pytest.approx(1.5, abs=1e-5)
        # 0.2 m below the ceiling, climbing at 1 m/s: the fence brakes (up is -z in NED)
        vehicle.send(vehicle.local_position(200, (3.0, 3.0, -(LIMITS.fence_high[2] - 0.2)), (0.0, 0.0, -1.0)))
        assert wait_until(lambda: listener.telemetry and listener.telemetry[-1].t_boot_ms == 200, 3.0)
        listener.publish_setpoint((0.0, 0.0, 1.0), t_boot_ms=200)
        assert wait_until(lambda: any(m.time_boot_ms == 200 for _, m in vehicle.messages(SETPOINT)), 3.0)
        sp = [m for _, m in vehicle.messages(SETPOINT) if m.time_boot_ms == 200][0]
        assert sp.afz == pytest.approx(1.0)  # full braking: downward in NED
        # a NaN payload from a live runtime: the vehicle gets braking, not the last acceleration replayed
        vehicle.send(vehicle.local_position(300, (3.0, 3.0, -1.0), (0.5, 0.0, 0.0)))
        assert wait_until(lambda: listener.telemetry[-1].t_boot_ms == 300, 3.0)
        listener.publish_setpoint((0.5, 0.0, 0.0), t_boot_ms=300)
        raw = bytearray(wire.encode_setpoint(wire.Setpoint(1, 9, time.time_ns(), 300, (0.0, 0.0, 0.0))))
        raw[4 + 18 : 4 + 22] = np.float32(np.nan).tobytes()  # the acceleration's x, behind the header and ids
        listener.setpoint_pub.put(bytes(raw))
        assert wait_until(lambda: bridge.counters["setpoints_braked"] > 0, 3.0), logs
        time.sleep(0.1)
        sp = vehicle.messages(SETPOINT)[-1][1]
        assert sp.afx == pytest.approx(-1.0) and sp.afy == 0.0  # north velocity 0.5: braking north at the axis limit
        c = bridge.counters
        assert c["setpoints_clamped"] >= 1 and c["setpoints_fenced"] >= 1 and c["setpoints_rejected"] == 1
        for _, m in vehicle.messages(SETPOINT):  # nothing beyond the envelope ever left the bridge
            a = np.array([m.afx, m.afy, m.afz])
            assert np.abs(a).max() <= 1.0 + 1e-6 and np.linalg.norm(a) <= 1.5 + 1e-5
    finally:
        vehicle.close()


def test_the_envelope_never_lets_a_hostile_stream_cross_the_fence():
    """`enforce_envelope` in the world's own integration (per-axis clip, 1.5 m/s cap, 0.1 s steps): from rest anywhere
    in the box, accelerations that slam every axis back and forth never take the UAV past the fence, and never
    leave the acceleration limits."""
    from swarmnav.runtime.limits import enforce_envelope

    rng = np.random.default_rng(0)
    low, high, worst = LIMITS.fence_low, LIMITS.fence_high, -np.inf
    for _ in range(150):
        p, v = rng.uniform(low, high), np.zeros(3)
        for k in range(60):
            wanted = rng.choice([-1.0, 1.0], 3) * 2.0 if k % 7 else rng.uniform(-50.0, 50.0, 3)
            a = enforce_envelope(LIMITS, p, v, wanted).acceleration
            assert np.abs(a).max() <= 2.0 + 1e-9 and np.linalg.norm(a) <= LIMITS.a_max_mps2 + 1e-9
            v = v + a * 0.1
            v *= min(1.0, 1.5 / max(np.linalg.norm(v), 1e-12))
            p = p + v * 0.1
            worst = max(worst, (low - p).max(), (p - high).max())
    assert worst <= 1e-12


# -- against PX4 as it is, and against what is not PX4 ----------------------------------------------------------------
def test_an_autopilot_that_is_not_px4_is_refused_in_one_line_and_never_commanded(swarm, capsys):
    _, listener, make_bridge, logs = swarm
    bridge = make_bridge(arm_and_offboard=True)
    vehicle = FakeVehicle(bridge.mavlink_address, autopilot=dialect.MAV_AUTOPILOT_ARDUPILOTMEGA)
    try:
        with pytest.raises(SwarmnavError, match="not a PX4 autopilot .*3.* without commanding it"):
            bridge.join(5.0)
        bridge.error = None  # expected: the fixture must not raise it again at teardown
        assert vehicle.commands() == [] and any("REFUSED" in line for line in logs)
    finally:
        vehicle.close()


def test_only_the_autopilot_components_messages_count(swarm):
    """A camera of the vehicle's system, through the vehicle's own endpoint (as PX4 routes it) and from an endpoint of
    its own: neither its state nor its positions reach the swarm."""
    _, listener, make_bridge, _ = swarm
    bridge = make_bridge()
    vehicle = FakeVehicle(bridge.mavlink_address)
    camera = FakeVehicle(bridge.mavlink_address, component=dialect.MAV_COMP_ID_CAMERA, armed=True, custom_mode=OFFBOARD)
    try:
        assert wait_until(lambda: listener.last_state() is not None and listener.last_state().link_up)
        for i in range(5):
            vehicle.sock.sendto(camera.frame(camera.local_position(900 + i, (9.0, 9.0, -9.0))), vehicle.target)
            camera.send(camera.local_position(950 + i, (9.0, 9.0, -9.0)))
        vehicle.send(vehicle.local_position(42))
        assert wait_until(lambda: listener.telemetry, 3.0)
        time.sleep(0.2)
        assert [t.t_boot_ms for t in listener.telemetry] == [42] and not listener.last_state().armed  # the camera's: dropped
        assert bridge.counters["mavlink_other_component"] >= 5
        assert bridge.counters["mavlink_other_endpoint"] >= 5
    finally:
        camera.close()
        vehicle.close()


# -- the flight, against the simulated PX4 vehicles ----------------------------------------------------------------------
def test_arm_takeoff_offboard_and_land_on_exit_against_a_vehicle_on_the_ground(vehicles, swarm):
    """The flight of a vehicle that starts on the ground: stream rates, arm (retried while the vehicle refuses it,
    each refusal logged with the vehicle's reason), take off, prime, OFFBOARD, the runtime flies; on exit, land."""
    _, listener, make_bridge, logs = swarm
    sim = vehicles()
    gcs = Gcs(sim)  # a ground station puts the vehicle in LAND, where PX4 refuses to arm
    gcs.mav.send(gcs.mav.heartbeat_encode(dialect.MAV_TYPE_GCS, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    assert gcs.command(dialect.MAV_CMD_DO_SET_MODE, 1, 4, 6) == dialect.MAV_RESULT_ACCEPTED
    gcs.close()
    bridge = make_bridge(arm_and_offboard=True, mavlink=gcs_link(sim), on_exit="land")
    assert wait_until(lambda: any("Arming denied: LAND mode" in line for line in logs), 5.0), logs
    pilot = Gcs(sim, port=0)
    assert pilot.command(dialect.MAV_CMD_DO_SET_MODE, 1, 4, 3) == dialect.MAV_RESULT_ACCEPTED  # HOLD: arming can go through
    pilot.close()
    runtime = Runtime(listener, (0.0, 0.0, 0.0))
    try:
        assert wait_until(lambda: bridge.flight.state == S.OFFBOARD, 15.0), logs
        path = [k.split("->") for k in bridge.flight.transitions]
        assert [a for a, _ in path][:5] == ["WAITING_FOR_VEHICLE", "CONFIGURING_STREAMS", "ARMING", "TAKING_OFF",
                                            "STARTING_OFFBOARD"]  # fmt: skip
        st = status(sim)
        assert st.armed and st.mode == "OFFBOARD" and st.landed_state == dialect.MAV_LANDED_STATE_IN_AIR
        assert sim.positions()[0][2] > 1.0  # took off to MIS_TAKEOFF_ALT before OFFBOARD
        # at least the refused arming in LAND (how many retries fit before the pilot's HOLD depends on the machine's load)
        assert bridge.counters["commands_failed"] >= 1 and sim.vehicle_stats()[0].setpoints_received > 0
        assert any("TEMPORARILY_REJECTED" in line and "Arming denied" in line for line in logs)
        assert wait_until(lambda: listener.last_state().offboard, 2.0)  # the state on Zenoh follows the vehicle's
        in_air = dialect.MAV_LANDED_STATE_IN_AIR
        assert wait_until(lambda: listener.telemetry[-1].armed and listener.telemetry[-1].landed_state == in_air, 2.0)
    finally:
        runtime.close()
    bridge.stop()
    bridge.join()
    assert bridge.flight.state == S.LANDING and bridge.counters["landings_commanded"] == 1
    assert wait_until(lambda: status(sim).landed_state == dialect.MAV_LANDED_STATE_ON_GROUND, 5.0)


def test_runtime_silence_holds_and_the_runtimes_return_re_enters_offboard(vehicles, swarm):
    """The bridge's HOLD comes before PX4's offboard-loss failsafe would (on the wall clock, as a real vehicle's)."""
    _, listener, make_bridge, logs = swarm
    sim = vehicles(start="air", speed_factor=1.0)
    bridge = make_bridge(arm_and_offboard=True, mavlink=gcs_link(sim))
    runtime = Runtime(listener)
    try:
        assert wait_until(lambda: bridge.flight.state == S.OFFBOARD, 10.0), logs
        assert "ARMING" not in str(bridge.flight.transitions)  # armed in the air already: straight to OFFBOARD
        runtime.running.clear()
        stopped_at = time.monotonic()
        assert wait_until(lambda: status(sim).mode == "HOLD", 3.0), logs
        assert time.monotonic() - stopped_at <= 1.0 and bridge.flight.state == S.SILENCE_HOLD
        assert bridge.counters["holds_commanded"] == 1 and sim.vehicle_stats()[0].offboard_losses == 0  # ours, not PX4's
        runtime.running.set()
        back_at = time.monotonic()
        assert wait_until(lambda: status(sim).mode == "OFFBOARD", 3.0), logs
        assert time.monotonic() - back_at <= 2.0 and bridge.counters["offboard_reentries"] == 1
    finally:
        runtime.close()


def test_a_hold_the_bridge_did_not_command_is_never_overridden(vehicles, swarm):
    """A ground station's HOLD: the bridge keeps forwarding setpoints but does not put the vehicle back in OFFBOARD;
    when the ground station hands OFFBOARD back, the bridge flies on."""
    _, listener, make_bridge, logs = swarm
    sim = vehicles(start="air")
    bridge = make_bridge(arm_and_offboard=True, mavlink=gcs_link(sim))
    runtime = Runtime(listener)
    pilot = None
    try:
        assert wait_until(lambda: bridge.flight.state == S.OFFBOARD, 10.0), logs
        pilot = Gcs(sim, port=0)  # the vehicle streams to whoever spoke last: the pilot and the bridge in turns
        pilot.mav.send(pilot.mav.heartbeat_encode(dialect.MAV_TYPE_GCS, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        assert pilot.command(dialect.MAV_CMD_DO_SET_MODE, 1, 4, 3) == dialect.MAV_RESULT_ACCEPTED
        assert wait_until(lambda: bridge.flight.state == S.HELD, 3.0), logs
        modes_before = len([line for line in logs if "OFFBOARD accepted" in line])
        received = sim.vehicle_stats()[0].setpoints_received
        time.sleep(1.0)  # the runtime keeps sending: forwarded, never an OFFBOARD command
        assert status(sim).mode == "HOLD" and sim.vehicle_stats()[0].setpoints_received > received
        assert len([line for line in logs if "OFFBOARD accepted" in line]) == modes_before
        assert bridge.counters["holds_respected"] == 1 and any("not overriding it" in line for line in logs)
        assert pilot.command(dialect.MAV_CMD_DO_SET_MODE, 1, 6, 0) == dialect.MAV_RESULT_ACCEPTED  # handed back
        assert wait_until(lambda: bridge.flight.state == S.OFFBOARD, 3.0), logs
    finally:
        runtime.close()
        if pilot is not None:
            pilot.close()


def test_a_link_cut_ends_in_the_vehicles_hold_which_only_resume_after_link_loss_overrides(vehicles, swarm):
    """A 4 s MAVLink cut: the vehicle's offboard-loss failsafe holds it. Back, the default bridge keeps that HOLD (a
    failsafe is not ours to override); one run with --resume-after-link-loss re-enters OFFBOARD within 2 s. The link
    state and the liveliness token follow the heartbeat."""
    session, listener, make_bridge, logs = swarm
    sim = vehicles(uavs=2, start="air")
    cutters = [LinkCutter(sim.vehicle_ports[i], sim.gcs_ports[i]) for i in range(2)]
    keep = make_bridge(1, arm_and_offboard=True)
    resume = make_bridge(2, arm_and_offboard=True, resume_after_link_loss=True)
    listener2 = Listener(session, keep.swarm, 2)
    for cutter, bridge in zip(cutters, (keep, resume)):
        cutter.bridge_address = ("127.0.0.1", bridge.mavlink_address[1])
    assert wait_until(lambda: listener2.setpoint_pub.matching_status.matching, 5.0)
    runtimes = [Runtime(listener), Runtime(listener2, vehicle=2)]
    try:
        assert wait_until(lambda: keep.flight.state == S.OFFBOARD and resume.flight.state == S.OFFBOARD, 10.0), logs
        assert wait_until(lambda: listener.alive and listener.alive[-1][1] == zenoh.SampleKind.PUT, 3.0)
        for cutter in cutters:
            cutter.cut.set()
        cut_at = time.monotonic()
        assert wait_until(lambda: all(s.mode == "HOLD" for s in sim.vehicle_status()), 2.0)  # COM_OF_LOSS_T on both
        assert wait_until(lambda: keep.flight.state == S.LINK_LOST and not listener.last_state().link_up, 4.0)
        assert time.monotonic() - cut_at >= 2.5
        # the token's withdrawal reaches the listener through Zenoh a moment after the bridge's own state changes
        assert wait_until(lambda: listener.alive[-1][1] == zenoh.SampleKind.DELETE, 1.0)
        time.sleep(max(0.0, cut_at + 4.0 - time.monotonic()))
        for cutter in cutters:
            cutter.cut.clear()
        back_at = time.monotonic()
        assert wait_until(lambda: status(sim, 1).mode == "OFFBOARD", 3.0), logs
        assert time.monotonic() - back_at <= 2.0 and resume.counters["link_loss_resumes"] == 1
        assert wait_until(lambda: keep.flight.state == S.HELD, 2.0), logs
        time.sleep(0.5)
        assert status(sim, 0).mode == "HOLD" and keep.counters["link_loss_holds_kept"] == 1
        assert any("--resume-after-link-loss" in line for line in logs)
        assert keep.counters["heartbeat_losses"] == 1 and listener.last_state().link_up
        assert listener.alive[-1][1] == zenoh.SampleKind.PUT  # the token is back with the link
    finally:
        for r in runtimes:
            r.close()
        listener2.close()
        for cutter in cutters:
            cutter.close()


def test_a_crash_disarms_the_vehicle_which_the_bridge_does_not_arm_again(vehicles, swarm):
    _, listener, make_bridge, logs = swarm
    wide = VehicleLimits(geofence_min_m=(-100.0,) * 3, geofence_max_m=(100.0,) * 3, min_altitude_m=-100.0)
    sim = vehicles(start="air", limits=wide)
    bridge = make_bridge(arm_and_offboard=True, mavlink=gcs_link(sim), limits=wide)
    runtime = Runtime(listener, (0.0, -2.0, 0.0))  # south, into the wall (the limits have no fence)
    try:
        assert wait_until(lambda: status(sim).crashed is not None, 10.0), logs
        assert wait_until(lambda: bridge.flight.state == S.DISARMED, 2.0), logs
        assert any("Crash detected: collision with a wall" in line for line in logs)
        assert wait_until(lambda: listener.telemetry and not listener.telemetry[-1].armed, 2.0)
        assert listener.telemetry[-1].landed_state == dialect.MAV_LANDED_STATE_ON_GROUND  # in the runtime's telemetry
        time.sleep(0.5)
        arms = [line for line in logs if "ARM" in line and "accepted" in line]
        assert arms == [] and bridge.counters["disarms_respected"] == 1  # never armed again
    finally:
        runtime.close()


def test_runtime_silence_counts_the_vehicles_clock_so_a_paused_lockstep_world_is_no_silence(swarm):
    """In OFFBOARD the bridge commands HOLD after 0.3 s without setpoints, counted on the smaller of wall time
    and the vehicle's own clock (as PX4 counts COM_OF_LOSS_T): a lockstep world that stands still while the
    runtime is slow is not a silent runtime; a world that moves on without answers is."""
    _, listener, make_bridge, logs = swarm
    bridge = make_bridge(arm_and_offboard=True)
    vehicle = FakeVehicle(bridge.mavlink_address, armed=True)  # armed in the air, in HOLD
    try:
        vehicle.send(vehicle.local_position(5000))
        assert wait_until(lambda: listener.last_state() is not None and listener.last_state().offboard, 10.0), logs
        priming = vehicle.messages(SETPOINT)
        first_mode = next(t for t, m in vehicle.messages("COMMAND_LONG") if m.command == dialect.MAV_CMD_DO_SET_MODE)
        assert len([1 for t, _ in priming if t < first_mode]) >= 2  # setpoints before the mode command, as PX4 needs
        assert all(m.time_boot_ms == PRIMING_T_BOOT_MS for _, m in priming)  # they answer no telemetry
        listener.publish_setpoint((0.0, 0.0, 0.0), t_boot_ms=5000)
        assert wait_until(lambda: bridge.counters["setpoints_received"] == 1, 5.0)
        for _ in range(8):  # 0.8 s of wall time, the world paused at 5000 ms (a lockstep state is re-sent)
            time.sleep(0.1)
            vehicle.send(vehicle.local_position(5000))
        assert bridge.counters["holds_commanded"] == 0, logs
        assert listener.last_state().offboard
        t_boot_ms = 5000
        for _ in range(5):  # the world steps on, 0.1 s a step, and no setpoint answers it
            t_boot_ms += 100
            vehicle.send(vehicle.local_position(t_boot_ms))
            time.sleep(0.05)
        assert wait_until(lambda: bridge.counters["holds_commanded"] == 1, 3.0), logs
        assert wait_until(lambda: listener.last_state().custom_mode == HOLD, 3.0)
        hold = vehicle.commands(dialect.MAV_CMD_DO_SET_MODE)
        assert (hold[-1].param2, hold[-1].param3) == (4, 3)  # AUTO / LOITER
    finally:
        vehicle.close()


# -- bad input ------------------------------------------------------------------------------------
def _corrupted_datagrams(vehicle: FakeVehicle, intruder_mav, rng: random.Random, n: int):
    """n bad datagrams: (bytes, category). Corrupted frames carry t_boot_ms >= 5e6, other systems' >= 7e6,
    so any that slipped through as telemetry would be recognised."""
    unknown_ids = [i for i in range(60000, 61000) if i not in dialect.mavlink_map]
    out = []
    for j in range(n):
        valid = bytearray(vehicle.frame(vehicle.local_position(5_000_000 + j, (1.0, 2.0, -3.0), (0.1, 0.2, 0.3))))
        category = rng.choice(("random", "crc", "truncated", "length", "unknown", "other_system"))
        if category == "random":
            data = rng.randbytes(rng.randint(1, 280))
        elif category == "crc":
            valid[-1 - rng.randint(0, 1)] ^= 1 << rng.randint(0, 7)
            data = bytes(valid)
        elif category == "truncated":
            data = bytes(valid[: rng.randint(1, len(valid) - 1)])
        elif category == "length":
            valid[1] = rng.choice([x for x in range(256) if x != valid[1]])
            data = bytes(valid)
        elif category == "unknown":
            msgid, payload = rng.choice(unknown_ids), rng.randbytes(rng.randint(1, 40))
            header = bytes([0xFD, len(payload), 0, 0, j & 0xFF, 1, 1, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16])
            data = header + payload + rng.randbytes(2)
        else:
            msg = (intruder_mav.local_position_ned_encode(7_000_000 + j, 9.0, 9.0, 9.0, 0.0, 0.0, 0.0) if j % 2 else
                   intruder_mav.heartbeat_encode(2, 12, 129 | 128, OFFBOARD, 4))  # fmt: skip
            data = msg.pack(intruder_mav)
        out.append((data, category))
    return out


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_a_link_told_what_it_reads_skips_the_rest_unparsed_and_still_counts_what_is_not_a_frame(signed):
    from swarmnav.bridge.mavlink_link import VehicleLink
    from swarmnav.bridge.mavlink_signing import enable_signing

    key = bytes(range(32))
    read = {dialect.MAVLINK_MSG_ID_HEARTBEAT, dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED}
    links = [VehicleLink("udpin:127.0.0.1:0", 1, signing_key=key if signed else None, read_messages=messages)
             for messages in (read, None)]  # fmt: skip
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    if signed:
        enable_signing(mav, key, 0)
    try:
        heartbeat = mav.heartbeat_encode(2, 12, 129, 0, 4).pack(mav)
        odometry = mav.odometry_encode(1, 1, 12, 1.0, 2.0, 3.0, (1.0, 0.0, 0.0, 0.0), 0, 0, 0, 0, 0, 0, [0.0] * 21,
                                       [0.0] * 21, 0, 0).pack(mav)  # fmt: skip
        position = mav.local_position_ned_encode(77, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0).pack(mav)
        broken_odometry = bytearray(mav.odometry_encode(2, 1, 12, *[0.0] * 3, (1.0, 0.0, 0.0, 0.0), *[0.0] * 6,
                                                        [0.0] * 21, [0.0] * 21, 0, 0).pack(mav))  # fmt: skip
        broken_odometry[12] ^= 0xFF  # a payload byte: its CRC (and signature) fail
        unknown = bytes([0xFD, 3, 0, 0, 9, 1, 1, 0x60, 0xEA, 0x00]) + b"abc" + b"\x00\x00"  # id 60000: not in the dialect
        datagram = heartbeat + odometry + bytes(broken_odometry) + position + unknown
        got = []
        for link in links:
            sender.sendto(datagram, link.local_address)
            assert select.select([link.fileno()], [], [], 2.0)[0]
            got.append(([m.get_type() for m in link.receive()], link.bad_data, link.bad_signature))
        (told, told_bad, told_bad_signature), (everything, bad, bad_signature) = got
        assert told == ["HEARTBEAT", "LOCAL_POSITION_NED"]  # the ODOMETRYs were skipped, broken or not
        assert (told_bad, told_bad_signature) == (1, 0)  # the frame of an unknown id is still bad data
        assert everything == ["HEARTBEAT", "ODOMETRY", "LOCAL_POSITION_NED"]
        assert bad + bad_signature == 2  # the broken ODOMETRY (bad CRC, or a signature that fails) and the unknown id
    finally:
        sender.close()
        for link in links:
            link.close()


def test_garbage_mavlink_is_counted_and_every_valid_frame_still_arrives(swarm):
    _, listener, make_bridge, logs = swarm
    bridge = make_bridge()
    vehicle = FakeVehicle(bridge.mavlink_address)
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder.bind(("127.0.0.1", 0))
    intruder.setblocking(False)
    intruder_mav = dialect.MAVLink(None, srcSystem=7, srcComponent=1)
    rng = random.Random(20240601)
    try:
        assert wait_until(lambda: listener.last_state() is not None and listener.last_state().link_up)
        bad = _corrupted_datagrams(vehicle, intruder_mav, rng, 10_000)
        seen: set[int] = set()
        sent_valid: list[int] = []

        def caught_up() -> bool:
            seen.update(t.t_boot_ms for t in listener.telemetry[len(seen) :])
            return sent_valid[-1] in seen

        for chunk_start in range(0, len(bad), 100):
            for i, (data, _) in enumerate(bad[chunk_start : chunk_start + 100]):
                (intruder.sendto if (chunk_start + i) % 2 else vehicle.sock.sendto)(data, vehicle.target)
                if i % 10 == 9:  # one valid LOCAL_POSITION_NED after every ten bad datagrams
                    t_boot = 1_000_000 + len(sent_valid)
                    vehicle.send(vehicle.local_position(t_boot, (0.001 * len(sent_valid), 0.0, -1.0)))
                    sent_valid.append(t_boot)
            # flow control, so that the kernel's socket buffer never overflows: wait for this chunk's last frame
            assert wait_until(caught_up, 10.0), f"valid frame {sent_valid[-1]} never came through as telemetry"

        assert wait_until(lambda: len(listener.telemetry) >= len(sent_valid), 10.0)
        assert wait_until(lambda: listener.counters and listener.counters[-1]["telemetry_published"] == len(sent_valid), 5.0)
        received = [t.t_boot_ms for t in listener.telemetry]
        assert sorted(received) == sent_valid, "a valid frame was lost, or a corrupted one published"
        counters = bridge.counters
        # every other datagram came from the intruder's address: dropped unread; of the vehicle's, each category counted
        from_vehicle = [c for i, (_, c) in enumerate(bad) if i % 2 == 0]
        n_other = sum(1 for c in from_vehicle if c == "other_system")
        assert counters["mavlink_other_endpoint"] == len(bad) - len(from_vehicle)
        assert counters["mavlink_wrong_system"] == n_other
        assert counters["mavlink_bad_data"] >= len(from_vehicle) - n_other
        assert counters["telemetry_published"] == len(sent_valid) == 1000
        state = listener.last_state()
        assert state.link_up and not state.armed and state.custom_mode == HOLD  # the intruder's heartbeats changed nothing

        # replies go to the vehicle only, never to the address garbage came from (even when that came last)
        vehicle.heartbeats = False
        before = bridge.counters
        intruder.sendto(b"\xfd\x09garbage", vehicle.target)
        intruder.sendto(intruder_mav.heartbeat_encode(2, 12, 129, OFFBOARD, 4).pack(intruder_mav), vehicle.target)
        assert wait_until(lambda: bridge.counters["mavlink_other_endpoint"] == before["mavlink_other_endpoint"] + 2)
        listener.publish_setpoint((0.0, 0.0, 1.0), t_boot_ms=1_000_999)
        assert wait_until(lambda: any(m.time_boot_ms == 1_000_999 for _, m in vehicle.messages(SETPOINT)), 5.0)
        with pytest.raises(BlockingIOError):
            intruder.recvfrom(65535)
        assert bridge._thread.is_alive()
    finally:
        intruder.close()
        vehicle.close()


def test_garbage_setpoints_are_counted_and_ignored(swarm):
    session, listener, make_bridge, _ = swarm
    bridge = make_bridge()
    vehicle = FakeVehicle(bridge.mavlink_address)
    try:
        assert wait_until(lambda: listener.last_state() is not None and listener.last_state().link_up)
        good = wire.encode_setpoint(wire.Setpoint(1, 0, time.time_ns(), 77, (0.0, 0.0, 0.0)))
        telemetry = wire.encode_telemetry(wire.Telemetry(1, 0, 0, 0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
        garbage = [
            b"",
            b"garbage",
            random.Random(3).randbytes(len(good)),
            good[:3] + bytes([wire.WIRE_VERSION + 1]) + good[4:],  # a future wire version
            telemetry,  # the wrong kind
            good + b"\0",  # the wrong length
            good[:-1],
        ]
        for bad_acceleration in ((math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, 1e3)):
            garbage.append(wire.encode_setpoint(wire.Setpoint(1, 0, time.time_ns(), 77, bad_acceleration)))
        garbage.append(wire.encode_setpoint(wire.Setpoint(2, 0, time.time_ns(), 77, (1.0, 0.0, 0.0))))  # another vehicle's
        for payload in garbage:
            listener.setpoint_pub.put(payload)
        listener.publish_setpoint((0.5, 0.0, 0.0), t_boot_ms=4242)
        assert wait_until(lambda: vehicle.messages(SETPOINT), 5.0)
        sent = [m for _, m in vehicle.messages(SETPOINT)]
        assert {m.time_boot_ms for m in sent} == {4242} and sent[0].afy == pytest.approx(0.5)
        assert bridge.counters["setpoints_rejected"] == len(garbage)
        assert bridge.counters["setpoints_received"] == 1
        assert bridge._thread.is_alive()
    finally:
        vehicle.close()


def test_a_tcp_stream_link_is_parsed_across_reads_and_its_close_ends_the_bridge(swarm):
    _, listener, make_bridge, _ = swarm
    server = socket.create_server(("127.0.0.1", 0))
    mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    stream = b"".join(mav.local_position_ned_encode(500 + i, float(i), 0.0, 0.0, 0.0, 0.0, 0.0).pack(mav) for i in range(20))
    try:
        bridge = make_bridge(mavlink=f"tcp://127.0.0.1:{server.getsockname()[1]}")
        connection, _ = server.accept()
        for start in range(0, len(stream), 7):  # frames split across writes, several frames per write
            connection.sendall(stream[start : start + 7])
            time.sleep(0.001)
        assert wait_until(lambda: len(listener.telemetry) == 20, 5.0)
        assert [t.t_boot_ms for t in listener.telemetry] == list(range(500, 520))
        connection.close()
        with pytest.raises(SwarmnavError, match="closed by the other end|Connection reset"):
            bridge.join()
        bridge.error = None  # expected: the fixture must not raise it again at teardown
    finally:
        server.close()


# -- the command line -----------------------------------------------------------------------------
def test_cli_bridge_runs_until_sigterm_and_prints_its_counters():
    zenoh_port, mavlink_port = free_tcp_port(), free_udp_port()
    session = open_session(None, zenoh_port)
    listener = Listener(session, "cli", 2)
    command = [sys.executable, "-m", "swarmnav.cli", "bridge", "--vehicle", "2", "--swarm", "cli", "--no-arm",
               "--mavlink", f"udpin://127.0.0.1:{mavlink_port}", "--zenoh-port", str(zenoh_port)]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    vehicle = None
    try:
        assert wait_until(lambda: listener.setpoint_pub.matching_status.matching, 30.0), "the bridge did not start"
        vehicle = FakeVehicle(("127.0.0.1", mavlink_port), system_id=2)
        assert wait_until(lambda: listener.alive and listener.alive[-1][1] == zenoh.SampleKind.PUT, 5.0)
        for i in range(5):
            vehicle.send(vehicle.local_position(100 + i))
        assert wait_until(lambda: len(listener.telemetry) == 5, 5.0)
        process.send_signal(signal.SIGTERM)
        out, err = process.communicate(timeout=20)
        assert process.returncode == 128 + signal.SIGTERM, err  # stopped by a signal, as a shell reports it
        assert "stopped by SIGTERM" in err
        counters = json.loads(out.split("counters:", 1)[1])
        assert counters["telemetry_published"] == 5 and set(counters) - {"flight"} == set(COUNTER_NAMES)
        assert counters["flight"]["state"] in ("CONFIGURING_STREAMS", "MONITORING")
        assert wait_until(lambda: listener.alive[-1][1] == zenoh.SampleKind.DELETE, 5.0), "token outlived the bridge"
        assert not listener.last_state().link_up  # its last word: this bridge no longer reaches the vehicle
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        if vehicle is not None:
            vehicle.close()
        listener.close()
        session.close()
