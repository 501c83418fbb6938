"""Only the swarm's own nodes command it: keys, Zenoh's mutual TLS and access control, our checks of what they vouch
for, the replay filter, the documented wire, and a router that joins network namespaces over TLS."""

import contextlib
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from onnx_models import write_linear_actor
from pymavlink.dialects.v20 import common as mav_common

from swarmnav.cli import main
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.keys import SwarmKeys, init_keys, parse_vehicles
from swarmnav.runtime.mission import make_mission, write_mission
from swarmnav.runtime.replay import SetpointFilter
from swarmnav.runtime.wire import (
    ENCODING_SETPOINT,
    ENCODING_TELEMETRY,
    LinkState,
    Setpoint,
    Telemetry,
    decode_setpoint,
    decode_state,
    decode_telemetry,
    encode_setpoint,
    encode_state,
    encode_telemetry,
    key,
)
from swarmnav.runtime.zenoh_session import UNAUTHENTICATED_WARNING, open_session

ROOT = Path(__file__).resolve().parents[1]
SWARM = "t"
IN_AIR = 2


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> SwarmKeys:
    return init_keys(tmp_path_factory.mktemp("keys") / "swarm", swarm=SWARM, vehicles=[1, 2, 3])


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    return write_linear_actor(tmp_path_factory.mktemp("model") / "linear.onnx", scale=0.5)


@pytest.fixture(scope="module")
def mission_file(tmp_path_factory) -> Path:
    starts = np.array([[1.0, 1.0, 1.0], [3.0, 1.0, 1.0], [5.0, 1.0, 1.0]])
    targets = np.array([[1.0, 5.0, 1.0], [3.0, 5.0, 1.0], [5.0, 5.0, 1.0]])
    path = tmp_path_factory.mktemp("mission") / "mission.json"
    write_mission(make_mission(starts, targets, np.zeros((0, 3)), swarm=SWARM, scenario={"name": "test"}), path)
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def state(vehicle: int, position, seq: int = 1) -> Telemetry:
    return Telemetry(vehicle, seq, time.time_ns(), 100 * seq, tuple(position), (0.0, 0.0, 0.0), armed=True,
                     landed_state=IN_AIR)  # fmt: skip


def setpoint(vehicle: int, seq: int, t_wall_ns: int | None = None, acceleration=(0.1, 0.0, 0.0)) -> Setpoint:
    return Setpoint(vehicle, seq, time.time_ns() if t_wall_ns is None else t_wall_ns, 100, acceleration)


@contextlib.contextmanager
def sessions(keys: SwarmKeys, topology: str, tmp_path: Path):
    """``open(node)`` for nodes of ``keys``: peers of one loopback mesh, or clients of a router (itself a node)."""
    port, opened = free_port(), []
    if topology == "router":
        router_file, client_file = tmp_path / "router.json5", tmp_path / "client.json5"
        router_file.write_text(json.dumps({"mode": "router", "listen": {"endpoints": [f"tls/127.0.0.1:{port}"]}}))
        client_file.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [f"tls/127.0.0.1:{port}"]}}))
        opened.append(open_session(router_file, keys=keys, node="router"))

    def open_node(node: str):
        if topology == "router":
            opened.append(open_session(client_file, keys=keys, node=node))
        else:
            opened.append(open_session(port=port, keys=keys, node=node))
        return opened[-1]

    try:
        yield open_node
    finally:
        for s in reversed(opened):
            s.close()


# -- keys -------------------------------------------------------------------------------------------------------------
def test_keys_init_makes_a_ca_a_certificate_and_a_zenoh_config_per_node_and_a_signing_key_per_vehicle(keys, tmp_path):
    import zenoh
    from cryptography import x509

    ca = x509.load_pem_x509_certificate(keys.ca().read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert set(keys.nodes) == {"bridge-1", "bridge-2", "bridge-3", "runtime-1", "runtime-2", "runtime-3", "runtime-swarm",
                               "mission", "router"}  # fmt: skip
    for node in keys.nodes:
        folder = keys.node_dir(node)
        cert = x509.load_pem_x509_certificate((folder / "cert.pem").read_bytes())
        cert.verify_directly_issued_by(ca)  # raises unless the swarm's CA signed it
        assert cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value == node
        assert (folder / "key.pem").stat().st_mode & 0o077 == 0  # private keys for their owner only
        zenoh.Config.from_file(str(folder / "zenoh.json"))  # every key of the file is one this Zenoh knows
        acl = json.loads((folder / "zenoh.json").read_text())["access_control"]
        assert acl["enabled"] and acl["default_permission"] == "deny"
    secrets = [keys.signing_key(v) for v in (1, 2, 3)]
    assert all(len(s) == 32 for s in secrets) and len(set(secrets)) == 3
    assert (keys.folder / "ca.key").stat().st_mode & 0o077 == 0
    with pytest.raises(SwarmnavError, match="not empty"):
        init_keys(keys.folder)
    with pytest.raises(SwarmnavError, match="no node 'bridge-4'"):
        keys.node_dir("bridge-4")
    assert parse_vehicles("1-3,7") == [1, 2, 3, 7]
    for bad in ("0-2", "3-1", "1,1", "x", "255"):
        with pytest.raises(SwarmnavError):
            parse_vehicles(bad)


def test_fly_refuses_keys_of_another_swarm_or_without_its_node_in_one_line(model, mission_file, tmp_path, capsys):
    other = init_keys(tmp_path / "other", swarm="other", vehicles=[1])
    fewer = init_keys(tmp_path / "fewer", swarm=SWARM, vehicles=[1])
    for argv, message in ((["--swarm", "--keys", str(other.folder)], "keys of swarm 'other', not of swarm 't'"),
                          (["--vehicle", "2", "--keys", str(fewer.folder)], "no node 'runtime-2'"),
                          (["--swarm", "--keys", str(tmp_path / "nowhere")], "no swarm.json here")):  # fmt: skip
        assert main(["fly", "--onnx", str(model), "--mission", str(mission_file), *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err, err


# -- Zenoh: mutual TLS and access control -----------------------------------------------------------------------------
def test_without_a_certificate_of_the_swarm_nobody_can_connect_or_publish(keys, tmp_path):
    """A plain TCP client, a TLS client without a certificate, and one with a certificate of another CA (its own
    swarm's "runtime-1") are all refused; the swarm's own runtime-1, configured the same way, gets through."""
    import zenoh

    foreign = init_keys(tmp_path / "foreign", swarm=SWARM, vehicles=[1]).zenoh_config("runtime-1")["transport"]["link"]["tls"]
    ours = keys.zenoh_config("runtime-1")["transport"]["link"]["tls"]
    port = free_port()
    bridge = open_session(port=port, keys=keys, node="bridge-1")
    got = []
    sub = bridge.declare_subscriber(key(SWARM, 1, "setpoint"), lambda s: got.append(decode_setpoint(s.payload.to_bytes())))

    def client(protocol: str, tls: dict | None):
        config = zenoh.Config()
        config.insert_json5("mode", '"client"')
        config.insert_json5("connect/endpoints", json.dumps([f"{protocol}/127.0.0.1:{port}"]))
        config.insert_json5("connect/timeout_ms", "1000")
        if tls is not None:
            config.insert_json5("transport/link/tls", json.dumps({"verify_name_on_connect": False, **tls}))
        return zenoh.open(config)

    with_cert = {"enable_mtls": True, "root_ca_certificate": str(keys.ca())}
    attempts = {
        "plain tcp": ("tcp", None),
        "tls without a certificate": ("tls", {"root_ca_certificate": str(keys.ca())}),
        "a certificate of another CA": ("tls", {**with_cert, "connect_certificate": foreign["connect_certificate"],
                                                "connect_private_key": foreign["connect_private_key"]}),
    }  # fmt: skip
    try:
        for what, (protocol, tls) in attempts.items():
            with pytest.raises(Exception, match="Unable to connect"):
                client(protocol, tls).close()
                pytest.fail(f"{what}: connected")
        ok = client("tls", {**with_cert, "connect_certificate": ours["connect_certificate"],
                            "connect_private_key": ours["connect_private_key"]})  # fmt: skip
        try:
            ok.put(key(SWARM, 1, "setpoint"), encode_setpoint(setpoint(1, 7)))
            assert wait_for(lambda: got, 5.0)
        finally:
            ok.close()
        assert [sp.seq for sp in got] == [7]  # nothing of the refused clients, the swarm's runtime-1 once
    finally:
        sub.undeclare()
        bridge.close()


@pytest.mark.parametrize("topology", ["peer mesh", "router"])
def test_a_node_outside_its_access_control_cannot_command_a_vehicle_or_read_its_setpoints(keys, topology, tmp_path):
    """Vehicle 1's setpoints: runtime-1 and runtime-swarm may publish them, bridge-1 alone may subscribe. Every other
    node tries, in the same rounds; the bridge hears only the two runtimes, the other bridge hears nothing."""
    senders = ["runtime-1", "runtime-swarm", "runtime-2", "bridge-2", "bridge-1", "mission"]
    allowed = {"runtime-1", "runtime-swarm"}
    with sessions(keys, topology, tmp_path) as open_node:
        heard: dict[str, list[str]] = {"bridge-1": [], "bridge-2": []}
        subscribers = []  # held: a subscriber lives as long as its handle
        for listener, names in heard.items():

            def hear(sample, names=names) -> None:
                names.append(sample.payload.to_bytes().decode())

            subscribers.append(open_node(listener).declare_subscriber(key(SWARM, 1, "setpoint"), hear))
        # each sender its own session (bridge-1's listener would hear its own puts without any transport)
        publishers = {name: open_node(name).declare_publisher(key(SWARM, 1, "setpoint")) for name in senders}

        def everyone_allowed_heard() -> bool:
            for name in senders:
                publishers[name].put(name.encode())
            return allowed <= set(heard["bridge-1"])

        assert wait_for(everyone_allowed_heard, 10.0), heard
        for _ in range(5):  # a few more rounds, for the refused ones to have had every chance
            everyone_allowed_heard()
            time.sleep(0.02)
        time.sleep(0.2)
        assert set(heard["bridge-1"]) == allowed, heard
        assert heard["bridge-2"] == [], heard


def test_the_runtime_rejects_and_counts_telemetry_that_names_another_vehicle_than_its_key(keys, model, mission_file):
    """bridge-2 may publish on vehicle 2's key only; what it publishes there naming vehicle 1 is refused by the runtime
    (telemetry_key_mismatch), and so is a record declaring another encoding. The runtime flies vehicle 1 on bridge-1's
    telemetry, and its setpoints declare their encoding and pass the bridge's replay filter."""
    from swarmnav.runtime.fly import FlyProcess

    port = free_port()
    proc = FlyProcess(model, mission_file, zenoh_port=port, keys=keys.folder, rate_hz=20, mission_wait_s=0.0)
    runner = threading.Thread(target=proc.run, kwargs={"duration_s": 30}, daemon=True)
    runner.start()
    bridge1 = open_session(port=port, keys=keys, node="bridge-1")
    bridge2 = open_session(port=port, keys=keys, node="bridge-2")
    got, encodings, replay = [], set(), SetpointFilter()

    def on_setpoint(sample) -> None:
        encodings.add(str(sample.encoding))
        sp = decode_setpoint(sample.payload.to_bytes())
        got.append((sp, replay.accept(sp)))

    sub = bridge1.declare_subscriber(key(SWARM, 1, "setpoint"), on_setpoint)
    genuine, spoof = (1.0, 1.0, 1.0), (5.5, 5.5, 1.0)
    try:
        seq = 0

        def report() -> bool:
            nonlocal seq
            seq += 1
            bridge1.put(key(SWARM, 1, "telemetry"), encode_telemetry(state(1, genuine, seq)), encoding=ENCODING_TELEMETRY)
            bridge2.put(key(SWARM, 2, "telemetry"), encode_telemetry(state(1, spoof, seq)), encoding=ENCODING_TELEMETRY)
            bridge2.put(key(SWARM, 2, "telemetry"), encode_telemetry(state(2, (3.0, 1.0, 1.0), seq)),
                        encoding="application/json")  # fmt: skip
            time.sleep(0.05)
            c = proc.counters()
            return len(got) >= 5 and c.get("telemetry_key_mismatch", 0) >= 3 and c.get("wrong_encoding", 0) >= 3

        assert wait_for(report, 15.0), (len(got), proc.counters())
        counters = proc.counters()
        assert counters["telemetry_rejected"] >= counters["telemetry_key_mismatch"] + counters["wrong_encoding"]
        assert proc.core.live_vehicles() == {1}  # vehicle 2 only ever came in the wrong encoding
        # The model (0.5 x the offset to the target) steers vehicle 1 from where bridge-1 says it is, toward +y
        # (0, 2, 0); from the spoof's place it would have steered toward -x and -y.
        assert all(sp.acceleration[0] == 0 and sp.acceleration[1] > 0 for sp, _ in got)
        assert encodings == {ENCODING_SETPOINT} and all(accepted for _, accepted in got)
    finally:
        proc.stop()
        runner.join(timeout=5)
        proc.close()
        sub.undeclare()
        bridge1.close()
        bridge2.close()


def test_a_node_without_keys_warns_once_that_control_is_unauthenticated_and_one_with_keys_does_not(keys):
    code = textwrap.dedent(f"""
        from swarmnav.runtime.zenoh_session import open_session
        sessions = [open_session(port={free_port()}, **{{kw}}) for _ in range(2)]
        for s in sessions:
            s.close()
    """)
    for kw, warnings in (("{}", 1), (f"{{'keys': {str(keys.folder)!r}, 'node': 'mission'}}", 0)):
        run = subprocess.run([sys.executable, "-c", code.replace("{kw}", kw)], capture_output=True, text=True, timeout=60)
        assert run.returncode == 0, run.stderr
        assert run.stderr.count(UNAUTHENTICATED_WARNING) == warnings and "Traceback" not in run.stderr, run.stderr


# -- replays ----------------------------------------------------------------------------------------------------------
def test_a_replayed_reordered_stale_or_future_setpoint_is_dropped_and_counted():
    now = 1_700_000_000_000_000_000
    ms = 1_000_000
    f = SetpointFilter(max_age_s=0.5, max_future_s=0.5)
    first, second = setpoint(1, 10, now - 40 * ms), setpoint(1, 11, now - 20 * ms)
    assert f.accept(first, now) and f.accept(second, now)
    assert not f.accept(second, now)  # the same setpoint again
    assert not f.accept(first, now)  # an older one, overtaken
    assert f.accept(setpoint(2, 5, now - 30 * ms), now)  # each vehicle on its own
    assert not f.accept(setpoint(1, 12, now - 600 * ms), now)  # too old, whatever its seq
    assert not f.accept(setpoint(1, 12, now + 600 * ms), now)  # from the future
    restarted = setpoint(1, 1, now - 5 * ms)  # a runtime that started again: seq from 1 again, a later stamp
    assert f.accept(restarted, now)
    assert not f.accept(restarted, now)  # and its setpoints are replays like any other's
    assert f.accept(setpoint(1, 2, now), now)
    c = f.counters
    assert (c.accepted, c.replayed, c.stale, c.future, c.sender_restarts) == (5, 3, 1, 1, 1)
    with pytest.raises(SwarmnavError):
        SetpointFilter(max_age_s=0)


# -- MAVLink: signing, the vehicle's endpoint, MAVLink 1 ---------------------------------------------------------------
def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def simulated_vehicle(signing_key: bytes | None):
    """One simulated PX4 vehicle (system 1) on the ground, free flight, on loopback; signed with ``signing_key``."""
    from swarmnav.sim_hil.scenario import scenario_config
    from swarmnav.sim_hil.vehicles import SimulatedSwarm

    config = scenario_config("easy", uavs=1, obstacles=0)
    keys = None if signing_key is None else {1: signing_key}
    swarm = SimulatedSwarm(config, seed=5, vehicle_port_base=free_udp_port(), gcs_port_base=free_udp_port(),
                           signing_keys=keys).start()  # fmt: skip
    try:
        yield swarm
    finally:
        swarm.close()


def mavlink_sender(port: int, key: bytes | None = None, link_id: int = 0, initial_timestamp: int | None = None,
                   system: int = 245, component: int = 191):  # fmt: skip
    """A pymavlink connection sending to 127.0.0.1:port from a port of its own, signed with ``key`` by mavutil's own
    setup_signing (its default clock, or ``initial_timestamp`` in 10 us units since 2015)."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system, source_component=component)
    # MAVLink 2 whatever dialect mavutil was left at by the process (it reads MAVLINK20 once, when first imported)
    conn.mav = mav_common.MAVLink(conn, srcSystem=system, srcComponent=component)
    conn.mav.robust_parsing = True
    conn.first_byte, conn.WIRE_PROTOCOL_VERSION = False, "2.0"  # no auto-switch that would replace it (and its signing)
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True, link_id=link_id, initial_timestamp=initial_timestamp)
    return conn


def request_version(conn) -> None:
    """A command every PX4 answers (MAV_CMD_REQUEST_MESSAGE AUTOPILOT_VERSION) and an acceleration setpoint."""
    mav = conn.mav
    mav.command_long_send(1, 1, mav_common.MAV_CMD_REQUEST_MESSAGE, 0, mav_common.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                          0, 0, 0, 0, 0, 0)  # fmt: skip
    mav.set_position_target_local_ned_send(0, 1, 1, 1, 3135, 0, 0, 0, 0, 0, 0, 0.1, 0, 0, 0, 0)


def test_a_vehicle_with_a_key_obeys_only_frames_signed_with_it_and_signs_what_it_sends(keys):
    """As PX4 with a key and MAV_SIGN_CFG 2: a command and a setpoint signed with the vehicle link's key are obeyed
    and answered with signed frames; unsigned, signed with another key, replayed, or signed with a timestamp more than
    the replay window old (a new stream), they are refused before they are read, and counted. PX4's whitelist
    (RADIO_STATUS) still gets in unsigned; SETUP_SIGNING cannot change the key."""
    from swarmnav.bridge.mavlink_signing import REPLAY_WINDOW_TICKS, timestamp_now

    key = keys.signing_key(1)
    with simulated_vehicle(key) as swarm:
        port = swarm.vehicle_ports[0]
        stats = lambda: swarm.vehicle_stats()[0]  # noqa: E731

        genuine = mavlink_sender(port, key)
        request_version(genuine)
        ack = genuine.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.result == mav_common.MAV_RESULT_ACCEPTED and ack.get_signed()
        assert wait_for(lambda: stats().setpoints_received == 1, 5.0)
        heartbeat = genuine.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert heartbeat is not None and heartbeat.get_signed()  # the vehicle signs its streams

        before = stats()
        unsigned, wrong_key = mavlink_sender(port), mavlink_sender(port, bytes(32 * [7]))
        stale = mavlink_sender(port, key, link_id=9, initial_timestamp=timestamp_now() - 2 * REPLAY_WINDOW_TICKS)
        for conn in (unsigned, wrong_key, stale):
            request_version(conn)
        # the genuine sender's command again, byte for byte (its timestamp already seen)
        replay = genuine.mav.command_long_encode(1, 1, mav_common.MAV_CMD_REQUEST_MESSAGE, 0,
                                                 mav_common.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)  # fmt: skip
        frame = replay.pack(genuine.mav)
        genuine.write(frame)
        assert genuine.recv_match(type="COMMAND_ACK", blocking=True, timeout=5) is not None  # the first copy: obeyed
        commands = stats().commands_received
        genuine.write(frame)
        unsigned.mav.radio_status_send(200, 190, 10, 5, 4, 0, 0)  # PX4's whitelist: accepted unsigned
        genuine.mav.setup_signing_send(1, 1, [0] * 32, 0)  # signed, asking to switch signing off
        assert wait_for(lambda: stats().unsigned_rejected - before.unsigned_rejected == 2
                        and stats().signature_rejected - before.signature_rejected == 5, 5.0), stats()  # fmt: skip
        time.sleep(0.2)
        after = stats()
        assert after.commands_received == commands and after.setpoints_received == 1  # none of theirs was read
        assert after.messages_refused == before.messages_refused + 1  # the SETUP_SIGNING, refused
        assert unsigned.recv_match(blocking=False) is None and wrong_key.recv_match(blocking=False) is None
        request_version(genuine)  # and the genuine sender is still obeyed: no forged frame locked its stream
        assert genuine.recv_match(type="COMMAND_ACK", blocking=True, timeout=5) is not None
        for conn in (genuine, unsigned, wrong_key, stale):
            conn.close()


def test_a_vehicle_without_a_key_obeys_unsigned_frames_as_px4_does_by_default():
    with simulated_vehicle(None) as swarm:
        conn = mavlink_sender(swarm.vehicle_ports[0])
        request_version(conn)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.result == mav_common.MAV_RESULT_ACCEPTED and not ack.get_signed()
        assert wait_for(lambda: swarm.vehicle_stats()[0].setpoints_received == 1, 5.0)
        conn.close()


@contextlib.contextmanager
def bridge_on(port: int | None = None, **kwargs):
    """Vehicle 1's bridge (monitor only) listening on 127.0.0.1:port (a free one if None), started, closed afterwards."""
    from swarmnav.bridge.mavlink_bridge import MavlinkBridge

    kwargs = {"arm_and_offboard": False, "on_exit": "hold", "log": lambda line: None, "zenoh_port": free_port(), **kwargs}
    bridge = MavlinkBridge(1, mavlink=f"udpin:127.0.0.1:{port or 0}", swarm=SWARM, **kwargs)
    bridge.start()
    try:
        yield bridge
    finally:
        bridge.stop()
        bridge.join()


def test_a_signed_bridge_flies_a_signed_vehicle_and_refuses_unsigned_frames_posing_as_it(keys):
    """The bridge with the swarm's keys signs its MAVLink with vehicle 1's key: the keyed vehicle obeys its requests
    (the streams it asks for arrive) and the bridge reads the vehicle's signed telemetry. Unsigned frames with the
    vehicle's system id, sent before the vehicle speaks, are refused: the bridge locks onto no one of them."""
    from swarmnav.sim_hil.scenario import scenario_config
    from swarmnav.sim_hil.vehicles import SimulatedSwarm

    gcs_port = free_udp_port()
    zenoh_port = free_port()
    runtime = open_session(port=zenoh_port, keys=keys, node="runtime-1")
    telemetry = []
    sub = runtime.declare_subscriber(
        key(SWARM, 1, "telemetry"), lambda s: telemetry.append(decode_telemetry(s.payload.to_bytes()))
    )
    spoof = mavlink_sender(gcs_port, system=1, component=1)
    try:
        with bridge_on(gcs_port, keys=keys.folder, zenoh_port=zenoh_port) as bridge:
            for i in range(5):
                spoof.mav.heartbeat_send(2, 12, 129, 0, 4)
                spoof.mav.local_position_ned_send(900 + i, 9.0, 9.0, 9.0, 0.0, 0.0, 0.0)
            assert wait_for(lambda: bridge.counters["mavlink_unsigned_rejected"] >= 10, 5.0), bridge.counters
            assert not bridge._link.locked
            config = scenario_config("easy", uavs=1, obstacles=0)
            swarm = SimulatedSwarm(config, seed=5, vehicle_port_base=free_udp_port(), gcs_port_base=gcs_port,
                                   signing_keys={1: keys.signing_key(1)}).start()  # fmt: skip
            try:
                assert wait_for(lambda: len(telemetry) >= 5 and bridge.flight.state.value == "MONITORING", 10.0)
                stats = swarm.vehicle_stats()[0]
                assert stats.commands_received >= 5 and stats.unsigned_rejected == stats.signature_rejected == 0
                assert all(t.t_boot_ms < 900 or t.position[0] != 9.0 for t in telemetry)  # nothing of the spoof's
                counters = bridge.counters
                assert counters["mavlink_signature_rejected"] == 0 and counters["mavlink_other_endpoint"] == 0
            finally:
                swarm.close()
    finally:
        spoof.close()
        sub.undeclare()
        runtime.close()


def test_the_bridge_locks_onto_its_vehicles_endpoint_and_a_spoofer_with_its_ids_gets_no_setpoint():
    """The first HEARTBEAT of system 1's autopilot makes its address the vehicle's endpoint. A spoofer from another
    port with the same ids is dropped unread and counted: its positions are never telemetry, its HEARTBEATs change no
    state, and the bridge sends it nothing: the runtime's setpoints, the bridge's heartbeats and its stream requests
    all go to the vehicle."""
    port, zenoh_port = free_udp_port(), free_port()
    with bridge_on(port, zenoh_port=zenoh_port) as bridge:
        runtime = open_session(port=zenoh_port)
        pub = runtime.declare_publisher(key(SWARM, 1, "setpoint"), encoding=ENCODING_SETPOINT)
        vehicle, spoof = mavlink_sender(port, system=1, component=1), mavlink_sender(port, system=1, component=1)
        try:
            spoof.mav.local_position_ned_send(1, 9.0, 9.0, 9.0, 0.0, 0.0, 0.0)  # before any HEARTBEAT: not telemetry
            assert wait_for(lambda: bridge.counters["mavlink_before_heartbeat"] == 1, 5.0)
            vehicle.mav.heartbeat_send(2, 12, 1, 0, 3)
            assert wait_for(lambda: bridge._link.locked and pub.matching_status.matching, 5.0)
            for i in range(10):
                spoof.mav.heartbeat_send(2, 12, 129 | 128, 393216, 4)  # armed, OFFBOARD
                spoof.mav.local_position_ned_send(100 + i, 9.0, 9.0, 9.0, 0.0, 0.0, 0.0)
                vehicle.mav.local_position_ned_send(200 + i, 1.0, 1.0, -1.0, 0.0, 0.0, 0.0)
                pub.put(encode_setpoint(Setpoint(1, 1 + i, time.time_ns(), 200 + i, (0.1, 0.0, 0.0))))
                time.sleep(0.01)
            assert wait_for(lambda: bridge.counters["telemetry_published"] == 10 and bridge.counters["setpoints_received"]
                            == 10 and bridge.counters["mavlink_other_endpoint"] == 20, 5.0), bridge.counters  # fmt: skip
            assert not bridge.state().armed and not bridge.state().offboard
            setpoint_to_vehicle = vehicle.recv_match(type="SET_POSITION_TARGET_LOCAL_NED", blocking=True, timeout=3)
            assert setpoint_to_vehicle is not None and 200 <= setpoint_to_vehicle.time_boot_ms < 210
            assert spoof.recv_match(blocking=True, timeout=1.5) is None  # and nothing at all to the spoofer
        finally:
            vehicle.close()
            spoof.close()
            pub.undeclare()
            runtime.close()


def test_mavlink_1_is_refused_unless_asked_for():
    from swarmnav.bridge.mavlink_link import dialect

    for accept, rejected, published in ((False, 4, 0), (True, 0, 3)):
        port = free_udp_port()
        with bridge_on(port, accept_mavlink1=accept) as bridge:
            vehicle = mavlink_sender(port, system=1, component=1)
            mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
            try:
                frames = [mav.heartbeat_encode(2, 12, 1, 0, 3).pack(mav, force_mavlink1=True)]
                frames += [mav.local_position_ned_encode(i, 1.0, 1.0, -1.0, 0, 0, 0).pack(mav, force_mavlink1=True)
                           for i in range(3)]  # fmt: skip
                assert all(frame[0] == 0xFE for frame in frames)
                for frame in frames:
                    vehicle.write(frame)

                def counted(bridge=bridge, rejected=rejected, published=published) -> bool:
                    c = bridge.counters
                    return (c["mavlink1_rejected"], c["telemetry_published"]) == (rejected, published)

                assert wait_for(counted, 5.0), bridge.counters
                assert bridge._link.locked == accept
            finally:
                vehicle.close()


def test_the_bridge_drops_replayed_stale_mislabelled_and_other_vehicles_setpoints_and_counts_them():
    """At the bridge's setpoint intake: a replayed setpoint (the same seq and stamp), one overtaken by a newer one,
    a stale one, one declaring another encoding and one naming vehicle 2 never reach the vehicle."""
    port = free_udp_port()
    zenoh_port = free_port()
    with bridge_on(port, zenoh_port=zenoh_port) as bridge:
        runtime = open_session(port=zenoh_port)
        vehicle = mavlink_sender(port, system=1, component=1)
        try:
            vehicle.mav.heartbeat_send(2, 12, 1, 0, 3)
            assert wait_for(lambda: bridge._link.locked, 5.0)
            pub = runtime.declare_publisher(key(SWARM, 1, "setpoint"), encoding=ENCODING_SETPOINT)
            assert wait_for(lambda: pub.matching_status.matching, 5.0)
            now = time.time_ns()
            newer, older = setpoint(1, 11, now), setpoint(1, 10, now - 10_000_000)
            for sp in (newer, newer, older, setpoint(1, 12, now - 2_000_000_000)):  # accepted, replayed, overtaken, stale
                pub.put(encode_setpoint(sp))
            runtime.put(key(SWARM, 1, "setpoint"), encode_setpoint(setpoint(1, 13)), encoding="application/json")
            pub.put(encode_setpoint(setpoint(2, 14)))
            expected = {"setpoints_received": 1, "setpoints_replayed": 2, "setpoints_stale": 1,
                        "setpoints_wrong_encoding": 1, "setpoints_wrong_vehicle": 1, "setpoints_rejected": 2}  # fmt: skip
            assert wait_for(lambda: all(bridge.counters[k] == v for k, v in expected.items()), 5.0), bridge.counters
            pub.undeclare()
        finally:
            vehicle.close()
            runtime.close()


def test_mavlink_options_and_keys_refused_in_one_line(keys, tmp_path, capsys):
    fewer = init_keys(tmp_path / "fewer", swarm=SWARM, vehicles=[1])
    cases = (
        (["vehicles", "--keys", str(tmp_path / "nowhere"), "--duration", "0.1"], "no swarm.json here"),
        (["vehicles", "--keys", str(fewer.folder), "--uavs", "2", "--duration", "0.1"], "no MAVLink signing key for vehicle 2"),
        (["bridge", "--vehicle", "1", "--swarm", SWARM, "--keys", str(keys.folder), "--accept-mavlink1",
          "--mavlink", f"udpin://127.0.0.1:{free_udp_port()}", "--zenoh-port", str(free_port())], "cannot be signed"),
        (["bridge", "--vehicle", "1", "--mavlink-bind", "anywhere", "--zenoh-port", str(free_port())], "IPv4 address"),
    )  # fmt: skip
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err, err
    from swarmnav.sim_hil.scenario import scenario_config
    from swarmnav.sim_hil.vehicles import SimulatedSwarm

    with pytest.raises(SwarmnavError, match="a key is 32 bytes"):
        SimulatedSwarm(scenario_config("easy", uavs=1, obstacles=0), signing_keys={1: b"short"})


def test_px4s_unsigned_whitelist_names_the_messages_pymavlink_knows():
    from swarmnav.bridge import px4

    ids = {mav_common.MAVLINK_MSG_ID_RADIO_STATUS, mav_common.MAVLINK_MSG_ID_ADSB_VEHICLE, mav_common.MAVLINK_MSG_ID_COLLISION}
    assert set(px4.SIGNING_ACCEPTED_UNSIGNED) == ids


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
@pytest.mark.parametrize("dialect_name", ["common", "development"])
def test_the_clocked_codec_frames_every_message_byte_for_byte_as_pymavlink(dialect_name, signed):
    import importlib

    from swarmnav.bridge.mavlink_signing import codec_class, enable_signing

    dialect = importlib.import_module(f"pymavlink.dialects.v20.{dialect_name}")

    class Wire:
        def __init__(self):
            self.frames = []

        def write(self, buf):
            self.frames.append(bytes(buf))

    ours, theirs = Wire(), Wire()
    fast = codec_class(dialect.MAVLink)(ours, srcSystem=7, srcComponent=1)
    plain = dialect.MAVLink(theirs, srcSystem=7, srcComponent=1)
    if signed:
        key = bytes(range(32))
        enable_signing(fast, key, 3)
        enable_signing(plain, key, 3)
        fast.signing.timestamp = plain.signing.timestamp = 1 << 46  # ahead of the clock: both count from here
    messages = [
        lambda m: m.heartbeat_encode(2, 12, 157, 393216, 4),
        lambda m: m.local_position_ned_encode(123_456, 1.5, -2.25, -1.0, 0.1, 0.0, -0.3),
        lambda m: m.odometry_encode(9_000_000, 1, 12, 1.0, 2.0, -1.0, (1.0, 0.0, 0.0, 0.0), 0.5, 0.0, 0.0, 0.0, 0.0,
                                    0.1, [float("nan")] + [0.0] * 20, [0.0] * 21, 0, 0),
        lambda m: m.statustext_encode(4, b"Offboard lost: holding", 0, 0),
        lambda m: m.param_value_encode(b"COM_OF_LOSS_T", 1.0, 9, 300, 12),
        lambda m: m.set_position_target_local_ned_encode(0xFFFFFFFF, 7, 1, 1, 3135, 0, 0, 0, 0, 0, 0, 0.5, -1, 0, 0, 0),
        lambda m: m.system_time_encode(0, 0),  # every byte zero: one is kept
    ]  # fmt: skip
    for _ in range(300):  # past the sequence number's wrap
        for make in messages:
            fast.send(make(fast))
            plain.send(make(plain))
    assert ours.frames == theirs.frames
    assert (fast.seq, fast.total_packets_sent, fast.total_bytes_sent) == (plain.seq, plain.total_packets_sent,
                                                                          plain.total_bytes_sent)  # fmt: skip
    parser = dialect.MAVLink(None)
    if signed:
        enable_signing(parser, bytes(range(32)), 3)
    decoded = [parser.parse_char(frame) for frame in ours.frames[: len(messages)]]
    assert [m.get_type() for m in decoded] == ["HEARTBEAT", "LOCAL_POSITION_NED", "ODOMETRY", "STATUSTEXT", "PARAM_VALUE",
                                               "SET_POSITION_TARGET_LOCAL_NED", "SYSTEM_TIME"]  # fmt: skip


# -- the wire, documented ---------------------------------------------------------------------------------------------
WIRE_EXAMPLES = [
    (decode_telemetry, encode_telemetry,
     Telemetry(vehicle=2, seq=17, t_wall_ns=1_700_000_000_123_456_789, t_boot_ms=123_456, position=(1.5, 2.0, 1.0),
               velocity=(0.25, -0.5, 0.0), attitude_rpy=(0.0, 0.0, 1.5), armed=True, landed_state=2, custom_mode=393216,
               battery_pct=87, lat_e7=473977420, lon_e7=85455940, alt_mm=488000)),
    (decode_setpoint, encode_setpoint,
     Setpoint(vehicle=2, seq=42, t_wall_ns=1_700_000_000_150_000_000, t_boot_ms=123_456, acceleration=(0.5, -1.25, 0.0),
              flags=8)),
    (decode_state, encode_state,
     LinkState(vehicle=2, t_wall_ns=1_700_000_000_200_000_000, link_up=True, armed=True, custom_mode=393216,
               heartbeat_age_ms=250, offboard=True)),
]  # fmt: skip


def test_every_example_in_the_wire_docs_decodes_to_its_description_and_encodes_back():
    text = (ROOT / "docs" / "WIRE.md").read_text()
    blocks = re.findall(r"```hex\n(.*?)```", text, flags=re.S)
    assert len(blocks) == len(WIRE_EXAMPLES)
    for block, (decode, encode, expected) in zip(blocks, WIRE_EXAMPLES, strict=True):
        data = bytes.fromhex(" ".join(line.split("#")[0] for line in block.splitlines()))
        assert decode(data) == expected
        assert encode(expected) == data
    for payload, size in (("Telemetry", 77), ("Setpoint", 35), ("LinkState", 25)):
        assert f"{payload}, {size} bytes" in text


# -- the SIL harness ---------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_sil_secures_its_own_run_with_fresh_keys_by_default(model, tmp_path):
    """Every process of a SIL run a node of fresh keys in its log folder: nobody warns that control is unauthenticated,
    the runtime says which node it is, and every vehicle's MAVLink is signed end to end: the bridges sign with their
    vehicle link's key, the vehicles refuse no frame of theirs and fly their setpoints."""
    from swarmnav.sim_hil.sil import SilHarness

    harness = SilHarness(model, "easy", episodes=1, uavs=3, obstacles=0, work_dir=tmp_path, progress=False)
    report = harness.run()
    assert len(report.episodes) == 1 and not report.interrupted
    assert harness.keys_dir is not None and (harness.keys_dir / "swarm.json").is_file()
    logs = {log.name: log.read_text() for log in tmp_path.glob("*.log")}
    assert {"runtime.log", "vehicles.log", "bridge1.log"} <= set(logs)
    assert not any(UNAUTHENTICATED_WARNING in text for text in logs.values()), logs
    assert "as runtime-swarm with the keys in" in logs["runtime.log"]
    assert all("(signed with the vehicle link's key)" in logs[f"bridge{i}.log"] for i in (1, 2, 3))
    for i, vehicle in enumerate(report.counters["vehicles"]["per_vehicle"], start=1):
        assert vehicle["setpoints_received"] > 0 and vehicle["unsigned_rejected"] == vehicle["signature_rejected"] == 0
        bridge = report.counters[f"bridge{i}"]
        assert bridge["telemetry_published"] > 0 and bridge["setpoints_sent"] > 0
        assert bridge["mavlink_unsigned_rejected"] == bridge["mavlink_signature_rejected"] == 0


# -- across hosts -----------------------------------------------------------------------------------------------------
def _netns_available() -> str | None:
    if os.name != "posix" or os.geteuid() != 0:
        return "needs root (ip netns)"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip netns)"
    name = f"snchk{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if made.returncode != 0:
        return f"ip netns does not work here: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


class Namespaces:
    """Network namespaces joined by veth pairs, link-local addresses only; removed (with their processes) at the end."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.links: list[str] = []
        self.procs: list[subprocess.Popen] = []

    def add(self, name: str) -> str:
        self._ip("netns", "add", name)
        self.names.append(name)
        self._ip("-n", name, "link", "set", "lo", "up")
        return name

    def link(self, a: str, address_a: str, b: str, address_b: str, tag: str) -> None:
        end_a, end_b = f"{tag}a", f"{tag}b"
        self._ip("link", "add", end_a, "type", "veth", "peer", "name", end_b)
        self.links.append(end_a)
        for ns, end, address in ((a, end_a, address_a), (b, end_b, address_b)):
            self._ip("link", "set", end, "netns", ns)
            self._ip("-n", ns, "link", "set", end, "addrgenmode", "none")  # no IPv6 address of its own either
            self._ip("-n", ns, "addr", "add", f"{address}/30", "dev", end)
            self._ip("-n", ns, "link", "set", end, "up")

    def run(self, ns: str, argv: list[str], log: Path | None = None) -> subprocess.Popen:
        self.procs.append(start(["ip", "netns", "exec", ns, *argv], log))
        return self.procs[-1]

    def close(self) -> None:
        stop(self.procs)
        for name in reversed(self.names):  # a namespace takes its ends of the veth pairs with it
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
        for end in self.links:  # one that never left this namespace
            subprocess.run(["ip", "link", "del", end], capture_output=True)

    @staticmethod
    def _ip(*args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


def start(argv: list[str], log: Path | None = None) -> subprocess.Popen:
    """A process; its stdout piped to us, its stderr too, or with ``log`` both into that file (a pipe nobody reads
    would fill)."""
    out = subprocess.PIPE if log is None else log.open("w")
    return subprocess.Popen(argv, stdout=out, stderr=subprocess.PIPE if log is None else subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"})  # fmt: skip


def stop(procs: list[subprocess.Popen]) -> None:
    """SIGTERM (a bridge then prints its counters), SIGKILL for whatever is still running 10 s later."""
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    for proc in procs:
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate(timeout=10)


def setpoints_received(log: Path) -> int:
    """What a stopped bridge counted (its last line 'bridge <id> counters: {json}')."""
    line = [x for x in log.read_text().splitlines() if " counters: " in x][-1]
    return json.loads(line[line.index("{") :])["setpoints_received"]


INTRUDER_SCRIPT = textwrap.dedent("""
    # A node of the swarm with the wrong certificate for what it does (runtime-2's), a Zenoh client of the router:
    # vehicle 1's setpoints, full acceleration, far ahead in seq, every 20 ms until killed.
    import json, sys, time
    from swarmnav.runtime.wire import ENCODING_SETPOINT, Setpoint, encode_setpoint, key
    from swarmnav.runtime.zenoh_session import open_session

    keys, node, config, swarm = sys.argv[1:5]
    session = open_session(config, keys=keys, node=node)
    deadline = time.monotonic() + 30
    while not list(session.info.routers_zid()) and time.monotonic() < deadline:
        time.sleep(0.05)
    print(json.dumps({"connected": bool(list(session.info.routers_zid()))}), flush=True)
    for seq in range(10**6, 10**7):
        sp = Setpoint(1, seq, time.time_ns(), 0, (9.0, 9.0, 9.0))
        session.put(key(swarm, 1, "setpoint"), encode_setpoint(sp), encoding=ENCODING_SETPOINT)
        time.sleep(0.02)
""")
VEHICLE_PORT_BASE, GCS_PORT_BASE = 24580, 24540  # the MAVLink ports of the SIL episodes below


def fly_one_sil_episode(keys: SwarmKeys, model: Path, tmp: Path, run, vehicles_zenoh: list[str], runtime_zenoh: list[str],
                        vehicle_side: str | None = None, runtime_side: str | None = None) -> dict:  # fmt: skip
    """One lockstep SIL episode of 3 UAVs on easy, composed as `swarmnav sil` composes it (the vehicles' process, a
    bridge per vehicle, `fly --swarm`), every process a node of ``keys``; ``run(side, log, argv)`` starts a process.
    Returns the episode's result as the vehicles' process reports it."""
    from swarmnav.sim_hil.scenario import generate_scenario, scenario_config

    seed = 1_000_000
    tmp.mkdir(parents=True, exist_ok=True)
    first = generate_scenario(scenario_config("easy", 3), seed)
    mission = tmp / "mission.json"
    write_mission(make_mission(first.starts, first.targets, first.obstacles, swarm=SWARM,
                               scenario={"name": "easy", "seed": seed}), mission)  # fmt: skip
    py, k = [sys.executable, "-m"], ["--keys", str(keys.folder)]
    world = run(vehicle_side, None, py + [
        "swarmnav.sim_hil.sil_world", "--scenario", "easy", "--uavs", "3", "--seed", str(seed), "--episodes", "1",
        "--clock", "lockstep", "--swarm", SWARM, "--runtimes", "swarm", "--vehicle-port-base", str(VEHICLE_PORT_BASE),
        "--gcs-port-base", str(GCS_PORT_BASE), "--trajectories", str(tmp / "trajectories.npz"), *k, *vehicles_zenoh,
    ])  # fmt: skip
    for i in range(3):
        run(vehicle_side, tmp / f"bridge{i + 1}.log", py + [
            "swarmnav.cli", "bridge", "--vehicle", str(i + 1), "--swarm", SWARM, "--mavlink",
            f"udpin:127.0.0.1:{GCS_PORT_BASE + i}", "--telemetry-rate", "50", "--on-exit", "hold", *k, *vehicles_zenoh,
        ])  # fmt: skip
    run(runtime_side, tmp / "runtime.log", py + [
        "swarmnav.cli", "fly", "--onnx", str(model), "--mission", str(mission), "--swarm", "--trigger", "telemetry",
        "--round-timeout", "0.4", "--mission-wait", "0", *k, *runtime_zenoh,
    ])  # fmt: skip
    out, err = world.communicate(timeout=120)
    events = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert world.returncode == 0 and [e["event"] for e in events] == ["episode", "done"], (out, err[-3000:])
    return events[0]["result"]


def _ports_free(*bases: int) -> bool:
    try:
        with contextlib.ExitStack() as held:
            for base in bases:
                for i in range(3):
                    held.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)).bind(("127.0.0.1", base + i))
    except OSError:
        return False
    return True


@pytest.mark.slow
def test_across_network_namespaces_a_router_joins_the_nodes_and_a_sil_episode_ends_as_on_one_host(keys, model, tmp_path):
    """The vehicles and their bridges in one network namespace, the runtime in another, `swarmnav router` in a third
    between them, link-local addresses only, every process a node of the swarm's keys: a lockstep SIL episode ends
    exactly as the same episode on one host. Beside the runtime an intruder with runtime-2's certificate publishes
    full-acceleration setpoints for vehicle 1 the whole time; the router lets none through to vehicle 1's bridge."""
    why_not = _netns_available() or (None if _ports_free(VEHICLE_PORT_BASE, GCS_PORT_BASE) else "MAVLink test ports taken")
    if why_not:
        pytest.skip(why_not)
    here: list[subprocess.Popen] = []

    def run_here(_side, log, argv):
        here.append(start(argv, log))
        return here[-1]

    loopback = ["--zenoh-port", str(free_port())]
    try:
        one_host = fly_one_sil_episode(keys, model, tmp_path / "one-host", run_here, loopback, loopback)
    finally:
        stop(here)

    tag = f"sn{os.getpid() % 100000}"
    net = Namespaces()
    try:
        vehicles, router, runtime = net.add(f"{tag}veh"), net.add(f"{tag}rtr"), net.add(f"{tag}run")
        net.link(vehicles, "169.254.10.2", router, "169.254.10.1", f"{tag}v")
        net.link(runtime, "169.254.20.2", router, "169.254.20.1", f"{tag}r")
        port = 7447  # each namespace has its own ports
        configs = {}
        for side, address in (("vehicles", "169.254.10.1"), ("runtime", "169.254.20.1")):
            configs[side] = tmp_path / f"{side}.json5"
            configs[side].write_text(json.dumps({"mode": "client", "connect": {"endpoints": [f"tls/{address}:{port}"],
                                                                               "timeout_ms": 10000}}))  # fmt: skip
        relay = net.run(router, [sys.executable, "-m", "swarmnav.cli", "router", "--keys", str(keys.folder), "--listen",
                                 f"tls/169.254.10.1:{port}", "--listen", f"tls/169.254.20.1:{port}"])  # fmt: skip
        assert "listening" in relay.stdout.readline(), relay.stderr.read() if relay.poll() is not None else ""
        script = tmp_path / "intruder.py"
        script.write_text(INTRUDER_SCRIPT)
        intruder = net.run(runtime, [sys.executable, str(script), str(keys.folder), "runtime-2", str(configs["runtime"]),
                                     SWARM])  # fmt: skip
        assert json.loads(intruder.stdout.readline()) == {"connected": True}
        sides = {"vehicles": vehicles, "runtime": runtime}
        across = fly_one_sil_episode(keys, model, tmp_path / "across", lambda side, log, argv: net.run(sides[side], argv, log),
                                     ["--zenoh-config", str(configs["vehicles"])],
                                     ["--zenoh-config", str(configs["runtime"])], "vehicles", "runtime")  # fmt: skip
        assert intruder.poll() is None  # it was publishing all along
    finally:
        net.close()
    assert across == one_host
    # A lockstep vehicle steps on the setpoint that answers its state, so an intruder's setpoint need not change the
    # episode; vehicle 1's bridge would have counted every one (50 a second) beside the runtime's (one a step)
    received = [setpoints_received(tmp_path / run / "bridge1.log") for run in ("one-host", "across")]
    print(f"\nvehicle 1's bridge received {received[0]} setpoints on one host, {received[1]} across namespaces")
    assert received[1] <= received[0] + 20, received
