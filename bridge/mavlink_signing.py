"""MAVLink 2 signing of one link with pymavlink's own signing, for both ends of the wire (the bridge and the vehicles).

The MAVLink signing spec: each signed frame carries a link id, a 48-bit timestamp (10 us units since 2015-01-01 UTC)
and the first 6 bytes of SHA-256(secret key + frame). A receiver keeps the last timestamp of every stream, a
(link id, system id, component id), and accepts a frame only if its timestamp is later; a stream it has not seen is
accepted only if its timestamp is at most one minute behind the receiver's own. pymavlink's `MAVLink.signing`
(`secret_key`, `link_id`, `timestamp`, `sign_outgoing`, `allow_unsigned_callback`, `stream_timestamps`) does all of
that; this module only sets it up as PX4 does (bridge/px4.py: PX4's unsigned whitelist and link id) and fixes two
things around it, without touching the cryptography:

- pymavlink advances its outgoing timestamp by one per frame sent, so a link that sends 100 frames a second falls a
  minute behind the wall clock within hours, and a peer that restarts then refuses it as a stale new stream. The
  spec asks for the current time (or the last one + 1): `codec_class` keeps the timestamp at least the current time.
- pymavlink records a frame's timestamp for its stream before it checks the frame's HMAC, so one forged frame with a
  future timestamp would lock the genuine sender's stream out. MAVLink's C library (what PX4 runs) checks the HMAC
  first. `parse_frame` puts the stream timestamps back as they were when a frame's signature fails.
"""

from __future__ import annotations

import functools
import hashlib
import struct
import sys
import time

from swarmnav.bridge import px4
from swarmnav.runtime.errors import SwarmnavError

SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01 00:00:00 UTC
SIGNING_TICKS_PER_S = 100_000  # 10 us units
SECRET_KEY_BYTES = 32
REPLAY_WINDOW_TICKS = 60 * SIGNING_TICKS_PER_S  # a new stream may be this far behind the receiver's clock
_PROTOCOL_MARKER_V1 = 0xFE
_IFLAG_SIGNED = 0x01
_SIGNATURE_REFUSED = "Invalid signature"  # pymavlink's BAD_DATA reason for a frame its signing refused


def timestamp_now() -> int:
    """The signing clock now: 10 us units since 2015-01-01 UTC."""
    return max(0, int((time.time() - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S))


def accepts_unsigned(mav, msg_id: int) -> bool:
    """pymavlink's allow_unsigned_callback: PX4's whitelist of messages accepted unsigned on a signed link."""
    return msg_id in px4.SIGNING_ACCEPTED_UNSIGNED


def enable_signing(mav, secret_key: bytes, link_id: int) -> None:
    """Sign what ``mav`` sends and refuse unsigned frames (but PX4's whitelist), as `mavutil.setup_signing` sets up a
    connection: pymavlink's signing fields of a bare `MAVLink` object."""
    if not isinstance(secret_key, bytes | bytearray) or len(secret_key) != SECRET_KEY_BYTES:
        raise SwarmnavError(f"a MAVLink signing key is {SECRET_KEY_BYTES} bytes")
    if not 0 <= link_id <= 255:
        raise SwarmnavError(f"MAVLink signing link id {link_id}: use 0 to 255")
    signing = mav.signing
    signing.secret_key = bytes(secret_key)
    signing.link_id = link_id
    signing.timestamp = timestamp_now()
    signing.sign_outgoing = True
    signing.allow_unsigned_callback = accepts_unsigned


def _payload_only(mav, crc_extra: int, payload: bytes, force_mavlink1: bool = False) -> bytes:
    return payload


@functools.cache
def codec_class(mavlink_class: type) -> type:
    """A subclass of a pymavlink dialect's `MAVLink` whose signed frames carry at least the current time.

    Its MAVLink 2 frames are pymavlink's byte for byte (tests/test_security.py), framed here in one pass: pymavlink's
    generic framing (a header object, a CRC object, the wire version parsed from a string, a bytearray grown five
    times) cost 20 us a message, most of what 50 simulated vehicles spent sending (docs/VEHICLES.md, Speed)."""
    dialect = sys.modules[mavlink_class.__module__]
    header_class, crc16 = dialect.MAVLink_header, getattr(dialect, "mcrf4xx", None)
    fast = float(dialect.WIRE_PROTOCOL_VERSION) == 2.0 and crc16 is not None
    header_v2 = struct.Struct("<BBBBBBBHB")
    signature_prefix = struct.Struct("<BQ")
    crc_bytes = struct.Struct("<H")
    signed_flag = dialect.MAVLINK_IFLAG_SIGNED

    class ClockedMAVLink(mavlink_class):
        def send(self, mavmsg, force_mavlink1: bool = False) -> None:
            signing = self.signing
            if signing.sign_outgoing:
                signing.timestamp = max(signing.timestamp, timestamp_now())
            if force_mavlink1 or not fast or self.send_callback is not None:
                super().send(mavmsg, force_mavlink1=force_mavlink1)
                return
            buf = self._frame(mavmsg)
            self.file.write(buf)
            self.seq = (self.seq + 1) % 256
            self.total_packets_sent += 1
            self.total_bytes_sent += len(buf)

        def _frame(self, mavmsg) -> bytes:
            """What pymavlink's MAVLink_message._pack makes of the message (MAVLink 2), and the state it leaves."""
            mavmsg._pack = _payload_only  # the message's own pack() lays out its payload and hands it over
            try:
                payload = mavmsg.pack(self)
            finally:
                del mavmsg._pack
            payload = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2 drops trailing zeros, keeping one byte
            signing = self.signing
            signed = signing.sign_outgoing
            msg_id = mavmsg._header.msgId
            header = header_v2.pack(253, len(payload), signed_flag if signed else 0, 0, self.seq, self.srcSystem,
                                    self.srcComponent, msg_id & 0xFFFF, msg_id >> 16)  # fmt: skip
            crc = crc16(header[1:] + payload + bytes((mavmsg.crc_extra,)), 0xFFFF)
            buf = header + payload + crc_bytes.pack(crc)
            if signed:
                buf += signature_prefix.pack(signing.link_id, signing.timestamp)[:7]
                buf += hashlib.sha256(signing.secret_key + buf).digest()[:6]
                signing.timestamp += 1
            mavmsg._header = header_class(msg_id, signed_flag if signed else 0, 0, len(payload), self.seq, self.srcSystem,
                                          self.srcComponent)  # fmt: skip
            mavmsg._payload, mavmsg._crc, mavmsg._msgbuf = payload, crc, bytearray(buf)
            return buf

    ClockedMAVLink.__name__ = ClockedMAVLink.__qualname__ = f"Clocked{mavlink_class.__name__}"
    return ClockedMAVLink


def parse_frame(mav, data: bytes):
    """``mav.parse_char(data)``; when the frame it returns failed its signature, the stream timestamps are left as they
    were before it (the C library's order: a forged frame changes nothing)."""
    signing = mav.signing
    if signing.secret_key is None:
        return mav.parse_char(data)
    before = dict(signing.stream_timestamps)
    message = mav.parse_char(data)
    if message is not None and refusal(message) is not None:
        signing.stream_timestamps.clear()
        signing.stream_timestamps.update(before)
    return message


def refusal(message) -> str | None:
    """Why signing refused a frame that came out as BAD_DATA: ``"mavlink1"`` (MAVLink 1 cannot be signed),
    ``"unsigned"`` or ``"signature"`` (signed, but with another key or a timestamp already seen); None otherwise."""
    if getattr(message, "reason", None) != _SIGNATURE_REFUSED:
        return None
    data = bytes(message.data)
    if data[:1] == bytes([_PROTOCOL_MARKER_V1]):
        return "mavlink1"
    return "signature" if len(data) > 2 and data[2] & _IFLAG_SIGNED else "unsigned"


def is_mavlink1(message) -> bool:
    """A decoded message that came in a MAVLink 1 frame."""
    buf = message.get_msgbuf()
    return bool(buf) and buf[0] == _PROTOCOL_MARKER_V1
