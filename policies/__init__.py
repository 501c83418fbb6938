"""Trained actors that swarmnav ships: installed with the package (importlib.resources), so `swarmnav sil` flies
the default policy from any directory. `FLOWN_POLICY_FOLDER`/`FLOWN_POLICY_FILE` is what `swarmnav sil` flies by default."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

FLOWN_POLICY_FOLDER = "ec-informappo-crash-ft"
# The teacher's own ONNX export: its distilled student lost 2.4 points of success on hard (docs/EXPORT.md), and at
# this size both cost the same per inference, where onnxruntime's per-call overhead dominates.
FLOWN_POLICY_FILE = "teacher.onnx"


def shipped_policy(folder: str = FLOWN_POLICY_FOLDER, name: str = FLOWN_POLICY_FILE) -> Path:
    """The path of a shipped policy file, wherever the package is installed."""
    return Path(str(files(__name__) / folder / name))
