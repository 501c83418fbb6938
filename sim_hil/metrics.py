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
    # (N, 3) int: the collision events split by what was touched, COLLISION_KINDS (None where not recorded)
    collision_kinds: np.ndarray | None = None

    @property
    def success(self) -> np.ndarray:
        return self.arrived & (self.collisions == 0)

    def to_json(self) -> dict:
        out = {
            "seed": int(self.seed),
            "steps": int(self.steps),
            "returns": [round(float(r), 4) for r in self.returns],
            "arrived": [bool(a) for a in self.arrived],
            "collisions": [int(c) for c in self.collisions],
        }
        if self.collision_kinds is not None:
            out["collision_kinds"] = np.asarray(self.collision_kinds, dtype=int).tolist()
        return out

    @classmethod
    def from_json(cls, data: dict) -> EpisodeResult:
        kinds = data.get("collision_kinds")
        return cls(
            int(data["seed"]), np.array(data["returns"], dtype=np.float64), np.array(data["arrived"], dtype=bool),
            np.array(data["collisions"], dtype=np.int64), int(data["steps"]),
            None if kinds is None else np.array(kinds, dtype=np.int64).reshape(-1, len(COLLISION_KINDS)),
        )  # fmt: skip


COLLISION_KINDS = ("obstacle", "uav", "wall")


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
        **collision_kind_summary(results),
    }


def collision_kind_summary(results: list[EpisodeResult]) -> dict:
    """Collision events per UAV per episode by what was touched (COLLISION_KINDS); empty where some episode did not
    record kinds."""
    if any(r.collision_kinds is None for r in results):
        return {}
    kinds = np.concatenate([r.collision_kinds for r in results])  # (UAVs, 3)
    return {"collision_frequency_by_kind": {k: float(kinds[:, i].mean()) for i, k in enumerate(COLLISION_KINDS)}}


def summary_lines(s: dict) -> list[str]:
    """The summary as the commands print it, one metric a line."""
    return [
        f"  average return      {s['average_return']:.2f}",
        f"  success rate        {s['success_rate']:.1f} %",
        f"  collision rate      {s['collision_rate']:.1f} %",
        f"  collision frequency {s['collision_frequency']:.3f}",
        f"  arrival rate        {s['arrival_rate']:.1f} % (collided on the way or not)",
        f"  timeout rate        {s['timeout_rate']:.1f} % (neither arrived nor collided)",
    ] + (
        [
            "  collisions by kind  "
            + ", ".join(f"{k} {v:.3f}" for k, v in s["collision_frequency_by_kind"].items())
            + " (events per UAV per episode)"
        ]  # fmt: skip
        if "collision_frequency_by_kind" in s
        else []
    )


def outcome_signature(result: EpisodeResult) -> tuple:
    """What counts as an episode's outcome when two evaluators are compared episode by episode."""
    return tuple(bool(s) for s in result.success) + tuple(int(c > 0) for c in result.collisions)
