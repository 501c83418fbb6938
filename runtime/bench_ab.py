"""Before/after in one run: a `swarmnav bench ...` figure for an earlier commit and for this tree, alternately.

    python -m swarmnav.runtime.bench_ab --before REF [--rounds 3] runtime --onnx M.onnx --calls 3000
    python -m swarmnav.runtime.bench_ab --before REF world --seconds 10

The earlier commit's package is extracted (`git archive`) into a temporary folder and imported in its own process
in place of this tree; both sides run *this tree's* benchmark code, so they are measured the same way, on the
same machine at the same time: rounds alternate before, after, before, ... and each figure is the median over the
rounds of each round's figure. On a shared machine that is the only fair comparison.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from swarmnav.runtime.benchmark import machine_info

_LAYERS = ("swarmnav", "runtime", "bridge", "sim_hil", "train", "export", "policies")
_REPO = Path(__file__).resolve().parent.parent
# the benchmark functions (this tree's files), run against whichever package is imported
_BENCHES = {"runtime": "runtime/bench.py", "world": "sim_hil/bench.py"}
_RUNNER = """
import json, runpy, sys
bench, path, kwargs, out = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), sys.argv[4]
import swarmnav.runtime.graph as g
functions = runpy.run_path(path)
figures = functions["bench_" + bench](**kwargs)
figures["package"] = g.__file__
open(out, "w").write(json.dumps(figures))
"""


def _extract(ref: str, into: Path) -> Path:
    """The package of commit `ref`, importable as `swarmnav` from `into`/pkg (layers as the editable install maps
    them)."""
    tree = into / "tree"
    tree.mkdir()
    archive = subprocess.run(["git", "-C", str(_REPO), "archive", ref, *_LAYERS], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    pkg = into / "pkg" / "swarmnav"
    pkg.mkdir(parents=True)
    for f in (tree / "swarmnav").glob("*.py"):
        (pkg / f.name).write_bytes(f.read_bytes())
    for layer in _LAYERS[1:]:
        (pkg / layer).symlink_to(tree / layer)
    return into / "pkg"


def _median_figures(runs: list[dict]) -> dict:
    """The median over runs of every number (nested dicts alike); other values from the first run."""
    out: dict = {}
    for key, first in runs[0].items():
        if isinstance(first, dict):
            out[key] = _median_figures([r[key] for r in runs])
        elif isinstance(first, (int, float)) and not isinstance(first, bool):
            out[key] = float(np.median([r[key] for r in runs]))
        else:
            out[key] = first
    return out


def run_before_after(bench: str, before: str, rounds: int, kwargs: dict) -> dict:
    with tempfile.TemporaryDirectory(prefix="swarmnav-ab-") as tmp:
        tmp_path = Path(tmp)
        pkg = _extract(before, tmp_path)
        runs: dict[str, list[dict]] = {"before": [], "after": []}
        for i in range(rounds):
            for side in ("before", "after"):
                out = tmp_path / f"{side}-{i}.json"
                # the before side runs from the temporary folder, so that this tree's package is not on the path
                env_path = str(pkg) if side == "before" else ""
                cwd = tmp if side == "before" else str(_REPO)
                cmd = [sys.executable, "-c", _RUNNER, bench, str(_REPO / _BENCHES[bench]), json.dumps(kwargs), str(out)]
                subprocess.run(cmd, check=True, cwd=cwd, env={**_env(), "PYTHONPATH": env_path})
                runs[side].append(json.loads(out.read_text()))
    for side in ("before", "after"):
        expected = "/pkg/swarmnav/" if side == "before" else str(_REPO)
        if not all(expected in r["package"] for r in runs[side]):
            raise RuntimeError(f"the {side} side imported {runs[side][0]['package']}")
    return {"before_ref": before, "rounds": rounds, "kwargs": kwargs,
            "before": _median_figures(runs["before"]), "after": _median_figures(runs["after"])}  # fmt: skip


def _env() -> dict:
    import os

    return dict(os.environ)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m swarmnav.runtime.bench_ab", description=__doc__.splitlines()[0])
    p.add_argument("--before", required=True, help="the earlier commit (any git ref)")
    p.add_argument("--rounds", type=int, default=3, help="before/after pairs, alternating")
    p.add_argument("--json", default=None, help="write the figures here")
    p.add_argument("--note", default="", help="what shared the machine")
    p.add_argument("bench", choices=sorted(_BENCHES))
    p.add_argument("--onnx", default=None, help="runtime: the actor")
    p.add_argument("--calls", type=int, default=3000, help="runtime: ticks per round")
    p.add_argument("--seconds", type=float, default=10.0, help="world: seconds per round")
    args = p.parse_args(argv)
    if args.bench == "runtime":
        kwargs = {"onnx_path": str(Path(args.onnx).resolve()), "ticks": args.calls}
    else:
        kwargs = {"seconds": args.seconds}
    figures = run_before_after(args.bench, args.before, args.rounds, kwargs)
    figures["machine"] = machine_info()
    if args.note:
        figures["note"] = args.note
    text = json.dumps(figures, indent=2)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
