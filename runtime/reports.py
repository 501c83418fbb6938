"""Report files: indented JSON whose per-episode records stay one per line (1000 episodes stay small).

Written atomically (a temporary file beside it, then a rename): a reader, or a run stopped mid-write, never
leaves half a report."""

from __future__ import annotations

import json
import os
from pathlib import Path


def write_report_json(path: str | Path | None, payload: dict) -> None:
    if not path:
        return
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    episodes = payload.get("per_episode")
    head = {k: v for k, v in payload.items() if k != "per_episode"}
    text = json.dumps(head, indent=2)
    if episodes is not None:
        rows = ",\n    ".join(json.dumps(e, separators=(",", ":")) for e in episodes)
        text = text[:-2] + f',\n  "per_episode": [\n    {rows}\n  ]\n}}'
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text + "\n")
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
