"""Setpoints on the receiving side: drop (and count) a replayed, reordered, stale or future-dated setpoint.

A runtime numbers its setpoints (``seq``, rising by one per setpoint it sends) and stamps them with its wall clock
(``t_wall_ns``, runtime/wire.py). `SetpointFilter.accept` keeps, per vehicle, the last setpoint it let through and
lets a new one through only when

- its timestamp is within ``max_age_s`` behind and ``max_future_s`` ahead of the receiver's clock, and
- its ``seq`` is greater than the last accepted one's, or, for a runtime that restarted and numbers from 1 again, its
  timestamp is later than the last accepted one's (counted in ``sender_restarts``).

So a replay of any setpoint already seen (same seq, same or older stamp) and a setpoint overtaken by a newer one
are dropped, whenever they come; anything older than ``max_age_s`` is dropped whatever its seq. The clocks of sender
and receiver must agree to well within ``max_age_s`` (NTP or PTP across machines; one clock on one machine).
Made for the bridge, to run every setpoint through before it reaches MAVLink; ``seq`` wrapping at 2**32 reads as
a restart (a later timestamp) and is let through.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.wire import Setpoint

MAX_AGE_S = 0.5  # older than this a setpoint is stale: the bridge would already be bringing the vehicle to HOLD (0.3 s)
MAX_FUTURE_S = 0.5  # clock disagreement allowed between a runtime's host and the bridge's


@dataclass
class SetpointFilterCounters:
    accepted: int = 0
    replayed: int = 0  # seq not greater than the last accepted one's, and no later timestamp
    stale: int = 0  # timestamp more than max_age_s behind the receiver's clock
    future: int = 0  # timestamp more than max_future_s ahead of it
    sender_restarts: int = 0  # accepted: a lower seq with a later timestamp (the runtime started again)

    def as_dict(self) -> dict:
        return {f"setpoints_{name}": value for name, value in self.__dict__.items()}


@dataclass
class _Last:
    seq: int
    t_wall_ns: int


@dataclass
class SetpointFilter:
    max_age_s: float = MAX_AGE_S
    max_future_s: float = MAX_FUTURE_S
    counters: SetpointFilterCounters = field(default_factory=SetpointFilterCounters)
    _last: dict[int, _Last] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not (0 < self.max_age_s <= 60 and 0 <= self.max_future_s <= 60):
            raise SwarmnavError(f"setpoint filter: max age {self.max_age_s:g} s must be in (0, 60], max future "
                                f"{self.max_future_s:g} s in [0, 60]")  # fmt: skip

    def accept(self, setpoint: Setpoint, now_ns: int | None = None) -> bool:
        """Whether ``setpoint`` may reach its vehicle; it then becomes the vehicle's last accepted one."""
        now_ns = time.time_ns() if now_ns is None else now_ns
        c = self.counters
        age_ns = now_ns - setpoint.t_wall_ns
        if age_ns > self.max_age_s * 1e9:
            c.stale += 1
            return False
        if -age_ns > self.max_future_s * 1e9:
            c.future += 1
            return False
        last = self._last.get(setpoint.vehicle)
        if last is not None and setpoint.seq <= last.seq:
            if setpoint.t_wall_ns <= last.t_wall_ns:
                c.replayed += 1
                return False
            c.sender_restarts += 1
        self._last[setpoint.vehicle] = _Last(setpoint.seq, setpoint.t_wall_ns)
        c.accepted += 1
        return True

    def forget(self, vehicle: int) -> None:
        """Start afresh for ``vehicle`` (e.g. after its link was re-established)."""
        self._last.pop(vehicle, None)
