"""Before/after for RMADDPG / RMATD3 in one process: whole training iterations of an earlier commit's
train/offpolicy.py and of this tree's, each at chosen update-to-data schedules, alternating round by round.

    python -m swarmnav.train.offpolicy_speed_ab --before 41e88e8 --algo rmaddpg --rounds 5 before:16 after:16 after:100

An arm is `before:N` or `after:N`: that code with one gradient step per N env steps (env_steps_per_gradient_step),
everything else the default configuration on hard. Every arm first fills its replay with one iteration of random
actions (not timed), then the rounds alternate the arms, one iteration (1,600 env steps: collection and gradient
steps together) each, so that every arm sees the same machine load; the figure is the median over the rounds.
Only train/offpolicy.py comes from the earlier commit (the world, the networks and the config are this tree's),
so the comparison is of that file alone. `runtime/bench_ab.py` does the same for `swarmnav bench train` in
separate processes.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from swarmnav.train.baseline_config import baseline_config
from swarmnav.train.config import curriculum_preset

_REPO = Path(__file__).resolve().parent.parent


def _module_at(ref: str, into: Path):
    source = subprocess.run(["git", "-C", str(_REPO), "show", f"{ref}:train/offpolicy.py"], check=True,
                            capture_output=True, text=True).stdout  # fmt: skip
    path = into / "offpolicy_before.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("offpolicy_before", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def speed_ab(before: str, algo: str, arms: list[str], rounds: int, scenario: str = "hard") -> dict:
    from swarmnav.train import offpolicy

    with tempfile.TemporaryDirectory(prefix="swarmnav-offpolicy-ab-") as tmp:
        code = {"before": _module_at(before, Path(tmp)), "after": offpolicy}
        trainers = {}
        try:
            for arm in arms:
                side, every = arm.split(":")
                config = baseline_config(algo, env_steps_per_gradient_step=int(every))
                config = replace(config, random_warmup_env_steps=config.steps_per_iteration * config.n_worlds)
                trainer = code[side].OffPolicyTrainer(config, curriculum_preset("none", scenario, 10**9), seed=0,
                                                      out_dir=f"{tmp}/{arm}")  # fmt: skip
                trainer.progress.env_steps += trainer.iterate()[0]  # the random warm-up fills the replay
                trainers[arm] = trainer
            rates: dict[str, list[float]] = {arm: [] for arm in arms}
            for _ in range(rounds):
                for arm, trainer in trainers.items():
                    t0 = time.perf_counter()
                    steps, _ = trainer.iterate()
                    rates[arm].append(steps / (time.perf_counter() - t0))
                    trainer.progress.env_steps += steps
        finally:
            for trainer in trainers.values():
                trainer.close()
    first = float(np.median(rates[arms[0]]))
    return {
        "algo": algo, "scenario": scenario, "before_ref": before, "rounds": rounds,
        "arms": {arm: {"env_steps_per_s_median": float(np.median(r)), "over_first_arm": float(np.median(r)) / first,
                       "hours_for_5m": 5e6 / float(np.median(r)) / 3600, "env_steps_per_s": r} for arm, r in rates.items()},
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m swarmnav.train.offpolicy_speed_ab", description=__doc__.splitlines()[0])
    p.add_argument("--before", required=True, help="the earlier commit (any git ref)")
    p.add_argument("--algo", choices=("rmaddpg", "rmatd3"), default="rmaddpg")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--json", default=None, help="write the figures here")
    p.add_argument("arms", nargs="+", help="before:N or after:N (N env steps per gradient step)")
    args = p.parse_args(argv)
    figures = speed_ab(args.before, args.algo, args.arms, args.rounds)
    text = json.dumps(figures, indent=2)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)
    for arm, f in figures["arms"].items():
        print(f"{args.algo} {arm:12s} median {f['env_steps_per_s_median']:5.0f} env steps/s  x{f['over_first_arm']:.2f}  "
              f"5M in {f['hours_for_5m']:.1f} h", file=sys.stderr)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
