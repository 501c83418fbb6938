"""Open a Zenoh session the swarmnav way: as one node of the swarm, with its keys, or unauthenticated on loopback.

Without keys: peer mode on loopback with multicast scouting off, so nothing else has to be started. The first
swarmnav process listens on tcp/127.0.0.1:<port> (7447 unless SWARMNAV_ZENOH_PORT or the caller says otherwise);
later ones find the port taken, listen on an ephemeral port and connect to it; gossip scouting then meshes every
peer, so the swarm keeps talking when the first process exits. Anyone on the machine can join that mesh, so the
process says so on stderr, once.

With a keys folder (runtime/keys.py, `swarmnav keys init`) and the node's name: the same loopback mesh, over TLS
with both ends' certificates checked against the swarm's CA, and Zenoh's access control admitting from each peer
only what its certificate's node may send. Across machines a json5 config file (``--zenoh-config``) says where to
listen and connect (and in which mode, e.g. client of a router); the keys add who the node is and what it may do.
Without keys such a file is used as it is.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path

from swarmnav.runtime.errors import SwarmnavError

DEFAULT_PORT = 7447
TX_QUEUE_BATCHES = 16  # per link, for the data priority (Zenoh default 2); allocated lazily
UNAUTHENTICATED_WARNING = ("warning: Zenoh control is unauthenticated (no --keys): any process that reaches this "
                           "machine's loopback can command the swarm; see docs/SECURITY.md")  # fmt: skip
_warned = False


def default_port() -> int:
    text = os.environ.get("SWARMNAV_ZENOH_PORT", str(DEFAULT_PORT))
    if not (text.strip().isdigit() and 1 <= int(text) <= 65535):
        raise SwarmnavError(f"SWARMNAV_ZENOH_PORT={text!r}: a TCP port is an integer from 1 to 65535")
    return int(text)


def warn_unauthenticated() -> None:
    """One line on stderr, once per process: this node's Zenoh control has no authentication."""
    global _warned
    if not _warned:
        _warned = True
        print(UNAUTHENTICATED_WARNING, file=sys.stderr, flush=True)


def _is_secured(config) -> bool:
    """A config of the user's with mutual TLS and access control switched on."""
    try:
        tls, acl = json.loads(config.get_json("transport/link/tls")), json.loads(config.get_json("access_control"))
    except Exception:
        return False
    return bool(tls.get("enable_mtls")) and bool(acl.get("enabled"))


def node_config(keys, node: str, config_path: str | Path | None = None):
    """The zenoh.Config of ``node``: the user's file (or an empty config) with the node's TLS and access control."""
    import zenoh

    from swarmnav.runtime.keys import SwarmKeys

    keys = keys if isinstance(keys, SwarmKeys) else SwarmKeys.load(keys)
    mine = keys.zenoh_config(node)
    try:
        if config_path is None:
            return zenoh.Config.from_json5(json.dumps(mine))
        config = zenoh.Config.from_file(str(config_path))
        config.insert_json5("transport/link/protocols", json.dumps(mine["transport"]["link"]["protocols"]))
        config.insert_json5("transport/link/tls", json.dumps(mine["transport"]["link"]["tls"]))
        config.insert_json5("access_control", json.dumps(mine["access_control"]))
        return config
    except Exception as exc:
        where = config_path or keys.node_dir(node) / "zenoh.json"
        raise SwarmnavError(f"{where}: not a Zenoh config this build accepts ({exc})") from None


def open_session(config_path: str | Path | None = None, port: int | None = None, *, keys=None, node: str | None = None):
    """A Zenoh session: node ``node`` of the keys folder ``keys`` (a path or SwarmKeys), or without keys as above."""
    import zenoh

    if keys is not None:
        if node is None:
            raise SwarmnavError("a session with keys needs the node's name")
        if config_path is not None:
            return _open(node_config(keys, node, config_path), config_path)
        return _open_loopback(lambda: node_config(keys, node), "tls", port)
    if config_path is not None:
        try:
            config = zenoh.Config.from_file(str(config_path))
        except Exception as exc:
            raise SwarmnavError(f"{config_path}: cannot open a Zenoh session with this config ({exc})") from None
        if not _is_secured(config):
            warn_unauthenticated()
        return _open(config, config_path)
    warn_unauthenticated()
    return _open_loopback(zenoh.Config, "tcp", port)


def _open(config, where):
    import zenoh

    try:
        return zenoh.open(config)
    except Exception as exc:
        raise SwarmnavError(f"{where}: cannot open a Zenoh session with this config ({exc})") from None


def _open_loopback(make_config, protocol: str, port: int | None):
    import zenoh

    port = default_port() if port is None else port
    hub = f"{protocol}/127.0.0.1:{port}"
    last_error = None
    for listen, connect in ((hub, None), (f"{protocol}/127.0.0.1:0", hub)):
        config = make_config()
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


def run_router(keys=None, listen: list[str] | None = None, config_path: str | Path | None = None,
               duration_s: float | None = None) -> int:  # fmt: skip
    """`swarmnav router`: a Zenoh router (the keys' ``router`` node) that joins the swarm's hosts, until SIGINT/SIGTERM
    (exit 128 + the signal's number) or ``duration_s`` (exit 0). ``listen``: its endpoints, e.g. tls/169.254.10.1:7447."""
    import zenoh

    from swarmnav.runtime.keys import ROUTER
    from swarmnav.runtime.stopping import stop_on_signals

    if keys is not None:
        config = node_config(keys, ROUTER, config_path)
    elif config_path is not None:
        config = zenoh.Config.from_file(str(config_path))
        if not _is_secured(config):
            warn_unauthenticated()
    else:
        warn_unauthenticated()
        config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    session = _open(config, config_path or "router")
    stop = threading.Event()
    with stop_on_signals(stop.set) as stopped:
        try:
            where = ", ".join(listen) if listen else f"the endpoints of {config_path or 'the default config'}"
            print(f"router {session.info.zid()} listening on {where}", flush=True)
            end = None if duration_s is None else time.monotonic() + duration_s
            while not stop.is_set() and (end is None or time.monotonic() < end):
                stop.wait(0.2 if end is None else max(0.0, min(0.2, end - time.monotonic())))
        finally:
            session.close()
    if stopped.stopped:
        print(f"router: stopped by {stopped.name}", file=sys.stderr, flush=True)
    return stopped.exit_code()
