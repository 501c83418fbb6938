"""One bridge process for many vehicles of one host (a simulated swarm): `swarmnav bridge --vehicles 1-50`.

One Zenoh session and one loop (``select`` over every vehicle's MAVLink socket and one wake pipe, the earliest of
the vehicles' deadlines as timeout) serve many vehicles; each vehicle keeps everything that is its own: its
MAVLink endpoint (the port PX4 SITL gives it), the endpoint lock, signing key and counters of its link
(bridge/mavlink_link.py), its setpoint intake and replay filter, its flight, its limits. Each is a MavlinkBridge
(bridge/mavlink_bridge.py) declared on the host's session, so the per-vehicle rules are the same code as a bridge of
its own. What is shared is the process and the Zenoh node: with keys that is the node ``bridge-host``, whose rights
are every bridge-i's (runtime/keys.py; docs/BRIDGE.md says why it is for one host's simulated swarm only).

Why: 50 bridge processes on a 2-core host spend most of their time being scheduled; one process does the same
work with one wakeup per burst (docs/BENCHMARKS.md, e2e). One bridge per vehicle stays the onboard default.
"""

from __future__ import annotations

import json
import math
import select
import socket
import threading
import time
from collections.abc import Callable

from swarmnav.bridge.loop_thread import LoopThread
from swarmnav.bridge.mavlink_bridge import LAND_ON_EXIT_WAIT_S, MavlinkBridge, _print_to_stderr
from swarmnav.bridge.mavlink_link import DEFAULT_BIND_HOST, PX4_SITL_FIRST_PORT, check_bind_host
from swarmnav.runtime import wire
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.limits import VehicleLimits
from swarmnav.runtime.stopping import stop_on_signals
from swarmnav.runtime.zenoh_session import open_session


def vehicle_connection(vehicle: int, port_base: int, bind_host: str = DEFAULT_BIND_HOST) -> str:
    """PX4 SITL's numbering: the vehicle with system id ``vehicle`` reaches its bridge on port_base + vehicle - 1."""
    port = port_base + vehicle - 1
    if not 1 <= port <= 65535:
        raise SwarmnavError(f"--mavlink-port-base {port_base}: vehicle {vehicle} would get port {port}, not a UDP port")
    return f"udpin:{check_bind_host(bind_host)}:{port}"


class HostBridge(LoopThread):
    """Bridge ``vehicles`` (MAVLink system ids) to the swarm's Zenoh keys from one process and one Zenoh session.

    Vehicle v listens on ``udpin:<mavlink_bind>:<mavlink_port_base + v - 1>``; every other argument means what it
    means for MavlinkBridge and applies to each vehicle. ``keys`` makes the process the node ``bridge-host`` and
    signs each vehicle's MAVLink with that vehicle link's own key. ``run()``, ``stop()`` and, from bridge/loop_thread.py
    as MavlinkBridge's, ``start()``, ``join()`` and the with-statement; ``bridges[v]`` is vehicle v's bridge (its
    counters, its link).
    """

    def __init__(self, vehicles: list[int], swarm: str = "swarm0", zenoh_config=None, zenoh_port: int | None = None,
                 mavlink_port_base: int = PX4_SITL_FIRST_PORT, mavlink_bind: str = DEFAULT_BIND_HOST,
                 log: Callable[[str], None] | None = None, keys=None, **bridge_options) -> None:  # fmt: skip
        if not vehicles:
            raise SwarmnavError("--vehicles names no vehicle: give system ids, e.g. 1-50")
        if len(set(vehicles)) != len(vehicles):
            raise SwarmnavError(f"--vehicles {vehicles}: a vehicle is named twice")
        connections = {v: vehicle_connection(v, mavlink_port_base, mavlink_bind) for v in vehicles}
        node = None
        if keys is not None:
            from swarmnav.runtime.keys import HOST_BRIDGE, SwarmKeys

            swarm_keys = SwarmKeys.load(keys)
            swarm_keys.check_swarm(swarm)
            node = HOST_BRIDGE
            swarm_keys.node_dir(node)  # a keys folder made without the host bridge's node says so here, in one line
        self.swarm = swarm
        self.vehicles = list(vehicles)
        self._log_line = log or _print_to_stderr
        self._stop = threading.Event()
        self.thread_name = "host bridge"
        self._thread: threading.Thread | None = None
        self._closed = False
        self.error: BaseException | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._woken = False  # a wake byte is in the pipe: later setpoints need not write another
        self.bridges: dict[int, MavlinkBridge] = {}
        self._session = None
        try:
            self._session = open_session(zenoh_config, zenoh_port, keys=keys, node=node)
            for v in vehicles:
                self.bridges[v] = MavlinkBridge(v, mavlink=connections[v], swarm=swarm, keys=keys, log=self._log_line,
                                                session=self._session, wake=self._wake, **bridge_options)  # fmt: skip
        except BaseException:
            for bridge in self.bridges.values():
                bridge.close()
            if self._session is not None:
                self._session.close()
            self._wake_r.close()
            self._wake_w.close()
            raise
        self.signed = all(b.signed for b in self.bridges.values())

    @property
    def counters(self) -> dict[int, dict[str, int]]:
        return {v: b.counters for v, b in self.bridges.items()}

    def report(self) -> dict:
        return {str(v): b.report() for v, b in self.bridges.items()}

    # -- lifecycle -----------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()
        self._woken = False
        self._wake()

    def run(self, duration_s: float | None = None) -> dict[int, dict[str, int]]:
        if self._closed:
            raise SwarmnavError("the host bridge is closed: make a new HostBridge to run again")
        end = math.inf if duration_s is None else time.monotonic() + duration_s
        active = dict(self.bridges)
        self._fds = {v: b.link_fileno() for v, b in active.items()}
        self._by_fd = {fd: v for v, fd in self._fds.items()}
        self._deadlines: dict[int, float] = {}
        for bridge in active.values():
            bridge.begin()
        try:
            while not self._stop.is_set() and time.monotonic() < end and active:
                self._loop_once(active, end)
            landing = {v: b for v, b in active.items() if b.begin_stop()}
            deadline = time.monotonic() + LAND_ON_EXIT_WAIT_S
            self._deadlines.clear()
            while landing and time.monotonic() < deadline:
                self._loop_once(landing, deadline)
                landing = {v: b for v, b in landing.items() if not b.stopped_flying()}
        finally:
            self.close()
        return self.counters

    def _loop_once(self, active: dict[int, MavlinkBridge], end: float) -> None:
        # Each vehicle's next deadline is kept from its last pass: only its own pass (or a setpoint, which the
        # wake brings) changes it.
        deadlines = self._deadlines
        now = time.monotonic()
        for v, bridge in active.items():
            if v not in deadlines:
                deadlines[v] = bridge.next_deadline(now)
        timeout = max(0.0, min(min(deadlines[v] for v in active), end) - now)
        by_fd = self._by_fd
        readable, _, _ = select.select([*(self._fds[v] for v in active), self._wake_r.fileno()], [], [], timeout)
        if self._wake_r.fileno() in readable:
            self._drain_wake()
        now = time.monotonic()
        ready = {by_fd[fd] for fd in readable if fd in by_fd}
        for v, bridge in list(active.items()):
            link_readable = v in ready
            # only the vehicles with something to do: a datagram, a queued setpoint, a timer that is due
            if not (link_readable or bridge.has_setpoints() or deadlines[v] <= now):
                continue
            bridge.service(link_readable, now)
            now = time.monotonic()
            deadlines[v] = bridge.next_deadline(now)
            try:
                bridge.check_refused()
            except SwarmnavError as exc:  # that vehicle alone: the others fly on
                self._log_line(f"{exc}")
                del active[v]
                bridge.close()

    def _wake(self) -> None:
        """The setpoint intake's wake (Zenoh's thread): one byte per loop pass is enough."""
        if self._woken:
            return
        self._woken = True
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass

    def _drain_wake(self) -> None:
        self._woken = False  # before reading: a setpoint queued from here on writes a new byte
        try:
            while self._wake_r.recv(4096):
                pass
        except OSError:
            pass

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for bridge in self.bridges.values():
            bridge.close()
        for step in (self._session.close, self._wake_r.close, self._wake_w.close):
            try:
                step()
            except Exception as exc:
                self._log_line(f"host bridge: while closing: {exc}")


def run_host_bridge(vehicles: list[int], swarm: str, zenoh_config, zenoh_port, mavlink_port_base: int,
                    duration_s: float | None, limits_path: str | None = None, keys=None,
                    mavlink_bind: str = DEFAULT_BIND_HOST, **bridge_options) -> int:  # fmt: skip
    """`swarmnav bridge --vehicles 1-50`: bridge every vehicle from this one process until SIGINT/SIGTERM or
    ``duration_s``; print each vehicle's counters."""
    from swarmnav.runtime.limits import load_limits

    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise SwarmnavError(f"--duration {duration_s}: give a positive number of seconds (or leave it out)")
    limits: VehicleLimits = load_limits(limits_path)
    host = HostBridge(vehicles, swarm=swarm, zenoh_config=zenoh_config, zenoh_port=zenoh_port,
                      mavlink_port_base=mavlink_port_base, mavlink_bind=mavlink_bind, keys=keys, limits=limits,
                      **bridge_options)  # fmt: skip
    signing = "each signed with its vehicle link's key" if host.signed else "unsigned"
    first, last = vehicles[0], vehicles[-1]
    _print_to_stderr(f"bridge: {len(vehicles)} vehicles in one process, MAVLink udpin:{mavlink_bind}:"
                     f"{mavlink_port_base + first - 1}.. ({signing}) <-> Zenoh {wire.key(swarm, '*', '*')}; "
                     f"vehicles {first}..{last}; limits {limits.source}")  # fmt: skip
    with stop_on_signals(host.stop) as stopped:
        try:
            host.run(duration_s)
        finally:
            print(f"bridge counters: {json.dumps(host.report())}", flush=True)
    if stopped.stopped:
        _print_to_stderr(f"bridge: stopped by {stopped.name}")
    return stopped.exit_code()
