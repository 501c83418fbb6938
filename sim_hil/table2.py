"""The paper's Table 2, replicated: seven systems at the paper's 5M env steps, four metrics per scenario.

A cell is an evaluation JSON (`swarmnav eval --json`) whose ``label`` is one of TABLE2_SYSTEMS exactly, flown in
the paper's world (``collision_model`` "crash", walls a collision) from the evaluation seed 1,000,000, the policy
alone and its mean (deterministic) actions. Where a
system has several such evaluations of a scenario, the one with the most episodes is taken. `swarmnav table`
writes this table first in docs/RESULTS.md and the cells as docs/table2.json:
``{system: {scenario: {success_rate, collision_rate, collision_frequency, average_return, env_steps, episodes, seed}}}``.

Our returns are not on the paper's scale (docs/RESULTS.md, "Why our returns are on another scale", works it out
from the reward terms): compare success, collisions and their frequency, and returns only within one column.
"""

from __future__ import annotations

import json
from pathlib import Path

from swarmnav.sim_hil.results import METRICS, PAPER_TABLE_2, SCENARIOS, is_sampled, shield_of
from swarmnav.sim_hil.scenario import EVALUATION_SEED_START

TABLE2_SYSTEMS = ("RMADDPG", "RMATD3", "RMAPPO", "InforMAPPO", "EC-InforMAPPO", "EC-InforMAPPO-CL-3M-2M", "EC-InforMAPPO-CL")
TABLE2_FIELDS = ("success_rate", "collision_rate", "collision_frequency", "average_return", "env_steps", "episodes", "seed")


def is_table2_cell(e: dict) -> bool:
    """An evaluation of one of the seven systems in the paper's world from the evaluation seed, the policy alone and
    its mean actions."""
    return (
        e.get("label") in TABLE2_SYSTEMS
        and shield_of(e) == "off"
        and not is_sampled(e)
        and e.get("collision_model") == "crash"
        and e.get("boundary", "collision") == "collision"
        and int(e.get("seed", -1)) == EVALUATION_SEED_START
        and e.get("scenario") in SCENARIOS
    )


def table2_cells(evaluations: list[dict]) -> dict[str, dict[str, dict]]:
    """{system: {scenario: evaluation}} of the Table 2 cells found, the most episodes winning."""
    cells: dict[str, dict[str, dict]] = {}
    for e in filter(is_table2_cell, evaluations):
        row = cells.setdefault(e["label"], {})
        if e["scenario"] not in row or e["episodes"] > row[e["scenario"]]["episodes"]:
            row[e["scenario"]] = e
    return {system: cells[system] for system in TABLE2_SYSTEMS if system in cells}


def table2_json(cells: dict[str, dict[str, dict]]) -> dict:
    return {
        system: {
            scenario: {
                "success_rate": e["success_rate"], "collision_rate": e["collision_rate"],
                "collision_frequency": e["collision_frequency"], "average_return": e["average_return"],
                "env_steps": e.get("trained_env_steps"), "episodes": e["episodes"], "seed": e["seed"],
            }
            for scenario, e in by_scenario.items()
        }
        for system, by_scenario in cells.items()
    }  # fmt: skip


def render_table2(cells: dict[str, dict[str, dict]]) -> list[str]:
    """The seven systems, each row ours (the paper's); a system not trained yet is a row that says so, with the
    paper's figures and the command that trains it."""
    lines = [
        "## Table 2, replicated",
        "",
        "The paper's seven systems, each trained for 5M env steps (curricula inside those 5M) and evaluated over "
        "1000 episodes per scenario from seed 1,000,000 in the paper's world, deterministic actions, the policy "
        "alone (no safety shield). `swarmnav replicate` trains and evaluates them. Each cell: ours (the paper's). "
        "Returns are on another scale than the paper's (the section below says why): compare them within a column.",
        "",
    ]
    header = ["system"] + [f"{s} {m[1]}" for s in SCENARIOS for m in METRICS] + ["ours"]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "---|" * len(header))
    for system in TABLE2_SYSTEMS:
        row, paper = cells.get(system, {}), PAPER_TABLE_2.get(system, {})
        out = [system]
        for s in SCENARIOS:
            e = row.get(s)
            for i, (key, _, fmt) in enumerate(METRICS):
                text = fmt.format(e[key]) if e else "-"
                if s in paper:
                    text += f" ({fmt.format(paper[s][i])})"
                out.append(text)
        if row:
            missing = [s for s in SCENARIOS if s not in row]
            out.append("trained" + (f"; {', '.join(missing)} not evaluated yet" if missing else ""))
        else:
            out.append(f"**not yet trained** (`swarmnav replicate --only {system}`)")
        lines.append("| " + " | ".join(out) + " |")
    lines.append("")
    return lines


def write_table2_json(cells: dict[str, dict[str, dict]], path: str | Path) -> Path:
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(table2_json(cells), indent=2) + "\n")
    tmp.replace(p)
    return p
