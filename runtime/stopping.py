"""SIGINT and SIGTERM alike: a long-running command stops where it stands, writes what is finished, exits non-zero.

`stop_on_signals(stop)` installs one handler for both signals (in the main thread; elsewhere it installs nothing)
that calls ``stop`` and records the first signal; the command's exit code is then 128 + its number (130 for
SIGINT, 143 for SIGTERM), as a shell reports a process that a signal ended.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@dataclass
class StopRecord:
    signum: int | None = None  # the first stop signal received

    @property
    def stopped(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        return "" if self.signum is None else signal.Signals(self.signum).name

    def exit_code(self, otherwise: int = 0) -> int:
        return otherwise if self.signum is None else 128 + self.signum


@contextmanager
def stop_on_signals(stop: Callable[[], None]) -> Iterator[StopRecord]:
    """Within the block, SIGINT and SIGTERM both call ``stop`` (which must be signal-safe: set an event)."""
    record = StopRecord()
    if threading.current_thread() is not threading.main_thread():
        yield record
        return

    def handler(signum, _frame) -> None:
        if record.signum is None:
            record.signum = signum
        stop()

    previous = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS}
    try:
        yield record
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
