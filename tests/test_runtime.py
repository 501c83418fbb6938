"""The onboard runtime: light imports, contract checks, safety, and a real Zenoh round trip."""

import contextlib
import json
import socket
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
from conftest import make_fresh_actor

from swarmnav.runtime.actor import OnnxActor
from swarmnav.runtime.core import RuntimeCore
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.mission import load_mission, make_mission, parse_mission, write_mission
from swarmnav.runtime.safety import SafetyConfig, brake, geofence
from swarmnav.runtime.wire import (
    FLAG_GEOFENCE,
    FLAG_HOLD_STALE_SELF,
    Setpoint,
    Telemetry,
    WireError,
    decode_setpoint,
    decode_telemetry,
    encode_setpoint,
    encode_telemetry,
    key,
)
from swarmnav.sim_hil.scenario import generate_scenario, scenario_config


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return make_fresh_actor(tmp_path_factory.mktemp("rt"), seed=0, output_scale=0.5)[1]


@pytest.fixture(scope="module")
def mission_file(tmp_path_factory):
    cfg = scenario_config("hard")
    s = generate_scenario(cfg, 3)
    path = tmp_path_factory.mktemp("mission") / "mission.json"
    write_mission(make_mission(s.starts, s.targets, s.obstacles, swarm="t", scenario={"name": "hard", "seed": 3}), path)
    return path


IN_AIR = 2  # MAVLink landed_state


def telemetry_for(mission, t_boot_ms=100, velocity=(0.0, 0.0, 0.0)):
    """Every vehicle of the mission at its start, armed and in the air."""
    return [Telemetry(vid, 1, time.time_ns(), t_boot_ms, tuple(mission.starts[i]), velocity, armed=True, landed_state=IN_AIR)
            for i, vid in enumerate(mission.vehicle_ids)]  # fmt: skip


def test_runtime_imports_and_ticks_without_torch_or_pybullet(model, mission_file):
    code = textwrap.dedent(f"""
        import sys, builtins
        real_import = builtins.__import__
        def guard(name, *a, **k):
            if name.split('.')[0] in ('torch', 'pybullet'):
                raise ImportError('the runtime must not import ' + name)
            return real_import(name, *a, **k)
        builtins.__import__ = guard
        from swarmnav.runtime.actor import OnnxActor
        from swarmnav.runtime.core import RuntimeCore
        from swarmnav.runtime.mission import load_mission
        from swarmnav.runtime.wire import Telemetry
        import swarmnav.runtime.fly, swarmnav.cli
        m = load_mission({str(mission_file)!r})
        core = RuntimeCore(OnnxActor({str(model)!r}), m, list(m.vehicle_ids))
        for i, vid in enumerate(m.vehicle_ids):
            core.accept(Telemetry(vid, 1, 0, 100, tuple(m.starts[i]), (0.0, 0.0, 0.0), armed=True, landed_state=2))
        sp = core.tick()
        assert len(sp) == 5, sp
        assert 'torch' not in sys.modules and 'pybullet' not in sys.modules
        print('ok')
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"


def test_swarm_tick_equals_the_graph_and_actor_applied_directly(model, mission_file):
    from swarmnav.runtime.graph import build_neighbour_graph

    m = load_mission(mission_file)
    actor = OnnxActor(model)
    core = RuntimeCore(actor, m, list(m.vehicle_ids))
    for t in telemetry_for(m, velocity=(0.1, 0.0, 0.0)):
        core.accept(t)
    setpoints = core.tick()
    g = build_neighbour_graph(m.starts, np.tile([0.1, 0, 0], (5, 1)), m.targets, m.obstacles, m.arena_size_m)
    expected = actor.accelerations(g)
    got = np.array([sp.acceleration for sp in setpoints])
    np.testing.assert_allclose(got, np.clip(expected, -2, 2), atol=1e-6)
    assert [sp.t_boot_ms for sp in setpoints] == [100] * 5
    # one vehicle onboard gives the same setpoint as its row in the swarm
    one = RuntimeCore(actor, m, [3])
    for t in telemetry_for(m, velocity=(0.1, 0.0, 0.0)):
        one.accept(t)
    np.testing.assert_allclose(one.tick()[0].acceleration, got[2], atol=1e-6)


def test_stale_own_telemetry_brakes_and_stale_neighbours_are_dropped(model, mission_file):
    m = load_mission(mission_file)
    core = RuntimeCore(OnnxActor(model), m, [1, 2], SafetyConfig(stale_self_s=0.5, stale_neighbour_s=1.0))
    now = 1000.0
    tel = telemetry_for(m, velocity=(1.0, -0.5, 0.0))
    core.accept(tel[0], received_s=now - 0.8)  # vehicle 1: stale for itself, still a fresh-enough neighbour
    core.accept(tel[1], received_s=now)
    core.accept(tel[2], received_s=now - 5.0)  # vehicle 3: gone
    sp = {s.vehicle: s for s in core.tick(now)}
    assert sp[1].flags == FLAG_HOLD_STALE_SELF
    np.testing.assert_allclose(sp[1].acceleration, brake(np.array([1.0, -0.5, 0.0]), 2.0, 0.4))
    assert core.counters.hold_stale_self == 1 and core.counters.neighbours_dropped_stale == 1
    assert not sp[2].flags & FLAG_HOLD_STALE_SELF


def test_geofence_brakes_toward_the_inside():
    p = np.array([[0.5, 3.0, 1.0], [3.0, 3.0, 1.0]])
    v = np.array([[-1.5, 0.0, 0.0], [0.5, 0.0, 0.0]])
    a = np.array([[-2.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    out, changed = geofence(p, v, a, np.full(3, 0.3), np.array([5.7, 5.7, 1.7]), 2.0)
    assert changed.tolist() == [True, False]
    assert out[0, 0] == 2.0 and out[1, 0] == 1.0


def test_geofence_flag_reaches_the_setpoint(model, mission_file):
    m = load_mission(mission_file)
    core = RuntimeCore(OnnxActor(model), m, [1])
    t = Telemetry(1, 1, 0, 5, (0.35, 3.0, 1.0), (-1.5, 0.0, 0.0), armed=True, landed_state=IN_AIR)
    core.accept(t)
    sp = core.tick()[0]
    assert sp.flags & FLAG_GEOFENCE and sp.acceleration[0] > 0


def test_wire_rejects_garbage_wrong_versions_and_nan():
    t = Telemetry(2, 7, 123, 456, (1.0, 2.0, 0.5), (0.1, 0.0, 0.0))
    data = encode_telemetry(t)
    assert decode_telemetry(data).vehicle == 2
    for bad, message in [
        (b"", "shorter"),
        (b"xx" + data[2:], "not a swarmnav"),
        (data[:2] + bytes([2]) + data[3:], "kind"),
        (data[:3] + bytes([9]) + data[4:], "version"),
        (data[:-1], "bytes"),
        (encode_telemetry(Telemetry(2, 7, 123, 456, (float("nan"), 0, 0), (0, 0, 0))), "not finite"),
        (encode_telemetry(Telemetry(2, 7, 123, 456, (0, 0, 0), (1e6, 0, 0))), "absurd"),
    ]:
        with pytest.raises(WireError, match=message):
            decode_telemetry(bad)
    with pytest.raises(WireError):
        decode_setpoint(data)  # a telemetry payload on the setpoint key
    sp = Setpoint(2, 1, 5, 456, (0.5, -0.5, 0.0), 0)
    assert decode_setpoint(encode_setpoint(sp)) == sp


def test_mission_validation(tmp_path, mission_file):
    data = json.loads(mission_file.read_text())
    assert parse_mission(data).vehicle_ids == (1, 2, 3, 4, 5)
    for mutate, message in [
        (lambda d: d.update(format="other"), "not a swarmnav.mission/1"),
        (lambda d: d["vehicles"][0].update(target=[0, "x", 1]), "vehicle 1 target must be a number"),
        (lambda d: d["vehicles"][1].update(id=1), "unique"),
        (lambda d: d.update(vehicles=[]), "no vehicles"),
        (lambda d: d["vehicles"][0].update(start=[float("nan"), 0, 0]), "finite"),
    ]:
        broken = json.loads(json.dumps(data))
        mutate(broken)
        with pytest.raises(SwarmnavError, match=message):
            parse_mission(broken)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(SwarmnavError, match="not valid JSON"):
        load_mission(tmp_path / "bad.json")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return bool(predicate())


@contextlib.contextmanager
def flying(model, mission_file, on_setpoint, **kwargs):
    """A FlyProcess on a test-private Zenoh port, run in a thread, and a peer session: a telemetry publisher
    per vehicle, and every setpoint handed to ``on_setpoint``. Yields (process, publishers, mission)."""
    import zenoh

    from swarmnav.runtime.fly import FlyProcess
    from swarmnav.runtime.zenoh_session import open_session

    port = free_port()
    proc = FlyProcess(model, mission_file, zenoh_port=port, **kwargs)
    runner = threading.Thread(target=proc.run, kwargs={"duration_s": 30}, daemon=True)
    runner.start()
    peer = open_session(port=port)
    sub = peer.declare_subscriber(key("t", "*", "setpoint"), lambda s: on_setpoint(decode_setpoint(s.payload.to_bytes())))
    m = load_mission(mission_file)
    pubs = {vid: peer.declare_publisher(key("t", vid, "telemetry"), congestion_control=zenoh.CongestionControl.BLOCK)
            for vid in m.vehicle_ids}  # fmt: skip
    try:
        yield proc, pubs, m
    finally:
        proc.stop()
        runner.join(timeout=5)
        proc.close()
        sub.undeclare()
        for pub in pubs.values():
            pub.undeclare()
        peer.close()


def test_fly_process_over_real_zenoh(model, mission_file):
    """Telemetry in, setpoints out, over real Zenoh; garbage is counted and flying goes on."""
    got: dict[int, list] = {}
    with flying(model, mission_file, lambda sp: got.setdefault(sp.vehicle, []).append(sp), rate_hz=20) as (proc, pubs, m):
        deadline = time.monotonic() + 10
        step = 0
        while time.monotonic() < deadline and not all(len(got.get(v, [])) >= 5 for v in m.vehicle_ids):
            step += 1
            for t in telemetry_for(m, t_boot_ms=step * 100):
                pubs[t.vehicle].put(encode_telemetry(t))
            pubs[1].put(b"garbage")
            pubs[2].put(b"SN\x01\x09" + bytes(73))  # wrong wire version
            time.sleep(0.05)
        assert all(len(got.get(v, [])) >= 5 for v in m.vehicle_ids), {v: len(x) for v, x in got.items()}
        counters = proc.counters()
        assert counters["telemetry_rejected"] >= 2 and counters["telemetry_received"] >= 25
        # vehicle 4 stops reporting: it drops out of the others' graphs and its own runtime holds
        t_stop = time.monotonic()
        while time.monotonic() - t_stop < 1.5:
            step += 1
            for t in telemetry_for(m, t_boot_ms=step * 100):
                if t.vehicle != 4:
                    pubs[t.vehicle].put(encode_telemetry(t))
            time.sleep(0.05)
        assert any(sp.flags & FLAG_HOLD_STALE_SELF for sp in got[4])
        assert proc.counters()["neighbours_dropped_stale"] > 0


def test_telemetry_trigger_waits_for_the_whole_round_up_to_its_timeout(model, mission_file):
    """Lockstep: one tick per world step, on every vehicle's state of that step; a missing vehicle delays the
    tick by the round timeout at most, and that tick is counted as a partial round."""
    from swarmnav.runtime.fly import FlyProcess

    with pytest.raises(SwarmnavError, match="--round-timeout"):
        FlyProcess(model, mission_file, trigger="telemetry", round_timeout_s=0.6, zenoh_port=free_port())
    got: list[tuple[float, Setpoint]] = []
    on_setpoint = lambda sp: got.append((time.monotonic(), sp))  # noqa: E731
    with flying(model, mission_file, on_setpoint, rate_hz=10, trigger="telemetry", round_timeout_s=0.4) as (proc, pubs, m):
        everyone = set(m.vehicle_ids)

        def report(t_boot_ms, vehicles):
            for t in telemetry_for(m, t_boot_ms=t_boot_ms):
                if t.vehicle in vehicles:
                    pubs[t.vehicle].put(encode_telemetry(t))

        def first_tick_on(t_boot_ms) -> set[int]:
            """The vehicles of the first tick that had a state of this step (idle ticks may follow it)."""
            this_step = [sp for _, sp in got if sp.t_boot_ms == t_boot_ms]
            first = min((sp.t_wall_ns for sp in this_step), default=None)
            return {sp.vehicle for sp in this_step if sp.t_wall_ns == first}

        whole = lambda t_boot: {sp.vehicle for _, sp in got if sp.t_boot_ms == t_boot} == everyone  # noqa: E731
        # the first round is the whole mission, even though nobody was heard before it
        report(100, everyone)
        assert wait_for(lambda: whole(100), 10.0)
        assert first_tick_on(100) == everyone  # one tick, on every vehicle's state
        assert proc.counters().get("partial_rounds", 0) == 0
        # then the swarm pauses for longer than stale_neighbour_s (an episode reset): everyone's state is stale
        # (with no state at all the runtime still ticks every 0.4 s, on what it has: t_boot_ms 100 here).
        # The next step's states come in one by one, the last 0.15 s late (more than the 0.1 s tick period,
        # well inside the 0.4 s round timeout): the round still waits for everyone.
        # On a loaded machine this thread can stall past the timeout, and then a tick on the timeout is right:
        # such a try is not judged, and the next world step tries again.
        pause_s = SafetyConfig().stale_neighbour_s + 0.2
        for t_boot in range(200, 1200, 100):
            time.sleep(pause_s)
            partial_before = proc.counters().get("partial_rounds", 0)
            t_first = time.monotonic()
            report(t_boot, everyone - {5})
            time.sleep(0.15)
            early = [sp for _, sp in got if sp.t_boot_ms == t_boot]
            stalled = time.monotonic() - t_first >= 0.3
            report(t_boot, {5})
            assert wait_for(lambda step=t_boot: whole(step), 5.0)
            if stalled:
                time.sleep(0.5)  # whatever partial round vehicle 5's late state opened is over
                continue
            assert not early, "ticked before the round was whole"
            assert first_tick_on(t_boot) == everyone  # one tick, on the whole round
            assert proc.counters().get("partial_rounds", 0) == partial_before
            break
        else:
            pytest.fail("the test thread stalled past the round timeout in every try: the machine is overloaded")
        # a vehicle that never reports: the tick comes anyway, on the round timeout, counted
        t_boot += 100
        t_sent = time.monotonic()
        report(t_boot, everyone - {5})
        assert wait_for(lambda step=t_boot: any(sp.t_boot_ms == step for _, sp in got), 5.0)
        first = min(t for t, sp in got if sp.t_boot_ms == t_boot)
        assert first - t_sent >= 0.3  # waited for vehicle 5 (0.4 s after the round's first state)
        assert proc.counters()["partial_rounds"] == partial_before + 1


def test_a_model_with_the_stall_memory_gets_it_kept_on_the_vehicles_clock(stall_model, mission_file):
    from swarmnav.runtime.graph import build_neighbour_graph, stall_feature

    actor = OnnxActor(stall_model[1])
    assert actor.self_features[-1] == "stall" and actor.stall_horizon_s == 1.0 and actor.stall_arrived_m == 0.1
    m = load_mission(mission_file)
    core = RuntimeCore(actor, m, list(m.vehicle_ids), SafetyConfig(geofence=False))
    ticks_ms = [100, 200, 200, 300, 700, 1300]  # one repeated telemetry (no time passed), gaps of 400 and 600 ms
    since = np.array([0.0, 0.1, 0.1, 0.2, 0.6, 1.2])  # the feature caps at 1 (the 1 s horizon)
    for t_ms, s in zip(ticks_ms, since, strict=True):
        for t in telemetry_for(m, t_boot_ms=t_ms):  # every vehicle hovers at its start: no closer
            core.accept(t)
        got = np.array([sp.acceleration for sp in core.tick()])
        stall = np.full(5, stall_feature(np.array(s), 1.0))
        g = build_neighbour_graph(m.starts, np.zeros((5, 3)), m.targets, m.obstacles, m.arena_size_m, stall=stall)
        np.testing.assert_allclose(got, np.clip(actor.accelerations(g), -2, 2), atol=1e-6)
    assert not np.allclose(got, np.clip(actor.accelerations(build_neighbour_graph(
        m.starts, np.zeros((5, 3)), m.targets, m.obstacles, m.arena_size_m, stall=np.zeros(5))), -2, 2), atol=1e-3)  # fmt: skip
    core.set_mission(m)  # a new mission: the memory starts again
    for t in telemetry_for(m, t_boot_ms=900):
        core.accept(t)
    g = build_neighbour_graph(m.starts, np.zeros((5, 3)), m.targets, m.obstacles, m.arena_size_m, stall=np.zeros(5))
    np.testing.assert_allclose([sp.acceleration for sp in core.tick()], np.clip(actor.accelerations(g), -2, 2), atol=1e-6)
