"""The parameters of one simulated PX4 vehicle: PX4's names (bridge/px4.py), our defaults, checked writes.

The defaults that describe the airframe's envelope come from the operator's limits file
(runtime/limits.py): speeds and accelerations never default above it, and the offboard-loss
timeout and action are the file's. The others are scaled to the 6 x 6 x 2 m arena (PX4's
takeoff altitude of 2.5 m would not fit). A write is refused, with the reason, when the value is
not finite or outside PX4's range for the parameter; the value then stays as it was (the
PARAM_VALUE echo says so, as the parameter protocol does).
"""

from __future__ import annotations

import math

from swarmnav.bridge import px4
from swarmnav.runtime.limits import VehicleLimits

_LOSS_ACTIONS = {"hold": px4.OFFBOARD_LOSS_HOLD, "land": px4.OFFBOARD_LOSS_LAND, "return": px4.OFFBOARD_LOSS_RETURN}


def default_parameters(limits: VehicleLimits, system_id: int) -> dict[str, float]:
    """Every simulated parameter's default for a vehicle of `system_id` flying inside `limits`."""
    horizontal_acc = min(limits.a_max_axis_mps2[0], limits.a_max_axis_mps2[1])
    vertical_acc = limits.a_max_axis_mps2[2]
    v = limits.v_max_mps
    return {
        "COM_OF_LOSS_T": limits.offboard_loss_timeout_s,
        "COM_OBL_RC_ACT": _LOSS_ACTIONS[limits.offboard_loss_action],
        "COM_DISARM_LAND": 2.0,
        "COM_DISARM_PRFLT": 10.0,
        "MIS_TAKEOFF_ALT": 1.0,
        "RTL_RETURN_ALT": 1.2,
        "NAV_ACC_RAD": 0.2,
        "MPC_XY_VEL_MAX": v,
        "MPC_XY_CRUISE": min(1.0, v),
        "MPC_Z_VEL_MAX_UP": min(1.0, v),
        "MPC_Z_VEL_MAX_DN": min(1.0, v),
        "MPC_TKO_SPEED": min(1.0, v),
        "MPC_LAND_SPEED": min(0.6, v),
        "MPC_ACC_HOR": horizontal_acc,
        "MPC_ACC_UP_MAX": vertical_acc,
        "MPC_ACC_DOWN_MAX": vertical_acc,
        "MPC_YAWRAUTO_MAX": 45.0,
        "MAV_SYS_ID": system_id,
        "MAV_COMP_ID": px4.AUTOPILOT_COMPONENT_ID,
        "MAV_TYPE": 2,
    }


# Parameters that describe what the vehicle is rather than how it flies: read-only here.
READ_ONLY = ("MAV_SYS_ID", "MAV_COMP_ID", "MAV_TYPE")


class ParameterStore:
    """Name -> value, in a fixed order (the PARAM_VALUE index); every name is one of bridge/px4.py's PARAMETERS."""

    def __init__(self, limits: VehicleLimits, system_id: int) -> None:
        self._values = default_parameters(limits, system_id)
        self.names = tuple(self._values)
        assert set(self.names) <= set(px4.PARAMETERS), set(self.names) - set(px4.PARAMETERS)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __contains__(self, name: str) -> bool:
        return name in self._values

    def index(self, name: str) -> int:
        return self.names.index(name)

    def kind(self, name: str) -> str:
        return px4.PARAMETERS[name].kind

    def set(self, name: str, value: float) -> str | None:
        """Write a parameter; None if written, else why not (the value stays)."""
        spec = px4.PARAMETERS[name]
        if name in READ_ONLY:
            return f"{name} is read-only on the simulated vehicle"
        if not math.isfinite(value):
            return f"{name}: {value} is not a finite number"
        if spec.kind == "int":
            if value != int(value):
                return f"{name} is an integer, got {value}"
            value = int(value)
        if not spec.minimum <= value <= spec.maximum:
            return f"{name} must be in [{spec.minimum:g}, {spec.maximum:g}], got {value:g}"
        self._values[name] = value
        return None
