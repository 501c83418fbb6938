"""The results table is built from evaluation JSONs, with the paper's Table 2 beside matching rows."""

import json

import pytest

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.sim_hil.results import render_table, write_results_table


def evaluation(label, scenario, success, steps=5_000_000):
    return {"label": label, "scenario": scenario, "episodes": 1000, "seed": 1_000_000, "success_rate": success,
            "average_return": 1.0, "collision_rate": 2.0, "collision_frequency": 0.03, "trained_env_steps": steps,
            "placement": "box", "collision_model": "crash", "boundary": "collision"}  # fmt: skip


def row(table, label):
    """The label's row in a table (below the Table 2 replica where the text has one)."""
    every = table.split("## Every evaluation", 1)[-1]
    return next(line for line in every.splitlines() if line.startswith(f"| {label} |")).split(" | ")


def test_table_2_comes_first_from_the_crash_world_evaluations_and_is_written_as_json(tmp_path):
    crash = {**evaluation("EC-InforMAPPO-CL", "hard", 97.5), "collision_model": "crash", "boundary": "collision"}
    fly_on = {**evaluation("RMAPPO", "hard", 80.0), "collision_model": "fly-on"}  # another world: not a Table 2 cell
    other_seed = {**crash, "label": "InforMAPPO", "seed": 1_500_000}
    for i, e in enumerate([crash, fly_on, other_seed]):
        (tmp_path / f"{i}.json").write_text(json.dumps(e))
    out = write_results_table([tmp_path], tmp_path / "docs" / "RESULTS.md")
    text = out.read_text()
    assert text.index("## Table 2, replicated") < text.index("## Every evaluation")
    table2 = text.split("## Table 2, replicated")[1].split("## Every evaluation")[0]
    systems = [line.split(" | ")[0][2:] for line in table2.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert systems == ["RMADDPG", "RMATD3", "RMAPPO", "InforMAPPO", "EC-InforMAPPO", "EC-InforMAPPO-CL-3M-2M",
                       "EC-InforMAPPO-CL"]  # fmt: skip
    cl = next(line for line in table2.splitlines() if line.startswith("| EC-InforMAPPO-CL |")).split(" | ")
    assert cl[2 + 2 * 4] == "97.5 (97.0)"
    assert "80.0" not in table2
    cells = json.loads((tmp_path / "docs" / "table2.json").read_text())
    assert list(cells) == ["EC-InforMAPPO-CL"]
    assert cells["EC-InforMAPPO-CL"]["hard"] == {"success_rate": 97.5, "collision_rate": 2.0, "collision_frequency": 0.03,
                                                "average_return": 1.0, "env_steps": 5_000_000, "episodes": 1000,
                                                "seed": 1_000_000}  # fmt: skip


def test_rows_carry_our_figures_and_the_papers_beside_them():
    evaluations = [evaluation("EC-InforMAPPO-CL", "hard", 41.25), evaluation("EC-InforMAPPO-CL (20M)", "hard", 60.0, 20_000_000)]
    table = render_table(evaluations + [evaluation("my-controller", "easy", 12.0)])
    shipped, longer, mine = row(table, "EC-InforMAPPO-CL"), row(table, "EC-InforMAPPO-CL (20M)"), row(table, "my-controller")
    assert shipped[1] == "5.00M steps" and longer[1] == "20.00M steps"
    hard_success = 2 + 2 * 4 + 1  # label, budget, then four metrics for easy and for medium
    assert shipped[hard_success] == "41.2 (97.0)"
    assert longer[hard_success] == "60.0 (97.0)"  # a variant of a paper row is compared with that row
    assert mine[3] == "12.0" and "(" not in " ".join(mine)


def test_the_table_is_written_from_a_folder_of_jsons_and_ignores_other_json(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps(evaluation("RMAPPO", "medium", 50.0)))
    (tmp_path / "parity.json").write_text(json.dumps({"max_abs_diff": 1e-6}))
    out = write_results_table([tmp_path], tmp_path / "docs" / "RESULTS.md")
    assert "| RMAPPO | 5.00M steps |" in out.read_text() and "50.0 (81.4)" in out.read_text()
    assert not (tmp_path / "docs" / "RESULTS.md.tmp").exists()


def test_a_folder_without_evaluations_is_a_clear_error(tmp_path):
    with pytest.raises(SwarmnavError, match="no evaluation JSONs"):
        write_results_table([tmp_path], tmp_path / "out.md")


def write_progress(run, rows):
    run.mkdir(parents=True)
    lines = ["env_steps,stage,scenario,mean_return,success_rate"] + [",".join(map(str, r)) for r in rows]
    (run / "progress.csv").write_text("\n".join(lines) + "\n")


def test_learning_curves_get_one_row_of_plots_per_scenario_trained_on(tmp_path):
    matplotlib_image = pytest.importorskip("matplotlib.image")
    from swarmnav.train.curves import plot_training_curves

    write_progress(tmp_path / "cl", [(6400 * i, i // 3, ("easy", "medium", "hard")[i // 3], i, 10 * i) for i in range(9)])
    write_progress(tmp_path / "none", [(6400 * i, 0, "hard", -i, 0) for i in range(9)])
    runs = [tmp_path / "cl", tmp_path / "none"]
    flat = matplotlib_image.imread(plot_training_curves(runs, tmp_path / "flat.png"))
    rows = matplotlib_image.imread(plot_training_curves(runs, tmp_path / "rows.png", by_scenario=True))
    assert rows.shape[0] == pytest.approx(3 * flat.shape[0], rel=0.1) and rows.shape[1] == flat.shape[1]
    with pytest.raises(SwarmnavError, match="no progress.csv"):
        plot_training_curves([tmp_path / "missing"], tmp_path / "x.png")


def test_claims_are_judged_on_success_with_a_test_over_episodes():
    from swarmnav.sim_hil.results import success_p_value

    evaluations = [
        evaluation("EC-InforMAPPO-CL", "hard", 30.0),
        evaluation("EC-InforMAPPO (5M, hard only)", "hard", 0.0),
        evaluation("InforMAPPO (5M, hard only)", "hard", 0.0),
        evaluation("EC-InforMAPPO (1M, easy only)", "easy", 41.0),
        evaluation("InforMAPPO (1M, easy only)", "easy", 44.0),
        evaluation("RMAPPO (1M, easy only)", "easy", 20.0),
        evaluation("RMADDPG (1M, easy only)", "easy", 25.0),
    ]
    table = render_table(evaluations)
    claims = {line.split(" | ")[0][2:]: line.split(" | ") for line in table.splitlines() if " > " in line}
    assert claims["EC-InforMAPPO-CL > EC-InforMAPPO (5M, hard only)"][4] == "holds"
    assert claims["EC-InforMAPPO-CL > EC-InforMAPPO (5M, hard only)"][2] == "30.0 vs 0.0 (97.0 vs 94.9)"
    assert claims["EC-InforMAPPO (5M, hard only) > InforMAPPO (5M, hard only)"][4] == "cannot tell (both 0 %)"
    assert claims["EC-InforMAPPO (1M, easy only) > InforMAPPO (1M, easy only)"][4] == "no clear difference"
    assert claims["InforMAPPO (1M, easy only) > RMAPPO (1M, easy only)"][4] == "holds"
    assert claims["RMAPPO (1M, easy only) > RMADDPG (1M, easy only)"][4] == "reversed"
    assert claims["RMAPPO (1M, easy only) > RMADDPG (1M, easy only)"][-1] == "- |"  # no episodes: no return test
    assert "RMATD3" not in table.split("## Every evaluation")[1]  # a claim appears only when both of its rows are there
    assert not any("CL-3M-2M" in k for k in claims)
    # a claim compares two rows flown on the same obstacle placement, never across placements
    legacy = {k: v for k, v in evaluation("InforMAPPO (5M, hard only)", "hard", 0.0).items() if k != "placement"}
    separated = [legacy, {**evaluation("EC-InforMAPPO-CL", "hard", 30.0), "placement": "separated"}]
    claims = [line.split(" | ")[0][2:] for line in render_table(evaluations[:1] + separated).splitlines() if " > " in line]
    assert claims == []
    separated.append({**evaluation("EC-InforMAPPO (5M, hard only)", "hard", 0.0), "placement": "separated"})
    claims = [line.split(" | ")[0][2:] for line in render_table(evaluations[:1] + separated).splitlines() if " > " in line]
    assert claims == [
        "EC-InforMAPPO-CL [separated placement] > EC-InforMAPPO (5M, hard only) [separated placement]",
        "EC-InforMAPPO (5M, hard only) [separated placement] > InforMAPPO (5M, hard only) [separated placement]",
    ]
    # runs trained on other worlds pair among themselves, never with the first runs
    box = [evaluation(f"{name} (trained on box worlds)", "hard", rate) for name, rate in (
        ("EC-InforMAPPO-CL", 70.0), ("EC-InforMAPPO-CL-3M-2M", 80.0), ("EC-InforMAPPO (5M, hard only)", 90.0),
        ("InforMAPPO (5M, hard only)", 85.0))]  # fmt: skip
    claims = [line.split(" | ")[0][2:] for line in render_table(evaluations[:2] + box).splitlines() if " > " in line]
    assert claims == [
        "EC-InforMAPPO-CL > EC-InforMAPPO (5M, hard only)",
        "EC-InforMAPPO-CL (trained on box worlds) > EC-InforMAPPO (5M, hard only) (trained on box worlds)",
        "EC-InforMAPPO-CL-3M-2M (trained on box worlds) > EC-InforMAPPO (5M, hard only) (trained on box worlds)",
        "EC-InforMAPPO-CL (trained on box worlds) > EC-InforMAPPO-CL-3M-2M (trained on box worlds)",
        "EC-InforMAPPO (5M, hard only) (trained on box worlds) > InforMAPPO (5M, hard only) (trained on box worlds)",
    ]
    # without per-episode records, a pooled z-test with one trial per episode: 41 % vs 44 % of 1000 is z = -1.36
    p = success_p_value(evaluation("a", "easy", 41.0), evaluation("b", "easy", 44.0))
    assert p == pytest.approx(0.1748, abs=1e-3)


def with_episodes(success_per_episode, returns=None, label="x"):
    """An evaluation of len(...) episodes of 5 UAVs, that many of them successful in each (and each UAV's
    return that episode's entry of ``returns``, 1.0 without them)."""
    e = evaluation(label, "easy", 100.0 * sum(success_per_episode) / (5 * len(success_per_episode)))
    returns = [1.0] * len(success_per_episode) if returns is None else returns
    e["average_return"] = sum(returns) / len(returns)
    e["per_episode"] = [{"arrived": [i < k for i in range(5)], "collisions": [0] * 5, "returns": [r] * 5}
                        for k, r in zip(success_per_episode, returns)]  # fmt: skip
    e["episodes"] = len(success_per_episode)
    return e


def test_with_per_episode_records_episodes_are_the_trials_of_a_permutation_test():
    from swarmnav.sim_hil.results import success_p_value

    # successes in 5 of 1000 episodes against none: a z-test on the fractions would call it (z about 2.2),
    # but a random split of those 5 episodes puts all of them on one side 2 x (1/2)^5 = 6 % of the time
    rare = with_episodes([2] * 5 + [0] * 995)
    assert success_p_value(rare, with_episodes([0] * 1000)) == pytest.approx(0.0625, abs=0.01)
    # all-or-nothing episodes, 60 vs 40 of 100 (Fisher's exact test: p = 0.0072)
    p = success_p_value(with_episodes([5] * 60 + [0] * 40), with_episodes([5] * 40 + [0] * 60))
    assert p == pytest.approx(0.0072, abs=0.004)
    assert success_p_value(with_episodes([3] * 100), with_episodes([3] * 100)) is None  # nothing to judge by
    assert success_p_value(with_episodes([3] * 100), with_episodes([2] * 100)) < 1e-3  # no spread, but apart
    assert success_p_value(rare, rare) == 1.0


def test_policies_that_never_succeed_are_still_ordered_by_return_over_episodes():
    from swarmnav.sim_hil.results import return_p_value

    never = [0] * 200
    rmappo = with_episodes(never, [-2.0 + (i % 7) for i in range(200)], "RMAPPO (1M, easy only)")  # mean 1.0
    rmatd3 = with_episodes(never, [-40.0 + (i % 7) for i in range(200)], "RMATD3 (1M, easy only)")
    rmaddpg = with_episodes(never, [-1.8 + (i % 7) for i in range(200)], "RMADDPG (1M, easy only)")
    claims = {line.split(" | ")[0][2:]: line.split(" | ") for line in render_table([rmappo, rmatd3, rmaddpg]).splitlines()
              if " > " in line}  # fmt: skip
    assert claims["RMAPPO (1M, easy only) > RMATD3 (1M, easy only)"][4:] == [
        "cannot tell (both 0 %)", "1.0 vs -37.0", "<= 0.0001", "holds |"]  # fmt: skip
    # 0.2 apart with a spread of 2 over 200 episodes each (one standard error): not called
    assert claims["RMAPPO (1M, easy only) > RMADDPG (1M, easy only)"][-1] == "no clear difference |"
    assert return_p_value(rmaddpg, rmappo) > 0.05
    assert claims["RMAPPO (1M, easy only) > RMADDPG (1M, easy only)"][5] == "1.0 vs 1.2"
    better = with_episodes(never, [30.0 + (i % 7) for i in range(200)], "RMATD3 (1M, easy only)")
    line = next(line for line in render_table([rmappo, better]).splitlines() if " > " in line)
    assert line.endswith("| 1.0 vs 33.0 | <= 0.0001 | reversed |")
    assert return_p_value(rmappo, rmappo) == 1.0
    assert return_p_value(evaluation("a", "easy", 0.0), rmappo) is None  # no per-episode records


def test_the_failure_split_adds_up_to_every_uav():
    e = evaluation("EC-InforMAPPO-CL", "hard", 50.0)
    e["per_episode"] = [{"arrived": [True, True, False, False], "collisions": [0, 1, 2, 0], "returns": [0.0] * 4}]
    table = render_table([e, evaluation("no-records", "hard", 10.0)])
    assert "## How the UAVs end (hard)" in table
    split = table.split("## How the UAVs end (hard)")[1]
    assert row(split, "EC-InforMAPPO-CL")[1:] == ["25.0", "25.0", "25.0", "25.0", "- |"]  # no kinds recorded
    e["collision_frequency_by_kind"] = {"obstacle": 0.5, "uav": 0.25, "wall": 0.0}
    split = render_table([e]).split("## How the UAVs end (hard)")[1]
    assert row(split, "EC-InforMAPPO-CL")[-1] == "0.500 / 0.250 / 0.000 |"
    assert "no-records" not in split.split("Episodes and seeds")[0]


def test_rows_off_the_default_placement_are_marked_and_keep_the_papers_numbers():
    box = evaluation("EC-InforMAPPO-CL", "hard", 50.0)
    uniform = {**evaluation("EC-InforMAPPO-CL", "hard", 80.0), "placement": "uniform"}
    legacy = {k: v for k, v in evaluation("EC-InforMAPPO-CL", "hard", 30.0).items() if k != "placement"}
    table = render_table([box, uniform, legacy])
    hard_success = 2 + 2 * 4 + 1
    assert row(table, "EC-InforMAPPO-CL")[hard_success] == "50.0 (97.0)"
    assert row(table, "EC-InforMAPPO-CL [uniform placement]")[hard_success] == "80.0 (97.0)"
    assert row(table, "EC-InforMAPPO-CL [separated placement]")[hard_success] == "30.0 (97.0)"  # before it was recorded


def flown(policy, label, success_by_seed, **extra):
    """An evaluation of `policy` whose episode of seed s has one UAV, successful when success_by_seed[s]."""
    e = {**evaluation(label, "hard", 100.0 * sum(success_by_seed.values()) / len(success_by_seed)), "policy": policy,
         "episodes": len(success_by_seed), **extra}  # fmt: skip
    e["per_episode"] = [{"seed": s, "arrived": [True], "collisions": [0 if ok else 1], "returns": [0.0]}
                        for s, ok in success_by_seed.items()]  # fmt: skip
    return e


def test_distillation_and_sil_sections_count_the_episodes_that_end_differently():
    seeds = {1_000_000 + i: i % 2 == 0 for i in range(10)}
    flipped = {**seeds, 1_000_001: True}  # one episode ends differently
    teacher = flown("/abs/policies/run-a/actor.pt", "T", seeds)
    student = flown("policies/run-a/student.pt", "S", seeds)
    onnx = flown("policies/run-a/student.onnx", "S (ONNX)", flipped)
    # `swarmnav sil` writes the shield's mode alone
    lockstep = flown("policies/run-a/student.onnx", "SIL lockstep", seeds, clock="lockstep", shield="off",
                     setpoint_latency={"median_us": 2500.0, "p99_us": 7000.0})  # fmt: skip
    first_four = dict(list(flipped.items())[:4])
    realtime = flown("policies/run-a/student.onnx", "SIL realtime", first_four, clock="realtime")
    other_world = flown("policies/run-a/student.onnx", "other", seeds, placement="uniform")
    shielded = [flown(f"policies/run-a/{name}", "shielded", flipped, shield={"mode": "cbf"})
                for name in ("student.pt", "student.onnx")]  # fmt: skip
    table = render_table([teacher, student, onnx, lockstep, realtime, other_world, *shielded])
    distil = table.split("## Distillation")[1].split("##")[0]
    assert row(distil, "run-a")[1:4] == ["hard", "box", "10"]
    assert row(distil, "run-a")[-1] == "1 of 10 |"  # ONNX against student.pt on the same seeds
    assert sum(line.startswith("| run-a |") for line in distil.splitlines()) == 1  # the shielded pair has no teacher
    sil = [line.split(" | ") for line in table.split("## SIL against")[1].splitlines() if line.startswith("| ")][1:]
    by = {(r[0], r[4]): r for r in sil}
    assert by[("| lockstep, run-a/student.onnx", "in-process eval")][6] == "1 of 10"  # nor the uniform or shielded
    assert sum(r[0] == "| lockstep, run-a/student.onnx" for r in sil) == 1
    assert by[("| lockstep, run-a/student.onnx", "in-process eval")][7] == "2.50 / 7.00 |"
    assert by[("| realtime, run-a/student.onnx", "SIL lockstep")][6] == "1 of 4"
    assert by[("| realtime, run-a/student.onnx", "in-process eval")][6] == "0 of 4"
    assert by[("| realtime, run-a/student.onnx", "in-process eval")][7] == "- |"  # no latency recorded


def test_the_shield_is_read_from_eval_and_from_sil_reports():
    """`swarmnav eval` writes {"mode": ..., counters}, `swarmnav sil` the mode alone; reports before either: off."""
    from swarmnav.sim_hil.results import shield_of

    assert shield_of({"shield": {"mode": "cbf", "interventions": 3}}) == "cbf" == shield_of({"shield": "cbf"})
    assert shield_of({"shield": {"mode": "off"}}) == "off" == shield_of({"shield": "off"}) == shield_of({})


def test_a_system_not_trained_yet_is_a_row_that_says_so_beside_the_papers_figures():
    table = render_table([evaluation("scripted:apf", "hard", 50.0)])
    table2 = table.split("## Table 2, replicated")[1].split("## ")[0]
    rmaddpg = next(line for line in table2.splitlines() if line.startswith("| RMADDPG |")).split(" | ")
    assert rmaddpg[-1] == "**not yet trained** (`swarmnav replicate --only RMADDPG`) |"
    assert rmaddpg[1 + 2 * 4 + 1] == "- (25.7)"  # hard success (no budget column): none of ours, the paper's beside it


def test_validation_runs_are_not_results_and_other_worlds_are_marked():
    validation = {**evaluation("EC-InforMAPPO-CL", "hard", 50.0), "seed": 1_500_000}
    fly_on = {k: v for k, v in evaluation("RMAPPO", "hard", 20.0).items() if k != "collision_model"}  # before it was recorded
    walls = {**evaluation("InforMAPPO", "hard", 30.0), "boundary": "stop"}
    table = render_table([validation, fly_on, walls])
    assert "50.0" not in table
    assert row(table, "RMAPPO [fly-on world]")[2 + 2 * 4 + 1] == "20.0 (77.8)"
    assert row(table, "InforMAPPO [walls stop]")[2 + 2 * 4 + 1] == "30.0 (93.0)"


def test_the_shipped_policy_comes_second_with_the_return_scale_worked_out_on_its_teacher():
    from swarmnav.policies import FLOWN_POLICY_FOLDER

    seeds = {1_000_000 + i: True for i in range(4)}
    teacher = flown(f"policies/{FLOWN_POLICY_FOLDER}/actor.pt", "T", seeds, mean_episode_steps=40.0)
    onnx = {**flown(f"policies/{FLOWN_POLICY_FOLDER}/student.onnx", "S", seeds), "collision_model": "fly-on"}
    other = flown("policies/another-run/actor.pt", "other", seeds)
    table = render_table([teacher, onnx, other])
    assert table.index("## Table 2") < table.index("## The shipped policy") < table.index("## Why our returns")
    shipped = [line.split(" | ") for line in table.split("## The shipped policy")[1].split("## ")[0].splitlines()
               if line.startswith("| ")][1:]  # fmt: skip
    assert [(r[0], r[1]) for r in shipped] == [("| teacher (torch)", "the paper's"), ("| student (ONNX)", "fly-on world")]
    assert "another-run" not in table.split("## The shipped policy")[1].split("## ")[0]
    scale = table.split("## Why our returns are on another scale")[1].split("## ")[0]
    assert "returns 0.0 on average" in scale  # the records' returns, not a figure typed in
    assert "196.66" in scale


def test_sampled_actions_are_a_marked_row_of_their_own_and_never_a_table_2_or_shipped_figure():
    from swarmnav.policies import FLOWN_POLICY_FOLDER

    seeds = {1_000_000 + i: True for i in range(4)}
    teacher = flown(f"policies/{FLOWN_POLICY_FOLDER}/actor.pt", "T", seeds)
    sampled_teacher = {**teacher, "label": "S", "actions": "sample", "success_rate": 12.5}
    cell = evaluation("EC-InforMAPPO-CL", "hard", 91.7)
    sampled_cell = {**cell, "actions": "sample", "success_rate": 90.1}
    table = render_table([sampled_teacher, teacher, sampled_cell, cell])  # the sampled first: they would win ties
    assert "12.5" not in table.split("## The shipped policy")[1].split("## ")[0]
    replica = table.split("## Table 2", 1)[1].split("\n## ", 1)[0]
    assert "91.7 (97.0)" in replica and "90.1" not in replica
    assert row(table, "EC-InforMAPPO-CL [sampled actions]")[2 + 2 * 4 + 1].startswith("90.1")
    assert row(table, "S [sampled actions]")


def test_the_shield_section_pairs_each_policy_with_itself_alone_and_table_2_stays_the_policy_alone():
    alone = {**evaluation("EC-InforMAPPO-CL", "hard", 96.0), "policy": "policies/run-a/teacher.onnx",
             "timeout_rate": 1.0, "shield": {"mode": "off"}}  # fmt: skip
    shielded = {**alone, "success_rate": 98.8, "collision_rate": 0.1,
                "shield": {"mode": "cbf", "intervention_rate": 0.066, "mean_delta_a_mps2": 1.28,
                           "infeasible_steps": 14}}  # fmt: skip
    unpaired = {**shielded, "policy": "policies/run-b/teacher.onnx"}  # no shield-off twin: no row
    table = render_table([alone, shielded, unpaired])
    section = table.split("## The safety shield", 1)[1].split("\n## ", 1)[0]
    (line,) = [r for r in section.splitlines() if r.startswith("| run-")]
    assert line.startswith("| run-a/teacher.onnx | hard | 1000 | 96.0 / 2.0 / 1.0 | 98.8 / 0.1 / 1.0 | 6.6 % | 1.28 | 14 |")
    replica = table.split("## The safety shield", 1)[0]
    assert "98.8" not in replica  # Table 2 is the policy alone
    assert "[cbf shield]" in row(table, "EC-InforMAPPO-CL [cbf shield]")[0]


def test_the_claims_are_judged_on_the_table_2_replica_too():
    cells = [evaluation("EC-InforMAPPO", scenario, 90.0) for scenario in ("easy", "hard")]
    cells += [evaluation("InforMAPPO", "hard", 92.0), evaluation("EC-InforMAPPO-CL", "hard", 95.0)]
    fly_on = {**evaluation("RMAPPO", "hard", 99.0), "collision_model": "fly-on"}  # not a Table 2 cell: no claim
    table = render_table(cells + [fly_on])
    replica = table.split("## The paper's claims, on the Table 2 replica")[1].split("\n## ")[0]
    claims = {line.split(" | ")[0][2:]: line.split(" | ") for line in replica.splitlines() if " > " in line}
    assert list(claims) == ["EC-InforMAPPO > InforMAPPO", "EC-InforMAPPO-CL > EC-InforMAPPO"]
    assert claims["EC-InforMAPPO > InforMAPPO"][1:3] == ["hard", "90.0 vs 92.0 (94.9 vs 93.0)"]
    assert claims["EC-InforMAPPO-CL > EC-InforMAPPO"][2] == "95.0 vs 90.0 (97.0 vs 94.9)"
    assert table.index("## Table 2, replicated") < table.index("## The paper's claims, on the Table 2 replica")


def seeded(label, scenario, arrived_per_episode):
    """An evaluation with per-episode records: episode i has arrived_per_episode[i] of its 5 UAVs arrived, none collided."""
    episodes = [{"seed": 1_000_000 + i, "arrived": [j < n for j in range(5)], "collisions": [0] * 5,
                 "returns": [10.0 * n] * 5} for i, n in enumerate(arrived_per_episode)]  # fmt: skip
    success = 100.0 * sum(arrived_per_episode) / (5 * len(arrived_per_episode))
    return {**evaluation(label, scenario, success), "episodes": len(episodes), "per_episode": episodes,
            "average_return": float(sum(10.0 * n for n in arrived_per_episode) / len(arrived_per_episode))}  # fmt: skip


def test_a_second_training_seed_gets_its_rows_and_the_claims_seed_by_seed_and_pooled():
    cells = [seeded("EC-InforMAPPO", "hard", [5] * 10), seeded("InforMAPPO", "hard", [4] * 10),
             seeded("EC-InforMAPPO (seed 1)", "hard", [3] * 10), seeded("InforMAPPO (seed 1)", "hard", [4] * 10),
             seeded("RMAPPO (seed 1)", "hard", [1] * 10)]  # fmt: skip  # RMAPPO has no seed 0: no seeds row
    other_world = {**seeded("RMAPPO", "hard", [5] * 10), "label": "RMAPPO (seed 2)", "collision_model": "fly-on"}
    table = render_table(cells + [other_world])
    section = table.split("## Table 2, training seeds")[1].split("\n## ")[0]
    rows = section.split("###")[0].splitlines()
    seeds = [line.split(" | ")[:3] for line in rows if line.startswith("| ") and "---" not in line][1:]
    assert seeds == [["| InforMAPPO", "0", "-"], ["| InforMAPPO", "1", "-"], ["| EC-InforMAPPO", "0", "-"],
                     ["| EC-InforMAPPO", "1", "-"]]  # fmt: skip
    claims = {line.split(" | ")[0][2:]: line.split(" | ") for line in section.splitlines() if " > " in line}
    assert list(claims) == ["EC-InforMAPPO (seed 0) > InforMAPPO (seed 0)", "EC-InforMAPPO (seed 1) > InforMAPPO (seed 1)",
                            "EC-InforMAPPO (seeds 0, 1) > InforMAPPO (seeds 0, 1)"]  # fmt: skip
    assert claims["EC-InforMAPPO (seed 0) > InforMAPPO (seed 0)"][2].startswith("100.0 vs 80.0")
    assert claims["EC-InforMAPPO (seed 1) > InforMAPPO (seed 1)"][4] == "reversed"
    pooled = claims["EC-InforMAPPO (seeds 0, 1) > InforMAPPO (seeds 0, 1)"]
    assert pooled[2].startswith("80.0 vs 80.0 (94.9 vs 93.0)")  # 20 episodes each: (100 + 60) / 2 against 80
    assert pooled[3:5] == ["1.0000", "no clear difference"]
    assert "RMAPPO" not in section
