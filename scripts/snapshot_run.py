"""Copy a training run's resumable state into the repository (policies/training/<run>/).

    python scripts/snapshot_run.py runs/ec-informappo-cl20m-s0 [DEST]

Copies checkpoint.pt, the stage actors and progress.csv cut at the checkpoint's env steps (rows
logged after the checkpoint would be logged again on resume). The run may still be training: the
checkpoint is written atomically, so the copy is always a whole one. Refuses off-policy checkpoints
(they hold their replay buffer, about 1 GB).
"""

from __future__ import annotations

import csv
import shutil
import sys
from pathlib import Path

import torch

MAX_BYTES = 20_000_000


def snapshot(run: Path, dest: Path) -> int:
    checkpoint = run / "checkpoint.pt"
    if not checkpoint.is_file():
        raise SystemExit(f"{run}: no checkpoint.pt")
    if checkpoint.stat().st_size > MAX_BYTES:
        raise SystemExit(f"{checkpoint}: {checkpoint.stat().st_size / 1e6:.0f} MB is too large to commit")
    dest.mkdir(parents=True, exist_ok=True)
    tmp = dest / "checkpoint.pt.tmp"
    shutil.copyfile(checkpoint, tmp)  # copy first, then read the copy: the run may replace the original meanwhile
    env_steps = int(torch.load(tmp, map_location="cpu", weights_only=False)["progress"]["env_steps"])
    tmp.replace(dest / "checkpoint.pt")
    for actor in sorted(run.glob("actor_stage*.pt")):
        shutil.copyfile(actor, dest / actor.name)
    with (run / "progress.csv").open(newline="") as f:
        rows = list(csv.reader(f))
    kept = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= env_steps]
    with (dest / "progress.csv").open("w", newline="") as f:
        csv.writer(f).writerows(kept)
    return env_steps


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        raise SystemExit(__doc__)
    run = Path(sys.argv[1])
    dest = Path(sys.argv[2]) if len(sys.argv) == 3 else Path("policies/training") / run.name
    print(f"{dest}: checkpoint at {snapshot(run, dest):,} env steps")
