"""The vehicle's envelope: limits its operator sets, enforced whatever the model or the runtime says.

A limits file (JSON, schema ``swarmnav.limits/1``) belongs to the airframe and its operator, never to a model:

    {
      "schema": "swarmnav.limits/1",
      "a_max_mps2": 3.4642,                   # norm of the commanded acceleration (the corner of the axis box)
      "a_max_axis_mps2": [2.0, 2.0, 2.0],     # each world axis (x, y, z up)
      "v_max_mps": 1.5,                       # speed the geofence and the runtime plan with
      "geofence_min_m": [0.2, 0.2, 0.2],      # the box the UAV's centre stays in (world frame, ENU)
      "geofence_max_m": [5.8, 5.8, 1.8],
      "min_altitude_m": 0.2,                  # floor of the box for the UAV's centre (z up)
      "offboard_loss_action": "hold",         # what the vehicle does when setpoints stop: hold, land or return
      "offboard_loss_timeout_s": 1.0          # PX4 COM_OF_LOSS_T
    }

Missing keys take the defaults below: those of the simulated vehicles and the paper's arena (6 x 6 x 2 m, a UAV of
radius 0.2 m, so its centre stays 0.2 m inside each wall; each axis at most 2 m/s^2, as the world's u * a_max). Every value is
checked where it enters (finite, positive, ordered) and a bad file is refused in one line.

`enforce_acceleration` is the one function that puts a setpoint inside the envelope: the bridge calls it on every
setpoint before it becomes MAVLink (the last hop), the runtime on every setpoint before it is sent.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from swarmnav.runtime.errors import SwarmnavError

LIMITS_SCHEMA = "swarmnav.limits/1"
OFFBOARD_LOSS_ACTIONS = ("hold", "land", "return")
_MAX_ACCELERATION_MPS2 = 50.0  # no multirotor airframe commands more; a larger number is a typo
_MAX_SPEED_MPS = 50.0
_MAX_FENCE_M = 10_000.0


class LimitsError(SwarmnavError, ValueError):
    """A limits file or value that cannot describe a vehicle's envelope."""


@dataclass(frozen=True)
class VehicleLimits:
    a_max_mps2: float = 3.4642  # 2 * sqrt(3), rounded up: the norm never binds before the per-axis limits do
    a_max_axis_mps2: tuple[float, float, float] = (2.0, 2.0, 2.0)
    v_max_mps: float = 1.5
    geofence_min_m: tuple[float, float, float] = (0.2, 0.2, 0.2)
    geofence_max_m: tuple[float, float, float] = (5.8, 5.8, 1.8)
    min_altitude_m: float = 0.2
    offboard_loss_action: str = "hold"
    offboard_loss_timeout_s: float = 1.0
    source: str = field(default="defaults", compare=False)  # where these limits came from (a path, or "defaults")

    def __post_init__(self) -> None:
        where = f"{self.source}: " if self.source != "defaults" else ""

        def positive(name: str, value: float, upper: float) -> None:
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)):
                raise LimitsError(f"{where}{name} must be a finite number, got {value!r}")
            if not 0.0 < value <= upper:
                raise LimitsError(f"{where}{name} must be in (0, {upper:g}], got {value!r}")

        positive("a_max_mps2", self.a_max_mps2, _MAX_ACCELERATION_MPS2)
        positive("v_max_mps", self.v_max_mps, _MAX_SPEED_MPS)
        positive("offboard_loss_timeout_s", self.offboard_loss_timeout_s, 60.0)
        for name in ("a_max_axis_mps2", "geofence_min_m", "geofence_max_m"):
            value = getattr(self, name)
            if not (isinstance(value, (tuple, list)) and len(value) == 3):
                raise LimitsError(f"{where}{name} must be a list of 3 numbers, got {value!r}")
        for i, a in enumerate(self.a_max_axis_mps2):
            positive(f"a_max_axis_mps2[{i}]", a, _MAX_ACCELERATION_MPS2)
        for name in ("geofence_min_m", "geofence_max_m"):
            for i, x in enumerate(getattr(self, name)):
                if not (isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)) or abs(x) > _MAX_FENCE_M:
                    raise LimitsError(f"{where}{name}[{i}] must be a finite number within ±{_MAX_FENCE_M:g} m, got {x!r}")
        if not all(lo < hi for lo, hi in zip(self.geofence_min_m, self.geofence_max_m)):
            raise LimitsError(f"{where}geofence_min_m {list(self.geofence_min_m)} must be below geofence_max_m "
                              f"{list(self.geofence_max_m)} on every axis")  # fmt: skip
        m = self.min_altitude_m
        if not (isinstance(m, (int, float)) and not isinstance(m, bool) and math.isfinite(m)):
            raise LimitsError(f"{where}min_altitude_m must be a finite number, got {m!r}")
        if not m < self.geofence_max_m[2]:
            raise LimitsError(f"{where}min_altitude_m {m} must be below the geofence's top {self.geofence_max_m[2]}")
        if self.offboard_loss_action not in OFFBOARD_LOSS_ACTIONS:
            raise LimitsError(f"{where}offboard_loss_action must be one of {', '.join(OFFBOARD_LOSS_ACTIONS)}, "
                              f"got {self.offboard_loss_action!r}")  # fmt: skip

    # -- derived -------------------------------------------------------------------------------------------
    @property
    def fence_low(self) -> np.ndarray:
        """The lowest corner the UAV's centre may reach: the geofence box raised to the minimum altitude."""
        low = np.array(self.geofence_min_m, dtype=np.float64)
        low[2] = max(low[2], self.min_altitude_m)
        return low

    @property
    def fence_high(self) -> np.ndarray:
        return np.array(self.geofence_max_m, dtype=np.float64)

    def contains_box(self, low: np.ndarray, high: np.ndarray) -> bool:
        """Whether the box [low, high] lies inside the geofence (a mission may narrow the fence, never widen it)."""
        return bool(np.all(np.asarray(low) >= np.asarray(self.geofence_min_m) - 1e-9)
                    and np.all(np.asarray(high) <= np.asarray(self.geofence_max_m) + 1e-9))  # fmt: skip

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop("source")
        return {"schema": LIMITS_SCHEMA, **{k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}}


_FIELDS = tuple(f for f in VehicleLimits.__dataclass_fields__ if f != "source")


def limits_from_dict(data: object, source: str = "limits") -> VehicleLimits:
    """Limits from a parsed JSON object: known keys only, the schema named, defaults for what is missing."""
    if not isinstance(data, dict):
        raise LimitsError(f"{source}: a limits file is a JSON object, got {type(data).__name__}")
    schema = data.get("schema", LIMITS_SCHEMA)
    if schema != LIMITS_SCHEMA:
        raise LimitsError(f"{source}: schema {schema!r} is not {LIMITS_SCHEMA!r}")
    unknown = sorted(set(data) - set(_FIELDS) - {"schema"})
    if unknown:
        raise LimitsError(f"{source}: unknown key(s) {', '.join(map(repr, unknown))}; known: {', '.join(_FIELDS)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k != "schema"}
    return VehicleLimits(**values, source=source)


def load_limits(path: str | Path | None) -> VehicleLimits:
    """The limits file at ``path`` (None: the defaults), refused in one line if it cannot be read or is invalid."""
    if path is None:
        return VehicleLimits()
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise LimitsError(f"{path}: cannot read the limits file ({exc.strerror or exc})") from None
    if len(text) > 65536:
        raise LimitsError(f"{path}: a limits file is a few hundred bytes, this one is {len(text)}")
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise LimitsError(f"{path}: not valid JSON ({exc})") from None
    return limits_from_dict(data, str(path))


def write_limits(limits: VehicleLimits, path: str | Path) -> Path:
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(limits.to_json(), indent=2) + "\n")
    tmp.replace(p)
    return p


def enforce_acceleration(limits: VehicleLimits, acceleration: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Put accelerations (..., 3) inside the envelope: non-finite -> 0, each axis clamped, then the norm scaled
    down to a_max_mps2 (the direction kept). Returns (the accelerations, which rows changed)."""
    a = np.asarray(acceleration, dtype=np.float64)
    finite = np.isfinite(a).all(axis=-1, keepdims=True)
    out = np.where(finite, a, 0.0)
    axis = np.asarray(limits.a_max_axis_mps2, dtype=np.float64)
    out = np.clip(out, -axis, axis)
    norm = np.sqrt((out * out).sum(-1, keepdims=True))
    out = out * np.minimum(1.0, limits.a_max_mps2 / np.maximum(norm, 1e-12))
    changed = ~finite[..., 0] | np.any(np.abs(out - np.where(finite, a, 0.0)) > 1e-9, axis=-1)
    return out, changed


@dataclass(frozen=True)
class EnvelopeResult:
    """One setpoint put inside the envelope by `enforce_envelope`, and what had to change (each counted by the caller)."""

    acceleration: np.ndarray  # (3,) world frame (x east, y north, z up), m/s^2
    braked: bool = False  # the setpoint (or the state it applies to) was not finite: braking instead
    clamped: bool = False  # an axis or the norm was beyond the acceleration limits
    speed_limited: bool = False  # the UAV was faster than v_max: nothing that adds speed, braking back to v_max
    fenced: bool = False  # reduced so that the UAV can still stop inside the geofence

    @property
    def changed(self) -> bool:
        return self.braked or self.clamped or self.speed_limited or self.fenced


def _speed_limit_one(distance_m: float, brake_mps2: float, step_s: float) -> float:
    """The fastest speed towards a fence `distance_m` away (negative: already beyond it) that a UAV may have after
    this step and still stop before the fence, braking at `brake_mps2` from the next step on.

    The world integrates v' = v + a t, p' = p + v' t: from speed w, braking at a stops within
    (w - a t / 2)^2 / (2 a) (exact at whole steps, at most a t^2 / 8 more in between), so p + w t + that <= fence
    gives w = sqrt(2 a d) - a t / 2; closer than a t^2 / 2, one step of w t must not pass the fence."""
    if distance_m < brake_mps2 * step_s * step_s / 2.0:
        return distance_m / step_s
    return math.sqrt(2.0 * brake_mps2 * distance_m) - brake_mps2 * step_s / 2.0


def enforce_envelope(
    limits: VehicleLimits,
    position,
    velocity,
    acceleration,
    *,
    lookahead_s: float = 0.1,
    fence_low: np.ndarray | None = None,
    fence_high: np.ndarray | None = None,
    top_speed_mps: float | None = None,
) -> EnvelopeResult:
    """One acceleration setpoint (world frame) for a UAV at `position` with `velocity`, put inside the envelope:

    1. not finite (the setpoint or the state): brake, -v / lookahead within the axis limits, and hold;
    2. the axis and norm limits (as `enforce_acceleration`);
    3. faster than v_max (beyond a 0.1 % tolerance for float32 telemetry): no acceleration that adds speed, and
       braking back to v_max within the lookahead;
    4. the geofence (the box [fence_low, fence_high], by default the limits' fence with the minimum altitude): each
       axis's acceleration reduced exactly as much as still lets the UAV stop inside it at the axis limit from the
       next step on, the speed cap `top_speed_mps` included in the prediction. A UAV whose every step goes through
       this never crosses the fence; a step that leaves it able to stop is not changed (so braking that a
       runtime's own, later fence already commanded passes unchanged).

    `lookahead_s` is the control period the setpoint holds for (0.1 s, the world's step; a real vehicle's
    controller is continuous, for which braking from the next period on is conservative). `top_speed_mps` is the
    fastest the vehicle can go, which the fence's prediction counts on (default: the limits' v_max). One setpoint
    at a time, in floats: it runs for every setpoint the bridge sends and every step each simulated vehicle flies."""
    axis = limits.a_max_axis_mps2
    p = [float(x) for x in np.asarray(position, dtype=np.float64).reshape(3)]
    v = [float(x) for x in np.asarray(velocity, dtype=np.float64).reshape(3)]
    a = [float(x) for x in np.asarray(acceleration, dtype=np.float64).reshape(3)]
    if not all(math.isfinite(x) for x in p + v):
        return EnvelopeResult(np.zeros(3), braked=True)  # no state to brake against: command nothing
    braked = not all(math.isfinite(x) for x in a)
    if braked:
        a = [-vi / lookahead_s for vi in v]
    clipped = [min(max(ai, -ci), ci) for ai, ci in zip(a, axis)]
    norm = math.sqrt(sum(x * x for x in clipped))
    if norm > limits.a_max_mps2:
        clipped = [x * limits.a_max_mps2 / norm for x in clipped]
    clamped = not braked and any(abs(x - y) > 1e-9 for x, y in zip(clipped, a))
    out = clipped
    speed_limited = False
    speed = math.sqrt(sum(x * x for x in v))
    if speed > limits.v_max_mps * 1.001:
        along = [x / speed for x in v]
        allowed = (limits.v_max_mps - speed) / lookahead_s  # negative: slow down
        a_along = sum(x * y for x, y in zip(out, along))
        if a_along > allowed:
            out = [x + (allowed - a_along) * u for x, u in zip(out, along)]
            out = [min(max(x, -ci), ci) for x, ci in zip(out, axis)]
            speed_limited = True
    low = limits.fence_low if fence_low is None else fence_low
    high = limits.fence_high if fence_high is None else fence_high
    top_speed = limits.v_max_mps if top_speed_mps is None else top_speed_mps
    w_high = [_speed_limit_one(float(high[k]) - p[k], axis[k], lookahead_s) for k in range(3)]
    w_low = [_speed_limit_one(p[k] - float(low[k]), axis[k], lookahead_s) for k in range(3)]
    fenced_axes = [False, False, False]
    # Braking one axis shrinks the speed the cap leaves the others: check again until nothing changes (each pass only
    # reduces outward accelerations, so this ends in a pass or two).
    for _ in range(4):
        v_next = [vi + ai * lookahead_s for vi, ai in zip(v, out)]
        s_next = math.sqrt(sum(x * x for x in v_next))
        if s_next > top_speed:
            v_next = [x * top_speed / s_next for x in v_next]
        changed = False
        for k in range(3):
            if v_next[k] > w_high[k] + 1e-12:
                reduced = max(min(out[k], (w_high[k] - v[k]) / lookahead_s), -axis[k])
            elif v_next[k] < -w_low[k] - 1e-12:
                reduced = min(max(out[k], (-w_low[k] - v[k]) / lookahead_s), axis[k])
            else:
                continue
            if reduced != out[k]:
                out[k], fenced_axes[k], changed = reduced, True, True
        if not changed:
            break
    fenced = any(fenced_axes)
    if fenced:
        norm = math.sqrt(sum(x * x for x in out))
        if norm > limits.a_max_mps2:  # the norm limit: keep the braking axes, shrink the others
            budget = max(limits.a_max_mps2**2 - sum(out[k] ** 2 for k in range(3) if fenced_axes[k]), 0.0)
            rest = math.sqrt(sum(out[k] ** 2 for k in range(3) if not fenced_axes[k]))
            if rest > 0:
                scale = min(1.0, math.sqrt(budget) / rest)
                out = [x if fenced_axes[k] else x * scale for k, x in enumerate(out)]
    return EnvelopeResult(np.array(out), braked=braked, clamped=clamped, speed_limited=speed_limited, fenced=fenced)
