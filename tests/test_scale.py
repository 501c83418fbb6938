"""Many vehicles from one bridge process (bridge/host_bridge.py), and bench e2e's floor beside its loop.

Real components only: the host bridge on loopback UDP and a real Zenoh session, PX4-shaped fake vehicles
(tests/test_bridge.py) as the vehicles, real MAVLink signing keys from `init_keys`. What a vehicle's own bridge
guarantees (docs/SECURITY.md: endpoint lock, signing, the setpoint filter) must hold for each vehicle of a host
bridge alone: one vehicle's setpoint, spoofer or key never touches another's.
"""

import json
import socket

import pytest
from test_bridge import HOLD, OFFBOARD, SETPOINT, FakeVehicle, Listener, free_tcp_port, wait_until
from test_vehicles import free_port_base

from swarmnav.bridge.host_bridge import HostBridge
from swarmnav.bridge.mavlink_signing import enable_signing
from swarmnav.cli import main
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.keys import HOST_BRIDGE, init_keys
from swarmnav.runtime.zenoh_session import open_session

VEHICLES = [1, 2, 3]


@pytest.fixture
def host(request):
    """(make_host, session, name): a host bridge factory on a test-private Zenoh port, a session on it; closed after."""
    port = free_tcp_port()
    name = request.node.name.replace("[", "_").replace("]", "")[:40]
    session = open_session(None, port)
    made, logs = [], []

    def make_host(vehicles=VEHICLES, **kwargs) -> tuple[HostBridge, int]:
        base = free_port_base(max(vehicles))
        kwargs = {"arm_and_offboard": False, "on_exit": "hold", "log": logs.append, **kwargs}
        bridge = HostBridge(vehicles, swarm=name, zenoh_port=port, mavlink_port_base=base, **kwargs).start()
        made.append(bridge)
        return bridge, base

    try:
        yield make_host, session, name
    finally:
        for bridge in made:
            bridge.stop()
            bridge.join()
        session.close()


def fake(base: int, vehicle: int, **kwargs) -> FakeVehicle:
    """Vehicle ``vehicle`` sending to its port of the host bridge (base + vehicle - 1)."""
    return FakeVehicle(("127.0.0.1", base + vehicle - 1), system_id=vehicle, armed=True, custom_mode=OFFBOARD, **kwargs)


def test_a_host_bridge_gives_each_vehicle_its_own_port_keys_and_setpoints(host):
    make_host, session, name = host
    bridge, base = make_host()
    listeners = {v: Listener(session, name, v) for v in VEHICLES}
    vehicles = {v: fake(base, v) for v in VEHICLES}
    try:
        assert wait_until(lambda: all(b.state().link_up for b in bridge.bridges.values()), 5.0)
        assert wait_until(lambda: all(lst.setpoint_pub.matching_status.matching for lst in listeners.values()), 5.0)
        for v, vehicle in vehicles.items():
            vehicle.send(vehicle.local_position(100 * v, (float(v), 0.0, -1.0)))
        assert wait_until(lambda: all(lst.telemetry for lst in listeners.values()), 5.0)
        for v, lst in listeners.items():  # each vehicle's telemetry on its own key, from it alone
            assert {t.vehicle for t in lst.telemetry} == {v} and lst.telemetry[0].t_boot_ms == 100 * v

        listeners[2].publish_setpoint((1.0, 0.0, 0.0), t_boot_ms=200, vehicle=2, seq=1)
        assert wait_until(lambda: vehicles[2].messages(SETPOINT), 5.0), "vehicle 2's setpoint never reached it"
        assert vehicles[2].messages(SETPOINT)[0][1].time_boot_ms == 200
        # a setpoint naming vehicle 2 on vehicle 3's key is refused by vehicle 3's intake: no vehicle flies it
        listeners[3].publish_setpoint((0.0, 1.0, 0.0), t_boot_ms=300, vehicle=2, seq=2)
        assert wait_until(lambda: bridge.bridges[3].counters["setpoints_wrong_vehicle"] == 1, 5.0)
        assert not vehicles[3].messages(SETPOINT) and not vehicles[1].messages(SETPOINT)
        assert all(m.time_boot_ms == 200 for _, m in vehicles[2].messages(SETPOINT))
        # the replay filter is per vehicle: vehicle 1's first setpoint may carry a seq vehicle 2 has passed
        listeners[1].publish_setpoint((0.0, 0.0, 1.0), t_boot_ms=100, vehicle=1, seq=1)
        assert wait_until(lambda: vehicles[1].messages(SETPOINT), 5.0)
        assert bridge.bridges[1].counters["setpoints_replayed"] == 0
        assert bridge.bridges[2].counters["setpoints_received"] == 1 and bridge.bridges[3].counters["setpoints_received"] == 0
    finally:
        for vehicle in vehicles.values():
            vehicle.close()
        for lst in listeners.values():
            lst.close()


def test_a_spoofer_of_one_vehicle_on_another_port_is_ignored_for_that_vehicle_only(host):
    make_host, session, name = host
    bridge, base = make_host()
    listeners = {v: Listener(session, name, v) for v in VEHICLES}
    vehicles = {v: fake(base, v) for v in VEHICLES}
    # vehicle 3's ids from another socket, after vehicle 3 showed itself: telling the bridge it is in HOLD
    spoofer = None
    try:
        assert wait_until(lambda: all(b.state().link_up for b in bridge.bridges.values()), 5.0)
        spoofer = FakeVehicle(("127.0.0.1", base + 2), system_id=3, armed=False, custom_mode=HOLD)
        spoofer.send(spoofer.local_position(999, (9.0, 9.0, -9.0)))
        assert wait_until(lambda: bridge.bridges[3].counters["mavlink_other_endpoint"] >= 2, 5.0)
        for v, vehicle in vehicles.items():
            vehicle.send(vehicle.local_position(10 * v))
        assert wait_until(lambda: all(lst.telemetry for lst in listeners.values()), 5.0)
        assert all(t.t_boot_ms == 30 for t in listeners[3].telemetry), "the spoofer's state was published"
        assert bridge.bridges[3].state().armed and bridge.bridges[3].state().custom_mode == OFFBOARD
        for v in (1, 2):
            assert bridge.bridges[v].counters["mavlink_other_endpoint"] == 0
        # and the bridge answers vehicle 3's endpoint only: nothing of its goes to the spoofer
        listeners[3].publish_setpoint((1.0, 0.0, 0.0), t_boot_ms=30, vehicle=3, seq=1)
        assert wait_until(lambda: vehicles[3].messages(SETPOINT), 5.0)
        assert not spoofer.messages(SETPOINT) and not spoofer.messages("HEARTBEAT")
    finally:
        for vehicle in [*vehicles.values(), *([spoofer] if spoofer else [])]:
            vehicle.close()
        for lst in listeners.values():
            lst.close()


def test_each_vehicle_of_a_signed_host_bridge_reads_only_frames_signed_with_its_own_key(host, tmp_path):
    make_host, session, name = host
    keys = init_keys(tmp_path / "keys", swarm=name, vehicles=[1, 2], host_bridge=True)
    assert HOST_BRIDGE in keys.nodes
    bridge, base = make_host([1, 2], keys=keys.folder)
    assert bridge.signed
    own, wrong = fake(base, 1), fake(base, 2)
    enable_signing(own.mav, keys.signing_key(1), 0)
    enable_signing(wrong.mav, keys.signing_key(1), 0)  # vehicle 2 with vehicle 1's key
    try:
        assert wait_until(lambda: bridge.bridges[1].state().link_up, 5.0)
        assert wait_until(lambda: bridge.bridges[2].counters["mavlink_signature_rejected"] >= 3, 5.0)
        assert not bridge.bridges[2].state().link_up
        assert bridge.bridges[1].counters["mavlink_signature_rejected"] == 0
    finally:
        own.close()
        wrong.close()


def test_a_keys_folder_without_the_host_bridges_node_is_refused_in_one_line(host, tmp_path):
    make_host, session, name = host
    keys = init_keys(tmp_path / "keys", swarm=name, vehicles=[1, 2])
    with pytest.raises(SwarmnavError, match="no node 'bridge-host'"):
        make_host([1, 2], keys=keys.folder)


def test_the_bridge_command_takes_one_vehicle_or_many_but_not_both(capsys):
    assert main(["bridge", "--vehicle", "1", "--vehicles", "1-3"]) != 0
    assert "exactly one of --vehicle" in capsys.readouterr().err
    assert main(["bridge", "--vehicles", "1-3", "--mavlink", "udpin:127.0.0.1:14540"]) != 0
    assert "--mavlink names one vehicle" in capsys.readouterr().err


def test_bench_e2e_reports_the_floor_beside_the_loop(tmp_path, capsys):
    out = tmp_path / "e2e.json"
    assert main(["bench", "e2e", "--uavs", "2", "--rate", "20", "--episodes", "1", "--bridges", "host",
                 "--json", str(out)]) == 0  # fmt: skip
    figures = json.loads(out.read_text())
    for part in ("floor", "latency"):
        assert figures[part]["samples"] > 0
        assert 0 < figures[part]["median_us"] <= figures[part]["p99_us"]
    assert figures["bridge_processes"] == 1 and figures["uavs"] == 2
    assert figures["median_above_floor_us"] == figures["latency"]["median_us"] - figures["floor"]["median_us"]
    assert len(figures["floor_median_by_vehicle_us"]) == len(figures["latency_median_by_vehicle_us"]) == 2
    # the simulator's own wait (a setpoint that arrived, then waited for the vehicles' one thread) is reported apart
    assert figures["host_read_delay_mean_us"] >= 0 and figures["floor_host_read_delay_mean_us"] >= 0
    assert "floor_median_ms" in capsys.readouterr().out


def test_host_bridge_ports_follow_px4_sitls_numbering():
    from swarmnav.bridge.host_bridge import vehicle_connection

    assert vehicle_connection(1, 14540) == "udpin:127.0.0.1:14540"
    assert vehicle_connection(7, 14540, "0.0.0.0") == "udpin:0.0.0.0:14546"
    with pytest.raises(SwarmnavError, match="not a UDP port"):
        vehicle_connection(10, 65530)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        with pytest.raises(SwarmnavError, match="cannot open MAVLink connection"):
            HostBridge([1, 2], mavlink_port_base=port - 1, zenoh_port=free_tcp_port())
