"""Safety around the model: what may reach it, and what may leave it.

In: telemetry older than a limit is stale (own -> brake and hold; a neighbour -> dropped
from the graph); non-finite or absurd records are rejected at decode (runtime/wire.py).
Out: a non-finite output becomes hold; outputs are put inside the vehicle's limits
(runtime/limits.py enforce_acceleration: per axis, then the norm); a geofence brakes any
axis whose stopping distance would carry the UAV through the fence. The accelerations
here are the vehicle's (its limits file), never the model's. Every intervention is counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.shield import SHIELD_MODES, ShieldCounters


@dataclass(frozen=True)
class SafetyConfig:
    stale_self_s: float = 0.5  # own telemetry older than this: hold
    stale_neighbour_s: float = 1.0  # a neighbour older than this is dropped from the graph
    hold_time_constant_s: float = 0.4  # braking: a = -v / tau, clamped to a_max
    geofence_margin_m: float = 0.0  # beyond the UAV radius: the fence is where the UAV would touch a wall
    geofence: bool = True  # off only to compare a flight step by step with an evaluation that has no fence
    shield: str = "off"  # SHIELD_MODES: "cbf" filters every policy setpoint through runtime/shield.py

    def __post_init__(self) -> None:
        if self.shield not in SHIELD_MODES:
            raise SwarmnavError(f"unknown shield {self.shield!r}: choose one of {', '.join(SHIELD_MODES)}")


@dataclass
class SafetyCounters:
    ticks: int = 0
    setpoints: int = 0
    hold_stale_self: int = 0
    hold_no_telemetry: int = 0
    hold_bad_output: int = 0
    grounded_no_setpoint: int = 0  # an ego disarmed or on the ground (crashed): nothing sent
    neighbours_absent_grounded: int = 0  # a neighbour disarmed or on the ground: in no graph
    neighbours_dropped_stale: int = 0
    clamped: int = 0
    geofence: int = 0
    telemetry_received: int = 0
    telemetry_rejected: int = 0
    extra: dict = field(default_factory=dict)
    shield: ShieldCounters | None = None  # what the shield did, once it has filtered a tick: as_dict()["shield"]

    def as_dict(self) -> dict:
        d = {k: v for k, v in vars(self).items() if k not in ("extra", "shield")}
        d.update(self.extra)
        if self.shield is not None:  # read when reported, not copied on every tick
            d["shield"] = self.shield.as_dict()
        return d


def brake(velocity: np.ndarray, a_max: float | np.ndarray, tau_s: float) -> np.ndarray:
    """The acceleration that brings the UAV to a stop and holds it there (a_max: one limit or one per axis)."""
    a_max = np.asarray(a_max, dtype=np.float64)
    return np.clip(-np.asarray(velocity, dtype=np.float64) / tau_s, -a_max, a_max)


def geofence(
    position: np.ndarray,
    velocity: np.ndarray,
    acceleration: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    a_max: float | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Brake on every axis where the UAV, moving outward, could not stop before the fence.

    position, velocity, acceleration: (A, 3); low, high: the fence (A, 3) or (3,); a_max: the braking
    acceleration, one for every axis or (3,) per axis (the vehicle's limits).
    Returns the new accelerations and which rows were changed.
    """
    a_max = np.asarray(a_max, dtype=np.float64)  # () or (3,): broadcasts over the rows either way
    stop = velocity * np.abs(velocity) / (2.0 * a_max)  # signed stopping distance at full braking
    ahead = position + stop
    # the common case, nowhere near a wall: position and stopping point both inside the fence
    if (np.minimum(ahead, position) >= low).all() and (np.maximum(ahead, position) <= high).all():
        return acceleration, np.zeros(len(acceleration), dtype=bool)
    out_low = (ahead < low) & (velocity < 0)
    out_high = (ahead > high) & (velocity > 0)
    # already beyond the fence: never accelerate further out
    beyond_low = (position < low) & (acceleration < 0)
    beyond_high = (position > high) & (acceleration > 0)
    a = acceleration.copy()
    a = np.where(out_low, a_max, a)
    a = np.where(out_high, -a_max, a)
    a = np.where(beyond_low | beyond_high, 0.0, a)
    return a, np.any(a != acceleration, axis=-1)
