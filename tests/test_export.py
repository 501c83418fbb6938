"""Export: one ONNX file that carries its contract, refuses bad input, and agrees with torch."""

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from conftest import make_fresh_actor

from swarmnav.cli import main
from swarmnav.export.parity import closed_loop_parity, open_loop_parity
from swarmnav.runtime.actor import INPUT_NAMES, OnnxActor, OnnxPolicy
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import GRAPH_SCHEMA_VERSION
from swarmnav.sim_hil.scenario import EVALUATION_SEED_START, scenario_config
from swarmnav.sim_hil.sil import DEFAULT_POLICY
from swarmnav.sim_hil.world import BatchedWorld
from swarmnav.train.checkpoint import load_actor
from swarmnav.train.networks import GraphActor


@pytest.fixture(scope="module")
def fresh_actor(tmp_path_factory):
    """A freshly initialised actor (with a non-trivial mean, so parity is not trivially zero)."""
    return make_fresh_actor(tmp_path_factory.mktemp("fresh"), seed=0, evaluation={"success_rate": 1.5})


def test_export_is_a_checked_self_contained_model_with_its_contract(fresh_actor):
    _, path = fresh_actor
    model = onnx.load(path)
    onnx.checker.check_model(model, full_check=True)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    assert [i.name for i in model.graph.input] == ["self_features", "node_features", "edge_features", "mask"]
    assert [o.name for o in model.graph.output] == ["acceleration"]
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param  # the agents dimension is dynamic
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["observation_schema"] == GRAPH_SCHEMA_VERSION and meta["k"] == "24"
    for key in ("sensor_range_m", "a_max_mps2", "dt_s", "node_features", "algorithm", "source_sha256", "evaluation"):
        assert key in meta
    assert json.loads(meta["evaluation"]) == {"success_rate": 1.5}
    assert json.loads(meta["node_features"])[9] == "distance"


def test_onnx_runs_any_batch_and_clamps_to_a_max(fresh_actor):
    _, path = fresh_actor
    actor = OnnxActor(path)
    for batch in (1, 5, 13):
        x = {"self_features": np.random.randn(batch, 6).astype(np.float32),
             "node_features": np.random.randn(batch, 24, 14).astype(np.float32),
             "edge_features": np.random.randn(batch, 24, 7).astype(np.float32),
             "mask": np.random.rand(batch, 24) > 0.5}  # fmt: skip
        out = actor.run(x)
        assert out.shape == (batch, 3) and np.all(np.abs(out) <= actor.a_max_mps2)


def test_open_loop_parity_on_a_fresh_actor(fresh_actor):
    pt, path = fresh_actor
    report = open_loop_parity(pt, path, observations=3000)
    assert report["observations"] >= 3000
    assert report["max_abs_diff"] <= 1e-5 and report["edge_case_max_abs_diff"] <= 1e-5


def test_closed_loop_parity_on_a_fresh_actor(fresh_actor):
    pt, path = fresh_actor
    report = closed_loop_parity(pt, path, episodes=8)
    for r in report.values():
        assert r["differing_episodes"] == 0
        assert r["torch_success_rate"] == r["onnx_success_rate"]


SHIPPED_ONNX = DEFAULT_POLICY  # the file that `swarmnav sil` and the runtime fly by default


@pytest.mark.skipif(not SHIPPED_ONNX.exists(), reason="no shipped policy yet")
def test_the_shipped_onnx_is_the_export_of_the_checkpoint_beside_it_and_agrees_with_it():
    metadata = OnnxActor(SHIPPED_ONNX).metadata
    source = SHIPPED_ONNX.parent / metadata["source_checkpoint"]  # the teacher itself, or a student distilled from it
    assert metadata["source_sha256"] == hashlib.sha256(source.read_bytes()).hexdigest()
    if metadata["distilled_from_sha256"]:
        teacher = SHIPPED_ONNX.parent / "actor.pt"
        assert metadata["distilled_from_sha256"] == hashlib.sha256(teacher.read_bytes()).hexdigest()
    report = open_loop_parity(source, SHIPPED_ONNX, observations=1500)
    # float32 floor: torch and onnxruntime each differ from the float64 result by about 1e-5 m/s^2 (docs/EXPORT.md)
    assert report["max_abs_diff"] <= 3e-5 and report["mean_abs_diff"] <= 3e-6
    for r in closed_loop_parity(source, SHIPPED_ONNX, episodes=4).values():
        assert r["differing_episodes"] == 0


def test_eval_of_the_onnx_file_equals_eval_of_the_checkpoint(fresh_actor, tmp_path):
    pt, path = fresh_actor
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    for policy, out in ((pt, a), (path, b)):
        main(["eval", "--policy", str(policy), "--scenario", "medium", "--episodes", "6", "--json", str(out), "--quiet"])
    ra, rb = json.loads(a.read_text()), json.loads(b.read_text())
    assert ra["success_rate"] == rb["success_rate"] and ra["collision_rate"] == rb["collision_rate"]


def run_cli(*argv):
    proc = subprocess.run([sys.executable, "-m", "swarmnav.cli", *argv], capture_output=True, text=True)
    lines = [line for line in proc.stderr.splitlines() if line.strip() and "pybullet build time" not in line]
    return proc.returncode, lines, proc.stdout


def test_inspect_prints_the_metadata(fresh_actor):
    _, path = fresh_actor
    rc, _, out = run_cli("inspect", str(path))
    assert rc == 0 and "observation_schema: swarmnav.graph/1" in out and "k: 24" in out


def test_bad_input_gets_one_line_and_a_nonzero_exit(fresh_actor, tmp_path):
    pt, path = fresh_actor
    truncated = tmp_path / "truncated.onnx"
    truncated.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a model at all")
    not_actor = tmp_path / "not_actor.pt"
    torch.save({"weights": torch.zeros(3)}, not_actor)
    old = tmp_path / "old.pt"
    payload = torch.load(pt, weights_only=False)
    payload["schema"] = "swarmnav.graph/0"
    torch.save(payload, old)
    cases = [
        (("inspect", str(truncated)), "not a loadable ONNX model"),
        (("inspect", str(garbage)), "not a loadable ONNX model"),
        (("parity", "--policy", str(pt), "--onnx", str(truncated)), "not a loadable ONNX model"),
        (("export", "--policy", str(not_actor), "--out", str(tmp_path / "x.onnx")), "not a swarmnav actor"),
        (("export", "--policy", str(old), "--out", str(tmp_path / "y.onnx")), "schema"),
        (("export", "--policy", str(path), "--out", str(tmp_path / "z.onnx")), "is an ONNX file"),
    ]
    for argv, message in cases:
        rc, lines, _ = run_cli(*argv)
        assert rc == 2, argv
        assert len(lines) == 1 and message in lines[0], (argv, lines)


# a run that observed the stall memory (docs/TRAINING.md)
STALL_CHECKPOINT = Path(__file__).resolve().parents[1] / "policies/training/ft13-stall/checkpoint.pt"


def test_a_model_trained_with_the_stall_memory_is_refused_in_one_line_naming_the_file(fresh_actor, tmp_path):
    """The stall memory (a 7th self feature) left swarmnav: its training checkpoint, an actor file and an ONNX
    export that observe it are each refused in one line that names the file and why, at every command."""
    from onnx_models import METADATA, write_linear_actor

    pt, _ = fresh_actor
    actor_file = tmp_path / "stall-actor.pt"
    payload = torch.load(pt, weights_only=False)  # as the builds with the stall memory wrote one: 7 self inputs
    payload["world"]["stall_horizon_s"] = 1.0
    payload["actor"]["encoder.embed.weight"] = torch.zeros(64, 7)
    torch.save(payload, actor_file)
    exported = write_linear_actor(tmp_path / "stall.onnx", self_dim=7, metadata={
        "self_features": json.dumps([*json.loads(METADATA["self_features"]), "stall"]), "stall_horizon_s": "1.0",
        "stall_progress_m": "0.05", "stall_arrived_m": "0.1"})  # fmt: skip
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(STALL_CHECKPOINT.read_bytes())
    cases = [
        (("export", "--policy", str(STALL_CHECKPOINT), "--out", str(tmp_path / "a.onnx")), STALL_CHECKPOINT),
        (("export", "--policy", str(actor_file), "--out", str(tmp_path / "b.onnx")), actor_file),
        (("eval", "--policy", str(actor_file), "--episodes", "1", "--quiet"), actor_file),
        (("eval", "--policy", str(exported), "--episodes", "1", "--quiet"), exported),
        (("train", "--resume", "--out", str(run), "--quiet"), run / "checkpoint.pt"),
        (("train", "--init-from", str(STALL_CHECKPOINT), "--out", str(tmp_path / "ft"), "--quiet"), STALL_CHECKPOINT),
    ]
    for argv, path in cases:
        rc, lines, _ = run_cli(*argv)
        assert rc == 2 and len(lines) == 1, (argv, lines)
        assert f"error: {path}: " in lines[0] and "stall memory" in lines[0], (argv, lines)
    with pytest.raises(SwarmnavError, match="stall memory"):
        load_actor(STALL_CHECKPOINT)


def test_runtime_refuses_models_of_another_contract(fresh_actor, tmp_path):
    _, path = fresh_actor
    model = onnx.load(path)
    for key, value, message in (
        ("observation_schema", "swarmnav.graph/0", "schema"), ("k", "16", "K=16"),
        ("self_features", json.dumps(["target_dx", "vx"]), "self features .* are not built by this runtime"),
        ("self_features", json.dumps(["target_dx", "target_dy", "target_dz", "vx", "vy", "vz", "stall"]),
         "observes the stall memory"),
    ):  # fmt: skip
        m = onnx.load(path)
        for p in m.metadata_props:
            if p.key == key:
                p.value = value
        bad = tmp_path / f"bad_{key}.onnx"
        onnx.save(m, bad)
        with pytest.raises(SwarmnavError, match=message):
            OnnxActor(bad)
    del model.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(model, bare)
    with pytest.raises(SwarmnavError, match="metadata lacks"):
        OnnxPolicy(bare)


def test_distillation_fits_the_teacher_and_records_its_rounds(fresh_actor, tmp_path, capsys):
    teacher_pt, _ = fresh_actor
    student_pt = tmp_path / "student.pt"
    assert main(["distill", "--teacher", str(teacher_pt), "--out", str(student_pt), "--hidden-dim", "16",
                 "--steps", "4800", "--rounds", "2"]) == 0  # fmt: skip
    log = capsys.readouterr().out
    assert "round 1/2" in log and "round 2/2" in log
    student, meta = load_actor(student_pt)
    teacher, _ = load_actor(teacher_pt)
    assert meta["distill_rounds"] == 2 and meta["hidden_dim"] == 16
    assert meta["distill_epochs"] == 2 * 4 and meta["distill_lr"] == [2e-3, 2e-3]
    assert meta["teacher_sha256"] == hashlib.sha256(teacher_pt.read_bytes()).hexdigest()
    assert meta["parameters"] < meta["teacher_parameters"]
    # on observations it never saw (held-out scenario seeds), the student is much closer to the teacher than
    # the same network freshly initialised
    world = BatchedWorld(scenario_config("hard"), 4, k=int(meta["k"]), seed_source=lambda w: EVALUATION_SEED_START + w)
    try:
        inputs = world.reset([EVALUATION_SEED_START + w for w in range(4)]).as_inputs()
    finally:
        world.close()
    obs = tuple(torch.from_numpy(inputs[n]) for n in INPUT_NAMES)
    torch.manual_seed(0)
    untrained = GraphActor(16, 2)
    with torch.no_grad():
        target = torch.tanh(teacher(*obs))
        fitted = torch.nn.functional.mse_loss(torch.tanh(student(*obs)), target).item()
        fresh = torch.nn.functional.mse_loss(torch.tanh(untrained(*obs)), target).item()
    assert fitted < 0.5 * fresh


def test_a_student_started_from_the_teacher_learns_only_where_the_shield_changed_its_action(fresh_actor, tmp_path, capsys):
    """--student-init teacher: the student starts as the teacher. Taught by the teacher itself it has nothing to learn
    (every label is its own action, the loss and its gradients 0); taught by the shielded teacher (--shield cbf) it
    learns the shield's corrections, which the log counts."""
    teacher_pt, _ = fresh_actor
    teacher, _ = load_actor(teacher_pt)
    common = ["--teacher", str(teacher_pt), "--hidden-dim", "64", "--student-init", "teacher", "--steps", "4800",
              "--rounds", "2"]  # fmt: skip
    assert main(["distill", *common, "--out", str(tmp_path / "plain.pt")]) == 0
    assert "shield" not in capsys.readouterr().out
    plain, meta = load_actor(tmp_path / "plain.pt")
    assert meta["distill_shield"] == "off" and meta["distill_student_init"] == "teacher"
    for name, value in teacher.state_dict().items():
        assert torch.equal(plain.state_dict()[name], value), name
    assert main(["distill", *common, "--shield", "cbf", "--out", str(tmp_path / "shielded.pt")]) == 0
    changed = [int(line.split("the shield changed ")[1].split(" ")[0].replace(",", ""))
               for line in capsys.readouterr().out.splitlines() if "the shield changed" in line]  # fmt: skip
    assert len(changed) == 2 and 0 < changed[0] <= changed[1]
    shielded, meta = load_actor(tmp_path / "shielded.pt")
    assert meta["distill_shield"] == "cbf"
    assert any(not torch.equal(shielded.state_dict()[n], v) for n, v in teacher.state_dict().items())


def test_a_student_started_from_the_teacher_must_have_its_shape(fresh_actor, tmp_path, capsys):
    teacher_pt, _ = fresh_actor
    # the student's default width is 20, the teacher's 64
    assert main(["distill", "--teacher", str(teacher_pt), "--out", str(tmp_path / "s.pt"), "--student-init", "teacher",
                 "--steps", "4800", "--rounds", "2"]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert "must have the teacher's shape (--hidden-dim 64" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "s.pt").exists()


@pytest.mark.parametrize(("steps", "rounds", "message"), [("960", "0", "--rounds: 0 is out of range"),
                                                          ("40", "2", "cannot fill 2 rounds")])  # fmt: skip
def test_distillation_refuses_impossible_settings_in_one_line(fresh_actor, tmp_path, capsys, steps, rounds, message):
    teacher_pt, _ = fresh_actor
    assert main(["distill", "--teacher", str(teacher_pt), "--out", str(tmp_path / "s.pt"), "--steps", steps,
                 "--rounds", rounds]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "s.pt").exists()
