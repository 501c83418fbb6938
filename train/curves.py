"""Training curves: mean return and success rate against env steps, one line per run."""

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


def plot_training_curves(runs: list[str | Path], out: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_s) = plt.subplots(1, 2, figsize=(12, 4.5))
    for run in runs:
        data = read_progress(run)
        label = Path(run).name
        ax_r.plot(data["env_steps"], _smooth(data["mean_return"]), label=label)
        ax_s.plot(data["env_steps"], _smooth(data["success_rate"]), label=label)
    ax_r.set_xlabel("env steps")
    ax_r.set_ylabel("mean return per agent (training episodes)")
    ax_s.set_xlabel("env steps")
    ax_s.set_ylabel("success rate % (training episodes, stochastic)")
    for ax in (ax_r, ax_s):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
