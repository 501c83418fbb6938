"""The training gate's report and the Table 2 driver: what they compare, and that finished work is kept."""

import json

import numpy as np
import pytest

from swarmnav.sim_hil.table2 import table2_cells
from swarmnav.train.gate import gate_rows, gate_table, paired_difference, run_dir


def write_validation(path, success_per_episode, seed=1_500_000):
    """An eval JSON of episodes with 5 UAVs each, the given fraction of which arrive without a collision."""
    episodes = []
    for i, fraction in enumerate(success_per_episode):
        good = int(round(5 * fraction))
        episodes.append({"seed": seed + i, "steps": 100, "returns": [0.0] * 5, "arrived": [True] * good + [False] * (5 - good),
                         "collisions": [0] * good + [1] * (5 - good)})  # fmt: skip
    success = 100 * float(np.mean(success_per_episode))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"success_rate": success, "collision_rate": 100 - success, "timeout_rate": 0.0,
                                "collision_frequency": (100 - success) / 100, "average_return": 0.0,
                                "per_episode": episodes}))  # fmt: skip


def test_the_gate_compares_each_arm_with_its_baseline_on_the_same_episodes(tmp_path):
    rng = np.random.default_rng(0)
    crash = rng.choice([0.6, 0.8, 1.0], size=300)
    write_validation(run_dir(tmp_path, "crash", "hard") / "validation.json", crash)
    write_validation(run_dir(tmp_path, "fly-on", "hard") / "validation.json", np.clip(crash - 0.2, 0, 1))
    diff, p = paired_difference(run_dir(tmp_path, "fly-on", "hard") / "validation.json",
                                run_dir(tmp_path, "crash", "hard") / "validation.json", flips=2000)  # fmt: skip
    assert diff == pytest.approx(-20.0, abs=0.5) and p < 0.01
    same, p_same = paired_difference(*(run_dir(tmp_path, "crash", "hard") / "validation.json",) * 2, flips=2000)
    assert same == 0.0 and p_same == 1.0
    rows = gate_rows(tmp_path)
    assert [(r["arm"], r["scenario"]) for r in rows] == [("crash", "hard"), ("fly-on", "hard")]
    assert "difference" not in rows[0] and rows[1]["difference"] == pytest.approx(diff)
    table = gate_table(rows)
    assert "| fly-on |" in table and "vs crash" in table


def test_an_arm_that_changes_the_world_is_judged_in_both_readings_against_its_baseline(tmp_path):
    rng = np.random.default_rng(1)
    (tmp_path / "winner.txt").write_text("crash\n")
    crash = rng.choice([0.6, 0.8, 1.0], size=200)
    write_validation(run_dir(tmp_path, "crash", "easy") / "validation.json", crash)
    write_validation(run_dir(tmp_path, "crash", "easy") / "validation_walls_stop.json", crash)
    write_validation(run_dir(tmp_path, "crash+walls-stop", "easy") / "validation.json", np.clip(crash - 0.4, 0, 1))
    write_validation(run_dir(tmp_path, "crash+walls-stop", "easy") / "validation_walls_stop.json", np.clip(crash + 0.2, 0, 1))
    rows = [r for r in gate_rows(tmp_path) if r["arm"] == "crash+walls-stop"]
    assert [r["judged"] for r in rows] == ["the paper's world", "--boundary stop"]
    assert rows[0]["difference"] < -30 and rows[1]["difference"] > 0  # each against the baseline in the same reading
    assert "| --boundary stop |" in gate_table(rows)


@pytest.mark.slow
def test_the_table_2_driver_trains_evaluates_labels_and_never_repeats_finished_work(tmp_path):
    """One system end to end at a tiny budget (the real one is 5M env steps and 1000 episodes per scenario)."""
    from swarmnav.sim_hil.results import collect_evaluations
    from swarmnav.train.replicate import replicate

    runs, shipped = tmp_path / "runs", tmp_path / "policies"
    replicate(runs, shipped, ["EC-InforMAPPO"], env_steps=6400, episodes=2, fast=False)
    folder = shipped / "ec-informappo"
    reports = sorted(p.name for p in folder.glob("eval_*.json"))
    assert reports == ["eval_easy.json", "eval_hard.json", "eval_medium.json"] and (folder / "actor.pt").exists()
    cells = table2_cells(collect_evaluations([shipped]))
    assert list(cells) == ["EC-InforMAPPO"] and sorted(cells["EC-InforMAPPO"]) == ["easy", "hard", "medium"]
    assert cells["EC-InforMAPPO"]["hard"]["trained_env_steps"] == 6400
    before = {p: p.stat().st_mtime_ns for p in folder.iterdir()}
    replicate(runs, shipped, ["EC-InforMAPPO"], env_steps=6400, episodes=2, fast=False)
    assert {p: p.stat().st_mtime_ns for p in folder.iterdir()} == before
