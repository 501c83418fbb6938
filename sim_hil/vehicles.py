"""Simulated PX4-style MAVLink vehicles flying in the PyBullet world: one process, one world, N links.

`SimulatedSwarm` hosts the world's UAVs as MAVLink 2 vehicles (sim_hil/vehicle_link.py), steps
the world on a realtime or lockstep clock, runs episode after episode (seed + i) and scores them
with the world's own code. `run_vehicles` is the `swarmnav vehicles` command around it.
docs/VEHICLES.md is the user's description; it and this module change together.
"""

from __future__ import annotations

import math
import select
import signal
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.mission import make_mission
from swarmnav.sim_hil.metrics import EpisodeResult, summarise
from swarmnav.sim_hil.scenario import Scenario, WorldConfig, generate_scenario, scenario_config
from swarmnav.sim_hil.vehicle_link import PX4_SITL_HOME, Home, VehicleLink, VehicleStats, VehicleStatus
from swarmnav.sim_hil.world import BatchedWorld

CLOCKS = ("realtime", "lockstep")
VEHICLE_PORT_BASE = 14580  # PX4 SITL: vehicle i listens and sends on 14580 + i ...
GCS_PORT_BASE = 14540  # ... to the offboard API's 14540 + i
LOCKSTEP_TIMEOUT_S = 2.0
LOCKSTEP_RESEND_S = 0.5  # a lockstep wait re-sends the state this often (a lost datagram costs no timeout)
_MAX_SELECT_S = 0.5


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
    dt of wall time with each vehicle's latest command; "lockstep" steps it as soon as every armed
    OFFBOARD vehicle has answered the latest LOCAL_POSITION_NED with a setpoint echoing its
    time_boot_ms (or after lockstep_timeout_s, counted in `lockstep_timeouts`).

    start_when_offboard: the world (episode 0's first step) waits until every vehicle is armed in
    OFFBOARD, so that all start together as in training; False steps from the start.
    Callbacks run on the swarm's thread, before the first state of the new episode is sent
    (on_episode_start) and right after an episode's last step (on_episode_end).
    All public methods are thread-safe.
    """

    def __init__(
        self,
        config: WorldConfig,
        *,
        seed: int = 0,
        clock: str = "realtime",
        position_rate_hz: float = 50.0,
        episodes: int | None = None,
        host: str = "127.0.0.1",
        vehicle_port_base: int = VEHICLE_PORT_BASE,
        gcs_port_base: int = GCS_PORT_BASE,
        start_when_offboard: bool = True,
        lockstep_timeout_s: float = LOCKSTEP_TIMEOUT_S,
        home: Home = PX4_SITL_HOME,
        swarm: str = "swarm0",
        on_episode_start: Callable[[EpisodeStart], None] | None = None,
        on_episode_end: Callable[[EpisodeResult], None] | None = None,
    ) -> None:
        if clock not in CLOCKS:
            raise SwarmnavError(f"unknown clock {clock!r}: choose realtime or lockstep")
        if not (math.isfinite(position_rate_hz) and 0 < position_rate_hz <= 1000):
            raise SwarmnavError(f"--position-rate must be in (0, 1000] Hz, got {position_rate_hz}")
        if episodes is not None and episodes < 1:
            raise SwarmnavError(f"--episodes must be at least 1, got {episodes}")
        if seed < 0:
            raise SwarmnavError(f"--seed must be non-negative, got {seed}")
        n = config.n_uavs
        for base, what in ((vehicle_port_base, "vehicle"), (gcs_port_base, "GCS")):
            if not 1 <= base <= 65535 - n + 1:
                raise SwarmnavError(f"{what} port base {base} leaves no room for {n} vehicles")
        self.config = config
        self.seed = seed
        self.clock = clock
        self.position_rate_hz = position_rate_hz
        self.episodes = episodes
        self.start_when_offboard = start_when_offboard
        self.lockstep_timeout_s = lockstep_timeout_s
        self.home = home
        self.swarm_name = swarm
        self.on_episode_start = on_episode_start
        self.on_episode_end = on_episode_end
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
        self._next_step_s = math.inf
        self._wait_since_s = 0.0
        self._last_state_sent_s = 0.0
        self._gating = False  # lockstep: some armed OFFBOARD vehicle holds the world until it echoes
        self.lockstep_timeouts = 0
        self.late_steps = 0  # realtime: steps more than one dt late (the machine could not keep up)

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
        self.links = [
            VehicleLink(i, sock, (host, gcs), config, clock_ms=self._time_boot_ms, position_rate_hz=position_rate_hz,
                        home=home)
            for i, (sock, gcs) in enumerate(zip(self._socks, self.gcs_ports))
        ]  # fmt: skip
        self._by_fd = {sock.fileno(): link for sock, link in zip(self._socks, self.links)}

        self._world = BatchedWorld(config, 1)  # no seed_source: the swarm starts each episode itself
        self._results: list[EpisodeResult] = []
        self._trajectories: list[np.ndarray] = []
        self._trajectory: list[np.ndarray] = []
        self._episode = -1
        self._announced = -1
        self._load_episode(0)

    # -- clocks ------------------------------------------------------------------------------
    def _time_boot_ms(self) -> int:
        if self.clock == "lockstep":
            return round(self._sim_step * self.config.dt_s * 1000)
        return int((time.monotonic() - self._boot_s) * 1000) & 0xFFFFFFFF

    # -- episodes ----------------------------------------------------------------------------
    def _load_episode(self, index: int) -> None:
        scenario = generate_scenario(self.config, self.seed + index)
        self._world.load_scenario(0, scenario)
        self._episode = index
        self._scenario = scenario
        self._trajectory = [scenario.starts.copy()]
        self._update_link_states()

    def _announce_episode(self) -> None:
        if self._announced == self._episode:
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

    def _step(self) -> None:
        lockstep = self.clock == "lockstep"
        p, v = self._world.positions[0], self._world.velocities[0]
        u = np.stack([link.action(p[i], v[i], lockstep=lockstep) for i, link in enumerate(self.links)])
        result = self._world.step(u[None], observe=False)
        self._sim_step += 1
        self._trajectory.append(self._world.positions[0].copy())
        for _, episode in result.finished:
            self._results.append(episode)
            self._trajectories.append(np.stack(self._trajectory))
            if self.on_episode_end is not None:
                self.on_episode_end(episode)
            if self.episodes is not None and len(self._results) >= self.episodes:
                self._finished = True
            else:
                self._load_episode(self._episode + 1)  # teleport: a real swarm would fly to the new starts
        self._update_link_states()
        if not self._finished:
            self._announce_episode()

    def _send_state(self, now_s: float) -> None:
        for link in self.links:
            link.send_state()
        self._last_state_sent_s = now_s

    def _tick(self, now_s: float) -> None:
        """Everything due at now_s: the start gate, offboard losses, the world step, the streams."""
        lockstep = self.clock == "lockstep"
        if not self._started and (not self.start_when_offboard or all(link.flying_offboard for link in self.links)):
            self._started = True
            self._next_step_s = now_s + (0.0 if lockstep else self.config.dt_s)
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
                    self._next_step_s += self.config.dt_s
                    if self._next_step_s < now_s:
                        self.late_steps += not lockstep
                        self._next_step_s = now_s + self.config.dt_s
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
                    self._next_step_s = now_s + self.config.dt_s
                elif now_s - self._last_state_sent_s >= LOCKSTEP_RESEND_S:
                    self._send_state(now_s)
        # Lockstep sends the state after each step; its stream schedule runs only while nobody gates the world.
        state_on_schedule = not lockstep or not gating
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
) -> int:
    """`swarmnav vehicles`: serve the vehicles until ^C / SIGTERM, duration_s or episodes; print the metrics."""
    config = scenario_config(scenario, uavs, obstacles, placement)
    if duration_s is not None and duration_s <= 0:
        raise SwarmnavError(f"--duration must be positive, got {duration_s}")

    def on_end(result: EpisodeResult) -> None:
        print(_episode_line(result), flush=True)

    swarm = SimulatedSwarm(config, seed=seed, clock=clock, position_rate_hz=position_rate_hz, episodes=episodes,
                           on_episode_end=on_end)  # fmt: skip
    h = swarm.home
    print(f"{config.n_uavs} simulated PX4 vehicles, scenario {config.scenario} seed {seed}, clock {clock}, "
          f"home {h.latitude_deg:.6f} {h.longitude_deg:.6f} {h.altitude_m:.1f} m", flush=True)  # fmt: skip
    for link, port, gcs in zip(swarm.links, swarm.vehicle_ports, swarm.gcs_ports):
        print(f"  vehicle {link.system_id}: udp 127.0.0.1:{port} -> 127.0.0.1:{gcs}", flush=True)
    print("the world starts when every vehicle is armed in OFFBOARD", flush=True)

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: swarm.stop())
    try:
        swarm.run(duration_s=duration_s)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        swarm.close()
    results = swarm.results
    if results:
        s = summarise(results)
        print(f"{s['episodes']} episodes: average return {s['average_return']:.2f}, success rate "
              f"{s['success_rate']:.1f} %, collision rate {s['collision_rate']:.1f} %, collision frequency "
              f"{s['collision_frequency']:.3f}, mean steps {s['mean_episode_steps']:.1f}")  # fmt: skip
    else:
        print("no episode finished")
    for link, st in zip(swarm.links, swarm.vehicle_stats()):
        print(f"  vehicle {link.system_id}: {st.setpoints_received} setpoints ({st.setpoints_ignored} ignored, "
              f"{st.setpoints_unsupported} unsupported), {st.offboard_losses} offboard losses")  # fmt: skip
    if clock == "lockstep":
        print(f"lockstep timeouts: {swarm.lockstep_timeouts}")
    elif swarm.late_steps:
        print(f"late steps (the machine could not keep real time): {swarm.late_steps}")
    return 0
