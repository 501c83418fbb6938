"""The command line: scripted evaluation with the paper's metrics, the world drawing, clear errors."""

import json
import subprocess
import sys

import pytest

from swarmnav.cli import main


def test_eval_scripted_writes_the_metrics_json(tmp_path, capsys):
    out = tmp_path / "goto.json"
    rc = main(["eval", "--policy", "scripted:goto", "--scenario", "easy", "--episodes", "6", "--seed", "0",
               "--json", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    data = json.loads(out.read_text())
    for key in (
        "success_rate",
        "collision_rate",
        "collision_frequency",
        "average_return",
        "episodes",
        "scenario",
        "seed",
    ):
        assert key in data
    assert data["episodes"] == 6 and data["scenario"] == "easy" and data["seed"] == 0
    assert 0 <= data["success_rate"] <= 100 and 0 <= data["collision_rate"] <= 100
    assert [e["seed"] for e in data["per_episode"]] == list(range(6))
    assert "success rate" in capsys.readouterr().out


def test_eval_is_deterministic_and_independent_of_the_batch(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    common = [
        "eval",
        "--policy",
        "scripted:apf",
        "--scenario",
        "hard",
        "--episodes",
        "5",
        "--seed",
        "1000000",
        "--quiet",
    ]
    main(common + ["--worlds", "5", "--json", str(a)])
    main(common + ["--worlds", "2", "--json", str(b)])
    ea, eb = json.loads(a.read_text())["per_episode"], json.loads(b.read_text())["per_episode"]
    for x, y in zip(ea, eb, strict=True):
        assert (x["seed"], x["arrived"], x["collisions"], x["steps"]) == (
            y["seed"],
            y["arrived"],
            y["collisions"],
            y["steps"],
        )
        # numpy's SIMD paths round differently for other array shapes: equal to ~1e-12, not bitwise
        assert x["returns"] == pytest.approx(y["returns"], rel=1e-9)


def test_sampled_actions_are_the_training_draws_seeded_and_recorded(tmp_path):
    """--actions sample: the same seed gives the same episodes, another seed other ones, and neither is the mean's;
    the JSON says how the actions were taken (a mean evaluation's JSON has no such key: the default)."""
    from swarmnav.policies import shipped_policy

    teacher = str(shipped_policy(name="actor.pt"))
    runs = {}
    for name, extra in (("mean", []), ("s1", ["--actions", "sample"]), ("s1b", ["--actions", "sample"]),
                        ("s2", ["--actions", "sample", "--seed", "1000001"])):  # fmt: skip
        out = tmp_path / f"{name}.json"
        main(["eval", "--policy", teacher, "--scenario", "easy", "--episodes", "4", "--worlds", "4", "--quiet",
              "--json", str(out), *extra])  # fmt: skip
        runs[name] = json.loads(out.read_text())
    returns = {name: [e["returns"] for e in r["per_episode"]] for name, r in runs.items()}
    assert returns["s1"] == returns["s1b"]  # the same draws
    assert returns["s1"] != returns["mean"]  # draws, not the mean
    assert returns["s1"][1:] != returns["s2"][:-1]  # seed 1,000,001's episodes 0-2 are seed 1,000,000's 1-3: other draws
    assert runs["s1"]["actions"] == "sample" and runs["s1"]["worlds"] == 4 and "actions" not in runs["mean"]


def test_overrides_reach_the_world(tmp_path):
    out = tmp_path / "o.json"
    main(["eval", "--policy", "scripted:goto", "--uavs", "3", "--obstacles", "4", "--episodes", "2", "--json", str(out),
          "--max-steps", "7", "--quiet"])  # fmt: skip
    data = json.loads(out.read_text())
    assert data["uavs"] == 3 and data["obstacles"] == 4 and data["max_steps"] == 7
    assert all(len(e["arrived"]) == 3 and e["steps"] == 7 for e in data["per_episode"])  # 7 steps: nobody arrives


def test_world_plot_and_mission(tmp_path):
    png, mission = tmp_path / "w.png", tmp_path / "m.json"
    assert main(["world", "--scenario", "hard", "--seed", "3", "--plot", str(png), "--mission-out", str(mission)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    m = json.loads(mission.read_text())
    assert len(m["vehicles"]) == 5 and len(m["obstacles"]) == 45


@pytest.mark.parametrize(
    "argv, message",
    [
        (["world", "--obstacles", "1000"], "too dense"),
        (["eval", "--policy", "scripted:nope", "--episodes", "1"], "unknown scripted controller"),
        (["eval", "--policy", "missing.pt", "--episodes", "1"], "no such policy file"),
        (["eval", "--policy", "scripted:goto", "--actions", "sample"], "--actions sample: only a trained graph actor"),
        (
            ["eval", "--policy", "policies/ec-informappo-crash-ft/teacher.onnx", "--actions", "sample"],
            "--actions sample: only a trained graph actor",
        ),
        (["eval", "--policy", "scripted:goto", "--max-steps", "0"], "argument --max-steps: 0 is out of range"),
        # every config field is its own flag; the old spellings say which flag replaced them
        (["train", "--set", "entropy_coef=0", "--out", "x"], "--set is gone: use --entropy-coef 0"),
        (["train", "--heads", "4", "--out", "x"], "--heads is gone: use --attention-heads"),
        (["train", "--worlds", "8", "--out", "x"], "--worlds is gone: use --n-worlds"),
        (["train", "--threads", "2", "--out", "x"], "--threads is gone: use --torch-threads"),
        (["distill", "--teacher", "t.pt", "--out", "s.pt", "--hidden", "32"], "--hidden is gone: use --hidden-dim"),
        (["distill", "--teacher", "t.pt", "--out", "s.pt", "--layers", "3"], "--layers is gone: use --gnn-layers"),
        (["train", "--entropy-coeff", "0", "--out", "x"], "unrecognized arguments: --entropy-coeff"),
        (["train", "--n-w", "8", "--out", "x"], "unrecognized arguments: --n-w"),  # no abbreviations: one name each
        # bad values, where they enter
        (["train", "--entropy-coef", "lots", "--out", "x"], "argument --entropy-coef: 'lots' is not a number"),
        (["train", "--n-worlds", "0", "--out", "x"], "argument --n-worlds: 0 is out of range"),
        (["train", "--gamma", "1.5", "--out", "x"], "argument --gamma: 1.5 is out of range: give a number from 0 to 1"),
        (["train", "--actor-lr", "nan", "--out", "x"], "not a finite number"),
        (["train", "--collision-model", "bounce", "--out", "x"], "argument --collision-model: invalid choice"),
        (["train", "--device", "gpu", "--out", "x"], "argument --device: 'gpu' does not match auto|cpu|cuda"),
        (["train", "--replay-failed", "1", "--out", "x"], "replay_failed must be in [0, 1)"),
        (["train", "--stall-horizon-s", "2", "--out", "x"], "--stall-horizon-s is gone: the stall memory left swarmnav"),
        (["distill", "--teacher", "t.pt", "--out", "s.pt", "--lr", "-1"], "argument --lr: -1 is out of range"),
        # an option of another algorithm's config
        (["train", "--init-from", "missing.pt", "--out", "x"], "no such file"),
        (["train", "--algo", "rmappo", "--init-from", "missing.pt", "--out", "x"], "--init-from is an option of ec-informappo"),
        (["train", "--algo", "rmatd3", "--compile", "--out", "x"], "--compile is an option of ec-informappo, informappo, not"),
        (["train", "--algo", "rmappo", "--update-procs", "2", "--out", "x"], "--update-procs is an option of ec-informappo"),
        (["train", "--algo", "rmaddpg", "--lr-schedule", "stage", "--out", "x"], "--lr-schedule is an option of"),
        (["train", "--algo", "ec-informappo", "--tau", "0.01", "--out", "x"], "--tau is an option of rmaddpg, rmatd3, not"),
        (["train", "--update-procs", "3", "--out", "x"], "argument --update-procs: invalid choice: 3"),
        (["train", "--algo", "rmaddpg", "--rollout-procs", "2", "--out", "x"], "--rollout-procs is an option of"),
        (["train", "--rollout-procs", "4", "--out", "x"], "argument --rollout-procs: invalid choice: 4"),
        (["train", "--rollout-procs", "2", "--n-worlds", "1", "--out", "x"], "needs n_worlds >= 2"),
        (["bench", "train", "--algo", "rmappo", "--rollout-procs", "2"], "--rollout-procs applies to ec-informappo"),
    ],
)
def test_bad_input_is_one_clear_line_and_exit_2(argv, message):
    proc = subprocess.run([sys.executable, "-m", "swarmnav.cli", *argv], capture_output=True, text=True)
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip() and "pybullet build time" not in line]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in proc.stderr


def test_console_script_is_installed():
    proc = subprocess.run(["swarmnav", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "eval" in proc.stdout


# -- the generated train and distill options -------------------------------------------------------
def _text_of(value) -> list[str]:
    """A value as the command line spells it (a bool is a flag of its own)."""
    return [] if isinstance(value, bool) else [str(value)]


def _another_value(leaf):
    """A valid value of an option other than its default."""
    import typing

    kind = next(k for k in (*typing.get_args(leaf.type), leaf.type) if k is not type(None))
    choices = leaf.meta("choices")
    if choices:
        return next(c for c in choices if c != leaf.default)
    if kind is bool:
        return not leaf.default
    if kind is str:
        return "cpu" if leaf.name == "device" else "some/checkpoint.pt"
    low, high = leaf.meta("low"), leaf.meta("high")
    value = (leaf.default or 0) + 1 if kind is int else (leaf.default or 0.0) / 2 + 0.01
    if high is not None and value > high:
        value = (low + high) / 2 if kind is float else int(low)
    return value


def _flag(leaf, value) -> list[str]:
    from swarmnav.args import flag_of

    if isinstance(value, bool):
        return [flag_of(leaf.name) if value else "--no-" + flag_of(leaf.name)[2:]]
    return [flag_of(leaf.name), *_text_of(value)]


# The shared world config's options that an algorithm cannot honour, refused when its config is made: the
# off-policy trainer draws every scenario fresh.
REFUSED_BY_DESIGN = {(algo, "replay_failed") for algo in ("rmaddpg", "rmatd3")}


def test_every_train_config_field_is_a_flag_of_its_own_name():
    """For every algorithm, each option of its config (its own and its parts') is `--field-name VALUE`, and the parsed
    config holds that value there; nothing else changes."""
    from swarmnav.args import config_values
    from swarmnav.cli import _options_of, build_parser, train_configs
    from swarmnav.runtime.errors import SwarmnavError
    from swarmnav.train.options import build, flat_options, leaf_fields

    parse = build_parser().parse_args
    for algo, cls in train_configs().items():
        default = flat_options(build(cls, algo=algo))
        for name, leaf in leaf_fields(cls).items():
            if name == "algo" or leaf.meta("derived"):  # --algo picks the class; derived fields are the run's own
                continue
            value = _another_value(leaf)
            args = parse(["train", "--algo", algo, *_flag(leaf, value), "--out", "x"])

            assert config_values(args) == {name: value}, (algo, name)
            _options_of(algo, config_values(args))
            if (algo, name) in REFUSED_BY_DESIGN:
                with pytest.raises(SwarmnavError, match=name):
                    build(cls, algo=algo, **config_values(args))
                continue
            config = build(cls, algo=algo, **config_values(args))
            assert flat_options(config) == {**default, name: value}, (algo, name)


def test_every_distill_config_field_is_a_flag_of_its_own_name():
    from swarmnav.args import config_values
    from swarmnav.cli import build_parser
    from swarmnav.export.distill_config import DistillConfig
    from swarmnav.train.options import flat_options, leaf_fields

    parse = build_parser().parse_args
    for name, leaf in leaf_fields(DistillConfig).items():
        value = _another_value(leaf)
        args = parse(["distill", "--teacher", "t.pt", "--out", "s.pt", *_flag(leaf, value)])
        assert flat_options(DistillConfig(**config_values(args))) == {**flat_options(DistillConfig()), name: value}, name


def test_an_option_has_one_meaning_and_one_type_across_the_algorithms():
    from swarmnav.cli import train_configs
    from swarmnav.train.options import leaf_fields

    kinds: dict[str, object] = {}
    for cls in train_configs().values():
        for name, leaf in leaf_fields(cls).items():
            assert kinds.setdefault(name, leaf.type) == leaf.type, name
            assert leaf.meta("help"), f"{name} has no help line"


def test_train_help_shows_each_option_with_its_default():
    proc = subprocess.run([sys.executable, "-m", "swarmnav.cli", "train", "--help"], capture_output=True, text=True)
    text = " ".join(proc.stdout.split())
    assert proc.returncode == 0
    for shown in ("--attention-heads ATTENTION_HEADS", "--n-worlds N_WORLDS", "--torch-threads TORCH_THREADS",
                  "--collision-model {crash,fly-on}", "--compile, --no-compile", "(default: 64; rmaddpg, rmatd3: 16)",
                  "(default: 0.0003)", "rmatd3: one actor (and target) update per policy_delay critic updates"):  # fmt: skip
        assert shown in text, shown
    assert "--heads" not in text and "--set" not in text


def test_a_resumed_run_may_change_only_how_fast_it_goes(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "swarmnav.cli", "train", "--resume", "--out", str(tmp_path)],
                          capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 2 and "nothing to resume" in proc.stderr
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    proc = subprocess.run([sys.executable, "-m", "swarmnav.cli", "train", "--resume", "--out", str(tmp_path)],
                          capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 2 and "not a swarmnav training checkpoint" in proc.stderr and "Traceback" not in proc.stderr
    from swarmnav.cli import build_parser, resume_overrides
    from swarmnav.runtime.errors import SwarmnavError
    from swarmnav.train.baseline_config import RMAPPOConfig
    from swarmnav.train.config import MAPPOConfig
    from swarmnav.train.options import build

    parse = build_parser().parse_args
    run = build(MAPPOConfig, n_worlds=16, entropy_coef=0.0)
    args = parse(["train", "--resume", "--compile", "--torch-threads", "2", "--out", "x"])
    assert resume_overrides(args, run) == {"compile": True, "torch_threads": 2}
    # the start's own command line with --resume appended: the options it gave are the run's, nothing changes
    assert resume_overrides(parse(["train", "--resume", "--n-worlds", "16", "--entropy-coef", "0", "--out", "x"]), run) == {}
    with pytest.raises(SwarmnavError, match=r"--entropy-coef 0.1 \(the run's: 0.0\) with --resume: a resumed run keeps"):
        resume_overrides(parse(["train", "--resume", "--entropy-coef", "0.1", "--out", "x"]), run)
    with pytest.raises(SwarmnavError, match="--compile is an option of ec-informappo, informappo, not rmappo"):
        resume_overrides(parse(["train", "--resume", "--compile", "--out", "x"]), RMAPPOConfig())


def test_a_resumed_run_keeps_its_shape(tmp_path):
    """--resume refuses, in one line, a run-shape flag (algorithm, curriculum, steps, seed, UAVs, placement) whose value
    is not the run's, instead of ignoring it; the start's own flags repeated with --resume are fine."""
    import shutil
    from pathlib import Path

    from swarmnav.cli import build_parser, resume_shape_changes
    from swarmnav.train.runner import checkpoint_run

    shutil.copy(Path(__file__).parents[1] / "policies/training/ft9b-replay-event/checkpoint.pt", tmp_path)
    run = checkpoint_run(tmp_path / "checkpoint.pt")  # ec-informappo, curriculum none, hard 10M, seed 0, 5 UAVs, box
    parse = build_parser().parse_args
    start = ["--algo", "ec-informappo", "--curriculum", "none", "--scenario", "hard", "--steps", "10000000", "--seed", "0"]
    assert resume_shape_changes(parse(["train", "--resume", "--out", "x"]), run) == []
    start += ["--uavs", "5", "--placement", "box"]
    assert resume_shape_changes(parse(["train", "--resume", "--out", "x", *start]), run) == []
    refused = {
        "--seed 3": "--seed 3 (the run's: 0)",
        "--algo informappo": "--algo informappo (the run's: ec-informappo)",
        "--steps 4000000": "--steps 4000000 (the run's stages: hard 10,000,000)",
        "--scenario easy": "--scenario easy (the run's stages: hard 10,000,000)",
        "--curriculum cl": "--curriculum cl (the run's: none)",
        "--uavs 6": "--uavs 6 (the run's: 5)",
        "--placement separated": "--placement separated (the run's: box)",
    }
    for flags, said in refused.items():
        assert resume_shape_changes(parse(["train", "--resume", "--out", "x", *flags.split()]), run) == [said]
    proc = subprocess.run([sys.executable, "-m", "swarmnav.cli", "train", "--resume", "--out", str(tmp_path), "--seed", "3"],
                          capture_output=True, text=True)  # fmt: skip
    said = [line for line in proc.stderr.splitlines() if not line.startswith("pybullet build time")]  # pybullet's own
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and len(said) == 1
    assert "--seed 3 (the run's: 0) with --resume: a resumed run keeps the algorithm" in proc.stderr


def test_the_gate_and_replicate_command_lines_are_the_options_they_mean(tmp_path, monkeypatch):
    """train/gate.py and train/replicate.py build `swarmnav train` commands: each parses, and the config it makes is
    the arm's world and the system's algorithm, as fast as both cores go."""
    from swarmnav.cli import build_parser, train_config
    from swarmnav.train import gate, replicate

    commands = []
    monkeypatch.setattr(gate, "run_swarmnav", lambda *args: commands.append(list(args)))
    monkeypatch.setattr(replicate, "run_swarmnav", lambda *args: commands.append(list(args)))
    walls = gate.variant_arms("crash")[1]
    gate.train_arm(tmp_path, walls, "easy")
    replicate.train_system(tmp_path, replicate.SYSTEMS[0])
    replicate.train_system(tmp_path, next(s for s in replicate.SYSTEMS if s.algo == "rmappo"))
    arm, shipped, rmappo = (train_config(build_parser().parse_args(argv)) for argv in commands)
    assert (arm.world.collision_model, arm.world.boundary, arm.world.d_other) == ("crash", "stop", "surface")
    assert arm.ppo.lr_schedule == walls.lr_schedule and (arm.compile, arm.update_procs, arm.rollout_procs) == (True, 2, 2)
    assert shipped.algo == "ec-informappo" and shipped.compile and shipped.rollout_procs == 2
    assert rmappo.algo == "rmappo" and "--compile" not in commands[2]
    # a second training seed: its own run folder and seed; Table 2 (seed 0) stays where it is
    replicate.train_system(tmp_path, replicate.SYSTEMS[2], seed=1)
    second = build_parser().parse_args(commands[3])
    assert (second.seed, second.out, second.algo) == (1, str(tmp_path / "informappo-seed1"), "informappo")
    assert replicate.SYSTEMS[2].label(1) == "InforMAPPO (seed 1)" and replicate.SYSTEMS[2].label(0) == "InforMAPPO"
    assert build_parser().parse_args(["replicate"]).seed == 0
