"""One tick of the onboard runtime, without any I/O: latest telemetry in, setpoints out.

`RuntimeCore` keeps the latest accepted telemetry of every vehicle of the mission, and on
each tick builds the neighbour graph of its ego vehicles (one vehicle onboard, or the whole
swarm batched into one onnxruntime call), runs the actor and applies the safety layer.
The vehicle's limits (runtime/limits.py), never the model's metadata, set the clamp, the
braking and the geofence; the mission may narrow the fence, never widen it.
A vehicle whose latest telemetry says it is disarmed or on the ground (a crashed UAV: the
simulated vehicles disarm it, as the training world takes it out) is absent from every
graph, and an ego in that state gets no setpoint.
The Zenoh process around it is runtime/fly.py; benchmarks and tests drive it directly.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from swarmnav.runtime import kernels as _kernels
from swarmnav.runtime.actor import OnnxActor, check_model_within_limits
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import NeighbourGraph, NeighbourGraphBuilder, squared_norm
from swarmnav.runtime.limits import VehicleLimits, enforce_acceleration
from swarmnav.runtime.mission import SENSOR_RANGE_TOLERANCE_M, Mission, check_mission_within_limits, mission_fence
from swarmnav.runtime.safety import SafetyConfig, SafetyCounters, brake, geofence
from swarmnav.runtime.shield import Shield, ShieldCounters
from swarmnav.runtime.wire import (
    FLAG_CLAMPED,
    FLAG_GEOFENCE,
    FLAG_HOLD_BAD_OUTPUT,
    FLAG_HOLD_STALE_SELF,
    FLAG_POLICY,
    FLAG_SHIELD,
    Setpoint,
    Telemetry,
)

MAV_LANDED_STATE_ON_GROUND = 1  # MAVLink EXTENDED_SYS_STATE landed_state (0 undefined, 2 in air, 3 takeoff, 4 landing)


def is_flying(telemetry: Telemetry) -> bool:
    """Armed and not on the ground: a vehicle that takes part in the swarm (a crashed one is disarmed)."""
    return telemetry.armed and telemetry.landed_state != MAV_LANDED_STATE_ON_GROUND


@dataclass
class _Latest:
    telemetry: Telemetry
    received_s: float  # local monotonic receive time


class RuntimeCore:
    def __init__(
        self,
        actor: OnnxActor,
        mission: Mission,
        egos: list[int],
        safety: SafetyConfig | None = None,
        limits: VehicleLimits | None = None,
        kernels: str | None = None,
    ) -> None:
        self.actor = actor
        # the graph, the shield's clear test and the geofence's: numpy or compiled (runtime/kernels.py), the same setpoints
        self.kernels = _kernels.resolve(kernels)
        if self.kernels == "numba":
            _kernels.warm_up()  # compiled, or loaded from the cache, before the first tick (docs/FLIGHT.md: the cost)
        compiled = self.kernels == "numba"
        self._fence_clear, self._tick_clear, self._largest, self._after = (
            _kernels.kernel(k) if compiled else None for k in ("fence", "tick", "largest", "after"))  # fmt: skip
        self.safety = safety or SafetyConfig()
        self.limits = limits or VehicleLimits()
        check_model_within_limits(actor, self.limits)
        self._a_axis = np.asarray(self.limits.a_max_axis_mps2, dtype=np.float64)
        self._a_norm_sq = self.limits.a_max_mps2**2
        self._a_min_axis = float(self._a_axis.min())
        self.egos = list(egos)
        if len(set(self.egos)) != len(self.egos):
            raise SwarmnavError(f"ego vehicles {self.egos} are not unique")
        self.counters = SafetyCounters()
        self.shield_counters = ShieldCounters()  # what the shield did (safety.shield "cbf"); in counters["shield"]
        self._latest: dict[int, _Latest] = {}
        self._seq = 0
        self.last_inference_s = 0.0  # what the last tick's actor call took (its share of the tick: swarmnav bench runtime)
        self.set_mission(mission)

    def check_mission(self, mission: Mission, source: str = "mission") -> None:
        """Whether this runtime can fly ``mission``: its egos in it, the model's sensor range, inside the limits."""
        missing = [vid for vid in self.egos if vid not in mission.vehicle_ids]
        if missing:
            raise SwarmnavError(f"{source}: lacks vehicle(s) {missing} that this runtime flies")
        if abs(mission.sensor_range_m - self.actor.sensor_range_m) > SENSOR_RANGE_TOLERANCE_M:
            raise SwarmnavError(f"{source}: sensor range {mission.sensor_range_m} m differs from the model's "
                                f"{self.actor.sensor_range_m} m")  # fmt: skip
        check_mission_within_limits(mission, self.limits, source)

    def set_mission(self, mission: Mission, source: str = "mission") -> None:
        """Fly a new mission (new targets and obstacle map) from the next tick on; telemetry is kept.
        Checked whole before anything changes: a mission that fails is refused and the old one flies on."""
        self.check_mission(mission, source)
        low, high = mission_fence(mission)
        low, high = low + self.safety.geofence_margin_m, high - self.safety.geofence_margin_m
        low = np.maximum(low, self.limits.fence_low)  # the limits' box, raised to the minimum altitude
        high = np.minimum(high, self.limits.fence_high)
        self.mission = mission
        self._targets = {vid: mission.targets[i] for i, vid in enumerate(mission.vehicle_ids)}
        self._layout_cache: dict = {}
        # The latest telemetry as arrays, one row per mission vehicle in id order (accept fills them): what the tick
        # reads without a loop over the vehicles.
        ids = sorted(mission.vehicle_ids)
        self._row_of = {vid: row for row, vid in enumerate(ids)}
        self._ids = np.array(ids, dtype=np.int64)
        self._target_rows = np.array([self._targets[vid] for vid in ids], dtype=np.float64).reshape(len(ids), 3)
        self._position = np.zeros((len(ids), 3))
        self._velocity = np.zeros((len(ids), 3))
        self._received_s = np.full(len(ids), -np.inf)  # never: stale at any time
        self._flying = np.zeros(len(ids), dtype=bool)
        self._everyone_fresh = np.ones(len(ids), dtype=bool)
        self._ego_rows = np.array([self._row_of[vid] for vid in self.egos], dtype=np.int64)
        self._fence_low, self._fence_high = low, high
        # the shield plans with the vehicle's limits, the mission's bodies and fence, and the model's step
        self._shield = None if self.safety.shield == "off" else Shield(
            self.limits, uav_radius_m=mission.uav_radius_m, obstacle_radius_m=mission.obstacle_radius_m,
            sensor_range_m=self.actor.sensor_range_m, dt_s=self.actor.dt_s, fence_low=low, fence_high=high,
            kernels=self.kernels,
        )  # fmt: skip
        # telemetry of vehicles that left the mission is forgotten
        self._latest = {vid: item for vid, item in self._latest.items() if vid in self._targets}
        for item in self._latest.values():
            self._store(item.telemetry, item.received_s)

    @property
    def fence(self) -> tuple[np.ndarray, np.ndarray]:
        """The box each UAV's centre is kept in: the mission's arena less the UAV radius, inside the limits."""
        return self._fence_low.copy(), self._fence_high.copy()

    # -- input ---------------------------------------------------------------------------------
    def accept(self, telemetry: Telemetry, received_s: float | None = None) -> None:
        """Take a decoded (already validated) telemetry record; records of unknown vehicles are dropped."""
        if telemetry.vehicle not in self._targets:
            self.counters.extra["telemetry_unknown_vehicle"] = self.counters.extra.get("telemetry_unknown_vehicle", 0) + 1
            return
        self.counters.telemetry_received += 1
        received_s = time.monotonic() if received_s is None else received_s
        self._latest[telemetry.vehicle] = _Latest(telemetry, received_s)
        self._store(telemetry, received_s)

    def _store(self, telemetry: Telemetry, received_s: float) -> None:
        row = self._row_of[telemetry.vehicle]
        self._position[row] = telemetry.position
        self._velocity[row] = telemetry.velocity
        self._received_s[row] = received_s
        self._flying[row] = is_flying(telemetry)

    def reject(self) -> None:
        self.counters.telemetry_rejected += 1

    def live_vehicles(self, now_s: float | None = None) -> set[int]:
        """Vehicles whose latest telemetry is fresh enough to be in the graph."""
        now_s = time.monotonic() if now_s is None else now_s
        limit = self.safety.stale_neighbour_s
        return {vid for vid, item in self._latest.items() if now_s - item.received_s <= limit}

    # -- the tick ------------------------------------------------------------------------------
    def tick(self, now_s: float | None = None) -> list[Setpoint]:
        """Setpoints for every flying ego vehicle that has telemetry (a brake-and-hold for stale ones); none for an
        ego with no telemetry yet, or one that is disarmed or on the ground."""
        now_s = time.monotonic() if now_s is None else now_s
        cfg, c = self.safety, self.counters
        c.ticks += 1
        a_axis = self._a_axis
        setpoints: list[Setpoint] = []
        wall_ns = time.time_ns()
        ego_rows = self._ego_rows
        # The common tick, in one compiled call where there is one: every vehicle fresh and flying, every ego too.
        common = self._tick_clear is not None and self._tick_clear(
            now_s, self._received_s, self._flying, ego_rows, cfg.stale_neighbour_s, cfg.stale_self_s
        )
        if common:
            fresh, everyone, ego_ok = self._everyone_fresh, True, None
            c.neighbours_dropped_stale += len(self._latest) - len(fresh)
        else:
            age_s = now_s - self._received_s
            fresh = age_s <= cfg.stale_neighbour_s
            everyone = bool(fresh.all())
            n_fresh = len(fresh) if everyone else int(np.count_nonzero(fresh))
            c.neighbours_dropped_stale += len(self._latest) - n_fresh
            ego_ok = self._flying.take(ego_rows) & (age_s.take(ego_rows) <= cfg.stale_self_s)
        if common or ego_ok.all():  # the common tick: every ego flying with fresh telemetry of its own
            flying = self.egos
        else:
            flying = []
            for vid, ok in zip(self.egos, ego_ok.tolist()):
                if ok:
                    flying.append(vid)
                    continue
                item = self._latest.get(vid)
                if item is None:
                    c.hold_no_telemetry += 1  # nothing known about ourselves: nothing to command
                elif not is_flying(item.telemetry):
                    c.grounded_no_setpoint += 1  # disarmed or on the ground (crashed): not ours to command
                else:
                    c.hold_stale_self += 1
                    hold = enforce_acceleration(self.limits, brake(item.telemetry.velocity, a_axis, cfg.hold_time_constant_s))[0]
                    setpoints.append(self._setpoint(vid, item.telemetry, hold, FLAG_HOLD_STALE_SELF, wall_ns))
        if flying:
            if everyone:  # rows in id order: the graph's order
                p, v, in_flight = self._position, self._velocity, self._flying
            else:
                rows = np.flatnonzero(fresh)
                p, v, in_flight = self._position[rows], self._velocity[rows], self._flying[rows]
            present = None  # the common tick: nobody grounded
            if not common and not in_flight.all():
                present = in_flight
                c.neighbours_absent_grounded += int(np.count_nonzero(~present))
            builder, ego_idx, everyone_ego, shield_clear = self._layout(fresh, everyone, flying)
            graph = builder.build(p, v, None, present=present)  # the layout's targets, set when it was made
            infer = self._layout_cache["infer"] if graph is self._layout_cache["graph"] else self._bind(graph)
            started = time.perf_counter()
            nominal = self.actor.accelerations(graph) if infer is None else infer()
            self.last_inference_s = time.perf_counter() - started
            lay = self._layout_cache
            after = lay["after"] if present is None else None
            if after is not None and self._after(nominal, lay["accel"], p, v, *after):
                # the common tick in one compiled call: finite, inside the limits, clear of the shield's every
                # constraint and of the fence: the nominal flies untouched
                accel, flags = lay["accel"], lay["policy_flags"]
                if self._shield is not None:
                    self.shield_counters.decisions += len(flying)
                    c.shield = self.shield_counters
            else:
                accel, flags = self._guard(nominal, p, v, present, flying, ego_idx, everyone_ego, shield_clear)
            latest, seq = self._latest, self._seq
            for vid, row, flag in zip(flying, accel.tolist(), flags):
                seq += 1
                setpoints.append(Setpoint(vid, seq, wall_ns, latest[vid].telemetry.t_boot_ms, tuple(row), flag or FLAG_POLICY))
            self._seq = seq
        c.setpoints += len(setpoints)
        return setpoints

    def _guard(self, nominal, p, v, present, flying, ego_idx, everyone_ego, shield_clear) -> tuple[np.ndarray, list[int]]:
        """The tick's checks after inference one by one (the general path): a non-finite output brakes and holds, the
        shield filters, the limits clamp, the geofence brakes. Returns the accelerations and each ego's flags."""
        cfg, c, a_axis = self.safety, self.counters, self._a_axis
        if self._largest is None:
            accel = nominal.astype(np.float64)
            largest = float(np.abs(accel).max())
        else:  # the float64 copy into this layout's buffer, and the largest component, in one compiled call
            accel = self._layout_cache["accel"]
            largest = self._largest(nominal, accel)
        # every array below is in the egos' order (`flying`): p and v are in id order, hence ego_idx
        p_ego, v_ego = (p, v) if everyone_ego else (p[ego_idx], v[ego_idx])
        flags = np.zeros(len(flying), dtype=np.int64)
        # Reached where the one compiled call after inference failed (or there is none): each check is one
        # whole-array test first, its branch taken only where that fails.
        policy = None  # every ego's acceleration is the policy's (none held)
        if not math.isfinite(largest):  # a NaN or an inf anywhere
            bad = ~np.isfinite(accel).all(axis=-1)
            c.hold_bad_output += int(bad.sum())
            accel[bad] = brake(v_ego[bad], a_axis, cfg.hold_time_constant_s)
            flags[bad] |= FLAG_HOLD_BAD_OUTPUT
            largest = float(np.abs(accel).max())
            policy = flags == 0
        if self._shield is not None:  # the policy behind its safety filter; held UAVs brake as they are
            if shield_clear is not None and present is None and policy is None and shield_clear(p, v, accel):
                self.shield_counters.decisions += len(flying)  # the common tick: every nominal met every constraint
            else:
                shielded = self._shield.filter(p, v, self.mission.obstacles, accel, ego=ego_idx, present=present)
                if not shielded.untouched and shielded.intervened.any():
                    changed = shielded.intervened if policy is None else shielded.intervened & policy
                    accel = np.where(changed[:, None], shielded.acceleration, accel)
                    flags[changed] |= FLAG_SHIELD
                    largest = float(np.abs(accel).max())
                self.shield_counters.add(shielded, counted=policy)
            c.shield = self.shield_counters
        if not self._within_limits(accel, largest):
            accel, clamped = enforce_acceleration(self.limits, accel)
            c.clamped += int(clamped.sum())
            flags[clamped] |= FLAG_CLAMPED
        if cfg.geofence and not (self._fence_clear is not None and
                                 self._fence_clear(p, v, self._layout_cache["ego_rows"], self._fence_low, self._fence_high,
                                                   a_axis)):  # fmt: skip
            accel, fenced = geofence(p_ego, v_ego, accel, self._fence_low, self._fence_high, a_axis)
            if fenced.any():
                c.geofence += int(fenced.sum())
                flags[fenced] |= FLAG_GEOFENCE
                if not self._within_limits(accel):  # the braking inside the norm limit too
                    accel, clamped = enforce_acceleration(self.limits, accel)
                    c.clamped += int(clamped.sum())
                    flags[clamped] |= FLAG_CLAMPED
        return accel, flags.tolist()

    @property
    def bound_inference(self):
        """The actor call the tick makes on its current layout's graph (OnnxActor.bound), None where it makes the plain
        call; called after a tick it runs the model on that tick's graph again (`swarmnav bench runtime`'s bare bound
        call)."""
        return self._layout_cache.get("infer")

    def _bind(self, graph: NeighbourGraph):
        """The actor bound to this layout's graph arrays (refilled in place by its builder: compiled, reusing), or None
        for a graph made anew by each build (the numpy path), which goes through OnnxActor.accelerations."""
        infer = None
        bound = getattr(self.actor, "bound", None)
        if graph.inputs is not None and bound is not None:  # OnnxActor's; a stand-in actor may have none
            infer = bound(graph)
        self._layout_cache["graph"], self._layout_cache["infer"] = graph, infer
        return infer

    def _within_limits(self, accel: np.ndarray, largest: float | None = None) -> bool:
        """Every row already inside the limits. The common case is one whole-array test: the largest component
        (|accel|'s largest, when the caller knows it) within the smallest axis limit, and three of it within the
        norm limit (true of the default limits)."""
        largest = float(np.abs(accel).max()) if largest is None else largest
        if largest <= self._a_min_axis and 3.0 * largest * largest <= self._a_norm_sq:
            return True
        return bool((np.abs(accel) <= self._a_axis).all() and squared_norm(accel).max() <= self._a_norm_sq)

    def _setpoint(self, vid: int, source: Telemetry, accel, flags: int, wall_ns: int) -> Setpoint:
        self._seq += 1
        return Setpoint(vehicle=vid, seq=self._seq, t_wall_ns=wall_ns, t_boot_ms=source.t_boot_ms,
                        acceleration=tuple(accel), flags=flags)  # fmt: skip

    def _layout(self, fresh: np.ndarray, everyone: bool, flying: list[int]) -> tuple:
        """The graph builder for this set of live vehicles and egos (the mission's obstacles and targets in it), the
        egos' rows among the live vehicles, whether those are all of them in order, and the shield's compiled clear
        test of that layout (None: none); cached: the set rarely changes."""
        key = (fresh.tobytes(), tuple(flying)) if not (everyone and flying is self.egos) else None
        cached = self._layout_cache.get("key", False)
        if cached is not False and cached == key:
            lay = self._layout_cache
            return lay["builder"], lay["ego_idx"], lay["everyone_ego"], lay["shield_clear"]
        order = self._ids[fresh].tolist()
        ego_idx = [order.index(vid) for vid in flying]
        builder = NeighbourGraphBuilder(len(order), self.mission.obstacles, self.mission.arena_size_m, k=self.actor.k,
                                        sensor_range_m=self.actor.sensor_range_m, ego=ego_idx, kernels=self.kernels,
                                        reuse=True)  # fmt: skip
        builder.set_targets(self._target_rows[fresh])  # the mission's: they do not move
        shield_clear = None if self._shield is None else self._shield.compiled_clear_test(len(order), self.mission.obstacles,
                                                                                          ego_idx)  # fmt: skip
        ego_rows = np.array(ego_idx, dtype=np.int64)
        after = None  # the arguments of the tick's one compiled call after inference (runtime/kernels.py _tick_after)
        clear_args = None if self._shield is None else self._shield.compiled_clear_args(len(order), self.mission.obstacles,
                                                                                        ego_idx)  # fmt: skip
        if self._after is not None and (self._shield is None or clear_args is not None):
            obstacles, _, everyone_present, params = clear_args or (
                np.zeros((0, 3)), None, np.ones(len(order), dtype=bool), np.zeros(_kernels.SHIELD_PARAMS))  # fmt: skip
            after = (obstacles, ego_rows, everyone_present, params, self._shield is not None, self._fence_low,
                     self._fence_high, self._a_axis, self.safety.geofence, self._a_min_axis, self._a_norm_sq)  # fmt: skip
        self._layout_cache = {"key": key, "builder": builder, "ego_idx": ego_idx, "ego_rows": ego_rows,
                              "everyone_ego": ego_idx == list(range(len(order))), "shield_clear": shield_clear,
                              "accel": np.empty((len(flying), 3)), "graph": None, "infer": None, "after": after,
                              "policy_flags": [FLAG_POLICY] * len(flying)}  # fmt: skip
        return builder, ego_idx, self._layout_cache["everyone_ego"], shield_clear
