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
import re
from pathlib import Path

from swarmnav.sim_hil.results import METRICS, ORDERING, PAPER_TABLE_2, SCENARIOS, is_sampled, render_claims, shield_of
from swarmnav.sim_hil.scenario import EVALUATION_SEED_START

TABLE2_SYSTEMS = ("RMADDPG", "RMATD3", "RMAPPO", "InforMAPPO", "EC-InforMAPPO", "EC-InforMAPPO-CL-3M-2M", "EC-InforMAPPO-CL")
TABLE2_FIELDS = ("success_rate", "collision_rate", "collision_frequency", "average_return", "env_steps", "episodes", "seed")


# A further training seed of a Table 2 system: `swarmnav replicate --seed N` labels its evaluations so.
SEED_LABEL = re.compile(r"^(?P<system>.+) \(seed (?P<seed>[0-9]+)\)$")


def is_table2_cell(e: dict) -> bool:
    """An evaluation of one of the seven systems in the paper's world from the evaluation seed, the policy alone and
    its mean actions."""
    return e.get("label") in TABLE2_SYSTEMS and follows_table2_protocol(e)


def follows_table2_protocol(e: dict) -> bool:
    """Flown as a Table 2 cell is, whatever its label: the paper's world, the evaluation seed, the policy alone and
    its mean actions."""
    return (
        shield_of(e) == "off"
        and not is_sampled(e)
        and e.get("collision_model") == "crash"
        and e.get("boundary", "collision") == "collision"
        and int(e.get("seed", -1)) == EVALUATION_SEED_START
        and e.get("scenario") in SCENARIOS
    )


def keep_most_episodes(row: dict[str, dict], e: dict) -> None:
    """Put e in its scenario's place of row unless an evaluation with at least as many episodes is there."""
    if e["scenario"] not in row or e["episodes"] > row[e["scenario"]]["episodes"]:
        row[e["scenario"]] = e


def table2_cells(evaluations: list[dict]) -> dict[str, dict[str, dict]]:
    """{system: {scenario: evaluation}} of the Table 2 cells found, the most episodes winning."""
    cells: dict[str, dict[str, dict]] = {}
    for e in filter(is_table2_cell, evaluations):
        keep_most_episodes(cells.setdefault(e["label"], {}), e)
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


def seed_cells(evaluations: list[dict]) -> dict[str, dict[int, dict[str, dict]]]:
    """{system: {training seed: {scenario: evaluation}}} of the systems trained with more than one seed: seed 0 is the
    Table 2 cell, seed N the evaluations labelled "<system> (seed N)" flown as Table 2's are (the most episodes
    winning)."""
    by_system: dict[str, dict[int, dict[str, dict]]] = {s: {0: row} for s, row in table2_cells(evaluations).items()}
    for e in filter(follows_table2_protocol, evaluations):
        m = SEED_LABEL.match(e.get("label", ""))
        if not m or m["system"] not in TABLE2_SYSTEMS or int(m["seed"]) == 0:
            continue
        keep_most_episodes(by_system.setdefault(m["system"], {}).setdefault(int(m["seed"]), {}), e)
    return {system: dict(sorted(seeds.items())) for system, seeds in by_system.items() if len(seeds) > 1}


def pooled(evaluations: list[dict]) -> dict:
    """Several evaluations of one scenario as one: their episodes together, the rates weighted by episodes."""
    episodes = sum(e["episodes"] for e in evaluations)
    mean = lambda key: sum(e[key] * e["episodes"] for e in evaluations) / episodes  # noqa: E731
    records = [x for e in evaluations for x in e.get("per_episode") or []]
    return {"episodes": episodes, "success_rate": mean("success_rate"), "collision_rate": mean("collision_rate"),
            "average_return": mean("average_return"), "per_episode": records if records else None}  # fmt: skip


def seeds_text(seeds) -> str:
    return "seeds " + ", ".join(str(s) for s in seeds)


def render_seeds(seeds_of: dict[str, dict[int, dict[str, dict]]]) -> list[str]:
    """Every training seed of the systems that have several, then the paper's claims between them seed by seed and
    over the seeds' episodes together."""
    if not seeds_of:
        return []
    lines = [
        "## Table 2, training seeds",
        "",
        "The systems trained with more than one seed (`swarmnav replicate --seed N`; seed 0 is Table 2's row), each "
        "evaluated as Table 2 is. Success / collision % per scenario.",
        "",
        "| system | training seed | " + " | ".join(f"{s} success / collision %" for s in SCENARIOS) + " |",
        "|---|---|" + "---|" * len(SCENARIOS),
    ]
    for system, seeds in seeds_of.items():
        for seed, row in seeds.items():
            cells = [f"{row[s]['success_rate']:.1f} / {row[s]['collision_rate']:.1f}" if s in row else "-" for s in SCENARIOS]
            lines.append(f"| {system} | {seed} | " + " | ".join(cells) + " |")
    lines.append("")
    rows: dict[str, dict[str, dict]] = {}
    pairs: list[tuple[str, str, str]] = []
    for better, worse in ORDERING:
        common = sorted(set(seeds_of.get(better, {})) & set(seeds_of.get(worse, {})))
        if len(common) < 2:
            continue
        for scenario in SCENARIOS:
            if not all(scenario in seeds_of[s][n] for s in (better, worse) for n in common):
                continue
            for label in (better, worse):
                for n in common:
                    rows.setdefault(f"{label} (seed {n})", {})[scenario] = seeds_of[label][n][scenario]
                together = pooled([seeds_of[label][n][scenario] for n in common])
                rows.setdefault(f"{label} ({seeds_text(common)})", {})[scenario] = together
            pairs += [(f"{better} (seed {n})", f"{worse} (seed {n})", scenario) for n in common]
            pairs.append((f"{better} ({seeds_text(common)})", f"{worse} ({seeds_text(common)})", scenario))
    claims = render_claims(rows, pairs, "### The paper's claims over the training seeds")
    if claims:
        note = (
            "Between systems trained with the same seeds: seed by seed, then over all their episodes together (the "
            "seeds' evaluations pooled). Pooling takes the episodes of every seed as one sample: with two seeds it "
            "cannot measure how far training seeds differ, only whether a difference holds on both."
        )
        lines += claims[:2] + [note, ""] + claims[2:]
    return lines


def write_table2_json(cells: dict[str, dict[str, dict]], path: str | Path) -> Path:
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(table2_json(cells), indent=2) + "\n")
    tmp.replace(p)
    return p
