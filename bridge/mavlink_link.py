"""One vehicle's MAVLink link: the pymavlink connection, datagram-framed parsing, the vehicle's endpoint, signing.

UDP is parsed one datagram at a time: each datagram is a fresh start for the parser, so a
truncated or lying frame (a wrong length field) cannot swallow the valid frame that comes in
the next datagram, which a byte-stream parser would do. Only frames from the expected system
id and its autopilot component (1) get through. On UDP the link locks onto the vehicle's endpoint: the address of
the first HEARTBEAT from that autopilot; from then on every datagram from another address is dropped unread and
counted, and replies go to that endpoint only, never to whoever else sent us a datagram (pymavlink's own udpin writes
to every address it ever heard from). MAVLink 1 frames are refused unless asked for. With a signing key, frames are
signed and only signed ones read (bridge/mavlink_signing.py, pymavlink's signing).

A link told which messages its owner reads (``read_messages``) skips the other complete MAVLink 2 frames of the
dialect unparsed (their header says their id and length): a PX4 onboard link streams about twice as many messages as
the bridge acts on (ODOMETRY, ATTITUDE_QUATERNION, GPS_RAW_INT, ...), and pymavlink's pure-Python parse, CRC and
signature check of each was most of what a bridge spent. A skipped frame changes nothing and counts nowhere; a frame
with an id the dialect does not know, a MAVLink 1 frame, a truncated one and whatever follows one that is not a frame
are parsed (and counted) as before.
"""

from __future__ import annotations

import errno
import ipaddress
import os
import socket

os.environ["MAVLINK20"] = "1"  # before pymavlink reads it: the bridge speaks MAVLink 2 only

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import development as dialect  # noqa: E402  (PX4's dialect: common + CURRENT_MODE etc.)

from swarmnav.bridge import px4  # noqa: E402
from swarmnav.bridge.mavlink_signing import codec_class, enable_signing, is_mavlink1, parse_frame, refusal  # noqa: E402
from swarmnav.runtime.errors import SwarmnavError  # noqa: E402

PX4_SITL_FIRST_PORT = px4.SITL_OFFBOARD_PORT_BASE  # vehicle with system id i sends to 14540 + i - 1
# The bridge's own MAVLink identity: 245 is the GCS-range system id MAVSDK uses for itself (QGroundControl
# is 255/190, which MAVSDK drops, and which we would clash with when QGC watches the same vehicle); the
# component is MAV_COMP_ID_ONBOARD_COMPUTER, not MAVSDK's 190, so a MAVSDK GCS alongside keeps its own ACKs.
BRIDGE_SYSTEM_ID = 245
BRIDGE_COMPONENT_ID = dialect.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_COMPONENT_ID = px4.AUTOPILOT_COMPONENT_ID  # 1, MAV_COMP_ID_AUTOPILOT1
BRIDGE_SIGNING_LINK_ID = 0  # the link id of the bridge's signed frames (its stream at the vehicle: 0, 245, 191)
DEFAULT_BIND_HOST = "127.0.0.1"  # where the bridge's UDP link listens unless told: loopback, the vehicle on this host
_MAX_DATAGRAM = 65535
_RECEIVE_BUFFER_BYTES = 1 << 20  # best effort: absorbs bursts while the loop is busy
_V2_MAGIC = 0xFD
_V2_HEADER_BYTES, _V2_CRC_BYTES, _V2_SIGNATURE_BYTES = 10, 2, 13


def default_connection(vehicle: int, bind_host: str = DEFAULT_BIND_HOST) -> str:
    """PX4 SITL: the vehicle with system id ``vehicle`` (1-based) sends to UDP port 14540 + vehicle - 1."""
    return f"udpin:{bind_host}:{PX4_SITL_FIRST_PORT + vehicle - 1}"


def check_bind_host(bind_host: str) -> str:
    """An IPv4 address to listen on (0.0.0.0: every interface); pymavlink's UDP links are IPv4."""
    try:
        ipaddress.IPv4Address(bind_host)
    except (ipaddress.AddressValueError, ValueError, TypeError):
        raise SwarmnavError(f"--mavlink-bind {bind_host!r}: give an IPv4 address to listen on, e.g. 127.0.0.1 (this host) "
                            "or 0.0.0.0 (every interface)") from None  # fmt: skip
    return bind_host


def to_pymavlink_connection(connection: str | None, vehicle: int, bind_host: str = DEFAULT_BIND_HOST) -> str:
    """The pymavlink form of a connection string; accepts MAVSDK-style URLs (``udpin://host:port``) too.

    ``udpin://`` and ``udp://`` listen (an empty host means ``bind_host``, loopback unless told), ``udpout://`` sends
    to host:port, ``tcp://`` connects, ``serial:///dev/ttyACM0:57600`` opens a serial port.
    Anything without ``://`` is taken to be pymavlink syntax already (``udpin:0.0.0.0:14540``).
    """
    check_bind_host(bind_host)
    if connection is None:
        return default_connection(vehicle, bind_host)
    scheme, sep, rest = connection.partition("://")
    if not sep:
        return connection
    scheme = scheme.lower()
    if scheme == "serial":
        device, _, baud = rest.rpartition(":")
        if not device or not baud.isdigit():
            raise SwarmnavError(f"--mavlink {connection!r}: write serial://DEVICE:BAUD, e.g. serial:///dev/ttyACM0:57600")
        return f"{device},{baud}"
    prefixes = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpout": "tcp"}
    if scheme not in prefixes:
        raise SwarmnavError(f"--mavlink {connection!r}: unknown scheme {scheme!r} (use udpin://, udpout://, tcp://, "
                            f"serial:// or pymavlink syntax such as udpin:0.0.0.0:14540)")  # fmt: skip
    host, _, port = rest.rpartition(":")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise SwarmnavError(f"--mavlink {connection!r}: expected HOST:PORT after {scheme}://")
    if not host:
        if prefixes[scheme] in ("udpout", "tcp"):
            raise SwarmnavError(f"--mavlink {connection!r}: {scheme}:// needs the host to send to")
        host = bind_host
    return f"{prefixes[scheme]}:{host}:{port}"


class VehicleLink:
    """The MAVLink link to one vehicle (system id ``vehicle``), speaking as system 245, component 191.

    ``receive()`` drains what is waiting without blocking and returns the decoded messages from the
    vehicle's autopilot; everything else is counted in ``bad_data`` (undecodable: bad CRC, bad length,
    truncated, unknown message id, garbage), ``wrong_system`` (a valid frame from another system id),
    ``other_component`` (from the vehicle's system but not its autopilot, component 1), ``mavlink1`` (a MAVLink 1
    frame, unless ``accept_mavlink1``), ``unsigned`` and ``bad_signature`` (with ``signing_key``: an unsigned frame,
    or one signed with another key or an old timestamp), ``other_endpoint`` (on UDP, a datagram from another address
    than the vehicle's endpoint) and ``before_heartbeat`` (on UDP, the vehicle's frames before its first HEARTBEAT
    told us its endpoint).
    """

    def __init__(self, connection: str, vehicle: int, source_system: int = BRIDGE_SYSTEM_ID,
                 source_component: int = BRIDGE_COMPONENT_ID, signing_key: bytes | None = None,
                 accept_mavlink1: bool = False, read_messages=None) -> None:  # fmt: skip
        self.connection = connection
        self.vehicle = vehicle
        try:
            self._link = mavutil.mavlink_connection(
                connection, source_system=source_system, source_component=source_component, robust_parsing=True
            )
        except (OSError, ValueError, ImportError) as exc:
            if getattr(exc, "errno", None) == errno.EADDRNOTAVAIL:
                raise SwarmnavError(f"cannot open MAVLink connection {connection!r}: no interface of this host has that "
                                    "address (--mavlink-bind 0.0.0.0 listens on every interface)") from None  # fmt: skip
            raise SwarmnavError(f"cannot open MAVLink connection {connection!r} ({exc}); is another bridge on it?") from None
        self._udp = isinstance(self._link, mavutil.mavudp)
        self._udp_server = self._udp and self._link.udp_server
        # Our own codec (PX4's dialect, robust parsing) for both directions, independent of whatever
        # dialect mavutil was set to globally by other code in this process.
        self.codec = codec_class(dialect.MAVLink)(self, srcSystem=source_system, srcComponent=source_component)
        self.codec.robust_parsing = True
        self.signed = signing_key is not None
        if self.signed:
            enable_signing(self.codec, signing_key, BRIDGE_SIGNING_LINK_ID)
        self.accept_mavlink1 = accept_mavlink1
        # message ids skipped unparsed (see the module docstring): the dialect's, less the ones read
        self._skipped_ids = frozenset() if read_messages is None else frozenset(dialect.mavlink_map) - set(read_messages)
        self.peer: tuple | None = None  # where frames to the vehicle go (UDP)
        self.endpoint: tuple | None = None  # UDP: the vehicle's address, from its first HEARTBEAT; then locked
        if self._udp:
            try:
                self._link.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RECEIVE_BUFFER_BYTES)
            except OSError:
                pass
            if not self._udp_server:
                self.peer = self._link.destination_addr
        self.bad_data = 0
        self.wrong_system = 0
        self.other_component = 0
        self.mavlink1 = 0
        self.unsigned = 0
        self.bad_signature = 0
        self.other_endpoint = 0
        self.before_heartbeat = 0
        self.frames_sent = 0

    # -- receiving -----------------------------------------------------------------------------
    def fileno(self) -> int:
        return self._link.fd

    @property
    def local_address(self) -> tuple | None:
        """The bound (host, port) of a UDP link: useful when it was opened on port 0."""
        return self._link.port.getsockname() if self._udp else None

    def receive(self, max_datagrams: int = 256) -> list:
        """Messages from the vehicle waiting now, oldest first; never blocks."""
        accepted: list = []
        if not self._udp:  # a byte stream (serial, TCP): call only when select() said readable
            try:
                data = self._link.recv(4096)
            except OSError as exc:
                raise SwarmnavError(f"MAVLink connection {self.connection!r} failed: {exc}") from None
            if not data:  # readable but empty: the other end closed the connection
                raise SwarmnavError(f"MAVLink connection {self.connection!r} was closed by the other end")
            self._parse(bytes(data), accepted, None)
            return accepted
        for _ in range(max_datagrams):
            try:
                data, address = self._link.port.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ECONNREFUSED after a send to a closed port, and the like
                break
            if self.endpoint is not None and address != self.endpoint:
                self.other_endpoint += 1  # not the vehicle: not even parsed, so nothing of it can reach any state
                continue
            self._parse_datagram(data, accepted, address)
        return accepted

    def _parse_datagram(self, data: bytes, accepted: list, address) -> None:
        start, end, skipped = 0, len(data), self._skipped_ids
        while skipped and start + _V2_HEADER_BYTES <= end and data[start] == _V2_MAGIC:
            size = _V2_HEADER_BYTES + data[start + 1] + _V2_CRC_BYTES + (_V2_SIGNATURE_BYTES if data[start + 2] & 1 else 0)
            if start + size > end:
                break  # truncated: pymavlink's parser says so below
            if data[start + 7] | data[start + 8] << 8 | data[start + 9] << 16 not in skipped:
                self._parse_chunk(data[start : start + size], accepted, address)
            start += size
        if start < end:
            self._parse_chunk(data[start:] if start else data, accepted, address)

    def _parse_chunk(self, data: bytes, accepted: list, address) -> None:
        # Each chunk parses from a clean state: a truncated frame cannot swallow the next datagram's.
        self._reset_parser()
        self._parse(data, accepted, address)
        if self.codec.buf_len() > 0:  # the chunk ended inside a frame: truncated or a lying length
            self.bad_data += 1

    def _reset_parser(self) -> None:
        self.codec.buf = bytearray()
        self.codec.buf_index = 0
        self.codec.expected_length = dialect.HEADER_LEN_V1 + 2

    def _parse(self, data: bytes, accepted: list, address) -> None:
        chunk = data
        for _ in range(len(data) + 1):  # every message consumes at least one byte
            try:
                message = parse_frame(self.codec, chunk)
            except Exception:  # robust parsing turns MAVError into bad data; this is for anything else
                message = dialect.MAVLink_bad_data(b"", "undecodable")
            chunk = b""
            if message is None:
                return
            refused = refusal(message)
            if refused == "mavlink1":
                self.mavlink1 += 1
            elif refused == "unsigned":
                self.unsigned += 1
            elif refused == "signature":
                self.bad_signature += 1
            elif isinstance(message, dialect.MAVLink_bad_data | dialect.MAVLink_unknown):
                self.bad_data += 1
            elif is_mavlink1(message) and not self.accept_mavlink1:
                self.mavlink1 += 1
            elif message.get_srcSystem() != self.vehicle:
                self.wrong_system += 1
            elif message.get_srcComponent() != AUTOPILOT_COMPONENT_ID:
                self.other_component += 1  # a camera, gimbal or companion of the vehicle: not the autopilot's word
            elif self._udp and self.endpoint is None and not _is_autopilot_heartbeat(message):
                self.before_heartbeat += 1  # from an address that has not shown itself to be the vehicle's
            elif self.signed and not message.get_signed():
                self.unsigned += 1  # PX4's whitelist of unsigned messages: none of them is the bridge's business
            else:
                if self._udp and self.endpoint is None:
                    self.endpoint = address
                    if self._udp_server:
                        self.peer = address
                accepted.append(message)

    # -- sending ------------------------------------------------------------------------------
    @property
    def locked(self) -> bool:
        """UDP: the vehicle's endpoint is known (from its first HEARTBEAT); other links: always."""
        return self.endpoint is not None or not self._udp

    @property
    def can_send(self) -> bool:
        """False on a udpin link until the vehicle's first valid frame told us where it is."""
        return self.peer is not None or not self._udp

    def send(self, message) -> bool:
        """Send one message to the vehicle; False when there is nowhere to send it yet."""
        if not self.can_send:
            return False
        self.codec.send(message)
        return True

    def write(self, buf: bytes) -> None:  # the codec's file interface
        try:
            if self._udp:
                self._link.port.sendto(buf, self.peer)
            else:
                self._link.write(buf)
            self.frames_sent += 1
        except OSError:
            pass  # the vehicle is not there (yet): heartbeat loss tells the user, not a crash

    def close(self) -> None:
        try:
            self._link.close()
        except OSError:
            pass


def _is_autopilot_heartbeat(message) -> bool:
    """A HEARTBEAT that an autopilot sends (not one of a ground station or companion sharing its ids)."""
    return (message.get_type() == "HEARTBEAT" and message.type != dialect.MAV_TYPE_GCS
            and message.autopilot != dialect.MAV_AUTOPILOT_INVALID)  # fmt: skip
