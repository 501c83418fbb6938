"""The runs table (docs/TRAINING.md) comes from the committed run folders; two evaluations compare episode by episode."""

import json
from pathlib import Path

import pytest

from swarmnav.cli import main
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.train.runs import BEGIN, END, compare_evaluations, load_manifest, run_rows, write_runs_table


def report(path, success_by_seed, scenario="hard", seed=1_500_000):
    """A `swarmnav eval --json` report of one UAV per episode, successful where success_by_seed says."""
    episodes = [
        {"seed": s, "arrived": [True], "collisions": [0 if ok else 1], "returns": [0.0]} for s, ok in success_by_seed.items()
    ]
    e = {"scenario": scenario, "seed": seed, "episodes": len(episodes), "placement": "box", "collision_model": "crash",
         "success_rate": 100.0 * sum(success_by_seed.values()) / len(episodes), "collision_rate": 1.0,
         "timeout_rate": 0.5, "per_episode": episodes}  # fmt: skip
    path.write_text(json.dumps(e))
    return path


def test_a_run_gets_its_steps_from_its_log_and_its_figure_from_its_json(tmp_path):
    run = tmp_path / "policies" / "training" / "ft-x"
    run.mkdir(parents=True)
    (run / "progress.csv").write_text("env_steps,success_rate\n6400,50.0\n1280000,90.0\n")
    report(run / "validation.json", {1_500_000 + i: i < 3 for i in range(4)})
    manifest = tmp_path / "runs.json"
    runs = [
        {"run": "ft-x", "folder": "policies/training/ft-x", "recipe": "a fine-tune",
         "figure": "policies/training/ft-x/validation.json", "verdict": "kept"},
        {"run": "lost", "folder": None, "steps": 900_000, "recipe": "an early form", "recorded": "95.0 / 3.6 / 1.4",
         "verdict": "replaced"},
    ]  # fmt: skip
    manifest.write_text(json.dumps(runs))
    rows = run_rows(load_manifest(manifest), tmp_path)
    assert rows[0][:4] == ["ft-x", "`policies/training/ft-x`", "a fine-tune", "1.28M"]
    assert rows[0][4].startswith("75.0 / 1.0 / 0.5 (4 hard validation, box; `policies/training/ft-x/validation.json`)")
    assert rows[1][1:5] == ["not kept", "an early form", "0.90M", "95.0 / 3.6 / 1.4"]


def test_the_table_is_written_between_its_markers_and_nowhere_else(tmp_path):
    manifest = tmp_path / "runs.json"
    manifest.write_text(json.dumps([{"run": "r", "recipe": "x", "recorded": "1 / 2", "verdict": "v"}]))
    doc = tmp_path / "TRAINING.md"
    doc.write_text(f"# Training\n\nbefore\n\n{BEGIN}\nold table\n{END}\n\nafter\n")
    write_runs_table(manifest, doc, tmp_path)
    text = doc.read_text()
    assert text.startswith("# Training\n\nbefore\n\n" + BEGIN) and text.endswith(END + "\n\nafter\n")
    assert "old table" not in text and "| r | not kept | x | - | 1 / 2 | v |" in text
    doc.write_text("# no markers\n")
    with pytest.raises(SwarmnavError, match="markers"):
        write_runs_table(manifest, doc, tmp_path)


def test_a_run_without_figures_or_verdict_is_refused_in_one_line(tmp_path):
    manifest = tmp_path / "runs.json"
    manifest.write_text(json.dumps([{"run": "r", "recipe": "x", "verdict": "v"}]))
    with pytest.raises(SwarmnavError, match="neither a figure JSON nor recorded figures"):
        load_manifest(manifest)
    manifest.write_text(json.dumps([{"run": "r", "recipe": "x", "recorded": "1"}]))
    with pytest.raises(SwarmnavError, match="has no verdict"):
        load_manifest(manifest)


def test_the_committed_manifest_names_only_folders_and_jsons_that_exist():
    root = Path(__file__).resolve().parents[1]
    rows = run_rows(load_manifest(root / "policies" / "runs.json"), root)
    assert rows and all(row[4] for row in rows)


def test_compare_pairs_the_episodes_both_flew(tmp_path, capsys):
    a = report(tmp_path / "a.json", {1_500_000 + i: i % 2 == 0 for i in range(20)})
    b = report(tmp_path / "b.json", {1_500_000 + i: True for i in range(20)})
    c = compare_evaluations(a, b, flips=2000)
    assert (c["episodes"], c["b_better"], c["b_worse"], c["same"]) == (20, 10, 0, 10)
    assert c["b_minus_a_points"] == pytest.approx(50.0) and c["p"] < 0.01
    assert main(["compare", str(a), str(b), "--flips", "2000"]) == 0
    assert "B - A: +50.00 points" in capsys.readouterr().out
    easy = report(tmp_path / "easy.json", {1_500_000: True}, scenario="easy")
    assert main(["compare", str(a), str(easy)]) == 2
    assert "differ in scenario: hard against easy" in capsys.readouterr().err
