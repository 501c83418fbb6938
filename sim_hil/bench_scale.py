"""`swarmnav bench scale`: the shipped actor, zero-shot, at 20 and 50 UAVs: `swarmnav sil` beside `swarmnav eval`.

The actor was trained with 5 UAVs; here it flies 20 and 50, once in the Python world (`evaluate`, what `swarmnav
eval` runs) and once through every process of a deployment (`SilHarness`, what `swarmnav sil` runs: simulated PX4
vehicles, bridges, the runtime, real MAVLink and Zenoh, signed and over mutual TLS, on the lockstep clock), on the
same seeds. Obstacles: the densest of the paper's presets whose scenarios can be placed at that size (the arena is
6 x 6 x 2 and every UAV needs a start and a target with clearance): hard's 45 at 20 UAVs; at 50 UAVs medium's 30
leave no room for every target, so easy's 15.
"""

from __future__ import annotations

from swarmnav.runtime.actor import OnnxPolicy
from swarmnav.sim_hil.evaluate import evaluate
from swarmnav.sim_hil.scenario import EVALUATION_SEED_START, scenario_config
from swarmnav.sim_hil.sil import DEFAULT_POLICY, SilHarness

SIZES = ((20, "hard"), (50, "easy"))  # UAVs, the preset whose obstacles fit (module docstring)


def _row(uavs: int, scenario: str, form: str, summary: dict, episodes, latency: dict | None, wall_s: float | None) -> dict:
    return {
        "uavs": uavs,
        "scenario": scenario,
        "obstacles": scenario_config(scenario).n_obstacles,
        "form": form,
        "episodes": len(episodes),
        "success_rate_pct": round(summary["success_rate"], 1),
        "collision_rate_pct": round(summary["collision_rate"], 1),
        "timeout_rate_pct": round(summary["timeout_rate"], 1),
        "arrived_per_episode": " ".join(str(sum(map(bool, e.arrived))) for e in episodes),
        "setpoint_latency_median_ms": round(latency["median_us"] / 1000, 1) if latency else "",
        "setpoint_latency_p99_ms": round(latency["p99_us"] / 1000, 1) if latency else "",
        "wall_s": round(wall_s, 1) if wall_s is not None else "",
    }


def bench_scale(policy: str | None = None, episodes: dict[int, int] | None = None) -> dict:
    """Rows of eval and SIL at each size of SIZES; ``episodes`` per size (default 10 at 20 UAVs, 5 at 50)."""
    policy = policy or str(DEFAULT_POLICY)
    episodes = episodes or {20: 10, 50: 5}
    rows = []
    for uavs, scenario in SIZES:
        n = episodes[uavs]
        config = scenario_config(scenario, uavs)
        actor = OnnxPolicy(policy)
        report = evaluate(actor, config, n, EVALUATION_SEED_START, k=getattr(actor, "k", 24))
        rows.append(_row(uavs, scenario, "eval", report.summary, sorted(report.episodes, key=lambda e: e.seed), None, None))
        sil = SilHarness(policy, scenario, episodes=n, seed=EVALUATION_SEED_START, uavs=uavs, progress=False).run()
        rows.append(_row(uavs, scenario, "sil lockstep", sil.summary, sil.episodes, sil.latency, sil.wall_s))
    return {"policy": policy, "rows": rows}
