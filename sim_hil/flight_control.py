"""The simulated vehicle's position controller: a PX4 trajectory setpoint -> the acceleration the world flies.

A `TrajectorySetpoint` is PX4's (src/modules/mavlink/mavlink_receiver.cpp turns every ignored field of
SET_POSITION_TARGET_* into NaN): per axis, the first finite one of position, velocity and acceleration is
flown, as PX4's PositionControl does. Position -> velocity -> acceleration is a cascade with PX4's
limits from the parameters (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN, MPC_ACC_HOR, MPC_ACC_UP/DOWN_MAX);
an axis flown by acceleration alone gets exactly that acceleration (PX4 limits it only by tilt), so
a policy's action reaches the world unchanged. The world frame is x east, y north, z up; yaw is
MAVLink's heading (rad from north, clockwise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

K_POSITION = 1.0  # 1/s: position error -> velocity
K_VELOCITY = 4.0  # 1/s: velocity error -> acceleration (with K_POSITION: a = 4 (p_sp - p) + 4 (v_ff - v), critically damped)
K_YAW = 4.0  # 1/s: yaw error -> yaw rate (then at most MPC_YAWRAUTO_MAX)
MAX_YAW_RATE_RAD_S = math.radians(200.0)  # PX4's MPC_MAN_Y_MAX: the fastest commanded yaw rate


def _nan3() -> np.ndarray:
    return np.full(3, np.nan)


@dataclass(frozen=True)
class TrajectorySetpoint:
    """World frame; NaN = not given on that axis."""

    position: np.ndarray = field(default_factory=_nan3)
    velocity: np.ndarray = field(default_factory=_nan3)
    acceleration: np.ndarray = field(default_factory=_nan3)
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan
    time_boot_ms: int = 0  # of the SET_POSITION_TARGET_* it came from (lockstep echo)

    @property
    def flies_something(self) -> bool:
        return bool(np.isfinite(np.concatenate((self.position, self.velocity, self.acceleration))).any())


@dataclass(frozen=True)
class ControlLimits:
    """The position controller's limits, from the vehicle's parameters (and the auto modes' cruise speed)."""

    xy_speed_mps: float
    up_speed_mps: float
    down_speed_mps: float
    horizontal_acc_mps2: float
    up_acc_mps2: float
    down_acc_mps2: float
    yaw_rate_rad_s: float


def limit_velocity(v: np.ndarray, limits: ControlLimits) -> np.ndarray:
    out = v.copy()
    xy = math.hypot(out[0], out[1])
    if xy > limits.xy_speed_mps:
        out[:2] *= limits.xy_speed_mps / xy
    out[2] = min(max(out[2], -limits.down_speed_mps), limits.up_speed_mps)
    return out


def limit_acceleration(a: np.ndarray, limits: ControlLimits) -> np.ndarray:
    out = a.copy()
    xy = math.hypot(out[0], out[1])
    if xy > limits.horizontal_acc_mps2:
        out[:2] *= limits.horizontal_acc_mps2 / xy
    out[2] = min(max(out[2], -limits.down_acc_mps2), limits.up_acc_mps2)
    return out


def track(sp: TrajectorySetpoint, position: np.ndarray, velocity: np.ndarray, limits: ControlLimits) -> np.ndarray:
    """The world acceleration that flies `sp` from (position, velocity). An axis with nothing given brakes."""
    pos_axes = np.isfinite(sp.position)
    vel_axes = ~pos_axes & np.isfinite(sp.velocity)
    acc_axes = ~pos_axes & ~vel_axes & np.isfinite(sp.acceleration)
    controlled = pos_axes | vel_axes | ~acc_axes  # every axis but the pure-acceleration ones has a velocity target
    v_sp = np.zeros(3)
    if pos_axes.any():
        error = np.where(pos_axes, sp.position - position, 0.0)
        v_sp = K_POSITION * error
        # slow enough to stop at the target with the acceleration at hand (no overshoot from far away)
        distance = float(np.sqrt(error @ error))
        reachable = math.sqrt(max(limits.horizontal_acc_mps2, 1e-6) * distance)
        speed = float(np.sqrt(v_sp @ v_sp))
        if speed > reachable:
            v_sp *= reachable / speed
        v_sp = v_sp + np.where(pos_axes & np.isfinite(sp.velocity), sp.velocity, 0.0)  # feed-forward
    v_sp = np.where(vel_axes, sp.velocity, v_sp)
    v_sp = limit_velocity(v_sp, limits)
    a = np.where(controlled, K_VELOCITY * (v_sp - velocity), 0.0)
    a = a + np.where(controlled & np.isfinite(sp.acceleration), sp.acceleration, 0.0)  # feed-forward
    a = np.where(controlled, limit_acceleration(a, limits), a)
    return np.where(acc_axes, sp.acceleration, a)


def brake(velocity: np.ndarray, a_max_mps2: float, dt_s: float) -> np.ndarray:
    """Stop as fast as a_max allows (in norm), then stay: a point mass without gravity hovers by braking."""
    a = -np.asarray(velocity, dtype=np.float64) / dt_s
    norm = float(np.sqrt(a @ a))
    return a * (a_max_mps2 / norm) if norm > a_max_mps2 else a


def wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def yaw_rate(sp_yaw_rad: float, sp_yaw_rate_rad_s: float, yaw_rad: float, limits: ControlLimits) -> float:
    """The yaw rate that flies a yaw (towards it, at most MPC_YAWRAUTO_MAX) or a yaw rate setpoint; 0 for neither."""
    if math.isfinite(sp_yaw_rad):
        rate = K_YAW * wrap_pi(sp_yaw_rad - yaw_rad)
        return min(max(rate, -limits.yaw_rate_rad_s), limits.yaw_rate_rad_s)
    if math.isfinite(sp_yaw_rate_rad_s):
        return min(max(sp_yaw_rate_rad_s, -MAX_YAW_RATE_RAD_S), MAX_YAW_RATE_RAD_S)
    return 0.0


def body_to_ned(vector_frd: np.ndarray, yaw_rad: float) -> np.ndarray:
    """A body-frame vector (forward, right, down; NaN kept per axis) in NED, rotated by the vehicle's yaw."""
    f, r, d = (float(x) for x in vector_frd)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    # A NaN axis stays NaN where it contributes; an axis given alone rotates alone (the other counts as 0).
    f0, r0 = (0.0 if math.isnan(f) else f), (0.0 if math.isnan(r) else r)
    horizontal_nan = math.isnan(f) and math.isnan(r)
    north = math.nan if horizontal_nan else f0 * c - r0 * s
    east = math.nan if horizontal_nan else f0 * s + r0 * c
    return np.array([north, east, d])
