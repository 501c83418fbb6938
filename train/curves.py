"""Training curves: mean return and success rate against env steps, one line per run.

With ``by_scenario`` the figure has one row per scenario (easy, medium, hard) and a run draws
only the updates it trained on that scenario, so the algorithms trained on each scenario
(and the curriculum stages) can be compared side by side.
"""

from __future__ import annotations

import csv
from pathlib import Path

from swarmnav.runtime.errors import SwarmnavError


def read_progress(run: str | Path) -> dict[str, list[float]]:
    path = Path(run) / "progress.csv"
    if not path.is_file():
        raise SwarmnavError(f"{run}: no progress.csv (is it a training run folder?)")
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return {
        "env_steps": [float(r["env_steps"]) for r in rows],
        "mean_return": [float(r["mean_return"]) for r in rows],
        "success_rate": [float(r["success_rate"]) for r in rows],
        "scenario": [r["scenario"] for r in rows],
    }


def _smooth(values: list[float], window: int = 5) -> list[float]:
    out, acc = [], []
    for v in values:
        acc.append(v)
        acc = acc[-window:]
        finite = [a for a in acc if a == a]
        out.append(sum(finite) / len(finite) if finite else float("nan"))
    return out


SCENARIO_ORDER = ("easy", "medium", "hard")


def plot_training_curves(runs: list[str | Path], out: str | Path, by_scenario: bool = False) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = {Path(run).name: read_progress(run) for run in runs}
    if by_scenario:
        seen = {s for d in data.values() for s in d["scenario"]}
        groups = [s for s in SCENARIO_ORDER if s in seen] + sorted(seen - set(SCENARIO_ORDER))
    else:
        groups = [None]
    fig, axes = plt.subplots(len(groups), 2, figsize=(12, 4.2 * len(groups)), squeeze=False)
    colours = {label: f"C{i % 10}" for i, label in enumerate(data)}  # a run keeps its colour in every row
    for (ax_r, ax_s), scenario in zip(axes, groups, strict=True):
        for label, d in data.items():
            keep = [i for i, s in enumerate(d["scenario"]) if scenario is None or s == scenario]
            if not keep:
                continue
            steps = [d["env_steps"][i] for i in keep]
            ax_r.plot(steps, _smooth([d["mean_return"][i] for i in keep]), label=label, color=colours[label])
            ax_s.plot(steps, _smooth([d["success_rate"][i] for i in keep]), label=label, color=colours[label])
        title = f"{scenario}: " if scenario else ""
        ax_r.set_title(f"{title}mean return per agent (training episodes)", fontsize=10)
        ax_s.set_title(f"{title}success rate % (training episodes, stochastic)", fontsize=10)
        for ax in (ax_r, ax_s):
            ax.set_xlabel("env steps (of the whole run)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
