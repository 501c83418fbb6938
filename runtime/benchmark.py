"""Shared pieces of the `swarmnav bench ...` commands: the machine, percentiles, the table, the JSON."""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
from pathlib import Path

import numpy as np


def machine_info() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "logical_cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


def latency_stats_us(samples_s: list[float] | np.ndarray) -> dict[str, float]:
    """Median, p90, p99 and mean of durations given in seconds, reported in microseconds."""
    us = np.asarray(samples_s, dtype=np.float64) * 1e6
    return {
        "median_us": float(np.median(us)),
        "p90_us": float(np.percentile(us, 90)),
        "p99_us": float(np.percentile(us, 99)),
        "mean_us": float(us.mean()),
        "samples": int(us.size),
    }


def print_table(title: str, rows: list[dict], columns: list[str]) -> None:
    """A readable fixed-width table of benchmark rows."""

    def fmt(v) -> str:
        if isinstance(v, float):
            return f"{v:,.1f}" if abs(v) >= 10 else f"{v:.3g}"
        return str(v)

    cells = [[fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    print(title)
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths)))
    print("  ".join("-" * w for w in widths))
    for row in cells:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)))


def _command() -> dict:
    """The command line that made the figures, when it was `swarmnav` (the report's way to regenerate them)."""
    if Path(sys.argv[0]).name not in ("swarmnav", "cli.py"):
        return {}
    return {"command": shlex.join(["swarmnav", *sys.argv[1:]])}


def write_json(path: str | Path | None, benchmark: str, figures: dict) -> None:
    if path is None:
        return
    payload = {"benchmark": benchmark, **_command(), "machine": machine_info(), **figures}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")  # a temporary file, then a rename: never half a report
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    tmp.replace(path)
