"""Scripted reference controllers that act on the observation graph alone, like the learned actor.

- ``goto``: fly straight at the target, slowing down near it (no avoidance).
- ``apf``: artificial potential field: attraction to the target plus a repulsion from every
  obstacle, UAV and wall slot closer than an influence distance.
"""

from __future__ import annotations

import numpy as np

from swarmnav.runtime.graph import NeighbourGraph, squared_norm
from swarmnav.sim_hil.scenario import WorldConfig

_SLOT_TYPES = slice(10, 14)  # one-hot [uav, obstacle, target, wall] in the node features


def _velocity_command(v_desired: np.ndarray, v: np.ndarray, config: WorldConfig, gain: float) -> np.ndarray:
    """Normalised acceleration that drives the velocity toward v_desired."""
    return np.clip(gain * (v_desired - v) / config.a_max_mps2, -1.0, 1.0)


class GotoController:
    name = "scripted:goto"

    def __init__(self, config: WorldConfig, slow_radius_m: float = 1.0, gain: float = 4.0) -> None:
        self.config = config
        self.slow_radius_m = slow_radius_m
        self.gain = gain

    def act(self, graph: NeighbourGraph) -> np.ndarray:
        to_target, v = graph.self_features[..., 0:3], graph.self_features[..., 3:6]
        d = np.sqrt(squared_norm(to_target))[..., None]
        speed = self.config.v_max_mps * np.minimum(1.0, d / self.slow_radius_m)
        v_des = to_target / np.maximum(d, 1e-9) * speed
        return _velocity_command(v_des, v, self.config, self.gain)


class PotentialFieldController:
    name = "scripted:apf"

    def __init__(
        self,
        config: WorldConfig,
        influence_m: float = 0.4,
        repulsion_gain: float = 0.1,
        slow_radius_m: float = 1.0,
        gain: float = 4.0,
    ) -> None:
        self.config = config
        self.influence_m = influence_m
        self.repulsion_gain = repulsion_gain
        self.slow_radius_m = slow_radius_m
        self.gain = gain
        c = config
        # Surface clearance = centre distance minus these radii (uav, obstacle, target, wall).
        self._radii = np.array([2 * c.uav_radius_m, c.obstacle_radius_m + c.uav_radius_m, 0.0, c.uav_radius_m])
        self._repels = np.array([1.0, 1.0, 0.0, 1.0])  # the target attracts, it does not repel

    def act(self, graph: NeighbourGraph) -> np.ndarray:
        c = self.config
        to_target, v = graph.self_features[..., 0:3], graph.self_features[..., 3:6]
        d = np.sqrt(squared_norm(to_target))[..., None]
        attraction = to_target / np.maximum(d, 1e-9) * np.minimum(1.0, d / self.slow_radius_m)

        rel = graph.node_features[..., 0:3]
        centre = graph.node_features[..., 9]
        types = graph.node_features[..., _SLOT_TYPES]
        clearance = np.maximum(centre - types @ self._radii, 1e-3)
        active = graph.mask & (types @ self._repels > 0) & (clearance < self.influence_m)
        # Classic Khatib repulsion magnitude (1/rho - 1/rho0) / rho^2, pushing away from the slot.
        magnitude = np.where(active, (1.0 / clearance - 1.0 / self.influence_m) / clearance**2, 0.0)
        away = -rel / np.maximum(centre, 1e-9)[..., None]
        # Ge & Cui's fix for goals near obstacles: repulsion fades as the UAV nears its target.
        fade = np.minimum(1.0, d / self.slow_radius_m)
        push = np.minimum(magnitude, 20.0)[..., None]
        repulsion = self.repulsion_gain * fade * (push * away).sum(-2)

        direction = attraction + repulsion
        norm = np.sqrt(squared_norm(direction))[..., None]
        speed = c.v_max_mps * np.minimum(1.0, norm)
        v_des = direction / np.maximum(norm, 1e-9) * speed
        return _velocity_command(v_des, v, c, self.gain)


SCRIPTED = {"goto": GotoController, "apf": PotentialFieldController}


def scripted_controller(name: str, config: WorldConfig):
    if name not in SCRIPTED:
        from swarmnav.runtime.errors import SwarmnavError

        raise SwarmnavError(f"unknown scripted controller {name!r}: choose one of {', '.join(SCRIPTED)}")
    return SCRIPTED[name](config)
