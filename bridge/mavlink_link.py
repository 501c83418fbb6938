"""One vehicle's MAVLink link: the pymavlink connection, datagram-framed parsing, system-id filtering.

UDP is parsed one datagram at a time: each datagram is a fresh start for the parser, so a
truncated or lying frame (a wrong length field) cannot swallow the valid frame that comes in
the next datagram, which a byte-stream parser would do. Only frames from the expected system
id and its autopilot component (1) get through; on ``udpin`` links replies go to the address the vehicle's last valid frame
came from, never to whoever else sent us a datagram (pymavlink's own udpin writes to every
address it ever heard from).
"""

from __future__ import annotations

import os
import socket

os.environ["MAVLINK20"] = "1"  # before pymavlink reads it: the bridge speaks MAVLink 2 only

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import development as dialect  # noqa: E402  (PX4's dialect: common + CURRENT_MODE etc.)

from swarmnav.bridge import px4  # noqa: E402
from swarmnav.runtime.errors import SwarmnavError  # noqa: E402

PX4_SITL_FIRST_PORT = px4.SITL_OFFBOARD_PORT_BASE  # vehicle with system id i sends to 14540 + i - 1
# The bridge's own MAVLink identity: 245 is the GCS-range system id MAVSDK uses for itself (QGroundControl
# is 255/190, which MAVSDK drops, and which we would clash with when QGC watches the same vehicle); the
# component is MAV_COMP_ID_ONBOARD_COMPUTER, not MAVSDK's 190, so a MAVSDK GCS alongside keeps its own ACKs.
BRIDGE_SYSTEM_ID = 245
BRIDGE_COMPONENT_ID = dialect.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_COMPONENT_ID = px4.AUTOPILOT_COMPONENT_ID  # 1, MAV_COMP_ID_AUTOPILOT1
_MAX_DATAGRAM = 65535
_RECEIVE_BUFFER_BYTES = 1 << 20  # best effort: absorbs bursts while the loop is busy


def default_connection(vehicle: int) -> str:
    """PX4 SITL: the vehicle with system id ``vehicle`` (1-based) sends to UDP port 14540 + vehicle - 1."""
    return f"udpin:0.0.0.0:{PX4_SITL_FIRST_PORT + vehicle - 1}"


def to_pymavlink_connection(connection: str | None, vehicle: int) -> str:
    """The pymavlink form of a connection string; accepts MAVSDK-style URLs (``udpin://host:port``) too.

    ``udpin://`` and ``udp://`` listen (an empty host means 0.0.0.0), ``udpout://`` sends to host:port,
    ``tcp://`` connects, ``serial:///dev/ttyACM0:57600`` opens a serial port.
    Anything without ``://`` is taken to be pymavlink syntax already (``udpin:0.0.0.0:14540``).
    """
    if connection is None:
        return default_connection(vehicle)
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
        host = "0.0.0.0"
    return f"{prefixes[scheme]}:{host}:{port}"


class VehicleLink:
    """The MAVLink link to one vehicle (system id ``vehicle``), speaking as system 245, component 191.

    ``receive()`` drains what is waiting without blocking and returns the decoded messages from the
    vehicle's autopilot; everything else is counted in ``bad_data`` (undecodable: bad CRC, bad length,
    truncated, unknown message id, garbage), ``wrong_system`` (a valid frame from another system id) or
    ``other_component`` (from the vehicle's system but not its autopilot, component 1).
    """

    def __init__(self, connection: str, vehicle: int, source_system: int = BRIDGE_SYSTEM_ID,
                 source_component: int = BRIDGE_COMPONENT_ID) -> None:  # fmt: skip
        self.connection = connection
        self.vehicle = vehicle
        try:
            self._link = mavutil.mavlink_connection(
                connection, source_system=source_system, source_component=source_component, robust_parsing=True
            )
        except (OSError, ValueError, ImportError) as exc:
            raise SwarmnavError(f"cannot open MAVLink connection {connection!r} ({exc}); is another bridge on it?") from None
        self._udp = isinstance(self._link, mavutil.mavudp)
        self._udp_server = self._udp and self._link.udp_server
        # Our own codec (PX4's dialect, robust parsing) for both directions, independent of whatever
        # dialect mavutil was set to globally by other code in this process.
        self.codec = dialect.MAVLink(self, srcSystem=source_system, srcComponent=source_component)
        self.codec.robust_parsing = True
        self.peer: tuple | None = None  # where frames to the vehicle go (UDP)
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
            self._reset_parser()
            self._parse(data, accepted, address)
            if self.codec.buf_len() > 0:  # the datagram ended inside a frame: truncated or a lying length
                self.bad_data += 1
        return accepted

    def _reset_parser(self) -> None:
        self.codec.buf = bytearray()
        self.codec.buf_index = 0
        self.codec.expected_length = dialect.HEADER_LEN_V1 + 2

    def _parse(self, data: bytes, accepted: list, address) -> None:
        chunk = data
        for _ in range(len(data) + 1):  # every message consumes at least one byte
            try:
                message = self.codec.parse_char(chunk)
            except Exception:  # robust parsing turns MAVError into bad data; this is for anything else
                message = dialect.MAVLink_bad_data(b"", "undecodable")
            chunk = b""
            if message is None:
                return
            if isinstance(message, dialect.MAVLink_bad_data | dialect.MAVLink_unknown):
                self.bad_data += 1
            elif message.get_srcSystem() != self.vehicle:
                self.wrong_system += 1
            elif message.get_srcComponent() != AUTOPILOT_COMPONENT_ID:
                self.other_component += 1  # a camera, gimbal or companion of the vehicle: not the autopilot's word
            else:
                if self._udp_server and address is not None:
                    self.peer = address
                accepted.append(message)

    # -- sending ------------------------------------------------------------------------------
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
