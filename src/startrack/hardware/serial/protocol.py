"""The startrack serial camera protocol: packet framing and command codes.

Every packet, in both directions, is::

    offset  size  field
    0       2     magic 0xA5 0x5A
    2       1     kind: 0x51 REQUEST, 0x06 ACK, 0x15 NAK
    3       1     command code (the request's code, echoed in ACK/NAK)
    4       2     sequence number, uint16 little-endian
    6       4     payload length N, uint32 little-endian (<= MAX_PAYLOAD_BYTES)
    10      4     header CRC-32 of bytes 2..9
    14      N     payload
    14+N    4     body CRC-32 of bytes 2..9 followed by the payload

Both CRCs are the CRC-32 of ISO-HDLC / zlib (reflected polynomial
0xEDB88320, initial value and final XOR 0xFFFFFFFF) stored little-endian; the
body CRC is the running CRC continued from the header CRC, i.e.
``zlib.crc32(payload, header_crc)``.  The separate header CRC lets a receiver
trust the length before it waits for the payload, so a corrupted length never
stalls the link, and lets it re-synchronise after garbage by scanning for the
magic.  Payload layouts are in :mod:`startrack.hardware.serial.payloads`, pixel
formats in :mod:`startrack.hardware.serial.pixels`.  Full specification:
``docs/serial-protocol.md``.
"""

from __future__ import annotations

import enum
import struct
import zlib
from dataclasses import dataclass

from startrack.errors import ProtocolError

__all__ = [
    "ANY_SEQ",
    "HEADER_BYTES",
    "MAGIC",
    "MAX_PAYLOAD_BYTES",
    "OVERHEAD_BYTES",
    "PROTOCOL_VERSION",
    "READ_OVERHEAD_BYTES",
    "RETRYABLE_NAKS",
    "SUPPORTED_VERSIONS",
    "BadPacket",
    "Command",
    "Decoder",
    "Kind",
    "NakCode",
    "Packet",
    "encode_packet",
]

# The version this code speaks; hosts also talk to version-1 cameras (one
# request in flight, no TRIGGER or SET_WINDOWS).
PROTOCOL_VERSION = 2
SUPPORTED_VERSIONS = (1, 2)
MAGIC = b"\xa5\x5a"
_HEAD = struct.Struct("<BBHI")  # kind, command, seq, length (bytes 2..9)
_U32 = struct.Struct("<I")
HEADER_BYTES = 2 + _HEAD.size + 4  # 14
OVERHEAD_BYTES = HEADER_BYTES + 4  # 18: header + body CRC
READ_OVERHEAD_BYTES = OVERHEAD_BYTES + 4  # a READ answer also carries its offset
# Largest payload a receiver accepts; a header announcing more is treated as
# garbage (it can only be a corrupted header that slipped past its CRC).
MAX_PAYLOAD_BYTES = 1 << 20
# Sequence number of a NAK that answers bytes whose header was unreadable.
ANY_SEQ = 0xFFFF


class Kind(enum.IntEnum):
    """Packet kinds (byte 2)."""

    REQUEST = 0x51
    ACK = 0x06
    NAK = 0x15


class Command(enum.IntEnum):
    """Command codes (byte 3)."""

    PING = 0x01
    GET_INFO = 0x02
    SET_EXPOSURE = 0x10
    SET_GAIN = 0x11
    SET_ROI = 0x12
    SET_PIXEL_FORMAT = 0x13
    SET_WINDOWS = 0x14
    CAPTURE = 0x20
    READ = 0x21
    GET_CENTROIDS = 0x22
    TRIGGER = 0x23


class NakCode(enum.IntEnum):
    """Error codes, the first payload byte of a NAK."""

    BAD_CRC = 0x01
    TRUNCATED = 0x02
    FRAMING = 0x03
    UNKNOWN_COMMAND = 0x04
    BAD_LENGTH = 0x05
    BAD_ARGUMENT = 0x06
    NO_FRAME = 0x07
    BUSY = 0x08
    UNSUPPORTED = 0x09
    INTERNAL = 0x0A


# NAKs after which the host resends the same request (same sequence number).
RETRYABLE_NAKS = frozenset({NakCode.BAD_CRC, NakCode.TRUNCATED, NakCode.FRAMING, NakCode.BUSY})


@dataclass(frozen=True, slots=True)
class Packet:
    """A packet whose header and body CRCs both verified."""

    kind: int
    command: int
    seq: int
    payload: bytes


@dataclass(frozen=True, slots=True)
class BadPacket:
    """A packet whose header verified but whose body did not (or never completed).

    ``reason`` is ``"crc"`` (body CRC mismatch) or ``"truncated"`` (the line
    went quiet before the announced length arrived).
    """

    kind: int
    command: int
    seq: int
    reason: str


def encode_packet(kind: int, command: int, seq: int, payload: bytes = b"") -> bytes:
    """One packet's bytes.

    Parameters
    ----------
    kind, command : int
        :class:`Kind` and :class:`Command` codes.
    seq : int
        Sequence number, 0..65535.
    payload : bytes
        At most :data:`MAX_PAYLOAD_BYTES`.
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(
            f"payload of {len(payload)} bytes exceeds the maximum {MAX_PAYLOAD_BYTES}"
        )
    head = _HEAD.pack(kind, command, seq & 0xFFFF, len(payload))
    header_crc = zlib.crc32(head)
    body_crc = zlib.crc32(payload, header_crc)
    return b"".join((MAGIC, head, _U32.pack(header_crc), payload, _U32.pack(body_crc)))


class Decoder:
    """Incremental packet decoder that re-synchronises after garbage.

    Feed it bytes as they arrive; it returns the complete :class:`Packet` and
    :class:`BadPacket` events found so far and keeps any incomplete tail.
    Bytes that cannot start a packet (no magic, or a header whose CRC fails)
    are skipped one at a time and counted in :attr:`garbage_bytes`.  A body
    CRC failure skips only the magic, so a valid packet hidden inside the
    bad one's announced span is still found.

    Parameters
    ----------
    max_payload_bytes : int
        Headers announcing a longer payload are treated as garbage.
    """

    def __init__(self, *, max_payload_bytes: int = MAX_PAYLOAD_BYTES) -> None:
        self._buf = bytearray()
        self._max = int(max_payload_bytes)
        self.garbage_bytes = 0
        self.bad_packets = 0
        self.packets = 0

    @property
    def pending(self) -> int:
        """Number of buffered bytes not yet part of a decoded packet."""
        return len(self._buf)

    def wanted(self) -> int:
        """Bytes still needed to complete the packet at the start of the buffer (>= 1)."""
        buf = self._buf
        n = len(buf)
        if n < HEADER_BYTES or buf[:2] != MAGIC:
            return max(1, HEADER_BYTES - n)
        header = self._header_at(0)
        if header is None:
            return 1
        return max(1, HEADER_BYTES + header[3] + 4 - n)

    def _header_at(self, pos: int) -> tuple[int, int, int, int, int] | None:
        buf = self._buf
        kind, command, seq, length = _HEAD.unpack_from(buf, pos + 2)
        (header_crc,) = _U32.unpack_from(buf, pos + 10)
        if length > self._max or zlib.crc32(bytes(buf[pos + 2 : pos + 10])) != header_crc:
            return None
        return kind, command, seq, length, header_crc

    def feed(self, data: bytes) -> list[Packet | BadPacket]:
        """Add received bytes; return the events they complete."""
        if data:
            self._buf += data
        return self._parse()

    def _parse(self) -> list[Packet | BadPacket]:
        out: list[Packet | BadPacket] = []
        buf = self._buf
        n = len(buf)
        pos = 0
        while True:
            i = buf.find(MAGIC, pos)
            if i < 0:
                # A trailing first magic byte may start the next packet.
                keep = 1 if n > pos and buf[n - 1] == MAGIC[0] else 0
                self.garbage_bytes += n - pos - keep
                pos = n - keep
                break
            self.garbage_bytes += i - pos
            pos = i
            if n - pos < HEADER_BYTES:
                break
            header = self._header_at(pos)
            if header is None:
                pos += 1
                self.garbage_bytes += 1
                continue
            kind, command, seq, length, header_crc = header
            end = pos + HEADER_BYTES + length + 4
            if end > n:
                break
            # CRC the payload in place (a memoryview, released at once so the
            # buffer can be resized) and copy it only when it is good.
            with memoryview(buf) as view:
                good = zlib.crc32(view[pos + HEADER_BYTES : end - 4], header_crc)
            if good == _U32.unpack_from(buf, end - 4)[0]:
                out.append(Packet(kind, command, seq, bytes(buf[pos + HEADER_BYTES : end - 4])))
                self.packets += 1
                pos = end
            else:
                out.append(BadPacket(kind, command, seq, "crc"))
                self.bad_packets += 1
                self.garbage_bytes += 1
                pos += 1
        if pos:
            del buf[:pos]
        return out

    def expire(self) -> list[Packet | BadPacket]:
        """The line went quiet: give up on the incomplete tail.

        A pending packet with a valid header is reported as a ``"truncated"``
        :class:`BadPacket`; complete packets found behind it are returned too;
        everything else is discarded as garbage.
        """
        out: list[Packet | BadPacket] = []
        buf = self._buf
        while buf:
            if len(buf) >= HEADER_BYTES and buf[:2] == MAGIC:
                header = self._header_at(0)
                if header is not None:
                    out.append(BadPacket(header[0], header[1], header[2], "truncated"))
                    self.bad_packets += 1
            self.garbage_bytes += 1
            del buf[:1]
            out.extend(self._parse())
        return out

    def reset(self) -> None:
        """Discard buffered bytes (after a reconnect)."""
        self._buf.clear()
