"""Paired comparison of two evaluations of the same episodes: the difference in success and a sign-flip test.

    python scripts/paired_test.py A.json B.json [--flips 100000] [--seed 0]

A and B are `swarmnav eval --json` files of two policies on the same scenario and seeds (validation is
`--scenario hard --seed 1500000`). Per episode the success fraction (UAVs that arrived with no collision, of the
episode's UAVs) is paired over the seeds both files hold; the test flips the sign of each episode's difference at
random and counts how often the mean difference is at least as far from 0 as the one measured (two-sided). A
diagnostic for docs/TRAINING.md: it says whether a difference between two checkpoints is larger than the episodes'
own scatter, not which one flies better elsewhere.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from swarmnav.sim_hil.results import episode_outcomes
from swarmnav.train.gate import sign_flip_p


def episode_success(path: str) -> tuple[dict, dict[int, float]]:
    """The evaluation's header and, per episode seed, the fraction of its UAVs that succeeded."""
    with open(path) as f:
        report = json.load(f)
    outcomes = episode_outcomes(report)
    if not outcomes:
        sys.exit(f"{path}: not a `swarmnav eval --json` report (no per_episode)")
    return report, {seed: float(np.mean([a and not c for a, c in uavs])) for seed, uavs in outcomes.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--flips", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    report_a, a = episode_success(args.a)
    report_b, b = episode_success(args.b)
    for key in ("scenario", "placement", "uavs", "obstacles", "max_steps"):
        if report_a.get(key) != report_b.get(key):
            sys.exit(f"the two evaluations differ in {key}: {report_a.get(key)} against {report_b.get(key)}")
    seeds = sorted(set(a) & set(b))
    if not seeds:
        sys.exit("the two evaluations share no episode seeds")
    diff = np.array([b[s] - a[s] for s in seeds])
    mean_a, mean_b = np.mean([a[s] for s in seeds]) * 100, np.mean([b[s] for s in seeds]) * 100
    print(f"{len(seeds)} shared episodes ({report_a['scenario']}, seeds {seeds[0]}-{seeds[-1]})")
    print(f"  A {args.a}: success {mean_a:.2f} %")
    print(f"  B {args.b}: success {mean_b:.2f} %")
    print(f"  B - A: {diff.mean() * 100:+.2f} points; episodes B better {int((diff > 0).sum())}, worse "
          f"{int((diff < 0).sum())}, same {int((diff == 0).sum())}; sign-flip p = "
          f"{sign_flip_p(diff, args.flips, args.seed):.3g} ({args.flips:,} flips)")  # fmt: skip


if __name__ == "__main__":
    main()
