"""A swarm's keys: its certificate authority, a certificate and a Zenoh config per node, and MAVLink signing keys.

`swarmnav keys init DIR` writes (docs/SECURITY.md)::

    DIR/swarm.json                  the swarm, its vehicles and nodes (read by every node that opens DIR)
    DIR/ca.pem                      the swarm's certificate authority: every node trusts it and nothing else
    DIR/ca.key                      the authority's private key: keep it off the vehicles (nothing but `keys init` reads it)
    DIR/nodes/<node>/cert.pem       the node's certificate; its common name is the node's name
    DIR/nodes/<node>/key.pem        the node's private key
    DIR/nodes/<node>/zenoh.json     the node's Zenoh config: mutual TLS and the swarm's access control
    DIR/mavlink/vehicle-<id>.key    the vehicle link's MAVLink 2 signing key: 32 random bytes

The nodes (and so the certificates' common names): ``bridge-<id>`` (a vehicle's MAVLink bridge), ``runtime-<id>``
(an onboard runtime, `fly --vehicle ID`), ``runtime-swarm`` (`fly --swarm`), ``mission`` (where missions come
from: it publishes them and answers the mission store's query) and ``router`` (a Zenoh router that joins hosts).
Every node's config carries the same access-control list, the swarm's whole policy, because in a mesh of peers each
node is the one that admits what its peers send it, and behind a router the router is.

Only `init_keys` needs `cryptography` (the `keys` extra); reading a folder needs nothing beyond the runtime's own.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.wire import runtime_name

KEYS_FORMAT = "swarmnav.keys/1"
SIGNING_KEY_BYTES = 32  # MAVLink 2 signing: a 32-byte secret per link
DEFAULT_VALID_DAYS = 365
CA_VALID_DAYS = 3650
MAX_VEHICLES = 254  # one MAVLink system id each
SWARM_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # one Zenoh key segment, no wildcard characters
# zenoh 1.x access_control messages
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query")  # fmt: skip
ROUTER, MISSION, SWARM_RUNTIME = "router", "mission", "runtime-swarm"
# One bridge process for every vehicle of one host's simulated swarm (`swarmnav bridge --vehicles`, bridge/host_bridge.py):
# the rights of every bridge-i together. Made only when asked for (init_keys(host_bridge=True), as `swarmnav sil` does
# for a large swarm): onboard, each vehicle's bridge is its own node and speaks for its vehicle alone.
HOST_BRIDGE = "bridge-host"


def bridge_node(vehicle: int) -> str:
    return f"bridge-{vehicle}"


def runtime_node(vehicle: int | None) -> str:
    """The node of `fly --vehicle ID` (``runtime-ID``) or of `fly --swarm` (``runtime-swarm``)."""
    return SWARM_RUNTIME if vehicle is None else f"runtime-{vehicle}"


def parse_vehicles(text: str) -> list[int]:
    """``1-5`` or ``1,2,7`` or ``1-3,8``: MAVLink system ids, each from 1 to 254, in order, none twice."""
    ids: list[int] = []
    for part in str(text).split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not m:
            raise SwarmnavError(f"vehicles {text!r}: give system ids like 1-5 or 1,2,7")
        low, high = int(m[1]), int(m[2] or m[1])
        if not 1 <= low <= high <= MAX_VEHICLES:
            raise SwarmnavError(f"vehicles {text!r}: {part.strip()} is not a range of system ids from 1 to {MAX_VEHICLES}")
        ids.extend(range(low, high + 1))
    if len(set(ids)) != len(ids):
        raise SwarmnavError(f"vehicles {text!r}: a system id is named twice")
    return sorted(ids)


# -- the access-control list -----------------------------------------------------------------------
def _rule(rule_id: str, messages: tuple[str, ...], key_exprs: list[str], flows: tuple[str, ...] = ("ingress",)) -> dict:
    return {"id": rule_id, "messages": list(messages), "flows": list(flows), "permission": "allow", "key_exprs": key_exprs}


def access_control(swarm: str, vehicles: list[int], host_bridge: bool = False) -> dict:
    """The swarm's policy in zenoh 1.x ``access_control`` form: deny by default; allow each node, matched by its
    certificate's common name, only what its job needs (ingress: what a node may send to the node that enforces).

    - bridge-i: publish vehicle i's telemetry, state and bridge counters, hold its liveliness token, subscribe to
      its setpoints;
    - runtime-i: publish vehicle i's setpoints; runtime-swarm: every vehicle's; each its own mission ack and
      counters; every runtime reads telemetry, state, liveliness and the mission, and queries the mission store;
    - mission: publish missions and answer the store's query; read what the swarm reports;
    - router: relay anything of the swarm (a router enforces this same policy on what it receives);
    - every node may send anything of the swarm to these nodes (egress): what they may receive is what they may
      subscribe to, and that is checked where they subscribe.
    """
    s = f"swarmnav/{swarm}"
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []

    def node(name: str, rule_list: list[dict]) -> None:
        subjects.append({"id": name, "cert_common_names": [name]})
        rules.extend(rule_list)
        policies.append({"id": name, "rules": [r["id"] for r in rule_list], "subjects": [name]})

    for vid in vehicles:
        v = f"{s}/{vid}"
        node(bridge_node(vid), [
            _rule(f"{bridge_node(vid)} publishes", ("put",), [f"{v}/telemetry", f"{v}/state", f"{v}/bridge_counters"]),
            _rule(f"{bridge_node(vid)} is alive", ("liveliness_token",), [f"{v}/alive"]),
            _rule(f"{bridge_node(vid)} takes setpoints", ("declare_subscriber",), [f"{v}/setpoint"]),
        ])  # fmt: skip
    if host_bridge:
        vs = [f"{s}/{vid}" for vid in vehicles]
        node(HOST_BRIDGE, [
            _rule(f"{HOST_BRIDGE} publishes", ("put",), [f"{v}/{t}" for v in vs for t in ("telemetry", "state",
                                                                                          "bridge_counters")]),
            _rule(f"{HOST_BRIDGE} is alive", ("liveliness_token",), [f"{v}/alive" for v in vs]),
            _rule(f"{HOST_BRIDGE} takes setpoints", ("declare_subscriber",), [f"{v}/setpoint" for v in vs]),
        ])  # fmt: skip
    runtimes = [(runtime_node(vid), [vid]) for vid in vehicles] + [(SWARM_RUNTIME, list(vehicles))]
    for name, commands in runtimes:
        own = f"{s}/runtime/{runtime_name(None if name == SWARM_RUNTIME else commands[0])}"
        node(name, [
            _rule(f"{name} commands", ("put",), [f"{s}/{vid}/setpoint" for vid in commands] + [f"{own}/mission_ack",
                                                                                              f"{own}/counters"]),
        ])  # fmt: skip
    reads = [f"{s}/*/telemetry", f"{s}/*/state", f"{s}/mission"]
    rules += [
        _rule("runtimes read", ("declare_subscriber",), reads),
        _rule("runtimes ask the mission store", ("query",), [f"{s}/mission"]),
        _rule("runtimes watch liveliness", ("declare_liveliness_subscriber", "liveliness_query"), [f"{s}/*/alive"]),
    ]
    policies.append({"id": "runtimes", "rules": ["runtimes read", "runtimes ask the mission store",
                                                 "runtimes watch liveliness"], "subjects": [n for n, _ in runtimes]})  # fmt: skip
    node(MISSION, [
        _rule("mission publishes missions", ("put", "declare_queryable", "reply"), [f"{s}/mission"]),
        _rule("mission reads the swarm", ("declare_subscriber",), reads + [f"{s}/*/bridge_counters",
                                                                          f"{s}/runtime/*/mission_ack",
                                                                          f"{s}/runtime/*/counters"]),
        _rule("mission watches liveliness", ("declare_liveliness_subscriber", "liveliness_query"), [f"{s}/*/alive"]),
    ])  # fmt: skip
    node(ROUTER, [_rule("router relays", ALL_MESSAGES, [f"{s}/**"])])
    rules.append(_rule("send to the swarm", ALL_MESSAGES, [f"{s}/**"], flows=("egress",)))
    policies.append({"id": "send to the swarm", "rules": ["send to the swarm"], "subjects": [x["id"] for x in subjects]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# -- a keys folder ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class SwarmKeys:
    """A keys folder, read: where each node's files are. Raises a one-line SwarmnavError for what is missing."""

    folder: Path
    swarm: str
    vehicles: tuple[int, ...]
    nodes: tuple[str, ...]

    @classmethod
    def load(cls, folder: str | Path) -> SwarmKeys:
        folder = Path(folder)
        manifest = folder / "swarm.json"
        try:
            data = json.loads(manifest.read_text())
        except FileNotFoundError:
            raise SwarmnavError(f"{folder}: no swarm.json here; make a keys folder with `swarmnav keys init {folder}`") from None
        except (OSError, ValueError) as exc:
            raise SwarmnavError(f"{manifest}: cannot read it ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != KEYS_FORMAT:
            raise SwarmnavError(f"{manifest}: not a {KEYS_FORMAT} keys folder")
        return cls(folder, str(data["swarm"]), tuple(int(v) for v in data["vehicles"]), tuple(data["nodes"]))

    def ca(self) -> Path:
        return self.folder / "ca.pem"

    def node_dir(self, node: str) -> Path:
        if node not in self.nodes:
            raise SwarmnavError(f"{self.folder}: swarm {self.swarm!r} has no node {node!r} (its vehicles are "
                                f"{_ranges(self.vehicles)}; make keys for more with `swarmnav keys init`)")  # fmt: skip
        return self.folder / "nodes" / node

    def zenoh_config(self, node: str) -> dict:
        """The node's Zenoh config, with its certificate files found in this folder (wherever it was written)."""
        path = self.node_dir(node) / "zenoh.json"
        try:
            config = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise SwarmnavError(f"{path}: cannot read the node's Zenoh config ({exc})") from None
        config["transport"]["link"]["tls"].update(_tls_files(self.folder, node))
        for file in (self.ca(), self.node_dir(node) / "cert.pem", self.node_dir(node) / "key.pem"):
            if not file.is_file():
                raise SwarmnavError(f"{file}: missing from the keys folder")
        return config

    def check_swarm(self, swarm: str) -> None:
        if swarm != self.swarm:
            raise SwarmnavError(f"{self.folder} holds the keys of swarm {self.swarm!r}, not of swarm {swarm!r}")

    def signing_key(self, vehicle: int) -> bytes:
        """The vehicle link's MAVLink 2 signing secret (32 bytes)."""
        path = self.folder / "mavlink" / f"vehicle-{vehicle}.key"
        try:
            key = path.read_bytes()
        except FileNotFoundError:
            raise SwarmnavError(f"{path}: no MAVLink signing key for vehicle {vehicle} in this keys folder") from None
        if len(key) != SIGNING_KEY_BYTES:
            raise SwarmnavError(f"{path}: a MAVLink signing key is {SIGNING_KEY_BYTES} bytes, this file has {len(key)}")
        return key


def _ranges(ids) -> str:
    return ",".join(str(i) for i in ids) or "none"


def _tls_files(folder: Path, node: str) -> dict:
    folder = folder.resolve()
    cert, key = str(folder / "nodes" / node / "cert.pem"), str(folder / "nodes" / node / "key.pem")
    return {"root_ca_certificate": str(folder / "ca.pem"), "listen_certificate": cert, "listen_private_key": key,
            "connect_certificate": cert, "connect_private_key": key}  # fmt: skip


def node_zenoh_config(folder: Path, node: str, acl: dict) -> dict:
    """A node's Zenoh config: TLS only, mutual, our CA only, and the swarm's access control. No endpoints: on one
    machine the node joins the loopback mesh (runtime/zenoh_session.py); across machines a ``--zenoh-config``
    says where to listen and connect (docs/SECURITY.md)."""
    return {
        "mode": "router" if node == ROUTER else "peer",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {
            "protocols": ["tls"],  # no plain TCP or UDP link can be opened to or from this node
            "tls": {
                **_tls_files(folder, node),
                "enable_mtls": True,  # both ends prove a certificate of the swarm's CA
                # Who a node is comes from its certificate's common name, which the access control matches; the
                # address it was reached at says nothing (loopback, link-local, DHCP), so it is not checked.
                "verify_name_on_connect": False,
                "close_link_on_expiration": True,  # an expired certificate ends the link, not only the next handshake
            },
        }},
        "access_control": acl,
    }  # fmt: skip


def init_keys(folder: str | Path, swarm: str = "swarm0", vehicles: list[int] | None = None,
              valid_days: int = DEFAULT_VALID_DAYS, host_bridge: bool = False) -> SwarmKeys:  # fmt: skip
    """Make a new keys folder: a fresh CA, a certificate and Zenoh config per node, a MAVLink key per vehicle;
    ``host_bridge`` adds the node of one bridge process for all the vehicles (HOST_BRIDGE, simulation only)."""
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:
        raise SwarmnavError("making keys needs the `cryptography` package: pip install 'swarmnav[keys]'") from None
    folder = Path(folder)
    vehicles = list(range(1, 6)) if vehicles is None else list(vehicles)
    if not SWARM_NAME.match(swarm):
        raise SwarmnavError(f"swarm name {swarm!r}: use 1 to 64 letters, digits, '-' or '_' (it is a Zenoh key segment)")
    if not vehicles:
        raise SwarmnavError("keys for no vehicle: give --vehicles, e.g. 1-5")
    if not 1 <= valid_days <= CA_VALID_DAYS:
        raise SwarmnavError(f"certificates valid {valid_days} days: give 1 to {CA_VALID_DAYS}")
    if folder.exists() and any(folder.iterdir()):
        raise SwarmnavError(f"{folder} is not empty: keys are made in a new folder (to rotate, make a new one, "
                            "see docs/SECURITY.md)")  # fmt: skip
    now = datetime.datetime.now(datetime.UTC)
    start = now - datetime.timedelta(minutes=5)  # clocks of other hosts a little behind this one's

    def pem_key(key) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    def write_secret(path: Path, data: bytes) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(data)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "swarmnav"),
                         x509.NameAttribute(NameOID.COMMON_NAME, f"swarmnav {swarm} CA")])  # fmt: skip
    ca_usage = x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                             data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                             encipher_only=False, decipher_only=False)  # fmt: skip
    ca = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(start)
        .not_valid_after(now + datetime.timedelta(days=CA_VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(ca_usage, critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )  # fmt: skip
    folder.mkdir(parents=True, exist_ok=True)
    write_secret(folder / "ca.key", pem_key(ca_key))
    (folder / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))

    nodes = [bridge_node(v) for v in vehicles] + [runtime_node(v) for v in vehicles] + [SWARM_RUNTIME, MISSION, ROUTER]
    nodes += [HOST_BRIDGE] if host_bridge else []
    acl = access_control(swarm, vehicles, host_bridge)
    usage = x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                          data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
                          encipher_only=False, decipher_only=False)  # fmt: skip
    # Every node listens and connects (a mesh of peers), so each certificate serves both ends of a TLS link.
    both_ends = x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
    loopback = x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
                                            x509.IPAddress(ipaddress.ip_address("::1"))])  # fmt: skip
    for node in nodes:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "swarmnav"),
                                     x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, swarm),
                                     x509.NameAttribute(NameOID.COMMON_NAME, node)]))  # fmt: skip
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(now + datetime.timedelta(days=valid_days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(usage, critical=True)
            .add_extension(both_ends, critical=False)
            .add_extension(loopback, critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256())
        )  # fmt: skip
        node_dir = folder / "nodes" / node
        write_secret(node_dir / "key.pem", pem_key(key))
        (node_dir / "cert.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        (node_dir / "zenoh.json").write_text(json.dumps(node_zenoh_config(folder, node, acl), indent=2) + "\n")
    for vid in vehicles:
        write_secret(folder / "mavlink" / f"vehicle-{vid}.key", secrets.token_bytes(SIGNING_KEY_BYTES))
    until = now + datetime.timedelta(days=valid_days)
    manifest = {"format": KEYS_FORMAT, "swarm": swarm, "vehicles": vehicles, "nodes": nodes,
                "created_utc": now.isoformat(timespec="seconds"),
                "certificates_valid_until_utc": until.isoformat(timespec="seconds")}  # fmt: skip
    (folder / "swarm.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return SwarmKeys.load(folder)
