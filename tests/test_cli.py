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
        (["eval", "--policy", "scripted:goto", "--max-steps", "0"], "argument --max-steps: 0 is out of range"),
        (["train", "--set", "entropy_coeff=0", "--out", "x"], "MAPPOConfig has no such field"),
        (["train", "--set", "entropy_coef=lots", "--out", "x"], "not a valid float"),
        (["train", "--set", "entropy_coef", "--out", "x"], "expected KEY=VALUE"),
        (["train", "--set", "algo=rmappo", "--out", "x"], "use --algo instead"),
        (["train", "--init-from", "missing.pt", "--out", "x"], "no such file"),
        (["train", "--algo", "rmappo", "--init-from", "missing.pt", "--out", "x"], "fine-tunes ec-informappo or informappo"),
        (["train", "--algo", "rmatd3", "--compile", "--out", "x"], "speeds up the updates of ec-informappo"),
        (["train", "--algo", "rmappo", "--update-procs", "2", "--out", "x"], "--update-procs speeds up the updates"),
        (["train", "--update-procs", "3", "--out", "x"], "1 or 2"),
        (["train", "--set", "update_procs=0", "--out", "x"], "update_procs must be 1 or 2"),
        (["train", "--algo", "rmaddpg", "--rollout-procs", "2", "--out", "x"], "--rollout-procs speeds up the rollouts"),
        (["train", "--rollout-procs", "4", "--out", "x"], "1 or 2 (the worlds in halves)"),
        (["train", "--rollout-procs", "2", "--worlds", "1", "--out", "x"], "needs n_worlds >= 2"),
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
