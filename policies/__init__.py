"""Trained actors that swarmnav ships: installed with the package (importlib.resources), so `swarmnav sil` flies
the default policy from any directory. `FLOWN_POLICY` is what `swarmnav sil` flies by default."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

FLOWN_POLICY_FOLDER = "ec-informappo-cl20m-ft"


def shipped_policy(folder: str = FLOWN_POLICY_FOLDER, name: str = "student.onnx") -> Path:
    """The path of a shipped policy file, wherever the package is installed."""
    return Path(str(files(__name__) / folder / name))
