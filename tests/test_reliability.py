"""Reliability: hostile input at every door of the runtime and the command line, and the flight stack stopped,
killed and restarted (issue 23). Asserted: no traceback, only one-line errors; no setpoint beyond the vehicle's limits
at the vehicles; HOLD within 1.0 s of losing the runtime and OFFBOARD again within 2 s of its return; nothing finished
lost. Each test prints its figures (run with -s); docs/RELIABILITY.md records them with the machine.

Not here: the bridge's own cases (a MAVLink link cut and its return, a bridge killed and restarted, HOLD re-entry after
a failsafe), which belong to the bridge's rewrite (docs/RELIABILITY.md, "Not covered yet").
"""

from __future__ import annotations

import contextlib
import json
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from onnx import TensorProto
from onnx_models import METADATA, write_linear_actor

from swarmnav.cli import main
from swarmnav.runtime.actor import REQUIRED_METADATA, OnnxActor
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.limits import VehicleLimits
from swarmnav.runtime.mission import make_mission, parse_mission, parse_mission_bytes, write_mission
from swarmnav.runtime.wire import Telemetry, decode_setpoint, encode_telemetry, key, mission_ack_key, mission_key
from swarmnav.sim_hil.scenario import generate_scenario, scenario_config

LIMITS = VehicleLimits()  # the simulated vehicles' envelope: 2 m/s^2 per axis, 3.4642 in norm
IN_AIR = 2


def one_line(message: str) -> bool:
    return bool(message.strip()) and "\n" not in message.strip() and "Traceback" not in message


# -- hostile missions: one validator for files and updates ---------------------------------------------------------
def base_mission(swarm: str = "t", seed: int = 3) -> dict:
    s = generate_scenario(scenario_config("hard"), seed)
    return make_mission(s.starts, s.targets, s.obstacles, swarm=swarm, scenario={"name": "hard", "seed": seed})


def _mutated(change) -> dict:
    data = base_mission()
    change(data)
    return data


def hostile_missions() -> list[tuple[str, object, str | None]]:
    """(what, the mission as a dict or raw bytes, None if it must be accepted else a pattern of its one-line refusal)."""
    nan, inf = float("nan"), float("inf")

    def at(*path_and_value):
        *path, value = path_and_value

        def change(d):
            for p in path[:-1]:
                d = d[p]
            d[path[-1]] = value

        return change

    def drop(k):
        return lambda d: d.pop(k)

    many = [{"center": [1.0, 1.0, 1.0], "radius_m": 0.4}]
    cases: list[tuple[str, object, str | None]] = [
        ("the base mission", base_mission(), None),
        ("a top-level list", [base_mission()], "a JSON object"),
        ("null", None, "a JSON object"),
        ("a string", "mission", "a JSON object"),
        ("an empty object", {}, "not a swarmnav.mission/1"),
        ("no format", _mutated(drop("format")), "not a swarmnav.mission/1"),
        ("another format", _mutated(at("format", "swarmnav.mission/2")), "not a swarmnav.mission/1"),
        ("an unknown key", _mutated(at("extra", 1)), "unknown key"),
        ("no vehicles key", _mutated(drop("vehicles")), "lacks 'vehicles'"),
        ("an empty swarm name", _mutated(at("swarm", "")), "one Zenoh key segment"),
        ("a ** swarm name", _mutated(at("swarm", "**")), "one Zenoh key segment"),
        ("a swarm name with /", _mutated(at("swarm", "a/b")), "one Zenoh key segment"),
        ("a numeric swarm name", _mutated(at("swarm", 5)), "swarm must be a JSON str"),
        ("scenario as a list", _mutated(at("scenario", ["hard"])), "scenario must be a JSON dict"),
        ("a 10 kB scenario", _mutated(at("scenario", {"x": "y" * 10_000})), "at most 4096"),
        ("a string UAV radius", _mutated(at("uav_radius_m", "0.2")), "uav_radius_m must be a number"),
        ("a NaN UAV radius", _mutated(at("uav_radius_m", nan)), "uav_radius_m must be finite"),
        ("a negative UAV radius", _mutated(at("uav_radius_m", -5.0)), "uav_radius_m must be in"),
        ("a zero UAV radius", _mutated(at("uav_radius_m", 0.0)), "uav_radius_m must be in"),
        ("a 1e9 m UAV radius", _mutated(at("uav_radius_m", 1e9)), "uav_radius_m must be in"),
        ("a boolean UAV radius", _mutated(at("uav_radius_m", True)), "uav_radius_m must be a number"),
        ("a string sensor range", _mutated(at("sensor_range_m", "2")), "sensor_range_m must be a number"),
        ("a NaN sensor range", _mutated(at("sensor_range_m", nan)), "sensor_range_m must be finite"),
        ("an infinite sensor range", _mutated(at("sensor_range_m", inf)), "sensor_range_m must be finite"),
        ("a negative sensor range", _mutated(at("sensor_range_m", -2.0)), "sensor_range_m must be in"),
        ("another sensor range", _mutated(at("sensor_range_m", 2.5)), "differs from the model's 2 m"),
        ("a sensor range within 1e-7", _mutated(at("sensor_range_m", 2.0 + 1e-7)), None),
        ("an arena of NaN", _mutated(at("arena_size_m", [nan, 6, 2])), "arena_size_m must be finite"),
        ("an arena of -6", _mutated(at("arena_size_m", [-6, 6, 2])), "arena_size_m must be in"),
        ("an arena of 0", _mutated(at("arena_size_m", [6, 6, 0])), "arena_size_m must be in"),
        ("an arena of 1e308", _mutated(at("arena_size_m", [1e308, 6, 2])), "arena_size_m must be in"),
        ("a 1 km arena", _mutated(at("arena_size_m", [1000, 1000, 1000])), "beyond the vehicle's geofence"),
        ("a taller arena", _mutated(at("arena_size_m", [6, 6, 3])), "beyond the vehicle's geofence"),
        ("an arena of two numbers", _mutated(at("arena_size_m", [6, 6])), "list of three numbers"),
        ("an arena with a string", _mutated(at("arena_size_m", [6, 6, "2"])), "arena_size_m must be a number"),
        ("an arena as a number", _mutated(at("arena_size_m", 6)), "arena_size_m must be a JSON list"),
        (
            "a smaller arena",
            _mutated(
                lambda d: d.update(
                    arena_size_m=[4, 4, 2], obstacles=[], vehicles=[{"id": 1, "start": [1, 1, 1], "target": [2, 2, 1]}]
                )
            ),
            None,
        ),  # fmt: skip
        ("no vehicles", _mutated(at("vehicles", [])), "no vehicles"),
        ("vehicles as an object", _mutated(at("vehicles", {"1": {}})), "vehicles must be a JSON list"),
        ("a vehicle as a number", _mutated(at("vehicles", 0, 7)), "must be an object"),
        ("a vehicle without id", _mutated(lambda d: d["vehicles"][0].pop("id")), "exactly the keys"),
        ("a vehicle with an extra key", _mutated(at("vehicles", 0, "x", 1)), "exactly the keys"),
        ("id 0", _mutated(at("vehicles", 0, "id", 0)), "MAVLink system id"),
        ("id 255", _mutated(at("vehicles", 0, "id", 255)), "MAVLink system id"),
        ("id 1.5", _mutated(at("vehicles", 0, "id", 1.5)), "MAVLink system id"),
        ("id '1'", _mutated(at("vehicles", 0, "id", "1")), "MAVLink system id"),
        ("id true", _mutated(at("vehicles", 0, "id", True)), "MAVLink system id"),
        ("a duplicate id", _mutated(at("vehicles", 1, "id", 1)), "unique"),
        ("ids listed as [2, 1, ...]", _mutated(lambda d: d["vehicles"].reverse()), None),
        ("a start of two numbers", _mutated(at("vehicles", 0, "start", [1, 1])), "list of three numbers"),
        ("a NaN start", _mutated(at("vehicles", 0, "start", [nan, 1, 1])), "start must be finite"),
        ("a string in a target", _mutated(at("vehicles", 0, "target", [0, "x", 1])), "target must be a number"),
        ("an infinite target", _mutated(at("vehicles", 2, "target", [1, 1, inf])), "target must be finite"),
        ("a start outside the arena", _mutated(at("vehicles", 0, "start", [7, 1, 1])), "outside the arena"),
        ("a target below the floor", _mutated(at("vehicles", 0, "target", [1, 1, -0.5])), "outside the arena"),
        ("300 vehicles", _mutated(at("vehicles", [{"id": 1, "start": [1, 1, 1], "target": [2, 2, 1]}] * 300)), "254"),
        ("obstacles as an object", _mutated(at("obstacles", {})), "obstacles must be a JSON list"),
        ("an obstacle as a number", _mutated(at("obstacles", 0, 3)), "must be an object with center"),
        ("an obstacle without centre", _mutated(at("obstacles", 0, {"radius_m": 0.4})), "must be an object with center"),
        ("a NaN obstacle centre", _mutated(at("obstacles", 0, "center", [nan, 1, 1])), "center must be finite"),
        ("an obstacle outside", _mutated(at("obstacles", 0, "center", [1, 1, 9])), "outside the arena"),
        ("a negative obstacle radius", _mutated(at("obstacles", 0, "radius_m", -0.4)), "radius_m must be in"),
        ("a NaN obstacle radius", _mutated(at("obstacles", 0, "radius_m", nan)), "radius_m must be finite"),
        ("two obstacle radii", _mutated(at("obstacles", 0, "radius_m", 0.3)), "share one radius"),
        ("1001 obstacles", _mutated(at("obstacles", many * 1001)), "at most 1000"),
        ("100,000 obstacles", _mutated(at("obstacles", many * 100_000)), "at most 1000|bytes"),
        ("1000 obstacles", _mutated(at("obstacles", many * 1000)), None),
    ]
    raw: list[tuple[str, object, str | None]] = [
        ("empty bytes", b"", "not valid JSON"),
        ("truncated JSON", json.dumps(base_mission()).encode()[:-7], "not valid JSON"),
        ("not UTF-8", b"\xff\xfe{}", "not valid JSON"),
        ("100,000 nested lists", b"[" * 100_000 + b"]" * 100_000, "not valid JSON"),
        (
            "nesting in the scenario",
            json.dumps(base_mission())[:-1].encode() + b', "scenario": ' + b"[" * 50_000 + b"]" * 50_000 + b"}",
            "not valid JSON",
        ),  # fmt: skip
        ("2 MB of spaces", b" " * (2 << 20), "bytes"),
        (
            "a NaN literal",
            json.dumps(base_mission()).replace('"uav_radius_m": 0.2', '"uav_radius_m": NaN').encode(),
            "uav_radius_m must be finite",
        ),
    ]
    return cases + raw


def test_hostile_missions_are_refused_in_one_line_or_flown_inside_the_limits():
    cases = hostile_missions()
    refused = accepted = 0
    for what, data, expect in cases:
        t0 = time.perf_counter()
        try:
            if isinstance(data, bytes):
                mission = parse_mission_bytes(data, "mission", sensor_range_m=2.0, limits=LIMITS)
            else:
                mission = parse_mission(data, "mission", sensor_range_m=2.0, limits=LIMITS)
        except SwarmnavError as exc:
            assert expect is not None, f"{what}: refused ({exc})"
            assert one_line(str(exc)) and re.search(expect, str(exc)), f"{what}: {exc}"
            refused += 1
        else:
            assert expect is None, f"{what}: accepted, expected a refusal matching {expect!r}"
            low, high = np.full(3, mission.uav_radius_m), np.asarray(mission.arena_size_m) - mission.uav_radius_m
            assert LIMITS.contains_box(low, high) and len(mission.obstacles) <= 1000
            accepted += 1
        assert time.perf_counter() - t0 < 5.0, f"{what}: the validator took too long"  # 100,000 obstacles once hung
    print(f"\nhostile missions: {len(cases)} tried, {refused} refused in one line, {accepted} accepted inside the limits")


# -- hostile ONNX files: the model is refused in one line at load ------------------------------------------------------
def hostile_models(folder: Path) -> list[tuple[str, Path, str]]:
    """(what, path, the pattern of its one-line refusal) for models that must not fly."""
    out = []

    def linear(name: str, pattern: str, **kwargs) -> None:
        out.append((name, write_linear_actor(folder / f"{len(out)}.onnx", **kwargs), pattern))

    for k in REQUIRED_METADATA:
        linear(f"no {k}", "metadata lacks " + k, drop_metadata=(k,))
    for name, values in (("a_max_mps2", ("nan", "inf", "-inf", "-2", "0", "1e400", "abc", "", "2,0")),
                         ("v_max_mps", ("nan", "-1", "0")), ("dt_s", ("nan", "0", "-0.1")),
                         ("sensor_range_m", ("nan", "-2", "x"))):  # fmt: skip
        for value in values:
            linear(
                f"{name} = {value!r}", f"metadata {name} = .* (is not a number|must be a finite number)", metadata={name: value}
            )
    for value, pattern in (("100", "up to 100 m/s\\^2 per axis"), ("2.5", "up to 2.5 m/s\\^2 per axis")):
        linear(f"a_max_mps2 = {value} (beyond the limits)", pattern, metadata={"a_max_mps2": value})
    linear("v_max_mps = 9 (beyond the limits)", "up to 9 m/s, the vehicle's limit is 1.5", metadata={"v_max_mps": "9"})
    linear("dt_s = 5 (beyond the offboard-loss timeout)", "offboard-loss timeout", metadata={"dt_s": "5"})
    for value in ("16", "abc", "-24", "24.0", "1e3"):
        linear(f"k = {value!r}", "graph slots", metadata={"k": value})
    for value in ("not json", "[6, 6]", '[6, 6, "x"]', "{}", "[6, 6, -2]", "[[[[" * 5000):
        linear(f"arena_size_m = {value[:12]!r}", "arena_size_m", metadata={"arena_size_m": value})
    for value in ("not json", "[1, 2]", "{}", '["target_dx"]'):
        linear(f"self_features = {value!r}", "self_features|self features", metadata={"self_features": value})
    for value in ("not json", "[1]", "[" * 100_000):
        linear(f"evaluation = {value[:10]!r}", "metadata evaluation", metadata={"evaluation": value})
    linear("another observation schema", "observation schema", metadata={"observation_schema": "swarmnav.graph/0"})
    stall = {"self_features": json.dumps([*json.loads(METADATA["self_features"]), "stall"])}
    linear("the stall memory, gone from swarmnav", "observes the stall memory", metadata=stall, self_dim=7)
    linear("the stall memory, as it was exported", "observes the stall memory", self_dim=7,
           metadata={**stall, "stall_horizon_s": "1.0", "stall_progress_m": "0.05", "stall_arrived_m": "0.1"})  # fmt: skip
    linear("a misnamed input", "model inputs", input_names=("self", "node_features", "edge_features", "mask"))
    linear("5 self features", "input self_features has shape", self_dim=5)
    linear("a float mask", "input mask is tensor\\(float\\)", mask_type=TensorProto.FLOAT)
    linear("16 slots in the inputs", "input node_features has shape", k=16, metadata={"k": "24"})
    linear("a misnamed output", "model outputs", output_name="accel")
    linear("a 2-wide output", "output acceleration has shape", output_dims=2)
    linear("a float64 output", "output acceleration is tensor\\(double\\)", output_type=TensorProto.DOUBLE)
    linear("an output of a fixed batch of 4", "fails a dry run", reshape_to=(4, 3))
    linear("NaN on an empty graph", "not finite", scale=float("nan"))
    for name, data in (("an empty file", b""), ("garbage", b"\x08\x07garbage" * 50), ("a JSON file", b"{}")):
        path = folder / f"{len(out)}.onnx"
        path.write_bytes(data)
        out.append((name, path, "not a loadable ONNX model|metadata lacks"))
    good = write_linear_actor(folder / "good.onnx")
    cut = folder / "truncated.onnx"
    cut.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    out.append(("a truncated model", cut, "not a loadable ONNX model"))
    out.append(("a folder", folder, "no such model file"))
    out.append(("a missing file", folder / "missing.onnx", "no such model file"))
    return out


def test_hostile_models_are_refused_in_one_line_at_load(tmp_path):
    models = hostile_models(tmp_path)
    for what, path, pattern in models:
        with pytest.raises(SwarmnavError) as caught:
            OnnxActor(path, limits=LIMITS)
        message = str(caught.value)
        assert one_line(message) and re.search(pattern, message), f"{what}: {message}"
    # the honest ones load, and one that lies about its outputs (x50, within its declared a_max) flies clamped
    OnnxActor(write_linear_actor(tmp_path / "honest.onnx"), limits=LIMITS)
    OnnxActor(write_linear_actor(tmp_path / "x50.onnx", scale=50.0), limits=LIMITS)
    print(f"\nhostile models: {len(models)} tried, {len(models)} refused in one line")


# -- the command line: every number checked, one line, exit 2 --------------------------------------------------------
_FLY = ["fly", "--onnx", "m", "--mission", "m", "--swarm"]
_DISTILL = ["distill", "--teacher", "t.pt", "--out", "s.pt"]
_EVAL = ["eval", "--policy", "scripted:goto"]
_TRAIN = ["train", "--out", "x"]
_BRIDGE = ["bridge", "--vehicle", "1"]
BAD_FLAGS = [
    ["world", "--seed", "-1"], ["world", "--uavs", "0"], ["world", "--obstacles", "100000"], ["world", "--stats", "-1"],
    ["world", "--reachability", "nan"], ["world", "--margin", "nan"], ["world", "--placement", "bogus"],
    _EVAL + ["--episodes", "0"], _EVAL + ["--worlds", "0"], _EVAL + ["--max-steps", "-5"], _EVAL + ["--seed", "1.5"],
    _EVAL + ["--uavs", "300"],
    ["bench", "actor", "--calls", "0"], ["bench", "world", "--seconds", "nan"], ["bench", "train", "--torch-threads", "0"],
    ["bench", "bogus"], ["bench", "train", "--update-procs", "0"],
    _TRAIN + ["--steps", "0"], _TRAIN + ["--worlds", "0"], _TRAIN + ["--heads", "0"], _TRAIN + ["--threads", "-1"],
    _TRAIN + ["--seed", "x"], _TRAIN + ["--uavs", "1e9"],
    _DISTILL + ["--hidden", "0"], _DISTILL + ["--rounds", "0"], _DISTILL + ["--steps", "-1"], _DISTILL + ["--layers", "inf"],
    ["export", "--policy", "p.pt"], ["inspect"], ["inspect", "missing.onnx"],
    ["parity", "--policy", "p", "--onnx", "o", "--episodes", "-1"],
    ["parity", "--policy", "p", "--onnx", "o", "--observations", "0"],
    ["bridge", "--vehicle", "0"], ["bridge", "--vehicle", "300"], _BRIDGE + ["--zenoh-port", "70000"],
    _BRIDGE + ["--setpoint-rate", "5"], _BRIDGE + ["--setpoint-rate", "nan"], _BRIDGE + ["--duration", "-1"],
    _BRIDGE + ["--origin-ned", "0", "nan", "0"],
    _FLY + ["--duration", "nan"], _FLY + ["--duration", "-1"], _FLY + ["--zenoh-port", "70000"], _FLY + ["--zenoh-port", "0"],
    _FLY + ["--rate", "0"], _FLY + ["--rate", "1000"], _FLY + ["--round-timeout", "inf"], _FLY + ["--mission-wait", "-1"],
    _FLY + ["--vehicle", "1"], ["fly", "--onnx", "m", "--mission", "m", "--vehicle", "0"],
    ["fly", "--onnx", "m", "--mission", "m"],
    ["vehicles", "--obstacles", "100000"], ["vehicles", "--episodes", "0"], ["vehicles", "--position-rate", "0"],
    ["vehicles", "--duration", "inf"], ["vehicles", "--seed", "-3"], ["vehicles", "--uavs", "0"],
    ["sil", "--episodes", "0"], ["sil", "--seed", "-1"], ["sil", "--uavs", "0"], ["sil", "--obstacles", "5000"],
    ["sil", "--policy", "missing.onnx"], ["gate", "--bogus"], ["replicate", "--bogus"], ["curves", "--out", "c.png"],
    ["curves", "nowhere", "--out", "c.png"],
    ["table", "--out", "t.md"], ["table", "--runs", "nowhere", "--out", "t.md"],
    ["keys", "init", "k", "--vehicles", "0-3"], ["keys", "init", "k", "--days", "0"], ["keys", "bogus"],
    ["router", "--duration", "nan"],
    ["bridge", "--vehicles", "0-3"], ["bridge", "--vehicles", "1-3", "--mavlink-port-base", "70000"],
    ["bench", "e2e", "--uavs", "0"], ["bench", "e2e", "--episodes", "0"], ["bench", "e2e", "--rate", "nan"],
    ["compare", "--bogus"], ["runs", "--bogus"],
]  # fmt: skip


def test_out_of_range_flags_of_every_subcommand_are_one_line_and_exit_2(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing a refused command might write lands in the repository
    commands = set()
    for argv in BAD_FLAGS:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip() and "pybullet build time" not in line]
        assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in err, (argv, err)
        commands.add(argv[0])
    from swarmnav.cli import build_parser

    subcommands = set(build_parser()._subparsers._group_actions[0].choices)
    assert commands == subcommands, subcommands - commands
    print(f"\nbad command lines: {len(BAD_FLAGS)} tried over {len(commands)} subcommands, each one line and exit 2")


def test_bad_limits_files_are_refused_in_one_line(tmp_path, capsys):
    mission = tmp_path / "mission.json"
    write_mission(base_mission(), mission)
    model = write_linear_actor(tmp_path / "m.onnx")
    for text in ('{"a_max_mps2": NaN}', '{"v_max_mps": -1}', '{"geofence_min_m": [6, 0, 0]}', "[]", "{", '{"x": 1}',
                 '{"offboard_loss_action": "fly away"}', '{"a_max_axis_mps2": [2, 2]}'):  # fmt: skip
        (tmp_path / "limits.json").write_text(text)
        argv = ["fly", "--onnx", str(model), "--mission", str(mission), "--swarm", "--limits", str(tmp_path / "limits.json")]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert one_line(err) and "limits.json" in err, err
    # limits the model exceeds: fly and sil refuse before anything starts; the limits a file sets reach the runtime
    (tmp_path / "limits.json").write_text('{"a_max_axis_mps2": [1.0, 1.0, 1.0]}')
    for argv in (["fly", "--onnx", str(model), "--mission", str(mission), "--swarm"],
                 ["sil", "--policy", str(model), "--episodes", "1"]):  # fmt: skip
        assert main([*argv, "--limits", str(tmp_path / "limits.json")]) == 2
        err = capsys.readouterr().err
        assert one_line(err) and "the vehicle's x limit is 1" in err, err


@pytest.mark.parametrize("argv", [
    ["fly", "--onnx", "m.onnx", "--mission", "m.json", "--swarm", "--duration", "nan"],
    ["fly", "--onnx", "m.onnx", "--mission", "m.json", "--swarm", "--zenoh-port", "70000"],
    ["fly", "--onnx", "m.onnx", "--mission", "m.json", "--swarm", "--duration", "-1"],
    ["vehicles", "--obstacles", "100000"], ["eval", "--policy", "scripted:goto", "--episodes", "0"],
    ["eval", "--policy", "scripted:goto", "--worlds", "0"],
])  # fmt: skip
def test_the_issues_command_lines_fail_at_once_in_one_line(argv):
    """The command lines of issue 23, as a user runs them: each once ran forever, hung, crashed or exited 0."""
    proc = subprocess.run([sys.executable, "-m", "swarmnav.cli", *argv], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and one_line(proc.stderr), proc.stderr
    assert "out of range" in proc.stderr or "not a finite number" in proc.stderr


# -- the runtime process: mission updates and the current mission over real Zenoh -----------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout_s: float, step_s: float = 0.01) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(step_s)
    return bool(predicate())


@contextlib.contextmanager
def runtime_in_thread(model, mission_file, **kwargs):
    """A FlyProcess (the `swarmnav fly` process's loop) on a private Zenoh port, and a peer session beside it with
    every setpoint recorded (arrival time, setpoint) and the runtime's mission acknowledgements."""
    from swarmnav.runtime.fly import FlyProcess
    from swarmnav.runtime.zenoh_session import open_session

    port = free_port()
    peer = open_session(port=port)  # the peer holds the hub: the runtime joins it
    got, acks = [], []
    swarm = json.loads(Path(mission_file).read_text())["swarm"]
    on_setpoint = lambda s: got.append((time.monotonic(), decode_setpoint(s.payload.to_bytes())))  # noqa: E731
    on_ack = lambda s: acks.append(json.loads(s.payload.to_bytes()))  # noqa: E731
    subs = [peer.declare_subscriber(key(swarm, "*", "setpoint"), on_setpoint),
            peer.declare_subscriber(mission_ack_key(swarm, "swarm"), on_ack)]  # fmt: skip
    started = []

    def make():
        proc = FlyProcess(model, mission_file, zenoh_port=port, **kwargs)
        started.append(proc)
        threading.Thread(target=proc.run, kwargs={"duration_s": 30}, daemon=True).start()
        return proc

    try:
        yield make, peer, got, acks
    finally:
        for proc in started:
            proc.stop()
            proc.close()
        for sub in subs:
            sub.undeclare()
        peer.close()


def publish_states(peer, mission: dict, stop: threading.Event, t_boot_ms: list[int]) -> threading.Thread:
    """Every vehicle of ``mission`` reporting its start at 20 Hz (armed, in the air) until ``stop``."""

    def loop():
        pubs = {v["id"]: peer.declare_publisher(key(mission["swarm"], v["id"], "telemetry")) for v in mission["vehicles"]}
        while not stop.is_set():
            t_boot_ms[0] += 50
            for v in mission["vehicles"]:
                t = Telemetry(v["id"], 1, time.time_ns(), t_boot_ms[0], tuple(v["start"]), (0.0, 0.0, 0.0), armed=True,
                              landed_state=IN_AIR)  # fmt: skip
                pubs[v["id"]].put(encode_telemetry(t))
            time.sleep(0.05)
        for pub in pubs.values():
            pub.undeclare()

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    return thread


def test_hostile_mission_updates_are_rejected_whole_counted_and_never_widen_the_fence(tmp_path):
    model = write_linear_actor(tmp_path / "m.onnx", scale=0.1)
    mission_file = tmp_path / "mission.json"
    write_mission(base_mission(), mission_file)
    bad = [(what, data) for what, data, expect in hostile_missions() if expect is not None]
    bad += [("another swarm's mission", {**base_mission(), "swarm": "other"})]
    with runtime_in_thread(model, mission_file, mission_wait_s=0.0) as (make, peer, got, acks):
        proc = make()
        assert wait_for(lambda: acks, 10.0)  # flying the file's mission (no store answered)
        flying, fence = proc.core.mission, proc.core.fence
        for _, data in bad:
            payload = data if isinstance(data, bytes) else json.dumps(data, allow_nan=True).encode()
            peer.put(mission_key("t"), payload)
        assert wait_for(lambda: proc.counters().get("missions_rejected", 0) == len(bad), 20.0), proc.counters()
        assert proc.core.mission is flying and all(np.array_equal(a, b) for a, b in zip(proc.core.fence, fence))
        good = base_mission(seed=4)
        peer.put(mission_key("t"), json.dumps(good))
        assert wait_for(lambda: acks and acks[-1] == good["scenario"], 10.0)
        assert proc.core.mission.scenario == good["scenario"] and proc.counters()["missions_rejected"] == len(bad)
    print(f"\nhostile mission updates: {len(bad)} published, {len(bad)} rejected and counted, the fence unchanged")


def test_a_starting_runtime_flies_the_current_mission_and_sends_nothing_before_it(tmp_path):
    """A runtime (re)started mid-flight asks the swarm's mission store for the current mission and flies it, not the
    stale file it was given; with a store that has none yet it sends nothing until a mission comes."""
    from swarmnav.runtime.mission_store import MissionStore

    model = write_linear_actor(tmp_path / "m.onnx", scale=0.1)
    stale, current = base_mission(seed=3), base_mission(seed=5)
    mission_file = tmp_path / "stale.json"
    write_mission(stale, mission_file)
    with runtime_in_thread(model, mission_file, mission_wait_s=5.0) as (make, peer, got, acks):
        store = MissionStore(peer, "t")
        stop, clock = threading.Event(), [0]
        states = publish_states(peer, current, stop, clock)
        try:
            # the store is empty: the runtime waits (up to its 5 s) and sends nothing meanwhile
            proc = make()
            time.sleep(1.0)
            assert got == [] and acks == [] and proc.counters().get("ticks_awaiting_mission", 0) > 0
            store.publish(json.dumps(current))  # the mission source speaks: the update reaches the runtime
            assert wait_for(lambda: got, 5.0)
            assert acks[0] == current["scenario"] and proc.core.mission.scenario == current["scenario"]
            # a second runtime started now gets the current mission from the store before its first setpoint
            proc.stop()
            proc.close()
            n = len(got)
            second = make()
            assert wait_for(lambda: len(got) > n, 10.0)
            assert second.core.mission.scenario == current["scenario"] and acks[-1] == current["scenario"]
            assert store.queries_answered >= 1
        finally:
            stop.set()
            states.join(timeout=2)
            store.close()


# -- the flight stack as processes: the runtime killed and restarted -------------------------------------------------
class MavlinkTap:
    """A UDP relay between each simulated vehicle and its bridge that decodes what reaches the vehicle: every
    SET_POSITION_TARGET_LOCAL_NED the vehicles receive passes through here (the last hop, seen from the vehicle)."""

    def __init__(self, n: int, vehicle_base: int, bridge_base: int) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        from swarmnav.sim_hil.sil import _free_udp_block

        self.base = _free_udp_block(n)
        self.socks = []
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", self.base + i))
            self.socks.append(s)
        self.vehicle = [("127.0.0.1", vehicle_base + i) for i in range(n)]
        self.bridge = [("127.0.0.1", bridge_base + i) for i in range(n)]
        self.parsers = [mavlink.MAVLink(None) for _ in range(n)]
        for p in self.parsers:
            p.robust_parsing = True
        self.setpoints = 0
        self.max_axis_mps2 = 0.0
        self.max_norm_mps2 = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._relay, daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        by_fd = {s.fileno(): i for i, s in enumerate(self.socks)}
        while not self._stop.is_set():
            ready, _, _ = select.select(self.socks, [], [], 0.1)
            for s in ready:
                i = by_fd[s.fileno()]
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue
                if addr == self.vehicle[i]:
                    s.sendto(data, self.bridge[i])
                    continue
                s.sendto(data, self.vehicle[i])
                for msg in self.parsers[i].parse_buffer(data) or []:
                    if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                        a = np.array([msg.afx, msg.afy, msg.afz], dtype=np.float64)
                        self.setpoints += 1
                        self.max_axis_mps2 = max(self.max_axis_mps2, float(np.abs(a).max()))
                        self.max_norm_mps2 = max(self.max_norm_mps2, float(np.linalg.norm(a)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for s in self.socks:
            s.close()


@pytest.mark.slow
def test_the_runtime_killed_and_restarted_holds_then_flies_again_within_the_limits(tmp_path):
    """Three simulated vehicles, three bridges and a runtime flying a model whose every output is 50 times too large
    (honest metadata): no setpoint beyond the limits reaches a vehicle. The runtime is killed (SIGKILL): every vehicle
    is in HOLD within 1.0 s. Started again with a stale mission file, it flies the swarm's current mission from the
    store, and every vehicle is in OFFBOARD within 2 s of its first setpoint. SIGTERM then ends it with exit 143."""
    from swarmnav.runtime.mission_store import MissionStore
    from swarmnav.runtime.zenoh_session import open_session
    from swarmnav.sim_hil.sil import _free_port, _free_udp_block
    from swarmnav.sim_hil.vehicles import SimulatedSwarm

    n = 3
    config = scenario_config("easy", uavs=n, obstacles=0)
    port = _free_port()
    session = open_session(port=port)  # the test holds the hub and the mission store, as the SIL harness does
    store = MissionStore(session, "rig")
    got: list[float] = []
    sub = session.declare_subscriber(key("rig", "*", "setpoint"), lambda s: got.append(time.monotonic()))
    acks: list[dict] = []
    ack_sub = session.declare_subscriber(mission_ack_key("rig", "swarm"), lambda s: acks.append(json.loads(s.payload.to_bytes())))
    vehicle_base, bridge_base = _free_udp_block(n), _free_udp_block(n)
    tap = MavlinkTap(n, vehicle_base, bridge_base)
    swarm = SimulatedSwarm(config, seed=21, clock="realtime", vehicle_port_base=vehicle_base, gcs_port_base=tap.base,
                           swarm="rig", on_episode_start=lambda start: store.publish(json.dumps(start.mission)))  # fmt: skip
    model = write_linear_actor(tmp_path / "x50.onnx", scale=50.0)
    stale = generate_scenario(config, 999)
    mission_file = tmp_path / "stale.json"
    write_mission(make_mission(stale.starts, stale.targets, stale.obstacles, swarm="rig", scenario={"stale": True}), mission_file)
    cli = [sys.executable, "-m", "swarmnav.cli"]
    # the shield off: the runtime's clamp and the bridges' envelope are what this test holds to the limits
    fly = cli + ["fly", "--onnx", str(model), "--mission", str(mission_file), "--swarm", "--zenoh-port", str(port),
                 "--shield", "off"]  # fmt: skip
    procs: dict[str, subprocess.Popen] = {}
    logs = {}

    def start(name: str, argv: list[str]) -> subprocess.Popen:
        logs[name] = (tmp_path / f"{name}.log").open("w")
        procs[name] = subprocess.Popen(argv, stdout=logs[name], stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        return procs[name]

    def all_in(mode: str, timeout_s: float) -> float:
        assert wait_for(lambda: all(s.mode == mode for s in swarm.vehicle_status()), timeout_s, 0.005), swarm.vehicle_status()
        return time.monotonic()

    def current_scenario() -> dict:
        return json.loads(store.latest)["scenario"]

    try:
        for i in range(n):
            start(f"bridge{i + 1}", cli + ["bridge", "--vehicle", str(i + 1), "--swarm", "rig", "--mavlink",
                                           f"udpin:127.0.0.1:{bridge_base + i}", "--zenoh-port", str(port)])  # fmt: skip
        swarm.start()  # publishes episode 0's mission to the store
        start("runtime", fly)
        all_in("OFFBOARD", 60)
        assert wait_for(lambda: acks and acks[-1] == current_scenario(), 10.0), acks
        time.sleep(1.0)  # flying, every setpoint clamped
        assert np.linalg.norm(swarm.velocities(), axis=-1).max() > 0.2
        procs["runtime"].kill()
        t_kill = time.monotonic()
        hold_s = all_in("HOLD", 5) - t_kill
        n_before, acks_before = len(got), len(acks)
        start("runtime", fly)  # a stale mission file: the store has the current mission
        assert wait_for(lambda: len(got) > n_before, 30.0)
        t_return = got[n_before]
        back_s = all_in("OFFBOARD", 10) - t_return
        assert len(acks) > acks_before and acks[acks_before] == current_scenario() and acks[acks_before] != {"stale": True}
        time.sleep(0.5)
        procs["runtime"].send_signal(signal.SIGTERM)
        assert procs["runtime"].wait(timeout=15) == 128 + signal.SIGTERM
        log = (tmp_path / "runtime.log").read_text()
        assert "runtime counters" in log and "Traceback" not in log
        counters = json.loads(log[log.rindex("runtime counters: ") + len("runtime counters: ") :].splitlines()[0])
        print(f"\nkill and restart: HOLD {hold_s:.3f} s after the kill, OFFBOARD {back_s:.3f} s after the return; "
              f"{tap.setpoints} setpoints at the vehicles, largest {tap.max_axis_mps2:.4f} m/s^2 on an axis, "
              f"{tap.max_norm_mps2:.4f} in norm; the runtime clamped {counters['clamped']}")  # fmt: skip
        assert hold_s <= 1.0
        assert back_s <= 2.0
        assert tap.setpoints > 100 and counters["clamped"] > 0
        assert tap.max_axis_mps2 <= max(LIMITS.a_max_axis_mps2) * (1 + 1e-6)
        assert tap.max_norm_mps2 <= LIMITS.a_max_mps2 * (1 + 1e-6)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs.values():
            f.close()
        swarm.close()
        tap.close()
        sub.undeclare()
        ack_sub.undeclare()
        store.close()
        session.close()


# -- `swarmnav sil` stopped by SIGINT and SIGTERM --------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_sil_keeps_every_finished_episode_and_leaves_no_process(tmp_path, signum):
    import psutil

    model = write_linear_actor(tmp_path / "m.onnx", scale=0.5)
    out = tmp_path / "sil.json"
    argv = [sys.executable, "-m", "swarmnav.cli", "sil", "--policy", str(model), "--scenario", "easy", "--uavs", "2",
            "--episodes", "500", "--seed", "7", "--quiet", "--json", str(out)]  # fmt: skip
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:

        def finished() -> int:
            try:
                return len(json.loads(out.read_text())["per_episode"])
            except (OSError, ValueError, KeyError):
                return 0

        assert wait_for(lambda: finished() >= 1 or proc.poll() is not None, 120.0, 0.1)
        assert proc.poll() is None, proc.communicate()
        children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= 4  # the vehicles, two bridges, the runtime
        proc.send_signal(signum)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signum, stderr
    assert "Traceback" not in stderr and f"stopped by {signal.Signals(signum).name}" in stderr
    data = json.loads(out.read_text())
    seeds = [e["seed"] for e in data["per_episode"]]
    assert data["interrupted"] is True and data["episodes"] == len(seeds) >= 1
    assert seeds == list(range(7, 7 + len(seeds)))  # every finished episode, none skipped
    gone, alive = psutil.wait_procs(children, timeout=10)
    assert not alive, alive
    print(f"\nsil stopped by {signal.Signals(signum).name}: exit {proc.returncode}, {len(seeds)} finished episodes kept, "
          f"{len(children)} child processes, none left")  # fmt: skip
