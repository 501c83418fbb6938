"""The MAVLink <-> Zenoh bridge over real loopback UDP and a real Zenoh session, against a fake PX4-style vehicle.

Every test has its own Zenoh hub port and its own MAVLink port (the bridge binds port 0 and says which
it got), so these tests can run alongside other swarmnav processes on the same machine.
"""

import json
import math
import random
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from swarmnav.bridge.mavlink_bridge import COUNTER_NAMES, PRIMING_T_BOOT_MS, TYPE_MASK_ACCELERATION, MavlinkBridge
from swarmnav.bridge.mavlink_link import dialect, to_pymavlink_connection
from swarmnav.cli import main
from swarmnav.runtime import wire
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.zenoh_session import open_session

OFFBOARD = 6 << 16  # PX4 custom_mode, main mode 6
HOLD = 4 << 16 | 3 << 24  # AUTO / LOITER
SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"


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
    """A PX4-shaped MAVLink vehicle on loopback: heartbeats, answers COMMAND_LONG, records what it receives.

    ``answers[command]`` is a list of MAV_RESULT values (None: stay silent) used one per attempt; once it
    is empty every further attempt is ACCEPTED. An accepted arm or set-mode shows in the next heartbeat.
    """

    def __init__(self, bridge_address, system_id: int = 1, heartbeat_hz: float = 10.0, answers=None,
                 armed: bool = False, custom_mode: int = HOLD):  # fmt: skip
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.target = ("127.0.0.1", bridge_address[1])
        self.mav = dialect.MAVLink(None, srcSystem=system_id, srcComponent=1)
        self.lock = threading.Lock()
        self.heartbeat_period_s = 1.0 / heartbeat_hz
        self.heartbeats = True
        self.answers = {k: list(v) for k, v in (answers or {}).items()}
        self.base_mode = dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (dialect.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.custom_mode = custom_mode
        self.received: list = []  # (monotonic time, message)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def frame(self, message) -> bytes:
        with self.lock:
            return message.pack(self.mav)

    def send(self, message) -> None:
        self.sock.sendto(self.frame(message), self.target)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)

    def heartbeat(self):
        return self.mav.heartbeat_encode(dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_PX4, self.base_mode,
                                         self.custom_mode, dialect.MAV_STATE_ACTIVE)  # fmt: skip

    def local_position(self, t_boot_ms: int, p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0)):
        return self.mav.local_position_ned_encode(t_boot_ms, *p, *v)

    def messages(self, kind: str) -> list:
        return [(t, m) for t, m in list(self.received) if m.get_type() == kind]

    def _loop(self) -> None:
        next_heartbeat = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.heartbeats and now >= next_heartbeat:
                next_heartbeat = now + self.heartbeat_period_s
                self.send(self.heartbeat())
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
                if m.get_type() == "COMMAND_LONG":
                    self._answer(m)

    def _answer(self, m) -> None:
        queue = self.answers.get(m.command, [])
        result = queue.pop(0) if queue else dialect.MAV_RESULT_ACCEPTED
        if result is None:
            return
        if result == dialect.MAV_RESULT_ACCEPTED:
            if m.command == dialect.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 1:
                self.base_mode |= dialect.MAV_MODE_FLAG_SAFETY_ARMED
            elif m.command == dialect.MAV_CMD_DO_SET_MODE:
                self.custom_mode = int(m.param2) << 16 | int(m.param3) << 24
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

    def publish_setpoint(self, acceleration, t_boot_ms: int, vehicle: int = 1, seq: int = 0) -> None:
        self.setpoint_pub.put(wire.encode_setpoint(wire.Setpoint(vehicle, seq, time.time_ns(), t_boot_ms, acceleration)))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.setpoint_pub.undeclare()


@pytest.fixture
def swarm(request):
    """(session, listener, make_bridge): a test-private Zenoh hub port, the listener's session on it, and a
    factory for bridges on vehicle 1 of a swarm named after the test. Everything is closed afterwards."""
    port = free_tcp_port()
    name = request.node.name.replace("[", "_").replace("]", "")[:40]
    session = open_session(None, port)
    listener = Listener(session, name, 1)
    bridges, logs = [], []

    def make_bridge(**kwargs):
        kwargs = {"mavlink": "udpin:127.0.0.1:0", "arm_and_offboard": False, "log": logs.append, **kwargs}
        bridge = MavlinkBridge(1, swarm=name, zenoh_port=port, **kwargs).start()
        bridges.append(bridge)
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


# -- connection strings and argument checks -------------------------------------------------------
def test_connection_strings():
    assert to_pymavlink_connection(None, 1) == "udpin:0.0.0.0:14540"
    assert to_pymavlink_connection(None, 5) == "udpin:0.0.0.0:14544"
    assert to_pymavlink_connection("udpin://0.0.0.0:14541", 2) == "udpin:0.0.0.0:14541"
    assert to_pymavlink_connection("udp://:14540", 1) == "udpin:0.0.0.0:14540"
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
        ({"vehicle": 0}, "1 to 254"),
        ({"vehicle": 255}, "1 to 254"),
        ({"origin_ned": (0.0, math.inf, 0.0)}, "finite"),
        ({"swarm": "a/b"}, "segment"),
        ({"mavlink": "bogus://x:1"}, "scheme"),
    ],
)
def test_bad_arguments_are_refused_before_anything_opens(kwargs, words):
    kwargs = {"vehicle": 1, "mavlink": "udpin:127.0.0.1:0", "zenoh_port": free_tcp_port(), **kwargs}
    with pytest.raises(SwarmnavError, match=words):
        MavlinkBridge(**kwargs)


def test_cli_refuses_a_slow_setpoint_rate(capsys):
    assert main(["bridge", "--vehicle", "1", "--setpoint-rate", "5", "--zenoh-port", str(free_tcp_port())]) == 2
    assert "10 Hz" in capsys.readouterr().err


def test_a_taken_mavlink_port_is_a_clear_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        with pytest.raises(SwarmnavError, match="cannot open MAVLink"):
            MavlinkBridge(1, mavlink=f"udpin://127.0.0.1:{port}", zenoh_port=free_tcp_port())


# -- telemetry out, setpoints in --------------------------------------------------------------------
def test_telemetry_in_the_world_frame_and_setpoints_out_as_ned_acceleration(swarm):
    session, listener, make_bridge, _ = swarm
    bridge = make_bridge(origin_ned=(10.0, 20.0, -1.0))
    vehicle = FakeVehicle(bridge.mavlink_address, armed=True, custom_mode=OFFBOARD)
    try:
        assert wait_until(lambda: listener.last_state() is not None and listener.last_state().link_up)
        vehicle.send(vehicle.mav.attitude_encode(1000, 0.1, -0.2, 1.5, 0.0, 0.0, 0.0))
        vehicle.send(vehicle.mav.global_position_int_encode(1000, 473977420, 85455940, 488000, 4000, 0, 0, 0, 0))
        vehicle.send(vehicle.mav.sys_status_encode(0, 0, 0, 0, 16000, 100, 87, 0, 0, 0, 0, 0, 0))
        vehicle.send(vehicle.mav.extended_sys_state_encode(0, dialect.MAV_LANDED_STATE_IN_AIR))
        # 1 m north, 2 m east, 3 m up of the vehicle's origin; moving 0.5 north, 0.25 west, 1 down
        vehicle.send(vehicle.local_position(1234, (1.0, 2.0, -3.0), (0.5, -0.25, 1.0)))
        assert wait_until(lambda: listener.telemetry, 5.0), "no telemetry"
        t = listener.telemetry[0]
        assert t.vehicle == 1 and t.t_boot_ms == 1234 and t.seq == 0
        assert t.position == pytest.approx((22.0, 11.0, 4.0))  # origin (10 N, 20 E, 1 up) + (1 N, 2 E, 3 up)
        assert t.velocity == pytest.approx((-0.25, 0.5, -1.0))
        assert t.attitude_rpy == pytest.approx((0.1, -0.2, 1.5))
        assert t.armed and t.custom_mode == OFFBOARD and t.battery_pct == 87
        assert t.landed_state == dialect.MAV_LANDED_STATE_IN_AIR
        assert (t.lat_e7, t.lon_e7, t.alt_mm) == (473977420, 85455940, 488000)
        assert abs(t.t_wall_ns - time.time_ns()) < 60e9  # a wall clock in ns, not ms or s

        # a monitor-only bridge commands nothing until a setpoint arrives
        assert vehicle.messages(SETPOINT) == [] and vehicle.messages("COMMAND_LONG") == []
        listener.publish_setpoint((1.0, 2.0, 3.0), t_boot_ms=1234)  # 1 east, 2 north, 3 up
        published_at = time.monotonic()
        assert wait_until(lambda: vehicle.messages(SETPOINT), 5.0), "the setpoint never reached the vehicle"
        first_at, sp = vehicle.messages(SETPOINT)[0]
        assert sp.get_srcSystem() == 245 and sp.get_srcComponent() == 191
        assert (sp.target_system, sp.target_component) == (1, 1)
        assert sp.coordinate_frame == dialect.MAV_FRAME_LOCAL_NED == 1
        assert sp.type_mask == TYPE_MASK_ACCELERATION == 3135
        assert (sp.afx, sp.afy, sp.afz) == pytest.approx((2.0, 1.0, -3.0))  # NED: 2 north, 1 east, -3 down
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
        assert set(listener.counters[-1]) == set(COUNTER_NAMES)
        assert bridge.counters["setpoints_received"] == 1 and bridge.counters["telemetry_published"] == 1
    finally:
        vehicle.close()


def test_arms_and_enters_offboard_with_retries(swarm):
    _, listener, make_bridge, logs = swarm
    bridge = make_bridge(arm_and_offboard=True)
    # The first ARM goes unanswered, the first OFFBOARD is DENIED: both must be retried.
    answers = {dialect.MAV_CMD_COMPONENT_ARM_DISARM: [None], dialect.MAV_CMD_DO_SET_MODE: [dialect.MAV_RESULT_DENIED]}
    vehicle = FakeVehicle(bridge.mavlink_address, answers=answers)
    try:
        assert wait_until(lambda: listener.last_state() is not None and listener.last_state().offboard, 10.0), logs
        state = listener.last_state()
        assert state.link_up and state.armed and state.custom_mode == OFFBOARD
        commands = [(t, m) for t, m in vehicle.messages("COMMAND_LONG")]
        assert [(m.command, m.confirmation) for _, m in commands] == [(400, 0), (400, 1), (176, 0), (176, 1)]
        assert all(m.param1 == 1 for _, m in commands)
        assert all(m.param2 == 6 for _, m in commands if m.command == 176)
        assert all((m.target_system, m.target_component) == (1, 1) for _, m in commands)
        assert bridge.counters["commands_acked"] == 2 and bridge.counters["commands_failed"] == 2
        assert any("DENIED" in line for line in logs) and any("no COMMAND_ACK" in line for line in logs)

        # PX4 enters OFFBOARD only after a setpoint stream of more than a second: zero acceleration until the
        # runtime sends its own
        first_offboard_at = next(t for t, m in commands if m.command == 176)
        priming = [(t, m) for t, m in vehicle.messages(SETPOINT) if t < first_offboard_at]
        assert len(priming) >= 5 and first_offboard_at - priming[0][0] >= 1.0
        assert all((m.afx, m.afy, m.afz, m.type_mask) == (0.0, 0.0, 0.0, 3135) for _, m in priming)
        assert all(m.time_boot_ms == PRIMING_T_BOOT_MS for _, m in priming)  # answers no telemetry

        # done: nothing more is commanded, and without a runtime's setpoints the priming stream stops
        time.sleep(0.3)
        setpoints, n_commands = len(vehicle.messages(SETPOINT)), len(vehicle.messages("COMMAND_LONG"))
        time.sleep(0.5)
        assert len(vehicle.messages(SETPOINT)) == setpoints and len(vehicle.messages("COMMAND_LONG")) == n_commands
    finally:
        vehicle.close()


def test_runtime_silence_counts_the_vehicles_clock_so_a_paused_lockstep_world_is_no_silence(swarm):
    """In OFFBOARD the bridge commands HOLD after 0.3 s without setpoints, counted on the smaller of wall time
    and the vehicle's own clock (as PX4 counts COM_OF_LOSS_T): a lockstep world that stands still while the
    runtime is slow is not a silent runtime; a world that moves on without answers is."""
    _, listener, make_bridge, logs = swarm
    bridge = make_bridge(arm_and_offboard=True)
    vehicle = FakeVehicle(bridge.mavlink_address)
    try:
        assert wait_until(lambda: listener.last_state() is not None and listener.last_state().offboard, 10.0), logs
        vehicle.send(vehicle.local_position(5000))
        assert wait_until(lambda: listener.telemetry, 5.0)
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
        hold = [m for _, m in vehicle.messages("COMMAND_LONG") if m.command == dialect.MAV_CMD_DO_SET_MODE]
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
        n_other = sum(1 for _, c in bad if c == "other_system")
        assert counters["mavlink_wrong_system"] == n_other
        assert counters["mavlink_bad_data"] >= len(bad) - n_other
        assert counters["telemetry_published"] == len(sent_valid) == 1000
        state = listener.last_state()
        assert state.link_up and not state.armed and state.custom_mode == HOLD  # the intruder's heartbeats changed nothing

        # replies go to the vehicle only, never to the address garbage came from (even when that came last)
        vehicle.heartbeats = False
        before = bridge.counters
        intruder.sendto(b"\xfd\x09garbage", vehicle.target)
        intruder.sendto(intruder_mav.heartbeat_encode(2, 12, 129, OFFBOARD, 4).pack(intruder_mav), vehicle.target)
        assert wait_until(lambda: bridge.counters["mavlink_wrong_system"] == before["mavlink_wrong_system"] + 1)
        assert bridge.counters["mavlink_bad_data"] == before["mavlink_bad_data"] + 1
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


# -- link state -----------------------------------------------------------------------------------
def test_heartbeat_loss_takes_the_link_down_and_the_liveliness_token_away(swarm):
    _, listener, make_bridge, _ = swarm
    bridge = make_bridge()
    vehicle = FakeVehicle(bridge.mavlink_address)
    try:
        assert wait_until(lambda: listener.alive and listener.alive[-1][1] == zenoh.SampleKind.PUT, 5.0)
        assert listener.last_state().link_up and listener.last_state().heartbeat_age_ms < 3000
        vehicle.heartbeats = False
        stopped_at = time.monotonic()
        assert wait_until(lambda: listener.alive[-1][1] == zenoh.SampleKind.DELETE, 10.0), "token still alive"
        assert wait_until(lambda: not listener.last_state().link_up, 2.0)
        down_at, down = next((t, s) for t, s in listener.states if t > stopped_at and not s.link_up)
        assert down_at - stopped_at >= 2.5  # not before the 3 s timeout
        assert down.heartbeat_age_ms >= 2900
        assert bridge.counters["heartbeat_losses"] == 1
        # the 2 Hz state keeps coming while the link is down, its heartbeat age growing
        assert wait_until(lambda: sum(1 for t, s in listener.states if t > down_at) >= 2, 3.0)
        ages = [s.heartbeat_age_ms for t, s in listener.states if t >= down_at]
        assert ages == sorted(ages)

        vehicle.heartbeats = True
        assert wait_until(lambda: listener.alive[-1][1] == zenoh.SampleKind.PUT, 5.0), "token not redeclared"
        assert wait_until(lambda: listener.last_state().link_up, 2.0)
        assert bridge.counters["heartbeat_losses"] == 1
    finally:
        vehicle.close()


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
        assert process.returncode == 0, err
        counters = json.loads(out.split("counters:", 1)[1])
        assert counters["telemetry_published"] == 5 and set(counters) == set(COUNTER_NAMES)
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
