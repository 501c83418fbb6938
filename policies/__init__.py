"""Trained actors that swarmnav ships: installed with the package (importlib.resources), so `swarmnav sil` flies
the default policy from any directory. `FLOWN_POLICY_FOLDER`/`FLOWN_POLICY_FILE` is what `swarmnav sil` flies by default."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

FLOWN_POLICY_FOLDER = "ec-informappo-shield-distilled"
# A student of the teacher's own size that learned the runtime shield's corrections over rounds of DAgger
# (docs/EXPORT.md, "Learning the shield"); actor.pt beside it is the round's teacher.
FLOWN_POLICY_FILE = "student.onnx"


def shipped_policy(folder: str = FLOWN_POLICY_FOLDER, name: str = FLOWN_POLICY_FILE) -> Path:
    """The path of a shipped policy file, wherever the package is installed."""
    return Path(str(files(__name__) / folder / name))
