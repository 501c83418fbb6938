"""`swarmnav fly`: the onboard runtime process.

Subscribes to every vehicle's telemetry of the swarm on Zenoh, ticks (default 10 Hz, up to
50 Hz), and publishes each ego vehicle's acceleration setpoint (congestion control BLOCK).
``--vehicle ID`` runs one vehicle (onboard); ``--swarm`` runs all of the mission's
vehicles in one process, batched into one onnxruntime call per tick.

Triggers: ``timer`` ticks on the wall clock (flight, realtime SIL); ``telemetry`` ticks as
soon as every vehicle of the round has reported since the last tick (one round of lockstep SIL,
or every vehicle's newest state in real time), or ``round_timeout_s`` after the round's first
state when some vehicle has not (default: one tick period; lockstep SIL waits longer, see
docs/FLIGHT.md), or ``round_timeout_s`` after the last tick when no state came at all.
A tick on the timeout with an incomplete round counts in the ``partial_rounds`` counter.

Missions: before its first setpoint the runtime asks the swarm's mission store (runtime/mission_store.py) for the
current mission and flies that; only when no store answers within ``mission_wait_s`` does it fly the mission file.
Until it has its mission it sends nothing. Every mission, from the file, the store or an update on
``swarmnav/<swarm>/mission``, goes through the one validator (runtime/mission.py parse_mission) against the model's
sensor range and the vehicle's limits; an update that fails is rejected whole, counted (``missions_rejected``) and
reported on stderr, and the mission before it flies on.
Keys (``keys``, `fly --keys DIR`, runtime/keys.py): the runtime joins as its node, ``runtime-<id>`` or
``runtime-swarm``, over mutual TLS with Zenoh's access control. Whatever the transport, a telemetry record whose payload
names another vehicle than its key is rejected and counted (``telemetry_key_mismatch``), and so is a payload that
declares another Zenoh encoding than its schema (``wrong_encoding``; docs/WIRE.md).
The vehicles of a round are the live ones (telemetry fresher than ``stale_neighbour_s``) and
those that were live or reported at the last tick that anyone reported to; before the first
such tick and after a new mission, all of the mission's vehicles. So a swarm that was silent
for a while (a pause, an episode reset) is still waited for as a whole, not ticked on
whichever vehicle reports first; a vehicle that stopped reporting leaves the rounds once
its telemetry is stale.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from pathlib import Path

from swarmnav.runtime.actor import OnnxActor
from swarmnav.runtime.core import RuntimeCore
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.keys import SwarmKeys, runtime_node
from swarmnav.runtime.limits import VehicleLimits, load_limits
from swarmnav.runtime.mission import load_mission, parse_mission_bytes
from swarmnav.runtime.mission_store import fetch_current_mission
from swarmnav.runtime.safety import SafetyConfig
from swarmnav.runtime.stopping import stop_on_signals
from swarmnav.runtime.wire import (
    ENCODING_COUNTERS,
    ENCODING_MISSION,
    ENCODING_MISSION_ACK,
    ENCODING_SETPOINT,
    ENCODING_TELEMETRY,
    Telemetry,
    WireError,
    counters_key,
    decode_telemetry,
    encode_setpoint,
    encoding_accepted,
    key,
    mission_ack_key,
    mission_key,
    runtime_name,
    vehicle_from_key,
)
from swarmnav.runtime.zenoh_session import open_session

MAX_RATE_HZ = 50.0
MISSION_WAIT_S = 1.0  # how long a starting runtime asks the swarm's mission store before it flies the mission file
ROUND_TIMEOUT_SHARE_OF_STALE_SELF = 0.9  # a waiting round stays below stale_self_s: no vehicle goes stale


class FlyProcess:
    def __init__(
        self,
        onnx_path: str | Path,
        mission_path: str | Path,
        *,
        vehicle: int | None = None,
        rate_hz: float = 10.0,
        trigger: str = "timer",
        round_timeout_s: float | None = None,
        zenoh_config: str | None = None,
        zenoh_port: int | None = None,
        safety: SafetyConfig | None = None,
        limits: VehicleLimits | None = None,
        mission_wait_s: float = MISSION_WAIT_S,
        name: str | None = None,
        keys: str | Path | None = None,
    ) -> None:
        if not 0 < rate_hz <= MAX_RATE_HZ:
            raise SwarmnavError(f"--rate must be in (0, {MAX_RATE_HZ:g}] Hz, got {rate_hz:g}")
        if trigger not in ("timer", "telemetry"):
            raise SwarmnavError(f"unknown trigger {trigger!r}: timer or telemetry")
        if not 0 <= mission_wait_s <= 60:
            raise SwarmnavError(f"--mission-wait must be in [0, 60] s, got {mission_wait_s:g}")
        self.limits = limits or VehicleLimits()
        self.actor = OnnxActor(onnx_path, limits=self.limits)
        self._checks = {"sensor_range_m": self.actor.sensor_range_m, "limits": self.limits}
        self.mission = load_mission(mission_path, **self._checks)
        egos = list(self.mission.vehicle_ids) if vehicle is None else [vehicle]
        self.core = RuntimeCore(self.actor, self.mission, egos, safety, self.limits)
        self.period_s = 1.0 / rate_hz
        self.round_timeout_s = self.period_s if round_timeout_s is None else float(round_timeout_s)
        limit = ROUND_TIMEOUT_SHARE_OF_STALE_SELF * self.core.safety.stale_self_s
        if not self.period_s <= self.round_timeout_s <= limit:
            raise SwarmnavError(f"--round-timeout must be in [{self.period_s:g}, {limit:g}] s (one tick period up to below "
                                f"the own-state staleness limit), got {self.round_timeout_s:g}")  # fmt: skip
        self.trigger = trigger
        self.name = name or runtime_name(vehicle)
        self.swarm = self.mission.swarm
        node = None
        if keys is not None:
            keys = SwarmKeys.load(keys)
            keys.check_swarm(self.swarm)
            node = runtime_node(vehicle)
            keys.node_dir(node)
            if self.name != runtime_name(vehicle):
                raise SwarmnavError(f"runtime name {self.name!r}: with keys, node {node} speaks as {runtime_name(vehicle)!r}")
        self.mission_wait_s = mission_wait_s
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._have_mission = threading.Event()  # the current mission is known: from the store, an update or the file
        self._stop_fetching = threading.Event()  # set when the mission is known or the process closes
        self._reported: set[int] = set()  # vehicles heard from since the last tick
        self._round_started_at: float | None = None  # when the first of them was heard
        self._last_round: set[int] = set(self.mission.vehicle_ids)  # who reported in the last round (see top)
        self._last_tick_at = -math.inf  # monotonic s of the latest tick, by either thread
        self.session = open_session(zenoh_config, zenoh_port, keys=keys, node=node)
        import zenoh

        block = zenoh.CongestionControl.BLOCK
        self._subscriber = self.session.declare_subscriber(key(self.swarm, "*", "telemetry"), self._on_telemetry)
        self._mission_sub = self.session.declare_subscriber(mission_key(self.swarm), self._on_mission)
        self._mission_ack = self.session.declare_publisher(
            mission_ack_key(self.swarm, self.name), congestion_control=block, encoding=ENCODING_MISSION_ACK
        )
        self._publishers = {
            vid: self.session.declare_publisher(
                key(self.swarm, vid, "setpoint"), congestion_control=block, encoding=ENCODING_SETPOINT
            )
            for vid in egos
        }
        self._counter_pub = self.session.declare_publisher(counters_key(self.swarm, self.name), encoding=ENCODING_COUNTERS)
        self._closed = False
        self._fetcher = threading.Thread(target=self._fetch_mission, name="mission-fetch", daemon=True)
        self._fetcher.start()

    def _count(self, name: str, n: int = 1) -> None:
        extra = self.core.counters.extra
        extra[name] = extra.get(name, 0) + n

    def _fetch_mission(self) -> None:
        """Ask the swarm's mission store for the current mission; fly the file's when no store answers."""
        payload = fetch_current_mission(self.session, self.swarm, self.mission_wait_s, self._stop_fetching)
        if self._closed:
            return
        if payload is not None and not self._have_mission.is_set():
            self._take_mission(payload, "the swarm's current mission")
        if not self._have_mission.is_set():
            if payload is None:
                print(f"no mission store answered on {mission_key(self.swarm)} within {self.mission_wait_s:g} s: "
                      "flying the mission file", file=sys.stderr, flush=True)  # fmt: skip
            with self._lock:
                self._have_mission.set()
            self._mission_ack.put(json.dumps(self.core.mission.scenario))
        self._wake.set()

    @staticmethod
    def _check_telemetry(sample) -> tuple[Telemetry | None, str | None]:
        """The sample's telemetry, or None and the counter that says why it was rejected (None: not a valid record)."""
        if not encoding_accepted(str(sample.encoding), ENCODING_TELEMETRY):
            return None, "wrong_encoding"
        try:
            telemetry = decode_telemetry(sample.payload.to_bytes())
            # The key is what Zenoh's access control vouches for (a bridge may publish only its own vehicle's
            # telemetry); the payload must speak for that vehicle and no other.
            if telemetry.vehicle != vehicle_from_key(sample.key_expr):
                return None, "telemetry_key_mismatch"
        except WireError:
            return None, None
        return telemetry, None

    def _on_telemetry(self, sample) -> None:
        telemetry, problem = self._check_telemetry(sample)
        if telemetry is None:
            with self._lock:
                self.core.reject()
                if problem:
                    self._count(problem)
            return
        with self._lock:
            self.core.accept(telemetry)
            if not self._reported:
                self._round_started_at = time.monotonic()
            self._reported.add(telemetry.vehicle)
            # Telemetry trigger: the state that completes the round ticks here, on Zenoh's thread, instead of waking
            # the main thread to do it: one thread hand-over less per round, a scheduler's slot on a loaded host
            # (docs/BENCHMARKS.md, e2e). Timeouts, partial rounds and the wait for a mission stay on the main thread.
            due = self.trigger == "telemetry" and self._have_mission.is_set() and self._round_complete()
            setpoints = self._tick_locked() if due else None
        if setpoints is not None:
            self._publish(setpoints)
        # No wake for the main thread: it sleeps until the round's deadline, which it reads itself (_round_wait_s).
        # Waking it for each state that did not complete a round handed the GIL to it and back four times a round of
        # 5, and on a loaded host each hand-over waits for the other thread to be scheduled (docs/BENCHMARKS.md, e2e).

    def _on_mission(self, sample) -> None:
        """A new mission (next SIL episode, or a re-plan): swap it in and acknowledge with its scenario."""
        if not encoding_accepted(str(sample.encoding), ENCODING_MISSION):
            with self._lock:
                self._count("missions_rejected")
                self._count("wrong_encoding")
            print(f"rejected mission update: encoding {sample.encoding}, expected {ENCODING_MISSION}", file=sys.stderr,
                  flush=True)  # fmt: skip
            return
        self._take_mission(sample.payload.to_bytes(), "mission update")

    def _take_mission(self, payload: bytes, source: str) -> bool:
        """Validate a mission whole and swap it in, or reject it (counted, reported) and keep the one flying."""
        try:
            mission = parse_mission_bytes(payload, source, **self._checks)
            if mission.swarm != self.swarm:
                raise SwarmnavError(f"{source}: it is swarm {mission.swarm!r}'s mission, this runtime flies {self.swarm!r}")
            with self._lock:
                self.core.set_mission(mission, source)
                self._last_round = set(mission.vehicle_ids)
                self._count("missions_accepted")
                self._have_mission.set()
                self._stop_fetching.set()
        except Exception as exc:  # a Zenoh callback: whatever a payload does, it is rejected and reported, never raised
            message = str(exc) if isinstance(exc, SwarmnavError) else f"{source}: {type(exc).__name__}: {exc}"
            with self._lock:
                self._count("missions_rejected")
            print(f"rejected {message[:300]}", file=sys.stderr, flush=True)
            return False
        self._mission_ack.put(json.dumps(mission.scenario))
        self._wake.set()
        return True

    def _round_complete(self) -> bool:
        """Telemetry trigger: every vehicle of the round has reported since the last tick (in lockstep: one
        world step). The round's vehicles are the live ones and the last round's (see the module docstring)."""
        expected = self.core.live_vehicles() | self._last_round
        return bool(expected) and expected <= self._reported

    def tick_once(self) -> int:
        with self._lock:
            setpoints = self._tick_locked()
        return self._publish(setpoints)

    def _tick_locked(self) -> list:
        if not self._have_mission.is_set():  # no setpoint before the current mission is known
            self._last_tick_at = time.monotonic()
            self._count("ticks_awaiting_mission")
            self._reported.clear()
            self._round_started_at = None
            return []
        self._last_tick_at = time.monotonic()
        setpoints = self.core.tick()
        if self._reported:  # an idle tick (nobody heard) keeps the last round's vehicles
            # (_reported may hold vehicles the mission does not know: the core dropped their telemetry)
            self._last_round = (self._reported | self.core.live_vehicles()) & set(self.core.mission.vehicle_ids)
        self._reported.clear()
        self._round_started_at = None
        return setpoints

    def _publish(self, setpoints) -> int:
        for sp in setpoints:
            self._publishers[sp.vehicle].put(encode_setpoint(sp))
        return len(setpoints)

    def _tick_round_if_due(self, idle_deadline: float) -> bool:
        """Telemetry trigger: tick when the round is whole, or on its timeout (counted as partial), or, when
        no state came since the last tick, at ``idle_deadline``. Decided and ticked under one lock, so a state
        that arrives meanwhile belongs wholly to the next round."""
        with self._lock:
            ready = self._round_complete()
            started = self._round_started_at
            deadline = idle_deadline if started is None else started + self.round_timeout_s
            if not ready and time.monotonic() < deadline:
                return False
            if not ready and started is not None:
                extra = self.core.counters.extra
                extra["partial_rounds"] = extra.get("partial_rounds", 0) + 1
            setpoints = self._tick_locked()
        self._publish(setpoints)
        return True

    def _round_wait_s(self) -> float:
        """Telemetry trigger: how long the main thread may sleep, until the round's timeout (from its first state) or,
        with no state since the last tick, the idle deadline; at most one tick period (the counters, a stop)."""
        with self._lock:
            started = self._round_started_at
            deadline = (self._last_tick_at if started is None else started) + self.round_timeout_s
        if deadline == -math.inf:  # no tick yet and no state: the first idle tick one period from the start
            return self.period_s
        return min(max(deadline - time.monotonic(), 0.0), self.period_s)

    def run(self, duration_s: float | None = None) -> None:
        t_end = None if duration_s is None else time.monotonic() + duration_s
        next_tick = time.monotonic()
        next_counters = time.monotonic() + 1.0
        while not self._stop.is_set():
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            if self.trigger == "timer":
                if now < next_tick:
                    self._stop.wait(min(next_tick - now, 0.05))
                    continue
                next_tick = max(next_tick + self.period_s, now)
                self.tick_once()
            else:
                self._wake.wait(timeout=self._round_wait_s())
                self._wake.clear()
                self._tick_round_if_due(idle_deadline=self._last_tick_at + self.round_timeout_s)
            if time.monotonic() >= next_counters:
                self._counter_pub.put(json.dumps(self.counters()))
                next_counters += 1.0

    def counters(self) -> dict:
        with self._lock:
            return self.core.counters.as_dict()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop_fetching.set()
        self._fetcher.join(timeout=2.0)
        try:
            self._counter_pub.put(json.dumps(self.counters()))
        except Exception:
            pass
        self._subscriber.undeclare()
        self._mission_sub.undeclare()
        self._mission_ack.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        self._counter_pub.undeclare()
        self.session.close()


def run_fly(
    onnx: str,
    mission: str,
    vehicle: int | None,
    rate_hz: float,
    trigger: str,
    zenoh_config: str | None,
    zenoh_port: int | None,
    duration_s: float | None,
    geofence: bool = True,
    round_timeout_s: float | None = None,
    limits_path: str | None = None,
    mission_wait_s: float = MISSION_WAIT_S,
    keys: str | None = None,
    shield: str = "cbf",
) -> int:
    """`swarmnav fly`: run until SIGINT/SIGTERM (exit 128 + the signal's number) or ``duration_s`` (exit 0)."""
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise SwarmnavError(f"--duration must be a positive number of seconds, got {duration_s}")
    limits = load_limits(limits_path)
    proc = FlyProcess(onnx, mission, vehicle=vehicle, rate_hz=rate_hz, trigger=trigger, round_timeout_s=round_timeout_s,
                      zenoh_config=zenoh_config, zenoh_port=zenoh_port, safety=SafetyConfig(geofence=geofence, shield=shield),
                      limits=limits, mission_wait_s=mission_wait_s, keys=keys)  # fmt: skip
    what = "all vehicles" if vehicle is None else f"vehicle {vehicle}"
    who = "unauthenticated" if keys is None else f"as {runtime_node(vehicle)} with the keys in {keys}"
    print(f"flying {what} of swarm {proc.swarm} with {onnx} at {rate_hz:g} Hz ({trigger} trigger), limits from "
          f"{limits.source}, shield {shield}, {who}", flush=True)  # fmt: skip
    # SIGINT and SIGTERM both end the loop where it stands, so the counters are always printed
    with stop_on_signals(proc.stop) as stopped:
        try:
            proc.run(duration_s)
        finally:
            counters = proc.counters()
            proc.close()
            print("runtime counters: " + json.dumps(counters), flush=True)
    if stopped.stopped:
        print(f"fly: stopped by {stopped.name}", file=sys.stderr, flush=True)
    return stopped.exit_code()
