"""What the keys cost: a setpoint-sized round trip between two nodes on loopback, plain TCP against mutual TLS with
access control, alternated in one process; and `init_keys` for a swarm. ``python -m swarmnav.runtime.bench_zenoh``.

A runtime's session (runtime-1) publishes a 35-byte payload on vehicle 1's setpoint key; a bridge's session
(bridge-1) answers each on vehicle 1's telemetry key; the time from the put to the answer is one round trip.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import tempfile
import threading
import time
from pathlib import Path

from swarmnav.runtime.keys import init_keys
from swarmnav.runtime.wire import key
from swarmnav.runtime.zenoh_session import open_session

SWARM = "bench"
PAYLOAD_BYTES = 35  # a Setpoint


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def round_trips_us(keys=None, n: int = 2000) -> list[float]:
    import zenoh

    port = _free_port()
    node = (lambda name: {"keys": keys, "node": name}) if keys is not None else (lambda name: {})
    runtime, bridge = open_session(port=port, **node("runtime-1")), open_session(port=port, **node("bridge-1"))
    answered = threading.Event()
    answer = bridge.declare_publisher(key(SWARM, 1, "telemetry"))
    echo = bridge.declare_subscriber(key(SWARM, 1, "setpoint"), lambda s: answer.put(s.payload.to_bytes()))
    heard = runtime.declare_subscriber(key(SWARM, 1, "telemetry"), lambda s: answered.set())
    ask = runtime.declare_publisher(key(SWARM, 1, "setpoint"), congestion_control=zenoh.CongestionControl.BLOCK)
    payload, out = bytes(PAYLOAD_BYTES), []
    try:
        deadline = time.monotonic() + 10
        while not answered.is_set() and time.monotonic() < deadline:  # until the two have met
            ask.put(payload)
            answered.wait(0.05)
        for _ in range(n):
            answered.clear()
            t0 = time.perf_counter_ns()
            ask.put(payload)
            if answered.wait(2.0):
                out.append((time.perf_counter_ns() - t0) / 1000.0)
    finally:
        for entity in (heard, echo, ask, answer):
            entity.undeclare()
        runtime.close()
        bridge.close()
    return out


def bench_keys(round_trips: int = 2000, repeats: int = 3) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        keys = init_keys(Path(tmp) / "keys", swarm=SWARM, vehicles=[1, 2, 3, 4, 5])
        init_ms = (time.perf_counter() - t0) * 1000.0
        runs = []
        for _ in range(repeats):
            for form, k in (("tcp", None), ("tls+acl", keys)):
                rtt = sorted(round_trips_us(k, round_trips))
                runs.append({"form": form, "round_trips": len(rtt), "median_us": round(statistics.median(rtt), 1),
                             "p99_us": round(rtt[int(0.99 * (len(rtt) - 1))], 1)})  # fmt: skip
    return {"keys_init_5_vehicles_ms": round(init_ms, 1), "payload_bytes": PAYLOAD_BYTES, "runs": runs}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--round-trips", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    print(json.dumps(bench_keys(args.round_trips, args.repeats), indent=1))


if __name__ == "__main__":
    main()
