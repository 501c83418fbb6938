"""Simulated PX4-style MAVLink vehicles flying in the PyBullet world: one process, one world, N links.

`SimulatedSwarm` hosts the world's UAVs as MAVLink 2 vehicles (sim_hil/vehicle_link.py) and steps the
world on a realtime or lockstep clock. Free flight (the default, what `swarmnav vehicles` serves) is one
endless world: the vehicles start on the ground, each flies alone whatever the others do, a collision
ends a vehicle's flight, and nothing teleports. As the SIL harness (`episodes`), it runs scored
episodes back to back (seed + i) from the scenario's starts in the air, teleporting the vehicles
between episodes and scoring them with the world's own code. `run_vehicles` is the `swarmnav vehicles`
command around it. docs/VEHICLES.md is the user's description; it and this module change together.
"""

from __future__ import annotations

import math
import select
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from swarmnav.bridge import px4
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.limits import VehicleLimits, load_limits
from swarmnav.runtime.mission import make_mission
from swarmnav.runtime.stopping import stop_on_signals
from swarmnav.sim_hil.arena_frame import PX4_SITL_ORIGIN, ArenaFrame, Origin
from swarmnav.sim_hil.autopilot import CRASH_WORDS
from swarmnav.sim_hil.metrics import COLLISION_KINDS, EpisodeResult, summarise
from swarmnav.sim_hil.scenario import Scenario, WorldConfig, generate_scenario, scenario_config
from swarmnav.sim_hil.vehicle_link import VehicleLink, VehicleStats, VehicleStatus
from swarmnav.sim_hil.world import BatchedWorld

CLOCKS = ("realtime", "lockstep")
STARTS = ("ground", "air")
VEHICLE_PORT_BASE = px4.SITL_VEHICLE_PORT_BASE  # PX4 SITL: vehicle i listens and sends on 14580 + i ...
GCS_PORT_BASE = px4.SITL_OFFBOARD_PORT_BASE  # ... to the offboard API's 14540 + i
POSITION_RATE_HZ = px4.ONBOARD_STREAM_RATES_HZ["LOCAL_POSITION_NED"]
LOCKSTEP_TIMEOUT_S = 2.0
LOCKSTEP_RESEND_S = 0.5  # a lockstep wait re-sends the state this often (a lost datagram costs no timeout)
_MAX_SELECT_S = 0.5
_FREE_FLIGHT_STEPS = 1 << 62  # free flight is one episode that never times out
PAD_CLEARANCE_M = 0.05  # a pad keeps this far from obstacles and other pads (surface to surface)


def ground_pads(scenario: Scenario, config: WorldConfig, ground_z_m: float) -> np.ndarray:
    """(N, 3) where the UAVs stand before takeoff: on the floor below their starts, each moved (along a
    deterministic spiral of 0.1 m steps) off any obstacle or earlier pad it would touch."""
    size = np.asarray(config.arena_size_m, dtype=np.float64)
    r_u, r_o = config.uav_radius_m, config.obstacle_radius_m
    low, high = np.full(2, r_u + PAD_CLEARANCE_M), size[:2] - r_u - PAD_CLEARANCE_M
    offsets = [np.zeros(2)] + [0.1 * k * np.array([math.cos(0.7 * k), math.sin(0.7 * k)]) for k in range(1, 400)]
    pads: list[np.ndarray] = []
    for start in scenario.starts:
        for offset in offsets:
            pad = np.array([*np.clip(start[:2] + offset, low, high), ground_z_m])
            clear_of_obstacles = all(np.linalg.norm(pad - o) >= r_o + r_u + PAD_CLEARANCE_M for o in scenario.obstacles)
            if clear_of_obstacles and all(np.linalg.norm(pad - q) >= 2 * r_u + PAD_CLEARANCE_M for q in pads):
                break
        else:
            raise SwarmnavError(f"no free spot on the floor for a UAV near {start[:2].round(2).tolist()}: "
                                "too many obstacles on the floor; use fewer obstacles or --start air")  # fmt: skip
        pads.append(pad)
    return np.stack(pads)


@dataclass(frozen=True)
class EpisodeStart:
    """What a harness needs to fly an episode: the scenario and its mission (swarmnav.mission/1)."""

    index: int  # 0-based episode number
    scenario: Scenario
    mission: dict


class SimulatedSwarm:
    """The world's UAVs as PX4-style MAVLink vehicles, in one thread (`start`) or the caller's (`run`).

    Vehicle i is system i + 1, component 1, on UDP host:vehicle_port_base + i, streaming to
    host:gcs_port_base + i until someone else speaks to it. clock "realtime" steps the world every
    dt / speed_factor of wall time with each vehicle's latest command; "lockstep" steps it as soon as
    every armed OFFBOARD vehicle has answered the latest LOCAL_POSITION_NED with a setpoint echoing
    its time_boot_ms (or after lockstep_timeout_s, counted in `lockstep_timeouts`).

    episodes None: free flight (one endless world, vehicles from `start`, by default on the ground,
    disarmed). A number: the SIL harness, that many scored episodes from the scenario's starts in the
    air (armed, in HOLD), vehicles teleported and crashed ones restored between episodes.
    start_when_offboard (the harness on the lockstep clock): episode 0 waits until every vehicle is
    armed in OFFBOARD, so that all start together as in training.
    Callbacks run on the swarm's thread: on_episode_start before the first state of an episode is sent (in free
    flight once, with the scenario's mission), on_episode_end right after an episode's last step, on_crash(system
    id, what it hit: one of COLLISION_KINDS) when a vehicle crashes.
    signing_keys (system id -> 32-byte secret, e.g. SwarmKeys.signing_key): each vehicle signs its MAVLink and reads only
    frames signed with its own key, as PX4 with a key and MAV_SIGN_CFG 2 (docs/SECURITY.md); None: unsigned, as PX4's
    default. All public methods are thread-safe.
    """

    def __init__(
        self,
        config: WorldConfig,
        *,
        seed: int = 0,
        clock: str = "realtime",
        position_rate_hz: float = POSITION_RATE_HZ,
        episodes: int | None = None,
        start: str | None = None,
        limits: VehicleLimits | None = None,
        speed_factor: float = 1.0,
        host: str = "127.0.0.1",
        vehicle_port_base: int = VEHICLE_PORT_BASE,
        gcs_port_base: int = GCS_PORT_BASE,
        start_when_offboard: bool = False,
        lockstep_timeout_s: float = LOCKSTEP_TIMEOUT_S,
        origin: Origin = PX4_SITL_ORIGIN,
        swarm: str = "swarm0",
        on_episode_start: Callable[[EpisodeStart], None] | None = None,
        on_episode_end: Callable[[EpisodeResult], None] | None = None,
        on_crash: Callable[[int, str], None] | None = None,
        signing_keys: Mapping[int, bytes] | None = None,
    ) -> None:
        if clock not in CLOCKS:
            raise SwarmnavError(f"unknown clock {clock!r}: choose realtime or lockstep")
        if not (math.isfinite(position_rate_hz) and 0 < position_rate_hz <= 1000):
            raise SwarmnavError(f"--position-rate must be in (0, 1000] Hz, got {position_rate_hz}")
        if episodes is not None and episodes < 1:
            raise SwarmnavError(f"--episodes must be at least 1, got {episodes}")
        if seed < 0:
            raise SwarmnavError(f"--seed must be non-negative, got {seed}")
        if not (math.isfinite(speed_factor) and 0.1 <= speed_factor <= 20):
            raise SwarmnavError(f"--speed-factor must be in [0.1, 20], got {speed_factor}")
        harness = episodes is not None
        start = start or ("air" if harness else "ground")
        if start not in STARTS:
            raise SwarmnavError(f"unknown start {start!r}: choose ground or air")
        if harness and start != "air":
            raise SwarmnavError("episodes start in the air at the scenario's starts: --episodes needs --start air")
        n = config.n_uavs
        for base, what in ((vehicle_port_base, "vehicle"), (gcs_port_base, "GCS")):
            if not 1 <= base <= 65535 - n + 1:
                raise SwarmnavError(f"{what} port base {base} leaves no room for {n} vehicles")
        if signing_keys is not None:
            missing = [i + 1 for i in range(n) if i + 1 not in signing_keys]
            if missing:
                raise SwarmnavError(f"no MAVLink signing key for vehicle(s) {missing}: make keys for vehicles 1-{n}")
            short = [vid for vid, key in signing_keys.items() if not isinstance(key, bytes) or len(key) != 32]
            if short:
                raise SwarmnavError(f"MAVLink signing key of vehicle(s) {short}: a key is 32 bytes")
        self.signing_keys = signing_keys
        self.config = config
        self.seed = seed
        self.clock = clock
        self.position_rate_hz = position_rate_hz
        self.episodes = episodes
        self._prepared: dict[int, Scenario] = {}  # seed -> the scenario made ahead (_prepare_scenario)
        self._preparing: dict[int, threading.Thread] = {}
        self.harness = harness
        self.start_position = start
        self.limits = limits or VehicleLimits()
        self.speed_factor = speed_factor
        self.start_when_offboard = start_when_offboard
        self.lockstep_timeout_s = lockstep_timeout_s
        self.origin = origin
        self.frame = ArenaFrame(config, self.limits, origin)
        self.swarm_name = swarm
        self.on_episode_start = on_episode_start
        self.on_episode_end = on_episode_end
        self.on_crash = on_crash
        self.vehicle_ports = [vehicle_port_base + i for i in range(n)]
        self.gcs_ports = [gcs_port_base + i for i in range(n)]

        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._boot_s = time.monotonic()
        self._sim_step = 0  # world steps since boot: the lockstep clock
        self._started = False  # the world is stepping
        self._finished = False  # the requested episodes are done
        self._all_offboard_once = False  # every vehicle was armed in OFFBOARD at some moment
        self._next_step_s = math.inf
        self._wait_since_s = 0.0
        self._last_state_sent_s = 0.0
        self._gating = False  # lockstep: some armed OFFBOARD vehicle holds the world until it echoes
        self.lockstep_timeouts = 0
        self.late_steps = 0  # realtime: steps more than one step period late (the machine could not keep up)
        self.crashes: list[tuple[int, int, str]] = []  # (sim step, system id, what it hit)

        self._socks: list[socket.socket] = []
        try:
            for i, port in enumerate(self.vehicle_ports):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._socks.append(sock)
                try:
                    sock.bind((host, port))
                except OSError as exc:
                    raise SwarmnavError(
                        f"cannot bind UDP {host}:{port} for vehicle {i + 1} ({exc.strerror}): is another "
                        "`swarmnav vehicles` or PX4 SITL running? choose other ports"
                    ) from None
                sock.setblocking(False)
            self._wake_r, self._wake_w = socket.socketpair()
            self._wake_r.setblocking(False)
        except BaseException:
            for sock in self._socks:
                sock.close()
            raise

        # Free flight never ends an episode by time or arrival: the world's episode is endless and its targets
        # out of reach; only the harness scores episodes.
        world_config = config if harness else replace(config, max_steps=_FREE_FLIGHT_STEPS)
        self._world = BatchedWorld(world_config, 1)  # no seed_source: the swarm starts each episode itself
        self._results: list[EpisodeResult] = []
        self._trajectories: list[np.ndarray] = []
        self._trajectory: list[np.ndarray] = []
        self._episode = -1
        self._announced = -1
        self._scenario = generate_scenario(config, seed)
        starts = self._scenario.starts
        if start == "ground":
            starts = ground_pads(self._scenario, config, self.frame.ground_z_m)
        in_air = start == "air"
        self.links = [
            VehicleLink(i, sock, (host, gcs), self.frame, clock_ms=self._time_boot_ms, position_rate_hz=position_rate_hz,
                        start_position=starts[i], in_air=in_air, armed=in_air, speed_factor=speed_factor,
                        signing_key=None if signing_keys is None else signing_keys[i + 1])
            for i, (sock, gcs) in enumerate(zip(self._socks, self.gcs_ports))
        ]  # fmt: skip
        self._by_fd = {sock.fileno(): link for sock, link in zip(self._socks, self.links)}
        if harness:
            self._load_episode(0)
        else:
            unreachable = starts - np.array([0.0, 0.0, 1000.0])
            self._world.load_scenario(0, Scenario(self._scenario.seed, self._scenario.obstacles, starts, unreachable))
            self._episode = 0
            self._trajectory = [starts.copy()]
            self._update_link_states()

    # -- clocks ------------------------------------------------------------------------------
    def _time_boot_ms(self) -> int:
        if self.clock == "lockstep":
            return round(self._sim_step * self.config.dt_s * 1000)
        return int((time.monotonic() - self._boot_s) * self.speed_factor * 1000) & 0xFFFFFFFF

    @property
    def step_period_s(self) -> float:
        """Wall time between world steps when nobody gates the world."""
        return self.config.dt_s / self.speed_factor

    # -- episodes ----------------------------------------------------------------------------
    def _load_episode(self, index: int) -> None:
        scenario = self._prepared_scenario(index)
        if self.episodes is None or index + 1 < self.episodes:
            self._prepare_scenario(index + 1)
        self._world.load_scenario(0, scenario)
        self._episode = index
        self._scenario = scenario
        self._trajectory = [scenario.starts.copy()]
        if index > 0:  # teleport: a real swarm would fly to the new starts; a crashed vehicle flies again
            for i, link in enumerate(self.links):
                link.restore(scenario.starts[i].copy(), armed=True)
        self._update_link_states()

    # The next episode's scenario is made while this one flies: for 50 UAVs placing the targets takes 0.2-0.7 s of
    # one core, and a world that stood that long between episodes sent no state for over a second, so that every
    # bridge rightly took the runtime for silent (wall time alone counts once the vehicle's clock is not seen).
    def _prepare_scenario(self, index: int) -> None:
        seed = self.seed + index
        thread = threading.Thread(target=lambda: self._prepared.update({seed: generate_scenario(self.config, seed)}),
                                  name="next-scenario", daemon=True)  # fmt: skip
        self._preparing[seed] = thread
        thread.start()

    def _prepared_scenario(self, index: int) -> Scenario:
        seed = self.seed + index
        thread = self._preparing.pop(seed, None)
        if thread is not None:
            thread.join()
        scenario = self._prepared.pop(seed, None)
        return scenario if scenario is not None else generate_scenario(self.config, seed)

    def _announce_episode(self) -> None:
        if self._announced == self._episode:  # free flight: once, with the scenario's mission
            return
        self._announced = self._episode
        if self.on_episode_start is not None:
            self.on_episode_start(EpisodeStart(self._episode, self._scenario, self.mission()))

    def mission(self) -> dict:
        """The current episode as a swarmnav.mission/1 dict (world frame; vehicle ids are system ids)."""
        with self._lock:
            c, s = self.config, self._scenario
            return make_mission(
                s.starts, s.targets, s.obstacles, swarm=self.swarm_name, arena_size_m=c.arena_size_m,
                uav_radius_m=c.uav_radius_m, obstacle_radius_m=c.obstacle_radius_m, sensor_range_m=c.sensor_range_m,
                scenario={"name": c.scenario, "seed": int(s.seed), "episode": self._episode},
            )  # fmt: skip

    # -- the world ---------------------------------------------------------------------------
    def _update_link_states(self) -> None:
        p, v = self._world.positions[0], self._world.velocities[0]
        for i, link in enumerate(self.links):
            link.set_state(p[i].copy(), v[i].copy())

    def _crash_kinds(self) -> np.ndarray:
        # BatchedWorld keeps each UAV's collisions by kind (COLLISION_KINDS) for its EpisodeResult: the kind of a
        # crash is the one that grew at the step the UAV stopped being alive.
        return self._world._collision_kinds[0].copy()

    def _step(self) -> None:
        lockstep = self.clock == "lockstep"
        p, v = self._world.positions[0], self._world.velocities[0]
        u = np.stack([link.action(p[i], v[i], lockstep=lockstep) for i, link in enumerate(self.links)])
        alive_before, kinds_before = self._world.alive[0].copy(), self._crash_kinds()
        result = self._world.step(u[None], observe=False)
        self._sim_step += 1
        self._trajectory.append(self._world.positions[0].copy())
        crashed = alive_before & ~self._world.alive[0]
        if crashed.any():
            grew = self._crash_kinds() - kinds_before
            for i in np.flatnonzero(crashed).tolist():
                kind = COLLISION_KINDS[int(np.argmax(grew[i]))] if grew[i].any() else "obstacle"
                self.crashes.append((self._sim_step, i + 1, kind))
                self.links[i].crash(kind)
                if self.on_crash is not None:
                    self.on_crash(i + 1, kind)
        p, v = self._world.positions[0], self._world.velocities[0]
        for i, link in enumerate(self.links):
            link.after_step(p[i].copy(), v[i].copy())
        for _, episode in result.finished if self.harness else ():  # free flight: every UAV crashed, the world parked
            self._results.append(episode)
            self._trajectories.append(np.stack(self._trajectory))
            if self.on_episode_end is not None:
                self.on_episode_end(episode)
            if self.episodes is not None and len(self._results) >= self.episodes:
                self._finished = True
            elif self.harness:
                self._load_episode(self._episode + 1)
        if not self._finished:
            self._announce_episode()

    def _send_state(self, now_s: float) -> None:
        for link in self.links:
            link.send_state()
        self._last_state_sent_s = now_s

    def _tick(self, now_s: float) -> None:
        """Everything due at now_s: the start gate, offboard losses, the world step, the streams."""
        lockstep = self.clock == "lockstep"
        all_offboard = all(link.flying_offboard for link in self.links)
        self._all_offboard_once |= all_offboard
        if not self._started and (not self.start_when_offboard or all_offboard):
            self._started = True
            self._next_step_s = now_s + (0.0 if lockstep else self.step_period_s)
            self._wait_since_s = now_s
        for link in self.links:
            link.check_offboard_loss()
        gating = lockstep and self._started and any(link.flying_offboard for link in self.links)
        if gating and not self._gating:  # a fresh wait, and a fresh state to echo
            self._wait_since_s = now_s
            self._send_state(now_s)
        self._gating = gating
        if self._started and not self._finished:
            if not lockstep or not gating:
                if now_s >= self._next_step_s:
                    self._step()
                    self._next_step_s += self.step_period_s
                    if self._next_step_s < now_s:
                        self.late_steps += not lockstep
                        self._next_step_s = now_s + self.step_period_s
                    if lockstep:
                        self._send_state(now_s)
            else:
                waiting = [link for link in self.links if link.flying_offboard and link.step_setpoint is None]
                timed_out = now_s - self._wait_since_s >= self.lockstep_timeout_s
                if not waiting or timed_out:
                    self.lockstep_timeouts += bool(waiting)
                    self._step()
                    self._send_state(now_s)
                    self._wait_since_s = now_s
                    self._next_step_s = now_s + self.step_period_s
                elif now_s - self._last_state_sent_s >= LOCKSTEP_RESEND_S:
                    self._send_state(now_s)
        # Lockstep sends the step messages after each step; their schedule runs only while nobody gates the world.
        # Every vehicle's state first, then the other streams: a runtime that waits for the round's last state waited
        # for every vehicle's other streams before it too (at 50 vehicles a burst of several hundred messages).
        state_on_schedule = not lockstep or not gating
        if state_on_schedule:
            for link in self.links:
                link.send_state_due(now_s)
        for link in self.links:
            link.send_due(now_s, state_messages=state_on_schedule)

    def _next_wakeup_s(self, now_s: float) -> float:
        lockstep = self.clock == "lockstep"
        gating = lockstep and self._started and any(link.flying_offboard for link in self.links)
        due = [link.next_due_s(state_messages=not gating) for link in self.links]
        if self._started and not self._finished:
            if gating:
                due.append(self._wait_since_s + self.lockstep_timeout_s)
                due.append(self._last_state_sent_s + LOCKSTEP_RESEND_S)
            else:
                due.append(self._next_step_s)
        if not lockstep:
            due.extend(d for link in self.links if (d := link.offboard_loss_due_s()) is not None)
        return min(due, default=now_s + _MAX_SELECT_S)

    # -- running -----------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> None:
        """Serve the vehicles until stop(), duration_s of wall time, or the requested episodes are done."""
        end_s = math.inf if duration_s is None else time.monotonic() + duration_s
        fds = [self._wake_r.fileno(), *self._by_fd]
        try:
            with self._lock:
                self._announce_episode()
            while not self._stop.is_set():
                now_s = time.monotonic()
                if now_s >= end_s:
                    break
                with self._lock:
                    wake_s = min(self._next_wakeup_s(now_s), end_s, now_s + _MAX_SELECT_S)
                readable, _, _ = select.select(fds, [], [], max(0.0, wake_s - now_s))
                now_s = time.monotonic()
                with self._lock:
                    for fd in readable:
                        link = self._by_fd.get(fd)
                        if link is None:
                            self._drain_wake()
                        else:
                            link.receive(now_s)
                    self._tick(now_s)
                    if self._finished:
                        break
        except BaseException as exc:
            self._error = exc
            raise
        finally:
            self._done.set()

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(64):
                pass
        except (BlockingIOError, OSError):
            pass

    def start(self) -> SimulatedSwarm:
        """Run in a daemon thread; returns self."""
        if self._thread is not None:
            raise RuntimeError("the swarm is already running")

        def target() -> None:
            try:
                self.run()
            except BaseException:
                pass  # kept in self._error, raised by wait()/close()

        self._thread = threading.Thread(target=target, name="simulated-swarm", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Ask run() to return (safe from any thread and from signal handlers)."""
        self._stop.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for run() to end (episodes done, duration, stop); True if it has. Raises what run() raised."""
        ended = self._done.wait(timeout_s)
        if self._error is not None:
            raise RuntimeError(f"the simulated swarm failed: {self._error!r}") from self._error
        return ended

    def close(self) -> None:
        """Stop, join the thread, release the sockets and the world."""
        self.stop()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for sock in (*self._socks, self._wake_r, self._wake_w):
            sock.close()
        self._world.close()
        if self._error is not None:
            raise RuntimeError(f"the simulated swarm failed: {self._error!r}") from self._error

    def __enter__(self) -> SimulatedSwarm:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- what a harness and the tests read ---------------------------------------------------
    @property
    def started(self) -> bool:
        """The world is stepping (after the start gate)."""
        return self._started

    @property
    def finished(self) -> bool:
        return self._finished

    @property
    def all_offboard_once(self) -> bool:
        """Every vehicle was armed in OFFBOARD at the same moment at least once."""
        return self._all_offboard_once

    @property
    def sim_step(self) -> int:
        """World steps since boot (all episodes); in lockstep, time_boot_ms = sim_step * dt."""
        return self._sim_step

    @property
    def episode(self) -> int:
        return self._episode

    @property
    def scenario(self) -> Scenario:
        """The current episode's scenario (obstacles, starts, targets; world frame)."""
        return self._scenario

    @property
    def results(self) -> list[EpisodeResult]:
        with self._lock:
            return list(self._results)

    @property
    def trajectories(self) -> list[np.ndarray]:
        """One (steps + 1, N, 3) array of world positions per finished episode, starts included."""
        with self._lock:
            return list(self._trajectories)

    def current_trajectory(self) -> np.ndarray:
        with self._lock:
            return np.stack(self._trajectory)

    def current_collisions(self) -> np.ndarray:
        """Collision events of each UAV so far in the current episode."""
        with self._lock:
            return self._world.episode_collisions[0]

    def positions(self) -> np.ndarray:
        """(N, 3) world positions now (x east, y north, z up)."""
        with self._lock:
            return self._world.positions[0].copy()

    def velocities(self) -> np.ndarray:
        with self._lock:
            return self._world.velocities[0].copy()

    def vehicle_status(self) -> list[VehicleStatus]:
        with self._lock:
            return [link.status() for link in self.links]

    def vehicle_stats(self) -> list[VehicleStats]:
        with self._lock:
            return [VehicleStats(**vars(link.stats)) for link in self.links]


def load_signing_keys(keys: str | Path, n_vehicles: int) -> dict[int, bytes]:
    """Vehicles 1..n's MAVLink signing keys from a `swarmnav keys init` folder (a one-line SwarmnavError if one is missing)."""
    from swarmnav.runtime.keys import SwarmKeys

    folder = SwarmKeys.load(keys)
    return {vehicle: folder.signing_key(vehicle) for vehicle in range(1, n_vehicles + 1)}


def _episode_line(result: EpisodeResult) -> str:
    s = summarise([result])
    return (f"episode seed {result.seed}: {result.steps} steps, success {s['success_rate']:.0f} %, "
            f"collision rate {s['collision_rate']:.0f} %, collisions/UAV {s['collision_frequency']:.2f}, "
            f"return {s['average_return']:.2f}")  # fmt: skip


def run_vehicles(
    scenario: str,
    seed: int,
    uavs: int | None,
    obstacles: int | None,
    clock: str,
    position_rate_hz: float,
    duration_s: float | None,
    episodes: int | None,
    placement: str | None = None,
    start: str | None = None,
    limits_path: str | None = None,
    speed_factor: float = 1.0,
    keys: str | None = None,
) -> int:
    """`swarmnav vehicles`: serve the vehicles until ^C / SIGTERM, duration_s or episodes; print what happened. With
    ``keys`` (a `swarmnav keys init` folder) each vehicle signs with its own link's key and reads only signed frames."""
    config = scenario_config(scenario, uavs, obstacles, placement)
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise SwarmnavError(f"--duration must be a positive number of seconds, got {duration_s}")
    limits = load_limits(limits_path)
    signing_keys = None if keys is None else load_signing_keys(keys, config.n_uavs)

    def on_end(result: EpisodeResult) -> None:
        print(_episode_line(result), flush=True)

    def on_crash(system_id: int, kind: str) -> None:
        print(f"vehicle {system_id} crashed: collision with {CRASH_WORDS.get(kind, kind)}", flush=True)

    swarm = SimulatedSwarm(config, seed=seed, clock=clock, position_rate_hz=position_rate_hz, episodes=episodes,
                           start=start, limits=limits, speed_factor=speed_factor, on_episode_end=on_end,
                           on_crash=on_crash, signing_keys=signing_keys)  # fmt: skip
    o = swarm.origin
    print(f"{config.n_uavs} simulated PX4 vehicles, scenario {config.scenario} seed {seed}, clock {clock}"
          f"{f' x{speed_factor:g}' if speed_factor != 1 else ''}, start {swarm.start_position}, limits {limits.source}, "
          f"origin {o.latitude_deg:.6f} {o.longitude_deg:.6f} {o.altitude_m:.1f} m", flush=True)  # fmt: skip
    signing = f", MAVLink signed with the keys in {keys}" if keys is not None else ", MAVLink unsigned (no --keys)"
    for link, port, gcs in zip(swarm.links, swarm.vehicle_ports, swarm.gcs_ports):
        print(f"  vehicle {link.system_id}: udp 127.0.0.1:{port} -> 127.0.0.1:{gcs}{signing}", flush=True)
    if swarm.harness:
        print(f"{episodes} episodes, the vehicles teleported to each episode's starts", flush=True)
    else:
        print("free flight: each vehicle flies alone; a collision ends its flight", flush=True)

    with stop_on_signals(swarm.stop) as stopped:  # SIGINT and SIGTERM alike: stop, report, exit 128 + the signal
        try:
            swarm.run(duration_s=duration_s)
        finally:
            swarm.close()
    results = swarm.results
    if results:
        s = summarise(results)
        print(f"{s['episodes']} episodes: average return {s['average_return']:.2f}, success rate "
              f"{s['success_rate']:.1f} %, collision rate {s['collision_rate']:.1f} %, collision frequency "
              f"{s['collision_frequency']:.3f}, mean steps {s['mean_episode_steps']:.1f}")  # fmt: skip
    elif swarm.harness:
        print("no episode finished")
    for link, st in zip(swarm.links, swarm.vehicle_stats()):
        print(f"  vehicle {link.system_id}: {st.setpoints_received} setpoints ({st.setpoints_ignored} ignored, "
              f"{st.setpoints_unsupported} unsupported), {st.offboard_losses} offboard losses, {st.crashes} crashes, "
              f"{st.envelope_interventions} setpoints changed by the limits"
              + (f", refused {st.unsigned_rejected} unsigned and {st.signature_rejected} wrongly signed frames"
                 if signing_keys is not None else ""))  # fmt: skip
    if clock == "lockstep":
        print(f"lockstep timeouts: {swarm.lockstep_timeouts}")
    elif swarm.late_steps:
        print(f"late steps (the machine could not keep real time): {swarm.late_steps}")
    if stopped.stopped:
        print(f"vehicles: stopped by {stopped.name}", file=sys.stderr, flush=True)
    return stopped.exit_code()
