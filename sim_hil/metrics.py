"""The paper's Table 2 metrics: one implementation for every evaluator (in-process, SIL).

- average return: mean cumulative reward per agent per episode;
- success rate (%): UAVs that reached their target and never collided;
- collision rate (%): UAVs with at least one collision;
- collision frequency: collisions per UAV per episode.

Two more that say how the others fail (not in the paper's table):

- arrival rate (%): UAVs that reached their target, collided on the way or not;
- timeout rate (%): UAVs that neither reached their target nor collided: out of time.

Every UAV is exactly one of: a success, a collided one (arrived or not), a timeout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class EpisodeResult:
    """What one episode did, per UAV."""

    seed: int
    returns: np.ndarray  # (N,) cumulative reward
    arrived: np.ndarray  # (N,) bool: reached d <= d_min at least once
    collisions: np.ndarray  # (N,) int: collision events
    steps: int

    @property
    def success(self) -> np.ndarray:
        return self.arrived & (self.collisions == 0)

    def to_json(self) -> dict:
        return {
            "seed": int(self.seed),
            "steps": int(self.steps),
            "returns": [round(float(r), 4) for r in self.returns],
            "arrived": [bool(a) for a in self.arrived],
            "collisions": [int(c) for c in self.collisions],
        }


def outcome_split(arrived: np.ndarray, collisions: np.ndarray) -> dict[str, float]:
    """Every UAV as exactly one outcome, in percent of UAVs: success, collided but arrived, collided and never
    arrived, timed out (neither arrived nor collided)."""
    arrived, collided = np.asarray(arrived, bool), np.asarray(collisions) > 0
    return {
        "success": 100.0 * float((arrived & ~collided).mean()),
        "collided, arrived": 100.0 * float((arrived & collided).mean()),
        "collided, never arrived": 100.0 * float((~arrived & collided).mean()),
        "timed out": 100.0 * float((~arrived & ~collided).mean()),
    }


def summarise(results: list[EpisodeResult]) -> dict[str, float | int]:
    """The four metrics over a list of episodes (rates in percent, 0-100)."""
    if not results:
        raise ValueError("no episodes to summarise")
    returns = np.concatenate([r.returns for r in results])
    collisions = np.concatenate([r.collisions for r in results])
    arrived = np.concatenate([r.arrived for r in results])
    split = outcome_split(arrived, collisions)
    return {
        "average_return": float(returns.mean()),
        "success_rate": split["success"],
        "collision_rate": float(100.0 * (collisions > 0).mean()),
        "collision_frequency": float(collisions.mean()),
        "arrival_rate": float(100.0 * arrived.mean()),
        "timeout_rate": split["timed out"],
        "episodes": len(results),
        "mean_episode_steps": float(np.mean([r.steps for r in results])),
    }


def summary_lines(s: dict) -> list[str]:
    """The summary as the commands print it, one metric a line."""
    return [
        f"  average return      {s['average_return']:.2f}",
        f"  success rate        {s['success_rate']:.1f} %",
        f"  collision rate      {s['collision_rate']:.1f} %",
        f"  collision frequency {s['collision_frequency']:.3f}",
        f"  arrival rate        {s['arrival_rate']:.1f} % (collided on the way or not)",
        f"  timeout rate        {s['timeout_rate']:.1f} % (neither arrived nor collided)",
    ]


def outcome_signature(result: EpisodeResult) -> tuple:
    """What counts as an episode's outcome when two evaluators are compared episode by episode."""
    return tuple(bool(s) for s in result.success) + tuple(int(c > 0) for c in result.collisions)
