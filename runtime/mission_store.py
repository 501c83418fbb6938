"""The swarm's current mission on Zenoh: kept where missions come from, so that a runtime that (re)starts gets it.

A `MissionStore` subscribes to ``swarmnav/<swarm>/mission``, keeps the latest payload that parses as a mission, and
answers queries on the same key with it (a Zenoh queryable: what a Zenoh storage does, for one key). Whoever
publishes missions runs one beside its publisher (`publish` puts and keeps in one call): in SIL the harness does.
A runtime asks with `fetch_current_mission` before its first setpoint (runtime/fly.py).
"""

from __future__ import annotations

import threading
import time

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.mission import parse_mission_bytes
from swarmnav.runtime.wire import ENCODING_MISSION, encoding_accepted, mission_key


class MissionStore:
    def __init__(self, session, swarm: str) -> None:
        self.session, self.swarm = session, swarm
        self.key = mission_key(swarm)
        self._lock = threading.Lock()
        self._latest: bytes | None = None
        self.rejected = 0
        self.queries_answered = 0
        self._sub = session.declare_subscriber(self.key, self._on_sample)
        self._queryable = session.declare_queryable(self.key, self._on_query)

    def _on_sample(self, sample) -> None:
        if not encoding_accepted(str(sample.encoding), ENCODING_MISSION):
            with self._lock:
                self.rejected += 1
            return
        self._keep(sample.payload.to_bytes())

    def _keep(self, payload: bytes) -> None:
        try:
            parse_mission_bytes(payload, "mission")  # a store keeps only what a runtime could parse
        except SwarmnavError:
            with self._lock:
                self.rejected += 1
            return
        with self._lock:
            self._latest = payload

    def _on_query(self, query) -> None:
        with self._lock:
            payload = self._latest
            self.queries_answered += payload is not None
        if payload is not None:
            query.reply(self.key, payload, encoding=ENCODING_MISSION)

    def publish(self, payload: bytes | str) -> None:
        """Put a mission on the key and keep it (the subscriber would too, a moment later)."""
        payload = payload.encode() if isinstance(payload, str) else bytes(payload)
        self._keep(payload)
        self.session.put(self.key, payload, encoding=ENCODING_MISSION)

    @property
    def latest(self) -> bytes | None:
        with self._lock:
            return self._latest

    def close(self) -> None:
        self._sub.undeclare()
        self._queryable.undeclare()


def fetch_current_mission(session, swarm: str, wait_s: float, stop: threading.Event | None = None) -> bytes | None:
    """The current mission's payload from whatever store answers on the swarm's mission key, asking again every
    0.1 s for up to ``wait_s`` (a session that has just opened may not have met its peers yet); None if none did."""
    deadline = time.monotonic() + wait_s
    while True:
        for reply in session.get(mission_key(swarm), timeout=min(0.5, max(wait_s, 0.05))):
            if reply.ok is not None and encoding_accepted(str(reply.ok.encoding), ENCODING_MISSION):
                return reply.ok.payload.to_bytes()
        if time.monotonic() >= deadline or (stop is not None and stop.is_set()):
            return None
        time.sleep(0.1)
