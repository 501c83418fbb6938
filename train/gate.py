"""The gate: a cheap A/B of the training world before any long run (`swarmnav gate`).

Every arm trains EC-InforMAPPO from scratch with the same seed, 1M env steps on easy and, separately, 2M on hard
(`--curriculum none`), and is judged on 1000 validation episodes (scenario seeds from 1,500,000: neither training,
below 1,000,000, nor the final evaluation, 1,000,000 + 1000, uses them) of the scenario it trained on, in the
paper's world (crash, walls a collision). First the collision model (`crash` against `fly-on`), then, each on the
winner's world, one change at a time: a constant learning rate, walls that only stop a UAV, d_other between centres.

The gate is resumable: a run with a finished actor is skipped, a run with a checkpoint resumes, an evaluation whose
JSON exists is not repeated. `swarmnav gate --report` writes the table (docs/GATE.md) and the curves (one PNG).
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from swarmnav.args import flag_of
from swarmnav.runtime.errors import SwarmnavError

VALIDATION_SEED = 1_500_000
VALIDATION_EPISODES = 1000
GATE_SEED = 0
STEPS = {"easy": 1_000_000, "hard": 2_000_000}


@dataclass(frozen=True)
class Arm:
    name: str
    what: str  # the one thing this arm changes, in words
    overrides: tuple[str, ...]  # MAPPOConfig options as KEY=VALUE (given as `--key value`), on top of BASE_WORLD
    lr_schedule: str = "curriculum"  # explicit, so that a later change of a default does not change an arm
    baseline: str | None = None  # the arm it is compared with (same seeds, one change)
    # A second reading of the world that the arm changes: the arm and its baseline are also judged in it, because an
    # arm that changes the world itself (walls that stop) is otherwise only judged by the world it left.
    also_judged: tuple[str, ...] = ()  # extra `swarmnav eval` flags
    also_judged_as: str = ""  # the reading's name, the suffix of its validation JSON


# Every arm states the world it trains in, so that adopting a winner as the default never changes an arm's meaning.
BASE_WORLD = ("boundary=collision", "d_other=surface")

WORLD_ARMS = (
    Arm("crash", "a collision ends the UAV's flight (the paper's world)", ("collision_model=crash",)),
    Arm("fly-on", "a collided UAV flies on", ("collision_model=fly-on",), baseline="crash"),
)


def variant_arms(winner: str) -> tuple[Arm, ...]:
    """The three changes tried on the winning collision model, each against the winner itself."""
    world = f"collision_model={winner}"
    return (
        Arm(f"{winner}+lr-constant", "a constant learning rate (MAPPO's default) instead of a linear decay to 5 %",
            (world,), lr_schedule="constant", baseline=winner),
        Arm(f"{winner}+walls-stop", "walls stop the UAV, no penalty, not a collision",
            (world, "boundary=stop"), baseline=winner, also_judged=("--boundary", "stop"), also_judged_as="walls_stop"),
        Arm(f"{winner}+d-other-centre", "the safety term's d_other between centres (the paper's d_ij)",
            (world, "d_other=centre"), baseline=winner),
    )  # fmt: skip


def run_dir(out: Path, arm: str, scenario: str) -> Path:
    return out / f"{arm}-{scenario}"


def run_swarmnav(*args: str) -> None:
    """Run a swarmnav subcommand in a child process (its own torch, its own compile), one clear line if it fails."""
    command = [sys.executable, "-m", "swarmnav.cli", *args]
    print("+ swarmnav " + " ".join(args), flush=True)
    done = subprocess.run(command, check=False)
    if done.returncode != 0:
        raise SwarmnavError(f"swarmnav {args[0]} exited with {done.returncode}: " + " ".join(args))


def train_arm(out: Path, arm: Arm, scenario: str, fast: bool = True) -> Path:
    """Train one arm on one scenario (or resume it); returns the final actor."""
    folder = run_dir(out, arm.name, scenario)
    actor = folder / "actor.pt"
    if actor.exists():
        return actor
    args = ["train", "--curriculum", "none", "--scenario", scenario, "--steps", str(STEPS[scenario]),
            "--seed", str(GATE_SEED), "--out", str(folder), "--quiet"]  # fmt: skip
    if fast:
        args += ["--compile", "--update-procs", "2", "--rollout-procs", "2"]
    if (folder / "checkpoint.pt").exists():
        args.append("--resume")
    else:
        overrides = dict(pair.split("=", 1) for pair in BASE_WORLD + arm.overrides)  # the arm's own settings win
        for key, value in overrides.items():
            args += [flag_of(key), value]
        args += ["--lr-schedule", arm.lr_schedule]
    run_swarmnav(*args)
    return actor


def validate_arm(out: Path, arm: Arm, scenario: str) -> Path:
    """1000 validation episodes of the arm's final actor on its scenario, in the paper's world (and, for an arm that
    changes the world, the arm and its baseline in that arm's reading too)."""
    report = validate(run_dir(out, arm.name, scenario), scenario)
    if arm.also_judged:
        for name in (arm.name, arm.baseline):
            validate(run_dir(out, name, scenario), scenario, arm.also_judged, arm.also_judged_as)
    return report


def validate(folder: Path, scenario: str, flags: tuple[str, ...] = (), reading: str = "") -> Path:
    report = folder / (f"validation_{reading}.json" if reading else "validation.json")
    if not report.exists():
        run_swarmnav("eval", "--policy", str(folder / "actor.pt"), "--scenario", scenario, "--episodes",
                     str(VALIDATION_EPISODES), "--seed", str(VALIDATION_SEED), "--quiet", "--json", str(report),
                     *flags)  # fmt: skip
    return report


def success_rate(report: Path) -> float:
    return float(json.loads(report.read_text())["success_rate"])


def winner_of(out: Path) -> str:
    """The collision model whose hard run validates better (success), the easy run breaking a tie."""
    score = {arm.name: (success_rate(validate_arm(out, arm, "hard")), success_rate(validate_arm(out, arm, "easy")))
             for arm in WORLD_ARMS}  # fmt: skip
    return max(score, key=lambda name: score[name])


def run_gate(out: str | Path, fast: bool = True) -> str:
    """Every arm, in order (the collision model first, then the variants on its winner); returns the winner."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for arm in WORLD_ARMS:
        for scenario in STEPS:
            train_arm(out, arm, scenario, fast)
            validate_arm(out, arm, scenario)
    winner = winner_of(out)
    (out / "winner.txt").write_text(winner + "\n")
    for arm in variant_arms(winner):
        for scenario in STEPS:
            train_arm(out, arm, scenario, fast)
            validate_arm(out, arm, scenario)
    return winner


# -- the report ------------------------------------------------------------------------------------------------
def paired_difference(a: Path, b: Path, flips: int = 100_000, seed: int = 0) -> tuple[float, float]:
    """Mean per-episode difference in success (points, a - b) over the seeds both hold, and its sign-flip p."""
    from swarmnav.sim_hil.results import episode_outcomes

    def per_episode(path: Path) -> dict[int, float]:
        outcomes = episode_outcomes(json.loads(path.read_text()))
        return {s: float(np.mean([arrived and not collided for arrived, collided in uavs])) for s, uavs in outcomes.items()}

    ea, eb = per_episode(a), per_episode(b)
    seeds = sorted(set(ea) & set(eb))
    diff = np.array([ea[s] - eb[s] for s in seeds]) * 100.0
    return float(diff.mean()), sign_flip_p(diff, flips, seed)


def sign_flip_p(diff: np.ndarray, flips: int, seed: int) -> float:
    """Two-sided p of the mean of ``diff`` under random sign flips of its entries."""
    rng = np.random.default_rng(seed)
    observed = abs(diff.mean())
    hits = 0
    for start in range(0, flips, 10_000):
        n = min(10_000, flips - start)
        signs = rng.choice((-1.0, 1.0), size=(n, len(diff)))
        hits += int((np.abs((signs * diff).mean(axis=1)) >= observed - 1e-12).sum())
    return (hits + 1) / (flips + 1)


def gate_rows(out: str | Path) -> list[dict]:
    """One row per (arm, scenario) whose validation exists, with its comparison to its baseline arm."""
    out = Path(out)
    winner_file = out / "winner.txt"
    arms = list(WORLD_ARMS)
    if winner_file.exists():
        arms += list(variant_arms(winner_file.read_text().strip()))
    rows = []
    for arm in arms:
        readings = [("", "")] + ([(arm.also_judged_as, " ".join(arm.also_judged))] if arm.also_judged else [])
        for scenario in STEPS:
            for reading, flags in readings:
                name = f"validation_{reading}.json" if reading else "validation.json"
                report = run_dir(out, arm.name, scenario) / name
                if not report.exists():
                    continue
                s = json.loads(report.read_text())
                row = {"arm": arm.name, "what": arm.what, "scenario": scenario, "env_steps": STEPS[scenario],
                       "judged": flags or "the paper's world", "success_rate": s["success_rate"],
                       "collision_rate": s["collision_rate"], "timeout_rate": s["timeout_rate"],
                       "collision_frequency": s["collision_frequency"], "average_return": s["average_return"],
                       "baseline": arm.baseline}  # fmt: skip
                base = None if arm.baseline is None else run_dir(out, arm.baseline, scenario) / name
                if base is not None and base.exists():
                    row["difference"], row["p"] = paired_difference(report, base)
                rows.append(row)
    return rows


TABLE_BEGIN, TABLE_END = "<!-- swarmnav gate: begin -->", "<!-- swarmnav gate: end -->"


def gate_table(rows: list[dict]) -> str:
    """The gate's table, between the markers that `swarmnav gate --report --table FILE` writes it between."""
    lines = [
        TABLE_BEGIN,
        "",
        "Generated by `swarmnav gate --report --table docs/GATE.md`; do not edit between these markers.",
        "",
        "| arm | what it changes | trained | judged in | validation: success / collision / timeout % | "
        "collision freq. | against its baseline (success, points) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        against = "-" if "difference" not in r else f"{r['difference']:+.2f} vs {r['baseline']}, p = {r['p']:.2g}"
        lines.append(
            f"| {r['arm']} | {r['what']} | {r['env_steps'] / 1e6:g}M {r['scenario']} | {r['judged']} | "
            f"{r['success_rate']:.1f} / "
            f"{r['collision_rate']:.1f} / {r['timeout_rate']:.1f} | {r['collision_frequency']:.3f} | {against} |"
        )
    return "\n".join(lines + ["", TABLE_END])


def write_gate_table(rows: list[dict], out: str | Path) -> None:
    from swarmnav.train.runs import write_between_markers

    write_between_markers(out, TABLE_BEGIN, TABLE_END, gate_table(rows), "the gate's table")


def plot_gate(out: str | Path, png: str | Path) -> Path:
    """Training success and collision rate of every arm against env steps, easy and hard side by side."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharex="col")
    names = sorted({f.name.rsplit("-", 1)[0] for f in out.glob("*-*") if f.is_dir()})
    colour = {name: f"C{i}" for i, name in enumerate(names)}  # one colour per arm in every panel
    for col, scenario in enumerate(STEPS):
        for folder in sorted(out.glob(f"*-{scenario}")):
            log = folder / "progress.csv"
            if not log.exists():
                continue
            with log.open() as f:
                rows = [r for r in csv.DictReader(f) if r["success_rate"] not in ("", "nan")]
            steps = np.array([int(r["env_steps"]) for r in rows]) / 1e6
            for row, key in enumerate(("success_rate", "collision_rate")):
                y = np.array([float(r[key]) for r in rows])
                if len(y) >= 5:  # a running mean of 5 updates, only where all 5 exist
                    y, steps_at = np.convolve(y, np.ones(5) / 5, mode="valid"), steps[4:]
                else:
                    steps_at = steps
                arm = folder.name.removesuffix(f"-{scenario}")
                label = arm if (folder / "actor.pt").exists() else f"{arm} (unfinished)"
                axes[row, col].plot(steps_at, y, label=label, color=colour[arm])
        for row, key in enumerate(("training success %", "training collision %")):
            axes[row, col].set_ylabel(key)
            axes[row, col].set_title(f"{scenario}, {STEPS[scenario] / 1e6:g}M env steps")
            axes[row, col].grid(alpha=0.3)
        axes[1, col].set_xlabel("env steps (millions)")
        axes[0, col].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return Path(png)
