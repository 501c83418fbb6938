"""Do the UAVs that time out have longer ways round than those that arrive? (docs/TRAINING.md, session 14)

    python scripts/detours.py EVAL_JSON [--control 200] [--margin 0.4]

EVAL_JSON is a hard evaluation written by `swarmnav eval --json` (its per-episode outcomes). For every UAV that
neither arrived nor collided, and for a sample of UAVs that arrived without a collision (the control), it computes
the detour from its start, the way around the obstacles minus the straight line (sim_hil/geodesic.py, the field of
the geodesic progress reward, whose way keeps --margin metres from the obstacles and walls where it can; 0 is the
bare geometry), and prints both groups' medians by straight-line distance, so that the longer distances of the
timed-out UAVs do not stand in for their detours.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from swarmnav.sim_hil.geodesic import MARGIN_M, DetourField
from swarmnav.sim_hil.scenario import generate_scenario, scenario_config

DISTANCE_BINS_M = ((2.0, 3.0), (3.0, 4.0), (4.0, 5.0), (5.0, 9.0))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("eval_json")
    p.add_argument("--control", type=int, default=200, help="UAVs that arrived, sampled as the control")
    p.add_argument("--margin", type=float, default=MARGIN_M, help="clearance (m) the way keeps where it can")
    args = p.parse_args()
    report = json.load(open(args.eval_json))
    cfg = scenario_config("hard", placement=report.get("placement"))
    field = DetourField(cfg.arena_size_m, cfg.uav_radius_m, margin_m=args.margin)
    timed_out, arrived = [], []
    for e in report["per_episode"]:
        for i, (ok, hits) in enumerate(zip(e["arrived"], e["collisions"], strict=True)):
            if hits == 0:
                (arrived if ok else timed_out).append((e["seed"], i))
    rng = np.random.default_rng(0)
    control = [arrived[j] for j in rng.choice(len(arrived), min(args.control, len(arrived)), replace=False)]

    def measure(group: list[tuple[int, int]]) -> np.ndarray:
        rows = []
        for seed, i in group:
            s = generate_scenario(cfg, seed)
            fields = field.compute(s.obstacles, cfg.obstacle_radius_m, cfg.uav_radius_m, s.targets[i : i + 1])
            detour, _ = field.detour(fields, s.starts[i : i + 1])
            rows.append((np.linalg.norm(s.targets[i] - s.starts[i]), detour[0]))
        return np.array(rows).reshape(-1, 2)

    groups = {"timed out": measure(timed_out), "arrived (control)": measure(control)}
    for name, rows in groups.items():
        print(
            f"{name}: {len(rows)} UAVs, straight line median {np.median(rows[:, 0]):.2f} m, detour median "
            f"{np.median(rows[:, 1]):.2f} m, detour > 0.5 m for {(rows[:, 1] > 0.5).sum()}"
        )
    print("by straight-line distance: detour median (m) [UAVs], timed out against arrived")
    for lo, hi in DISTANCE_BINS_M:
        cells = []
        for rows in groups.values():
            part = rows[(rows[:, 0] >= lo) & (rows[:, 0] < hi), 1]
            cells.append(f"{np.median(part):.2f} [{len(part)}]" if len(part) else "- [0]")
        print(f"  {lo:.0f}-{hi:.0f} m: {cells[0]} against {cells[1]}")


if __name__ == "__main__":
    main()
