"""A bridge's loop in a background thread: start, join, the with-statement; what the one-vehicle bridge and the host
bridge share (bridge/mavlink_bridge.py, bridge/host_bridge.py).

A subclass has ``run()`` (the loop, which closes everything on its way out), ``stop()`` (thread- and signal-safe),
``close()``, ``counters`` and ``thread_name``; it sets ``_thread = None`` and ``error = None`` before anything can
fail. What ``run()`` raised in the thread is kept in ``error`` and raised by ``join()``.
"""

from __future__ import annotations

import threading

JOIN_TIMEOUT_S = 10.0


class LoopThread:
    _thread: threading.Thread | None
    error: BaseException | None
    thread_name: str

    def start(self):
        """Run the loop in a background thread (for tests and embedding); returns self."""
        self._thread = threading.Thread(target=self._run_in_thread, name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def join(self, timeout: float | None = JOIN_TIMEOUT_S):
        """Wait for the thread; raise what the loop raised, or TimeoutError; return the counters."""
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise TimeoutError(f"{self.thread_name} did not stop within {timeout} s")
        if self.error is not None:
            raise self.error
        return self.counters

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        if self._thread is not None:
            self.stop()
            self._thread.join(JOIN_TIMEOUT_S)
        else:
            self.close()

    def _run_in_thread(self) -> None:
        try:
            self.run()
        except BaseException as exc:  # surfaced by join()
            self.error = exc
