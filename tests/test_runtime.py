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
        swarmnav.cli.build_parser()  # what `swarmnav fly` and `swarmnav bridge` parse their flags with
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
    kwargs.setdefault("mission_wait_s", 0.0)  # no mission store here: fly the file at once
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


# -- the safety layer on RuntimeCore, unit by unit (hand-built models whose every output is known) --------------------
A_AXIS = 2.0  # the default limits: 2 m/s^2 on each axis


@pytest.fixture(scope="module")
def linear(tmp_path_factory):
    """ONNX actors of known output: acceleration = scale * (target - position); "nan" adds NaN for negative velocity."""
    from onnx_models import write_linear_actor

    folder = tmp_path_factory.mktemp("linear")
    return {
        "zero": OnnxActor(write_linear_actor(folder / "zero.onnx", scale=0.0)),
        "gentle": OnnxActor(write_linear_actor(folder / "gentle.onnx", scale=0.1)),
        "x50": OnnxActor(write_linear_actor(folder / "x50.onnx", scale=50.0)),
        "nan": OnnxActor(write_linear_actor(folder / "nan.onnx", scale=0.1, nan_on_negative_velocity=True)),
    }


def open_mission(ids=(1, 2, 3), arena=(6.0, 6.0, 2.0)):
    """A mission of len(ids) vehicles listed in the order of ``ids``, no obstacles: starts on a line, targets opposite."""
    n = len(ids)
    starts = np.array([[1.0 + i, 1.0, 1.0] for i in range(n)])
    targets = np.array([[1.0 + i, arena[1] - 1.0, 1.0] for i in range(n)])
    data = make_mission(starts, targets, np.zeros((0, 3)), swarm="t", arena_size_m=arena)
    for v, vid in zip(data["vehicles"], ids):
        v["id"] = vid
    return parse_mission(data)


def state(vid, position, velocity=(0.0, 0.0, 0.0), t_boot_ms=100, armed=True, landed_state=IN_AIR):
    return Telemetry(vid, 1, 0, t_boot_ms, tuple(map(float, position)), tuple(map(float, velocity)), armed=armed,
                     landed_state=landed_state)  # fmt: skip


def one_tick(core, states, now_s=100.0):
    for t in states:
        core.accept(t, received_s=now_s)
    return {sp.vehicle: sp for sp in core.tick(now_s)}


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("side", ["low", "high"])
def test_the_geofence_brakes_at_every_wall_exactly_when_the_stopping_distance_crosses_it(linear, axis, side):
    """A UAV 0.5 m inside the fence, moving outward: braking at 2 m/s^2 stops it in v^2 / 4 m. The fence steps in
    (that axis at full braking inward, flag 4, counted) at 5 % above the speed that stops exactly at it, not 5 % below."""
    m = open_mission((1,))
    core = RuntimeCore(linear["zero"], m, [1])
    low, high = core.fence
    np.testing.assert_allclose(low, [0.2, 0.2, 0.2])
    np.testing.assert_allclose(high, [5.8, 5.8, 1.8])
    gap = 0.5
    p = np.array([3.0, 3.0, 1.0])
    p[axis] = low[axis] + gap if side == "low" else high[axis] - gap
    outward = -1.0 if side == "low" else 1.0
    v_stop = np.sqrt(2 * A_AXIS * gap)  # 1.41 m/s stops 0.5 m later
    for factor, expect_fence in ((0.95, False), (1.05, True)):
        v = np.zeros(3)
        v[axis] = outward * factor * v_stop
        before = core.counters.geofence
        sp = one_tick(core, [state(1, p, v)])[1]
        a = np.array(sp.acceleration)
        if expect_fence:
            assert sp.flags & FLAG_GEOFENCE and core.counters.geofence == before + 1
            assert a[axis] == pytest.approx(-outward * A_AXIS)
            assert np.delete(a, axis) == pytest.approx(0.0)  # the other axes keep the policy's (zero) setpoint
        else:
            assert not sp.flags & FLAG_GEOFENCE and core.counters.geofence == before
            assert a == pytest.approx(0.0)


def test_beyond_the_fence_nothing_pushes_further_out(linear):
    """A UAV already beyond the fence (a gust): the axis that points further out is zeroed, the inward one kept."""
    m = open_mission((1,))
    core = RuntimeCore(linear["x50"], m, [1])
    # at x = 0.1 (fence 0.2), target to the +x side: the model pushes +x (inward), kept; below the floor, z pushed up
    sp = one_tick(core, [state(1, (0.1, 1.0, 0.15))])[1]
    a = np.array(sp.acceleration)
    assert a[0] > 0 and a[2] > 0
    # beyond the top of the fence with the target above it: the upward push is zeroed
    m2 = parse_mission(make_mission([[1.0, 1.0, 1.0]], [[1.0, 1.0, 1.95]], np.zeros((0, 3)), swarm="t"))
    core2 = RuntimeCore(linear["x50"], m2, [1])
    sp = one_tick(core2, [state(1, (1.0, 1.0, 1.85))])[1]
    assert sp.acceleration[2] == 0.0 and sp.flags & FLAG_GEOFENCE


def test_the_limits_not_the_model_set_the_clamp_and_the_fence(linear):
    """Outputs beyond the limits are clamped per axis (flag 8, counted), then the norm; a mission may narrow the
    geofence, not widen it; a narrower limits box moves the fence."""
    from swarmnav.runtime.limits import VehicleLimits
    from swarmnav.runtime.wire import FLAG_CLAMPED

    m = open_mission((1, 2))
    core = RuntimeCore(linear["x50"], m, [1, 2])
    sp = one_tick(core, [state(1, (1.0, 1.0, 1.0)), state(2, (2.0, 1.0, 1.0))])
    for s in sp.values():
        assert s.flags & FLAG_CLAMPED
        assert np.abs(s.acceleration).max() == pytest.approx(2.0)  # +y 4 m away, times 50: clamped to 2
    assert core.counters.clamped == 2
    # the norm limit, and a minimum altitude that raises the fence's floor above the mission's
    tight = VehicleLimits(a_max_mps2=2.5, a_max_axis_mps2=(2.0, 2.0, 2.0), min_altitude_m=0.5)
    diagonal = parse_mission(make_mission([[1.0, 1.0, 1.0]], [[5.0, 5.0, 1.4]], np.zeros((0, 3)), swarm="t"))
    core = RuntimeCore(linear["x50"], diagonal, [1], limits=tight)
    assert core.fence[0].tolist() == [0.2, 0.2, 0.5]
    a = np.array(one_tick(core, [state(1, (1.0, 1.0, 1.0))])[1].acceleration)
    assert np.linalg.norm(a) == pytest.approx(2.5) and (np.abs(a) <= 2.0 + 1e-9).all()
    # a mission on a smaller arena narrows the fence; one on a larger arena is refused whole
    small = RuntimeCore(linear["zero"], open_mission((1,), arena=(4.0, 4.0, 2.0)), [1])
    assert small.fence[1].tolist() == pytest.approx([3.8, 3.8, 1.8])
    with pytest.raises(SwarmnavError, match="reaches beyond the vehicle's geofence"):
        RuntimeCore(linear["zero"], open_mission((1,), arena=(8.0, 6.0, 2.0)), [1])
    with pytest.raises(SwarmnavError, match="beyond the vehicle's geofence"):
        small.set_mission(open_mission((1,), arena=(6.0, 6.0, 3.0)))
    assert small.fence[1].tolist() == pytest.approx([3.8, 3.8, 1.8])  # the refused mission changed nothing
    assert small.mission.arena_size_m == (4.0, 4.0, 2.0)


def test_a_model_beyond_the_vehicles_limits_is_refused(tmp_path):
    from onnx_models import write_linear_actor

    from swarmnav.runtime.limits import VehicleLimits

    for meta, message in (({"a_max_mps2": "3.0"}, "up to 3 m/s\\^2 per axis, the vehicle's x limit is 2"),
                          ({"v_max_mps": "2.0"}, "at up to 2 m/s, the vehicle's limit is 1.5"),
                          ({"dt_s": "2.0"}, "longer than the vehicle's offboard-loss timeout")):  # fmt: skip
        path = write_linear_actor(tmp_path / "m.onnx", metadata=meta)
        OnnxActor(path)  # the model alone is fine: eval may run it
        with pytest.raises(SwarmnavError, match=message):
            OnnxActor(path, limits=VehicleLimits())
    roomy = VehicleLimits(a_max_mps2=6.0, a_max_axis_mps2=(3.0, 3.0, 3.0), v_max_mps=2.0)
    OnnxActor(write_linear_actor(tmp_path / "fast.onnx", metadata={"a_max_mps2": "3.0", "v_max_mps": "2.0"}), limits=roomy)


def test_permuted_mission_ids_fence_each_vehicle_with_its_own_state(linear):
    """A mission listing ids [2, 1, 3]: the swarm tick's geofence must use vehicle 2's state for vehicle 2."""
    m = open_mission((2, 1, 3))
    core = RuntimeCore(linear["zero"], m, list(m.vehicle_ids))
    states = [state(1, (3.0, 3.0, 1.0)),  # in the middle, still: nothing to fence
              state(2, (0.4, 3.0, 1.0), (-1.5, 0.0, 0.0)),  # heading fast into the x = 0 wall
              state(3, (3.0, 3.0, 1.0))]  # fmt: skip
    sp = one_tick(core, states)
    assert sp[2].flags & FLAG_GEOFENCE and sp[2].acceleration[0] == pytest.approx(2.0)
    assert not sp[1].flags & FLAG_GEOFENCE and sp[1].acceleration == pytest.approx((0.0, 0.0, 0.0))
    assert not sp[3].flags & FLAG_GEOFENCE


def test_swarm_mode_equals_per_vehicle_mode(model):
    """One core for the swarm and one per vehicle give the same setpoints, flags included, for a permuted mission
    and states near the walls (the fence acting on some), with the real exported actor."""
    rng = np.random.default_rng(7)
    m = open_mission((4, 2, 5, 1, 3))
    actor = OnnxActor(model)
    fenced = 0
    for _ in range(5):
        p = rng.uniform([0.3, 0.3, 0.3], [5.7, 5.7, 1.7], (5, 3))
        v = rng.uniform(-1.5, 1.5, (5, 3))
        states = [state(vid, p[i], v[i]) for i, vid in enumerate(m.vehicle_ids)]
        swarm = one_tick(RuntimeCore(actor, m, list(m.vehicle_ids)), states)
        for vid in m.vehicle_ids:
            alone = one_tick(RuntimeCore(actor, m, [vid]), states)[vid]
            np.testing.assert_allclose(alone.acceleration, swarm[vid].acceleration, atol=1e-6)
            assert alone.flags == swarm[vid].flags
        fenced += sum(bool(sp.flags & FLAG_GEOFENCE) for sp in swarm.values())
    assert fenced > 0  # the states near the walls made the fence act


def test_a_non_finite_output_becomes_brake_and_hold(linear):
    """NaN from the model (this one gives NaN for a negative velocity): that vehicle brakes (flag 2, counted),
    within the axis limits; the others fly the model's setpoint."""
    from swarmnav.runtime.wire import FLAG_HOLD_BAD_OUTPUT

    m = open_mission((1, 2))
    core = RuntimeCore(linear["nan"], m, [1, 2])
    sp = one_tick(core, [state(1, (1.0, 1.0, 1.0), (-1.0, 0.2, 0.0)), state(2, (2.0, 1.0, 1.0), (0.0, 0.5, 0.0))])
    assert sp[1].flags & FLAG_HOLD_BAD_OUTPUT and core.counters.hold_bad_output == 1
    np.testing.assert_allclose(sp[1].acceleration, [2.0, -0.5, 0.0])  # -v / 0.4 s, clipped to 2 m/s^2
    assert not sp[2].flags & FLAG_HOLD_BAD_OUTPUT
    np.testing.assert_allclose(sp[2].acceleration, [0.0, 0.4, 0.0], atol=1e-6)  # 0.1 * (target - position)


def test_no_telemetry_yet_sends_nothing_and_stale_own_state_brakes_within_the_limits(linear):
    m = open_mission((1, 2))
    core = RuntimeCore(linear["gentle"], m, [1, 2])
    assert core.tick(50.0) == [] and core.counters.hold_no_telemetry == 2 and core.counters.setpoints == 0
    core.accept(state(1, (1.0, 1.0, 1.0), (3.0, -0.2, 0.0)), received_s=50.0)
    sp = {s.vehicle: s for s in core.tick(50.6)}  # vehicle 1's state is 0.6 s old; vehicle 2 never reported
    assert list(sp) == [1] and sp[1].flags == FLAG_HOLD_STALE_SELF
    np.testing.assert_allclose(sp[1].acceleration, [-2.0, 0.5, 0.0])


def test_a_crashed_vehicle_gets_no_setpoint_and_is_in_no_graph(model):
    """Disarmed or on the ground (a crashed UAV, as the simulated vehicles report it): no setpoint for it as an ego,
    and every other vehicle's graph is built as the training world builds it, with that UAV absent."""
    from swarmnav.runtime.graph import build_neighbour_graph

    actor = OnnxActor(model)
    m = open_mission((1, 2, 3))
    p = np.array([[1.0, 1.0, 1.0], [1.6, 1.2, 1.0], [2.0, 1.0, 1.0]])  # within sensor range of each other
    core = RuntimeCore(actor, m, [1, 2, 3], SafetyConfig(geofence=False))
    ON_GROUND = 1
    states = [state(1, p[0]), state(2, p[1], armed=False), state(3, p[2], landed_state=ON_GROUND)]
    sp = one_tick(core, states)
    assert list(sp) == [1]
    assert core.counters.grounded_no_setpoint == 2 and core.counters.neighbours_absent_grounded == 2
    g = build_neighbour_graph(p, np.zeros((3, 3)), m.targets, m.obstacles, m.arena_size_m, ego=[0],
                              present=np.array([True, False, False]))  # fmt: skip
    expected = np.clip(actor.accelerations(g)[0], -2, 2)
    np.testing.assert_allclose(sp[1].acceleration, expected, atol=1e-6)
    with_them = build_neighbour_graph(p, np.zeros((3, 3)), m.targets, m.obstacles, m.arena_size_m, ego=[0])
    assert not np.allclose(actor.accelerations(with_them)[0], actor.accelerations(g)[0], atol=1e-4)  # they mattered


def test_the_shield_changes_only_unsafe_setpoints_flags_and_counts_them(linear):
    """`fly --shield cbf`: two UAVs flying at each other at 1.2 m/s, 0.6 m apart, and a x50 model pushing them on:
    their setpoints become the shield's (the same as runtime/shield.py gives for that state), flagged 32 and counted;
    a third UAV far away keeps the policy's setpoint bit for bit. With the shield off nothing changes."""
    from swarmnav.runtime.shield import Shield
    from swarmnav.runtime.wire import FLAG_SHIELD

    m = open_mission((1, 2, 3))
    p = np.array([[2.0, 3.0, 1.0], [2.6, 3.0, 1.0], [5.0, 1.0, 1.0]])
    v = np.array([[0.6, 0.0, 0.0], [-0.6, 0.0, 0.0], [0.0, 0.0, 0.0]])
    states = [state(i + 1, p[i], v[i]) for i in range(3)]
    actor = linear["gentle"]
    off = one_tick(RuntimeCore(actor, m, [1, 2, 3], SafetyConfig(geofence=False)), states)
    core = RuntimeCore(actor, m, [1, 2, 3], SafetyConfig(geofence=False, shield="cbf"))
    on = one_tick(core, states)
    assert on[3].acceleration == off[3].acceleration and on[3].flags == off[3].flags
    for vid in (1, 2):
        assert on[vid].flags & FLAG_SHIELD and not off[vid].flags & FLAG_SHIELD
        assert on[vid].acceleration != off[vid].acceleration
    shield = Shield(
        core.limits,
        uav_radius_m=m.uav_radius_m,
        obstacle_radius_m=m.obstacle_radius_m,
        sensor_range_m=actor.sensor_range_m,
        dt_s=actor.dt_s,
        fence_low=core.fence[0],
        fence_high=core.fence[1],
    )
    nominal = np.array([off[vid].acceleration for vid in (1, 2, 3)])
    expected = shield.filter(p, v, m.obstacles, nominal).acceleration
    np.testing.assert_allclose([on[vid].acceleration for vid in (1, 2)], expected[:2], atol=1e-5)
    assert on[1].acceleration[0] < 0 < on[2].acceleration[0]  # both brake, each its share
    counted = core.counters.as_dict()["shield"]
    assert counted["decisions"] == 3 and counted["interventions"] == 2
    with pytest.raises(SwarmnavError, match="unknown shield"):
        SafetyConfig(shield="maybe")


def test_the_tick_gives_the_first_ticks_setpoints_and_counters():
    """Today's tick (telemetry kept as arrays, a graph builder per mission) against the first one
    (tests/reference_v1.py) on scripted flights: 3 to 8 vehicles, swarm and one vehicle, shield on and off,
    telemetry missing, late, stale and from grounded vehicles, speeds that make the shield and the fence act:
    every setpoint (vehicle, seq, time, acceleration, flags) and every counter the same."""
    from reference_v1 import RuntimeCoreV1

    from swarmnav.policies import shipped_policy

    actor = OnnxActor(shipped_policy())
    flags_seen = 0
    for case in range(4):
        rng = np.random.default_rng(case)
        n = (5, 3, 8, 5)[case]
        s = generate_scenario(scenario_config("hard"), case)
        data = make_mission(np.r_[s.starts, s.targets][:n], np.r_[s.targets, s.starts][:n], s.obstacles, swarm="t")
        for vehicle, vid in zip(data["vehicles"], rng.permutation(n) + 1):  # ids not in the mission's order
            vehicle["id"] = int(vid)
        m = parse_mission(data)
        ids = list(m.vehicle_ids)
        egos = ids if case % 2 else [ids[int(rng.integers(n))]]
        safety = SafetyConfig(shield="cbf" if case < 3 else "off")
        now_core, first_core = RuntimeCore(actor, m, egos, safety), RuntimeCoreV1(actor, m, egos, safety)
        pos, vel = m.starts.copy(), np.zeros((n, 3))
        for t in range(30):
            now = 100.0 + 0.1 * t
            for j, vid in enumerate(ids):
                if rng.random() < 0.1 or (t < 2 and rng.random() < 0.3):
                    continue  # nothing from this vehicle this tick
                vel[j] = rng.normal(0, 3, 3) if rng.random() < 0.05 else np.clip(vel[j] + rng.normal(0, 0.3, 3), -1.5, 1.5)
                pos[j] += vel[j] * 0.1
                late = rng.choice([0.0, 0.05, 0.7, 1.2], p=[0.85, 0.05, 0.05, 0.05])
                telemetry = Telemetry(vid, t, 0, t * 100, tuple(pos[j]), tuple(vel[j]), armed=rng.random() > 0.05,
                                      landed_state=IN_AIR)  # fmt: skip
                for core in (now_core, first_core):
                    core.accept(telemetry, received_s=now - late)
            got, want = now_core.tick(now), first_core.tick(now)
            sent = [[(sp.vehicle, sp.seq, sp.t_boot_ms, sp.acceleration, sp.flags) for sp in sps] for sps in (got, want)]
            assert sent[0] == sent[1], (case, t)  # all but the wall-clock time of sending
            flags_seen |= sum(1 << sp.flags for sp in got)
        assert now_core.counters.as_dict() == first_core.counters.as_dict()
    assert flags_seen.bit_count() >= 4  # policy, hold, geofence, shield: the branches were taken
