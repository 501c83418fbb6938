"""Where a simulated vehicle flies: the arena's geodetic origin, its ground, and the boxes a vehicle may fly in.

The world is x east, y north, z up with the arena's corner, on its floor, at the origin; every
vehicle's local NED origin (its EKF origin, GPS_GLOBAL_ORIGIN) is that corner, at PX4 SITL's default
home position. A UAV is a sphere: "on the ground" means its centre `ground_z_m` above the floor,
a millimetre above the world's floor contact so that resting on the ground is not a collision.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from swarmnav.runtime.limits import VehicleLimits
from swarmnav.sim_hil.scenario import WorldConfig

EARTH_RADIUS_M = 6_378_137.0
GROUND_CLEARANCE_M = 1e-3  # a landed UAV's sphere sits this far above the floor
WALL_MARGIN_M = 5e-4  # the vehicle's own fence stays this far inside the world's walls (float rounding)


@dataclass(frozen=True)
class Origin:
    """The geodetic position of the arena's corner on its floor: every vehicle's local NED origin."""

    latitude_deg: float = 47.397742  # PX4 SITL's default home (PX4_HOME_LAT/LON/ALT), Zurich
    longitude_deg: float = 8.545594
    altitude_m: float = 488.0  # AMSL

    def global_from_world(self, position) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) of a world position: flat earth, fine over an arena of metres."""
        x_east, y_north, z_up = (float(c) for c in position)
        lat = self.latitude_deg + math.degrees(y_north / EARTH_RADIUS_M)
        lon = self.longitude_deg + math.degrees(x_east / (EARTH_RADIUS_M * math.cos(math.radians(self.latitude_deg))))
        return lat, lon, self.altitude_m + z_up

    def world_from_global(self, latitude_deg: float, longitude_deg: float, altitude_m: float) -> np.ndarray:
        """The world position of (lat, lon, alt AMSL); NaN in, NaN out (per axis)."""
        y_north = math.radians(latitude_deg - self.latitude_deg) * EARTH_RADIUS_M
        x_east = math.radians(longitude_deg - self.longitude_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.latitude_deg))
        return np.array([x_east, y_north, altitude_m - self.altitude_m])


PX4_SITL_ORIGIN = Origin()


@dataclass(frozen=True)
class ArenaFrame:
    """One world's geometry as the simulated vehicles see it: walls, ground, and the fence they fly inside."""

    config: WorldConfig
    limits: VehicleLimits
    origin: Origin = PX4_SITL_ORIGIN

    @property
    def ground_z_m(self) -> float:
        return self.config.uav_radius_m + GROUND_CLEARANCE_M

    @property
    def walls_low(self) -> np.ndarray:
        """The lowest centre position the world's walls allow, a margin inside them."""
        return np.full(3, self.config.uav_radius_m + WALL_MARGIN_M)

    @property
    def walls_high(self) -> np.ndarray:
        return np.asarray(self.config.arena_size_m, dtype=np.float64) - self.config.uav_radius_m - WALL_MARGIN_M

    def fence(self, near_ground: bool) -> tuple[np.ndarray, np.ndarray]:
        """The box a vehicle's centre stays in: the limits' geofence, a margin inside any wall it lies on (rounding
        must not turn braking at the fence into touching the wall). A fence wider than the arena leaves the walls to
        the world: flying into one is a crash. Near the ground (taking off, landing, landed) its floor is the ground,
        whatever the minimum altitude says."""
        wall_low, wall_high = self.walls_low - WALL_MARGIN_M, self.walls_high + WALL_MARGIN_M  # the walls themselves
        low, high = self.limits.fence_low.copy(), self.limits.fence_high.copy()
        low = np.where(low >= wall_low - 1e-9, np.maximum(low, self.walls_low), low)
        high = np.where(high <= wall_high + 1e-9, np.minimum(high, self.walls_high), high)
        if near_ground:
            low[2] = self.walls_low[2]
        return low, np.maximum(high, low)

    def clamp_target(self, target: np.ndarray, *, landing: bool = False) -> np.ndarray:
        """A navigation target moved inside the fence and the walls (an auto mode flies into neither)."""
        low, high = self.fence(near_ground=landing)
        return np.clip(target, np.maximum(low, self.walls_low), np.minimum(high, self.walls_high))
