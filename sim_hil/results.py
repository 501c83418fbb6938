"""The results table (docs/RESULTS.md), regenerated from evaluation JSONs, with the paper's Table 2 beside ours.

Every evaluation JSON written by `swarmnav eval --json` (or the training deliverables) carries
its policy, scenario and metrics. Rows are labelled by the JSON's ``label`` (set for trained
policies: the algorithm and curriculum) or else its ``policy``.

Below the table, the paper's claims: each is two rows compared on one scenario's success rate,
judged by a permutation test over episodes (a difference is called at p < 0.05; success_p_value),
with the paper's two figures beside ours. Rows named "ALGO (BUDGET, SCENARIO only)" (a from-scratch run of
one scenario, scripts/train_budget.sh) are grouped by budget and scenario, and each group is
checked against the paper's ordering EC-InforMAPPO > InforMAPPO > RMAPPO > RMATD3, RMADDPG.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.sim_hil.metrics import COLLISION_KINDS, outcome_split
from swarmnav.sim_hil.scenario import DEFAULT_PLACEMENT, LEGACY_PLACEMENT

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


PLACEMENT_MARK = re.compile(r"\s*\[\w+ placement\]")
TRAINED_ON = re.compile(r" \(trained on \w+ worlds\)$")  # rows of runs trained on other worlds than the first runs


def split_mark(label: str) -> tuple[str, str]:
    """A row label as (label without its placement mark, the mark with its leading space or "")."""
    m = PLACEMENT_MARK.search(label)
    return (label, "") if m is None else (label[: m.start()] + label[m.end() :], m.group(0))


def placement_of(e: dict) -> str:
    """The obstacle placement an evaluation flew (JSONs written before it was recorded: the legacy default)."""
    return e.get("placement", LEGACY_PLACEMENT)


def row_label(e: dict) -> str:
    """An evaluation's row: its label, marked "[P placement]" unless its worlds used the default placement."""
    label = e.get("label") or e.get("policy", "?")
    placement = placement_of(e)
    if placement != DEFAULT_PLACEMENT and not split_mark(label)[1]:
        label = f"{label} [{placement} placement]"
    return label


def render_table(evaluations: list[dict]) -> str:
    rows: dict[str, dict[str, dict]] = {}
    for e in evaluations:
        rows.setdefault(row_label(e), {})[e["scenario"]] = e
    rows = dict(sorted(rows.items(), key=lambda row: split_mark(row[0])[1]))  # the default placement's rows first
    lines = [
        "# Results",
        "",
        "Generated by `swarmnav table`; do not edit by hand. Each cell: ours (paper's Table 2 in brackets).",
        "Evaluation: deterministic actions, episode i on scenario seed `seed + i`. Unmarked rows flew the default "
        f"obstacle placement, `{DEFAULT_PLACEMENT}` (every centre anywhere in the 6 x 6 x 2 box, the paper's words); "
        "rows marked [separated placement] flew worlds whose obstacles lie fully inside the arena and never overlap "
        "(the default of sessions 1-7), [uniform placement] fully inside and placed independently (docs/WORLD.md). "
        "The mark names the worlds a row was evaluated on, not those it was trained on (docs/TRAINING.md says which).",
        "",
    ]
    from swarmnav.sim_hil.table2 import render_table2, table2_cells

    lines.extend(render_table2(table2_cells(evaluations)))
    lines.extend(["## Every evaluation", ""])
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
    lines.extend(render_claims(rows))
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
        f"## How the UAVs end ({scenario})",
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


def _rates(e: dict) -> str:
    return f"{e['success_rate']:.1f} / {e['collision_rate']:.1f}"


def render_distillation(evaluations: list[dict]) -> list[str]:
    """Teacher (actor.pt), student (student.pt) and its ONNX export (student.onnx) on the same episodes."""
    roles = {"actor.pt": "teacher", "student.pt": "student", "student.onnx": "onnx"}
    groups: dict[tuple, dict[str, dict]] = {}
    for e in evaluations:
        key = policy_key(e)
        run, name = key.split("/", 1)
        if name in roles and "clock" not in e:
            groups.setdefault((run, *_world_of(e)), {})[roles[name]] = e
    rows = [(k, g) for k, g in groups.items() if "teacher" in g and "student" in g]
    if not rows:
        return []
    lines = [
        "## Distillation and export: teacher, student and ONNX on the same episodes",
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
    for (run, scenario, placement, _seed), g in sorted(rows, key=lambda r: (r[0][0], r[0][2], SCENARIOS.index(r[0][1]))):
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
        "## SIL against the in-process evaluation",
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
        refs = [r for r in evaluations if r is not e and policy_key(r) == policy_key(e) and _world_of(r)[:2] == _world_of(e)[:2]]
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


def render_claims(rows: dict[str, dict[str, dict]]) -> list[str]:
    pairs = claim_pairs(rows)
    if not pairs:
        return []
    lines = [
        "## The paper's claims",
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
