"""Open a Zenoh session the swarmnav way.

Default: peer mode on loopback with multicast scouting off, so nothing else has to be
started. The first swarmnav process listens on tcp/127.0.0.1:<port> (7447 unless
SWARMNAV_ZENOH_PORT or the caller says otherwise); later ones find the port taken, listen
on an ephemeral port and connect to it; gossip scouting then meshes every peer, so the
swarm keeps talking when the first process exits. For client/router deployments across
machines pass a json5 config file (``--zenoh-config``), which is used as it is.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from swarmnav.runtime.errors import SwarmnavError

DEFAULT_PORT = 7447
TX_QUEUE_BATCHES = 16  # per link, for the data priority (Zenoh default 2); allocated lazily


def default_port() -> int:
    text = os.environ.get("SWARMNAV_ZENOH_PORT", str(DEFAULT_PORT))
    if not (text.strip().isdigit() and 1 <= int(text) <= 65535):
        raise SwarmnavError(f"SWARMNAV_ZENOH_PORT={text!r}: a TCP port is an integer from 1 to 65535")
    return int(text)


def open_session(config_path: str | Path | None = None, port: int | None = None):
    import zenoh

    if config_path is not None:
        try:
            return zenoh.open(zenoh.Config.from_file(str(config_path)))
        except Exception as exc:
            raise SwarmnavError(f"{config_path}: cannot open a Zenoh session with this config ({exc})") from None
    port = default_port() if port is None else port
    hub = f"tcp/127.0.0.1:{port}"
    last_error = None
    for listen, connect in ((hub, None), ("tcp/127.0.0.1:0", hub)):
        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        # Room for bursts: after a scheduling stall a bridge forwards every LOCAL_POSITION_NED that queued up
        # in its socket at once, and Zenoh's default of 2 batches per priority drops DROP-publications 1 ms
        # after the queue is full (measured here: 2 of a burst of 10 telemetry records lost on a loaded CPU).
        config.insert_json5("transport/link/tx/queue/size/data", str(TX_QUEUE_BATCHES))
        config.insert_json5("listen/endpoints", json.dumps([listen]))
        if connect:
            config.insert_json5("connect/endpoints", json.dumps([connect]))
        try:
            return zenoh.open(config)
        except Exception as exc:  # the hub port is taken: join as a peer of whoever holds it
            last_error = exc
    raise SwarmnavError(f"cannot open a Zenoh peer session on loopback port {port}: {last_error}")
