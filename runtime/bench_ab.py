"""Before/after in one run: a `swarmnav bench ...` figure for an earlier commit and for this tree, alternately.

    python -m swarmnav.runtime.bench_ab --before REF [--rounds 3] runtime --onnx M.onnx --calls 3000
    python -m swarmnav.runtime.bench_ab --before REF world --seconds 10
    python -m swarmnav.runtime.bench_ab --before REF --rounds 2 train --seconds 60
    python -m swarmnav.runtime.bench_ab --before REF --rounds 2 e2e --uavs 5 --episodes 2

The earlier commit's package is extracted (`git archive`) into a temporary folder and imported in its own process
in place of this tree; both sides run *this tree's* benchmark code, so they are measured the same way, on the
same machine at the same time: rounds alternate before, after, after, before, ... and each figure is the median
over the rounds of each round's figure. On a shared machine that is the only fair comparison.

With ``--overlay PATH ...`` the after side is the earlier commit too, with only those files taken from this tree:
the change they make and nothing else that reached the branch meanwhile.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from swarmnav.runtime.benchmark import machine_info

_LAYERS = ("swarmnav", "runtime", "bridge", "sim_hil", "train", "export", "policies")
_REPO = Path(__file__).resolve().parent.parent
# the benchmark functions (this tree's files), run against whichever package is imported
_BENCHES = {"runtime": "runtime/bench.py", "world": "sim_hil/bench.py", "train": "train/bench.py",
            "e2e": "sim_hil/bench_e2e.py"}  # fmt: skip
_RUNNER = """
import json, runpy, sys
bench, path, kwargs, out = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), sys.argv[4]
import swarmnav.runtime.graph as g
functions = runpy.run_path(path)
figures = functions["bench_" + bench](**kwargs)
figures["package"] = g.__file__
open(out, "w").write(json.dumps(figures))
"""


def _extract(ref: str, into: Path, overlay: tuple[str, ...] = ()) -> Path:
    """The package of commit `ref`, importable as `swarmnav` from `into`/pkg (layers as the editable install maps
    them), with the `overlay` files (repository paths) taken from this tree."""
    tree = into / "tree"
    tree.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(_REPO), "archive", ref, *_LAYERS], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    for path in overlay:
        (tree / path).write_bytes((_REPO / path).read_bytes())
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


def _flatten(prefix: str, value, out: dict) -> dict:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else k, v, out)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        out[prefix] = float(value)
    return out


_COMPARED = ("median_us", "p99_us", "steps_per_s", "steps_per_cpu_s", "_over_inference", "_share_of_tick", "rollout_s",
             "update_s", "_above_floor_us", "_one_core")  # fmt: skip


def comparison(before: dict, after: dict) -> list[dict]:
    """One row per compared figure (medians, p99s, rates, ratios): before, after, after / before."""
    b, a = _flatten("", before, {}), _flatten("", after, {})
    rows = []
    for key, x in b.items():
        if key in a and any(key.endswith(s) or s in key.rsplit(".", 1)[-1] for s in _COMPARED):
            rows.append({"figure": key, "before": x, "after": a[key], "after_over_before": a[key] / x if x else float("nan")})
    return rows


def run_before_after(bench: str, before: str, rounds: int, kwargs: dict, overlay: tuple[str, ...] = ()) -> dict:
    with tempfile.TemporaryDirectory(prefix="swarmnav-ab-") as tmp:
        tmp_path = Path(tmp)
        pkgs = {"before": _extract(before, tmp_path / "before")}
        if overlay:
            pkgs["after"] = _extract(before, tmp_path / "after", overlay)
        runs: dict[str, list[dict]] = {"before": [], "after": []}
        for i in range(rounds):
            for side in ("before", "after") if i % 2 == 0 else ("after", "before"):  # ABBA: a drifting load cancels
                out = tmp_path / f"{side}-{i}.json"
                # an extracted side runs from the temporary folder, so that this tree's package is not on the path
                env_path = str(pkgs[side]) if side in pkgs else ""
                cwd = tmp if side in pkgs else str(_REPO)
                # the benchmark's own code: this tree's, but for train the earlier commit's when only some files are
                # overlaid (the rest of this tree may have moved on meanwhile)
                code = _REPO if bench != "train" or not overlay else tmp_path / "before" / "tree"
                cmd = [sys.executable, "-c", _RUNNER, bench, str(code / _BENCHES[bench]), json.dumps(kwargs), str(out)]
                subprocess.run(cmd, check=True, cwd=cwd, env={**_env(), "PYTHONPATH": env_path})
                runs[side].append(json.loads(out.read_text()))
    for side in ("before", "after"):
        expected = f"/{side}/pkg/swarmnav/" if side == "before" or overlay else str(_REPO)
        if not all(expected in r["package"] for r in runs[side]):
            raise RuntimeError(f"the {side} side imported {runs[side][0]['package']}")
    return {"before_ref": before, "after": "this tree" if not overlay else f"{before} with {', '.join(overlay)} of this tree",
            "rounds": rounds, "kwargs": kwargs,
            "rows": comparison(_median_figures(runs["before"]), _median_figures(runs["after"]))}  # fmt: skip


def _env() -> dict:
    import os

    return dict(os.environ)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m swarmnav.runtime.bench_ab", description=__doc__.splitlines()[0])
    p.add_argument("--before", required=True, help="the earlier commit (any git ref)")
    p.add_argument("--rounds", type=int, default=3, help="before/after pairs, alternating")
    p.add_argument("--json", default=None, help="write the figures here")
    p.add_argument("--note", default="", help="what shared the machine")
    p.add_argument("--overlay", nargs="+", default=[], help="the after side: --before with these files of this tree")
    p.add_argument("bench", choices=sorted(_BENCHES))
    p.add_argument("--onnx", default=None, help="runtime: the actor")
    p.add_argument("--calls", type=int, default=3000, help="runtime: ticks per round")
    p.add_argument("--seconds", type=float, default=10.0, help="world, train: seconds per round")
    p.add_argument("--scenario", default="hard", help="world, train: the scenario")
    p.add_argument("--uavs", type=int, default=5, help="e2e: this many UAVs")
    p.add_argument("--episodes", type=int, default=2, help="e2e: episodes of 10 s per round, floor and loop each")
    p.add_argument("--rate", type=float, default=None, help="e2e: LOCAL_POSITION_NED Hz (50 up to 10 UAVs, 20 above)")
    args = p.parse_args(argv)
    if args.bench == "runtime":
        kwargs = {"onnx_path": str(Path(args.onnx).resolve()), "ticks": args.calls}
    elif args.bench == "e2e":  # the sizes of `swarmnav bench e2e`: above 20 UAVs no obstacles (no room for the targets)
        kwargs = {"uavs": args.uavs, "rate_hz": args.rate or (50.0 if args.uavs <= 10 else 20.0),
                  "episodes": args.episodes, "obstacles": None if args.uavs <= 20 else 0}  # fmt: skip
    else:
        kwargs = {"seconds": args.seconds, "scenario": args.scenario}
    figures = run_before_after(args.bench, args.before, args.rounds, kwargs, tuple(args.overlay))
    given = list(argv if argv is not None else sys.argv[1:])
    if "--note" in given:  # the note is printed beside the figures, not part of how to run them again
        del given[given.index("--note") : given.index("--note") + 2]
    command = "python -m swarmnav.runtime.bench_ab " + shlex.join(given)
    figures = {"benchmark": args.bench, "command": command, **figures, "machine": machine_info()}
    if args.note:
        figures["note"] = args.note
    text = json.dumps(figures, indent=2)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
