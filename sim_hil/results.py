"""docs/RESULTS.md, regenerated from evaluation JSONs: the Table 2 replica, the shipped policy, the paper's claims,
why our returns are on another scale, and an appendix of every evaluation.

Every evaluation JSON written by `swarmnav eval --json` (or `swarmnav sil --json`) carries its policy, world,
scenario and metrics. Rows are labelled by the JSON's ``label`` (set for trained policies: the algorithm and
curriculum) or else its ``policy``, and marked by the world they flew where it is not the paper's: "[P placement]"
for another obstacle placement, "[fly-on world]" where a collided UAV flew on (every JSON written before the
collision model was recorded), "[walls stop]" where the walls were no collision. Only evaluations from the
evaluation seed (1,000,000) are results; validation runs (seeds from 1,500,000) belong to the runs table of
docs/TRAINING.md (`swarmnav runs`).

The paper's claims: each is two rows compared on one scenario's success rate, judged by a permutation test over
episodes (a difference is called at p < 0.05; success_p_value), with the paper's two figures beside ours. Rows
named "ALGO (BUDGET, SCENARIO only)" (a from-scratch run of one scenario) are grouped by budget and scenario, and
each group is checked against the paper's ordering EC-InforMAPPO > InforMAPPO > RMAPPO > RMATD3, RMADDPG.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.sim_hil.metrics import COLLISION_KINDS, outcome_split
from swarmnav.sim_hil.scenario import DEFAULT_PLACEMENT, EVALUATION_SEED_START, LEGACY_PLACEMENT

SCENARIOS = ("easy", "medium", "hard")
METRICS = (
    ("average_return", "return", "{:.1f}"),
    ("success_rate", "success %", "{:.1f}"),
    ("collision_rate", "collision %", "{:.1f}"),
    ("collision_frequency", "coll. freq", "{:.2f}"),
)
# The paper's Table 2: (average return, success %, collision %, collision frequency) per scenario.
PAPER_TABLE_2 = {
    "RMADDPG": {"easy": (93.10, 39.9, 2.2, 0.04), "medium": (72.39, 38.2, 3.6, 0.07), "hard": (48.35, 25.7, 6.4, 0.13)},
    "RMATD3": {"easy": (97.25, 38.8, 2.4, 0.05), "medium": (92.53, 37.6, 3.0, 0.06), "hard": (60.75, 18.6, 4.4, 0.09)},
    "RMAPPO": {
        "easy": (164.67, 87.5, 11.9, 0.24),
        "medium": (146.15, 81.4, 17.1, 0.35),
        "hard": (114.53, 77.8, 20.4, 0.41),
    },
    "InforMAPPO": {
        "easy": (189.66, 94.4, 5.8, 0.12),
        "medium": (191.26, 94.7, 4.7, 0.09),
        "hard": (180.39, 93.0, 6.1, 0.12),
    },
    "EC-InforMAPPO": {
        "easy": (202.15, 96.9, 3.1, 0.06),
        "medium": (199.36, 96.5, 3.4, 0.07),
        "hard": (189.77, 94.9, 4.8, 0.10),
    },
    "EC-InforMAPPO-CL": {"medium": (199.99, 97.5, 2.4, 0.05), "hard": (196.66, 97.0, 2.9, 0.06)},
    "EC-InforMAPPO-CL-3M-2M": {"hard": (191.74, 95.9, 4.0, 0.08)},
}


# The paper's ordering in success (its sections 4.2-4.3), as the pairs it implies.
ORDERING = (("EC-InforMAPPO", "InforMAPPO"), ("InforMAPPO", "RMAPPO"), ("RMAPPO", "RMATD3"), ("RMAPPO", "RMADDPG"))
# The curriculum claims (sections 4.4-4.5), all on hard: (better, worse) by label.
CURRICULUM_CLAIMS = (
    ("EC-InforMAPPO-CL", "EC-InforMAPPO (5M, hard only)"),
    ("EC-InforMAPPO-CL-3M-2M", "EC-InforMAPPO (5M, hard only)"),
    ("EC-InforMAPPO-CL", "EC-InforMAPPO-CL-3M-2M"),
)
# The same claims among the Table 2 replica's systems (sim_hil/table2.py), where EC-InforMAPPO is the hard-only run.
REPLICA_CURRICULUM_CLAIMS = (
    ("EC-InforMAPPO-CL", "EC-InforMAPPO"),
    ("EC-InforMAPPO-CL-3M-2M", "EC-InforMAPPO"),
    ("EC-InforMAPPO-CL", "EC-InforMAPPO-CL-3M-2M"),
)
FROM_SCRATCH = re.compile(r"^(?P<algo>[\w-]+) \((?P<budget>[\d.]+[kM]), (?P<scenario>\w+) only\)$")
P_CALL = 0.05  # a difference is called below this two-sided p-value
PERMUTATIONS = 10_000


def collect_evaluations(roots: list[str | Path] | str | Path) -> list[dict]:
    roots = [roots] if isinstance(roots, (str, Path)) else roots
    paths = []
    for root in map(Path, roots):
        if not root.exists():
            raise SwarmnavError(f"{root}: no such folder")
        paths.extend(sorted(root.rglob("*.json")))
    found = []
    for path in paths:
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue
        if isinstance(data, dict) and {"success_rate", "scenario", "episodes"} <= data.keys():
            data["_path"] = str(path)
            found.append(data)
    if not found:
        raise SwarmnavError(f"{', '.join(map(str, roots))}: no evaluation JSONs found (write them with `swarmnav eval --json`)")
    return found


def paper_row(label: str) -> dict:
    """The paper's row for a label: exact, or its name before a parenthesised variant ("EC-InforMAPPO-CL (20M)")."""
    label = split_mark(label)[0].strip()
    return PAPER_TABLE_2.get(label) or PAPER_TABLE_2.get(label.split(" (", 1)[0], {})


WORLD_MARK = re.compile(r"\s*\[(?:\w+ placement|fly-on world|walls stop|\w+ shield)\]")
TRAINED_ON = re.compile(r" \(trained on \w+ worlds\)$")  # rows of runs trained on other worlds than the first runs


def split_mark(label: str) -> tuple[str, str]:
    """A row label as (label without its world marks, the marks with their leading spaces or "")."""
    marks = "".join(m.group(0) for m in WORLD_MARK.finditer(label))
    return WORLD_MARK.sub("", label), marks


def placement_of(e: dict) -> str:
    """The obstacle placement an evaluation flew (JSONs written before it was recorded: the legacy default)."""
    return e.get("placement", LEGACY_PLACEMENT)


def collision_model_of(e: dict) -> str:
    """What a collision did in the evaluation's world (JSONs written before it was recorded: "fly-on")."""
    return e.get("collision_model", "fly-on")


def is_papers_world(e: dict) -> bool:
    """The paper's world: obstacles anywhere in the box, a collision ends that UAV's flight, walls a collision."""
    return (
        placement_of(e) == DEFAULT_PLACEMENT
        and collision_model_of(e) == "crash"
        and e.get("boundary", "collision") == "collision"
    )


def row_label(e: dict) -> str:
    """An evaluation's row: its label, marked by every way its world was not the paper's."""
    label = e.get("label") or e.get("policy", "?")
    placement = placement_of(e)
    if placement != DEFAULT_PLACEMENT and "placement]" not in label:
        label = f"{label} [{placement} placement]"
    if collision_model_of(e) == "fly-on" and "world]" not in label:
        label = f"{label} [fly-on world]"
    if e.get("boundary", "collision") == "stop" and "[walls stop]" not in label:
        label = f"{label} [walls stop]"
    shield = shield_of(e)
    if shield != "off" and "shield]" not in label:
        label = f"{label} [{shield} shield]"
    if is_sampled(e) and "[sampled actions]" not in label:
        label = f"{label} [sampled actions]"
    return label


def is_sampled(e: dict) -> bool:
    """An evaluation of sampled actions (`swarmnav eval --actions sample`): a row of its own, marked, and never the
    figure of a policy's deterministic sections (shipped, distillation, SIL)."""
    return e.get("actions", "mean") != "mean"


def shield_of(e: dict) -> str:
    """The runtime's safety shield the evaluation flew behind ("off": the policy alone). `swarmnav eval` writes
    {"mode": ..., counters}, `swarmnav sil` the mode alone."""
    shield = e.get("shield") or "off"
    return shield if isinstance(shield, str) else shield.get("mode", "off")


def is_result(e: dict) -> bool:
    """An evaluation from the evaluation seed: validation runs (seeds from 1,500,000) are not results."""
    return int(e.get("seed", EVALUATION_SEED_START)) == EVALUATION_SEED_START


def render_table(evaluations: list[dict]) -> str:
    from swarmnav.sim_hil.table2 import render_seeds, render_table2, seed_cells, table2_cells

    evaluations = [e for e in evaluations if is_result(e)]
    rows: dict[str, dict[str, dict]] = {}
    for e in evaluations:
        rows.setdefault(row_label(e), {})[e["scenario"]] = e
    rows = dict(sorted(rows.items(), key=lambda row: split_mark(row[0])[1]))  # the paper's world's rows first
    lines = [
        "# Results",
        "",
        "Generated by `swarmnav table --runs results policies --out docs/RESULTS.md` from the evaluation JSONs "
        "committed under results/ and policies/; do not edit by hand. Evaluation: 1000 episodes per cell unless "
        "said, episode i on scenario seed 1,000,000 + i, deterministic actions, the policy alone (no safety shield). "
        "The paper's world is obstacles anywhere in the 6 x 6 x 2 box (`--placement box`), a collision ends that "
        "UAV's flight (`--collision-model crash`) and the walls are a collision (docs/WORLD.md).",
        "",
    ]
    cells = table2_cells(evaluations)
    lines.extend(render_table2(cells))
    lines.extend(render_shipped(evaluations))
    lines.extend(render_shield(evaluations))
    lines.extend(render_claims(cells, replica_claim_pairs(cells), "## The paper's claims, on the Table 2 replica"))
    lines.extend(render_seeds(seed_cells(evaluations)))
    lines.extend(render_claims(rows, claim_pairs(rows), "## The paper's claims, in the other worlds and runs"))
    lines.extend(render_return_scale(evaluations))
    lines.extend([
        "## Appendix: the other worlds and runs",
        "",
        "Every evaluation, the other worlds included. A row is marked by each way its world was not the paper's: "
        "[separated placement] obstacles fully inside the arena, never overlapping (the first default), [uniform "
        "placement] fully inside and placed independently, [fly-on world] a collided UAV flew on (every evaluation "
        "written before the collision model was recorded), [walls stop] the walls stopped a UAV without a "
        "collision. The marks name the world a row was evaluated in, not the one it was trained in (docs/TRAINING.md "
        "says which). Each cell: ours (the paper's Table 2).",
        "",
        "### Every evaluation",
        "",
    ])  # fmt: skip
    header = ["policy", "budget"] + [f"{s} {m[1]}" for s in SCENARIOS for m in METRICS]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "---|" * len(header))
    for label, by_scenario in rows.items():
        paper = paper_row(label)
        any_eval = next(iter(by_scenario.values()))
        budget = any_eval.get("trained_env_steps")
        budget_text = f"{budget / 1e6:.2f}M steps" if budget else "-"
        cells = [label, budget_text]
        for s in SCENARIOS:
            e = by_scenario.get(s)
            for i, (key, _, fmt) in enumerate(METRICS):
                ours = fmt.format(e[key]) if e else "-"
                if s in paper:
                    ours += f" ({fmt.format(paper[s][i])})"
                cells.append(ours)
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.extend(render_failures(rows))
    lines.extend(render_distillation(evaluations))
    lines.extend(render_sil_agreement(evaluations))
    lines.append("Episodes and seeds per cell:")
    lines.append("")
    for label, by_scenario in rows.items():
        parts = [f"{s}: {e['episodes']} from seed {e.get('seed', '?')}" for s, e in sorted(by_scenario.items())]
        lines.append(f"- {label}: " + "; ".join(parts))
    return "\n".join(lines) + "\n"


# -- the shipped policy ------------------------------------------------------------------------------------------
SHIPPED_ROLES = (("actor.pt", "teacher (torch)"), ("teacher.onnx", "teacher (ONNX)"), ("student.pt", "student (torch)"),
                 ("student.onnx", "student (ONNX)"))  # fmt: skip


def shipped_evaluations(evaluations: list[dict], folder: str) -> list[tuple[str, dict]]:
    """(role, evaluation) of the shipped policy folder's files, in-process first, then SIL."""
    found = []
    for e in evaluations:
        run, name = policy_key(e).split("/", 1)
        if run != folder or is_sampled(e):
            continue
        if "clock" in e:
            found.append((f"SIL {e['clock']} (ONNX)", e))
        else:
            found.extend((role, e) for file, role in SHIPPED_ROLES if file == name)
    order = [role for _, role in SHIPPED_ROLES]
    return sorted(found, key=lambda r: (not is_papers_world(r[1]), "SIL" in r[0], r[0] not in order or order.index(r[0]),
                                        SCENARIOS.index(r[1]["scenario"])))  # fmt: skip


def render_shipped(evaluations: list[dict]) -> list[str]:
    """The policy `swarmnav sil` flies: teacher, student, ONNX and SIL, the paper's world first."""
    from swarmnav.policies import FLOWN_POLICY_FOLDER

    found = shipped_evaluations(evaluations, FLOWN_POLICY_FOLDER)
    if not found:
        return []
    paper = PAPER_TABLE_2["EC-InforMAPPO-CL"]
    from swarmnav.policies import FLOWN_POLICY_FILE

    lines = [
        "## The shipped policy",
        "",
        f"policies/{FLOWN_POLICY_FOLDER}/: the ONNX file `swarmnav sil` flies ({FLOWN_POLICY_FILE}) through the "
        "runtime, Zenoh, the bridges and the simulated MAVLink vehicles (docs/FLIGHT.md), the torch actor it was "
        "exported from and, where it was distilled, its teacher (actor.pt), each evaluated in process on the same "
        "episodes, and SIL runs of that file. It was trained "
        "longer than the paper's 5M env steps (docs/TRAINING.md); the paper's column is EC-InforMAPPO-CL, the policy "
        "alone: rows behind the shield (docs/FLIGHT.md) are the runtime's safety filter on top. Rows in the paper's "
        "world first.",
        "",
        "| flown | world | scenario | episodes | success % | collision % | coll. freq | timeout % | return | paper "
        "(success / collision %) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for role, e in found:
        world = split_mark(row_label({**e, "label": "-"}))[1].replace("] [", ", ").strip(" []") or "the paper's"
        p = paper.get(e["scenario"])
        timeout = f"{e['timeout_rate']:.1f}" if "timeout_rate" in e else "-"
        shield = shield_of(e)
        flown = role if shield == "off" else f"{role} behind the {shield} shield"
        lines.append(
            f"| {flown} | {world} | {e['scenario']} | {e['episodes']} | {e['success_rate']:.1f} | "
            f"{e['collision_rate']:.1f} | {e['collision_frequency']:.3f} | {timeout} | {e['average_return']:.1f} | "
            f"{f'{p[1]:.1f} / {p[2]:.1f}' if p else '-'} |"
        )
    lines.append("")
    folder = Path(found[0][1]["_path"]).parent if "_path" in found[0][1] else None
    for parity in sorted(folder.glob("parity_*.json")) if folder is not None else []:
        report = json.loads(parity.read_text())
        loops = report.get("closed_loop") or {}
        differ = sum(v.get("differing_episodes", 0) for v in loops.values())
        episodes = sum(v.get("episodes", 0) for v in loops.values())
        lines.append(
            f"Parity of {Path(report['policy']).name} and {Path(report['onnx']).name} ({parity.name}, "
            f"`swarmnav parity`): largest action difference "
            f"{report['max_abs_diff']:.2g} {report.get('units', '')} over {report['observations']:,} observations; "
            f"closed loop, {differ} of {episodes} episodes end differently (docs/EXPORT.md)."
        )
        lines.append("")
    return lines


# -- the safety shield -------------------------------------------------------------------------------------------
def render_shield(evaluations: list[dict]) -> list[str]:
    """Each policy with and without the runtime's shield on the same episodes, the paper's world only."""
    pairs: dict[tuple, dict[str, dict]] = {}
    for e in evaluations:
        if is_papers_world(e):
            key = (e.get("policy", "?"), e["scenario"], e.get("seed"), e["episodes"])
            pairs.setdefault(key, {})[shield_of(e)] = e
    pairs = {k: v for k, v in pairs.items() if "off" in v and len(v) > 1}
    if not pairs:
        return []
    lines = [
        "## The safety shield",
        "",
        "The runtime's control-barrier-function shield (`--shield cbf`, docs/FLIGHT.md) behind each policy, against "
        "the policy alone on the same episodes. Success / collision / timeout % of UAVs; the shield's counters: "
        "the share of ego accelerations it changed, the mean change, and the steps where no safe acceleration "
        "existed (it then brakes at the limit).",
        "",
        "| policy | scenario | episodes | alone | behind the shield | changed | mean abs(delta a) m/s^2 | infeasible steps |",
        "|---|---|---|---|---|---|---|---|",
    ]
    order = {s: i for i, s in enumerate(SCENARIOS)}
    for (policy, scenario, _, episodes), by_mode in sorted(pairs.items(), key=lambda kv: (kv[0][0], order[kv[0][1]])):
        alone = by_mode["off"]
        for mode, e in sorted(by_mode.items()):
            if mode == "off":
                continue
            c = e.get("shield") or {}
            lines.append(
                f"| {policy_key(e) if '/' in policy else policy} | {scenario} | {episodes} | {_outcome(alone)} | "
                f"{_outcome(e)} | {100 * c.get('intervention_rate', float('nan')):.1f} % | "
                f"{c.get('mean_delta_a_mps2', float('nan')):.2f} | {c.get('infeasible_steps', '-')} |"
            )
    return lines + [""]


def _outcome(e: dict) -> str:
    return f"{e['success_rate']:.1f} / {e['collision_rate']:.1f} / {e.get('timeout_rate', float('nan')):.1f}"


# -- the return scale --------------------------------------------------------------------------------------------
def mean_start_to_target_m(scenario: str, seed: int, episodes: int) -> float:
    """The mean straight-line distance from a UAV's start to its target over the scenarios of these seeds."""
    from swarmnav.sim_hil.scenario import generate_scenario, scenario_config

    config = scenario_config(scenario)
    distances = [np.linalg.norm(s.targets - s.starts, axis=-1).mean()
                 for s in (generate_scenario(config, seed + i) for i in range(episodes))]  # fmt: skip
    return float(np.mean(distances))


def render_return_scale(evaluations: list[dict]) -> list[str]:
    """Why our returns are about 115 where the paper's best are about 197: the same seven terms, summed over
    fewer steps of holding at the target. Worked on the shipped teacher's hard evaluation in the paper's world."""
    from swarmnav.policies import FLOWN_POLICY_FOLDER
    from swarmnav.sim_hil.scenario import WorldConfig
    from swarmnav.sim_hil.world import ARRIVAL_REWARD, HOLD_REWARD

    shipped = shipped_evaluations(evaluations, FLOWN_POLICY_FOLDER)
    teacher = [e for role, e in shipped if role.startswith("teacher") and e["scenario"] == "hard" and is_papers_world(e)]
    teacher = [e for e in teacher if e.get("per_episode")]
    if not teacher:
        return []
    e = teacher[0]
    config = WorldConfig()
    successful = [r for x in e["per_episode"] for r, a, c in zip(x["returns"], x["arrived"], x["collisions"]) if a and c == 0]
    ours = float(np.mean(successful))
    d0 = mean_start_to_target_m("hard", int(e["seed"]), len(e["per_episode"]))
    move = 10.0 * (d0 - config.d_min_m)  # w_move 10 times the distance flown down to d_min
    fixed = ARRIVAL_REWARD + move
    paper_return, paper_success = PAPER_TABLE_2["EC-InforMAPPO-CL"]["hard"][:2]
    paper_per_success = paper_return / (paper_success / 100.0)  # an upper bound on what its failures cost it
    hold_steps = (paper_per_success - ours) / HOLD_REWARD
    return [
        "## Why our returns are on another scale",
        "",
        "The reward is the paper's, term for term and weight for weight (sim_hil/world.py `reward_terms`): arrival "
        f"{ARRIVAL_REWARD:g} once, move 10 x the metres gained, orientation 0.5 x cos per step, time -0.05 per step "
        f"away, hold {HOLD_REWARD:g} per step at the target, collision -100, safety 2.5 x (d_other - d_safe). What "
        "differs is how many steps a UAV spends holding at its target, which no figure of the paper fixes:",
        "",
        f"- Arrival and move are fixed by the world: {ARRIVAL_REWARD:g} + 10 x {d0 - config.d_min_m:.2f} m (the mean "
        f"start-to-target distance over these {len(e['per_episode'])} hard worlds, {d0:.2f} m, less d_min) = {fixed:.1f} "
        "for every UAV that arrives.",
        f"- A successful UAV of the shipped teacher (hard, the paper's world) returns {ours:.1f} on average: "
        f"{ours - fixed:.1f} from orientation (at most 0.5 a step) and hold ({HOLD_REWARD:g} a step), so at most about "
        f"{(ours - fixed) / HOLD_REWARD:.0f} steps of holding at its target. Its episodes last "
        f"{e.get('mean_episode_steps', float('nan')):.1f} steps on average and end when the last UAV has arrived or "
        f"crashed; at its top speed, {config.v_max_mps:g} m/s with steps of {config.dt_s:g} s (ours: the paper gives "
        f"neither), a UAV needs at least {math.ceil((d0 - config.d_min_m) / (config.v_max_mps * config.dt_s))} steps "
        "to cover that distance.",
        f"- The paper's EC-InforMAPPO-CL returns {paper_return:.2f} on hard with {paper_success:.1f} % success: at "
        f"least {paper_per_success:.1f} per successful UAV, {paper_per_success - fixed:.1f} from orientation and hold, "
        f"about {hold_steps:.0f} more steps of holding at {HOLD_REWARD:g} per step than ours. Its UAVs wait at their "
        "targets far longer: longer episodes (its step length and speeds are not given) or episodes that run to the "
        "100-step limit.",
        "",
        "So returns compare only within one column of our tables; success, collision rate and collision frequency "
        "are on the paper's scale.",
        "",
    ]


def uav_outcomes(e: dict) -> dict[str, float] | None:
    """metrics.outcome_split of an evaluation's UAVs; None without per-episode records."""
    episodes = e.get("per_episode")
    if not episodes:
        return None
    return outcome_split(np.concatenate([x["arrived"] for x in episodes]), np.concatenate([x["collisions"] for x in episodes]))


def render_failures(rows: dict[str, dict[str, dict]], scenario: str = "hard") -> list[str]:
    """How each row's UAVs end on one scenario: the split behind success and collision rate."""
    outcomes = {label: uav_outcomes(by[scenario]) for label, by in rows.items() if scenario in by}
    outcomes = {label: o for label, o in outcomes.items() if o is not None}
    if not outcomes:
        return []
    names = list(next(iter(outcomes.values())))
    lines = [
        f"### How the UAVs end ({scenario})",
        "",
        "Every UAV of every episode is one of these (% of UAVs); success and collision rate above are the first "
        "column and the sum of the middle two. The paper reports no such split. The last column splits the "
        "collision frequency by what was touched (events per UAV per episode: obstacle / UAV / wall), where the "
        "evaluation recorded it.",
        "",
        "| policy | " + " | ".join(f"{n} %" for n in names) + " | collisions: obstacle / UAV / wall |",
        "|---|" + "---|" * (len(names) + 1),
    ]
    for label, o in outcomes.items():
        kinds = rows[label][scenario].get("collision_frequency_by_kind")
        split = " / ".join(f"{kinds[k]:.3f}" for k in COLLISION_KINDS) if kinds else "-"
        lines.append(f"| {label} | " + " | ".join(f"{o[n]:.1f}" for n in names) + f" | {split} |")
    return lines + [""]


# -- the same episodes flown two ways: teacher / student / ONNX, and SIL / in-process -----------------------
def policy_key(e: dict) -> str:
    """The policy file as RUN/FILE (``ec-informappo-cl20m/student.onnx``), whether the JSON holds it relative or
    absolute."""
    path = Path(e.get("policy", "?"))
    return f"{path.parent.name}/{path.name}"


def episode_outcomes(e: dict) -> dict[int, tuple]:
    """Each episode's outcome by scenario seed: every UAV's (arrived, collided). Empty without per-episode records."""
    return {x["seed"]: tuple((bool(a), c > 0) for a, c in zip(x["arrived"], x["collisions"])) for x in e.get("per_episode") or []}


def differing_episodes(a: dict, b: dict) -> tuple[int, int] | None:
    """(episodes of ``a`` whose outcome differs in ``b``, episodes compared); None unless b flew all of a's."""
    oa, ob = episode_outcomes(a), episode_outcomes(b)
    if not oa or not set(oa) <= set(ob):
        return None
    return sum(oa[s] != ob[s] for s in oa), len(oa)


def rates_on(e: dict, seeds) -> str:
    """Success / collision % of ``e``'s UAVs on the episodes of these seeds (all of which ``e`` flew)."""
    outcomes = episode_outcomes(e)
    uavs = [uav for s in seeds for uav in outcomes[s]]
    success = 100 * np.mean([arrived and not collided for arrived, collided in uavs])
    return f"{success:.1f} / {100 * np.mean([collided for _, collided in uavs]):.1f}"


def _world_of(e: dict) -> tuple:
    return (e["scenario"], placement_of(e), e.get("seed"))


def _flown_as(e: dict) -> tuple:
    """What else decides the episodes' outcomes besides the scenarios: the collision model, the walls, the shield."""
    return (collision_model_of(e), e.get("boundary", "collision"), shield_of(e))


def _rates(e: dict) -> str:
    return f"{e['success_rate']:.1f} / {e['collision_rate']:.1f}"


def render_distillation(evaluations: list[dict]) -> list[str]:
    """Teacher (actor.pt), student (student.pt) and its ONNX export (student.onnx) on the same episodes."""
    roles = {"actor.pt": "teacher", "student.pt": "student", "student.onnx": "onnx"}
    groups: dict[tuple, dict[str, dict]] = {}
    for e in evaluations:
        key = policy_key(e)
        run, name = key.split("/", 1)
        if name in roles and "clock" not in e and not is_sampled(e):
            groups.setdefault((run, *_world_of(e), *_flown_as(e)), {})[roles[name]] = e
    rows = [(k, g) for k, g in groups.items() if "teacher" in g and "student" in g]
    if not rows:
        return []
    lines = [
        "### Distillation and export: teacher, student and ONNX on the same episodes",
        "",
        "Success / collision % of a run's teacher (actor.pt), its distilled student (student.pt) and the student's "
        "ONNX export (student.onnx, run by onnxruntime), each evaluated in process on the same scenario seeds; "
        "the last column counts the episodes in which any UAV ends differently (arrived, collided) under ONNX than "
        "under torch (docs/EXPORT.md).",
        "",
        "| run | scenario | placement | episodes | teacher | student | student - teacher (success) | ONNX "
        "| ONNX vs torch: episodes that differ |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (run, scenario, placement, *_), g in sorted(rows, key=lambda r: (r[0][0], r[0][2], SCENARIOS.index(r[0][1]),
                                                                         r[0][4:])):  # fmt: skip
        t, st, onnx = g["teacher"], g["student"], g.get("onnx")
        delta = st["success_rate"] - t["success_rate"]
        parity = differing_episodes(onnx, st) if onnx else None
        lines.append(
            f"| {run} | {scenario} | {placement} | {st['episodes']} | {_rates(t)} | {_rates(st)} | {delta:+.1f} | "
            f"{_rates(onnx) if onnx else '-'} | {f'{parity[0]} of {parity[1]}' if parity else '-'} |"
        )
    return lines + [""]


def _latency_text(e: dict) -> str:
    lat = e.get("setpoint_latency") or {}
    if "median_us" not in lat:
        return "-"
    return f"{lat['median_us'] / 1000:.2f} / {lat['p99_us'] / 1000:.2f}"


def render_sil_agreement(evaluations: list[dict]) -> list[str]:
    """Every SIL run against the same policy file flown in process on the same episodes (and a realtime run
    against lockstep SIL on them too)."""
    sil = [e for e in evaluations if "clock" in e]
    if not sil:
        return []
    lines = [
        "### SIL against the in-process evaluation",
        "",
        "Each `swarmnav sil` run (the exported actor flown through the runtime, Zenoh, the bridges and MAVLink "
        "vehicles, docs/FLIGHT.md) beside `swarmnav eval` of the same ONNX file on the same scenario seeds, and a "
        "realtime run beside the lockstep run on its seeds: episodes in which any UAV ends differently (arrived, "
        "collided). Latency: from a vehicle's state to the setpoint that answers it, at the vehicles, median / "
        "p99 ms.",
        "",
        "| SIL run | placement | episodes | success / collision % | compared with | on these episodes "
        "| episodes that differ | setpoint latency ms |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in sorted(sil, key=lambda e: (policy_key(e), placement_of(e), e["clock"])):
        refs = [r for r in evaluations if r is not e and policy_key(r) == policy_key(e) and _world_of(r)[:2] == _world_of(e)[:2]
                and _flown_as(r) == _flown_as(e) and not is_sampled(r)]  # fmt: skip
        refs = [r for r in refs if "clock" not in r or (e["clock"] == "realtime" and r["clock"] == "lockstep")]
        compared = []
        for r in sorted(refs, key=lambda r: "clock" in r):
            diff = differing_episodes(e, r)
            if diff is None:
                continue
            name = f"SIL {r['clock']}" if "clock" in r else "in-process eval"
            compared.append((name, rates_on(r, episode_outcomes(e)), diff))
        if not compared:
            compared = [("-", "-", None)]
        for name, rates, diff in compared:
            lines.append(
                f"| {e['clock']}, {policy_key(e)} | {e.get('placement', 'separated')} | {e['episodes']} | {_rates(e)} | "
                f"{name} | {rates} | {f'{diff[0]} of {diff[1]}' if diff else '-'} | {_latency_text(e)} |"
            )
    return lines + [""]


def episode_success(e: dict) -> np.ndarray | None:
    """Each episode's fraction of successful UAVs, from the JSON's per-episode records (None without them)."""
    episodes = e.get("per_episode")
    if not episodes:
        return None
    return np.array([np.mean([a and c == 0 for a, c in zip(x["arrived"], x["collisions"])]) for x in episodes])


def episode_return(e: dict) -> np.ndarray | None:
    """Each episode's mean return over its UAVs, from the JSON's per-episode records (None without them)."""
    episodes = e.get("per_episode")
    if not episodes:
        return None
    return np.array([np.mean(x["returns"]) for x in episodes])


def permutation_p_value(fa: np.ndarray, fb: np.ndarray, permutations: int = PERMUTATIONS) -> float | None:
    """Two-sided p-value of the difference in means of two samples of episodes: the share of ``permutations``
    random relabellings (fixed seed, so a table is the same every time it is built) at least as far apart as
    observed, counting the observed labelling. None when there is nothing to judge by (every value the same)."""
    x = np.concatenate([fa, fb])
    if np.all(x == x[0]):
        return None
    observed = abs(fa.mean() - fb.mean())
    rng = np.random.default_rng(0)
    at_least, done = 0, 0
    while done < permutations:
        rows = min(1000, permutations - done)
        shuffled = rng.permuted(np.broadcast_to(x, (rows, len(x))), axis=1)
        diffs = np.abs(shuffled[:, : len(fa)].mean(axis=1) - shuffled[:, len(fa) :].mean(axis=1))
        at_least += int((diffs >= observed - 1e-9 * max(1.0, observed)).sum())
        done += rows
    return (at_least + 1) / (permutations + 1)


def success_p_value(a: dict, b: dict, permutations: int = PERMUTATIONS) -> float | None:
    """Two-sided p-value of the difference in success rate between a and b; None when there is nothing to
    judge by (every episode of both the same, e.g. both 0 %).

    Episodes are the independent trials (the UAVs of one episode are not). With per-episode records it is a
    permutation test of the mean per-episode success fraction: exact enough for rare successes, where a
    normal approximation calls a difference from a handful of episodes. Without records, a pooled
    two-proportion z-test with one trial per episode."""
    fa, fb = episode_success(a), episode_success(b)
    if fa is not None and fb is not None and len(fa) and len(fb):
        return permutation_p_value(fa, fb, permutations)
    n1, n2 = a["episodes"], b["episodes"]
    p1, p2 = a["success_rate"] / 100.0, b["success_rate"] / 100.0
    pooled = (p1 * n1 + p2 * n2) / (n1 + n2)
    if pooled in (0.0, 1.0):
        return None
    z = (p1 - p2) / math.sqrt(pooled * (1 - pooled) * (1 / n1 + 1 / n2))
    return math.erfc(abs(z) / math.sqrt(2))


def return_p_value(a: dict, b: dict, permutations: int = PERMUTATIONS) -> float | None:
    """Two-sided p-value of the difference in average return, the same permutation test over episodes; None
    without per-episode records (a mean alone says nothing of the spread)."""
    fa, fb = episode_return(a), episode_return(b)
    if fa is None or fb is None or not len(fa) or not len(fb):
        return None
    return permutation_p_value(fa, fb, permutations)


def verdict(p: float | None, a: dict, b: dict, key: str = "success_rate") -> str:
    if p is None:
        return f"cannot tell (both {a['success_rate']:.0f} %)" if key == "success_rate" else "-"
    if p >= P_CALL:
        return "no clear difference"
    return "holds" if a[key] > b[key] else "reversed"


def p_text(p: float | None) -> str:
    floor = 1 / (PERMUTATIONS + 1)  # no relabelling was as far apart: p is at most this
    return "-" if p is None else (f"<= {floor:.4f}" if p <= floor * 1.000001 else f"{p:.4f}")


def split_training_world(label: str) -> tuple[str, str]:
    """A label (without placement mark) as (its name, its " (trained on X worlds)" suffix or "")."""
    m = TRAINED_ON.search(label)
    return (label, "") if m is None else (label[: m.start()], m.group(0))


def claim_pairs(rows: dict[str, dict[str, dict]]) -> list[tuple[str, str, str]]:
    """(better, worse, scenario) of every claim whose two rows are both here, flown on the same obstacle placement
    and trained on the same worlds (the same " (trained on X worlds)" suffix, or none)."""
    marks = sorted({(split_training_world(split_mark(label)[0])[1], split_mark(label)[1]) for label in rows})
    pairs = [
        (a + trained + mark, b + trained + mark, "hard")
        for trained, mark in marks
        for a, b in CURRICULUM_CLAIMS
        if "hard" in rows.get(a + trained + mark, {}) and "hard" in rows.get(b + trained + mark, {})
    ]
    groups: dict[tuple[str, str, str, str], dict[str, str]] = {}
    for label in rows:
        base, mark = split_mark(label)
        base, trained = split_training_world(base)
        m = FROM_SCRATCH.match(base)
        if m and m["scenario"] in rows[label]:
            groups.setdefault((m["budget"], m["scenario"], trained, mark), {})[m["algo"]] = label
    for (_, scenario, _, _), by_algo in groups.items():
        pairs += [(by_algo[a], by_algo[b], scenario) for a, b in ORDERING if a in by_algo and b in by_algo]
    return pairs


def replica_claim_pairs(cells: dict[str, dict[str, dict]]) -> list[tuple[str, str, str]]:
    """(better, worse, scenario) of the paper's claims among the Table 2 replica's systems, where both cells exist:
    its ordering of the algorithms on every scenario, then its curriculum claims on hard."""
    both = lambda a, b, scenario: scenario in cells.get(a, {}) and scenario in cells.get(b, {})  # noqa: E731
    pairs = [(a, b, scenario) for scenario in SCENARIOS for a, b in ORDERING if both(a, b, scenario)]
    return pairs + [(a, b, "hard") for a, b in REPLICA_CURRICULUM_CLAIMS if both(a, b, "hard")]


def render_claims(rows: dict[str, dict[str, dict]], pairs: list[tuple[str, str, str]], title: str) -> list[str]:
    """The claims table for ``pairs`` of ``rows`` ({label: {scenario: evaluation}}) under ``title``."""
    if not pairs:
        return []
    lines = [
        title,
        "",
        f"Success rates, ours (paper's): the paper's claims are about success. A difference is called at p < "
        f"{P_CALL:g}: a two-sided permutation test with episodes as the trials ({PERMUTATIONS:,} relabellings; "
        "`swarmnav.sim_hil.results.success_p_value`). Average return (the paper reports it, but claims nothing "
        "by it) is judged by the same test over each episode's mean return: it still orders policies that "
        "never succeed.",
        "",
        "| claim | scenario | success % | p | on our world | return | p | in return |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for better, worse, scenario in pairs:
        a, b = rows[better][scenario], rows[worse][scenario]
        pa, pb = paper_row(better).get(scenario), paper_row(worse).get(scenario)
        paper = f" ({pa[1]:.1f} vs {pb[1]:.1f})" if pa and pb else ""
        p, p_ret = success_p_value(a, b), return_p_value(a, b)
        lines.append(
            f"| {better} > {worse} | {scenario} | {a['success_rate']:.1f} vs {b['success_rate']:.1f}{paper} | "
            f"{p_text(p)} | {verdict(p, a, b)} | {a['average_return']:.1f} vs {b['average_return']:.1f} | "
            f"{p_text(p_ret)} | {verdict(p_ret, a, b, 'average_return')} |"
        )
    lines.append("")
    return lines


def write_results_table(root, out: str | Path) -> Path:
    """docs/RESULTS.md (``out``) from every evaluation JSON under ``root``, and table2.json beside it."""
    from swarmnav.sim_hil.table2 import table2_cells, write_table2_json

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    evaluations = collect_evaluations(root)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(render_table(evaluations))
    tmp.replace(out)
    write_table2_json(table2_cells(evaluations), out.parent / "table2.json")
    return out
