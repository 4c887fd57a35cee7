"""The startrack serial camera protocol: packet framing, commands and payloads.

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
magic.  Full specification: ``docs/serial-protocol.md``.
"""

from __future__ import annotations

import enum
import struct
import zlib
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from startrack.errors import ProtocolError

__all__ = [
    "ANY_SEQ",
    "CENTROIDS_HEAD_STRUCT",
    "CENTROID_STRUCT",
    "HEADER_BYTES",
    "MAGIC",
    "MAX_PAYLOAD_BYTES",
    "OVERHEAD_BYTES",
    "PIXEL_FORMATS",
    "PROTOCOL_VERSION",
    "READ_STRUCT",
    "RETRYABLE_NAKS",
    "ROI_STRUCT",
    "U16_STRUCT",
    "U32_STRUCT",
    "BadPacket",
    "CameraInfo",
    "Command",
    "Decoder",
    "FrameHeader",
    "Kind",
    "NakCode",
    "Packet",
    "encode_packet",
    "pack_pixels",
    "packed_size",
    "unpack_pixels",
]

PROTOCOL_VERSION = 1
MAGIC = b"\xa5\x5a"
_HEAD = struct.Struct("<BBHI")  # kind, command, seq, length (bytes 2..9)
_U32 = struct.Struct("<I")
HEADER_BYTES = 2 + _HEAD.size + 4  # 14
OVERHEAD_BYTES = HEADER_BYTES + 4  # 18: header + body CRC
# Largest payload a receiver accepts; a header announcing more is treated as
# garbage (it can only be a corrupted header that slipped past its CRC).
MAX_PAYLOAD_BYTES = 1 << 20
# Fixed payload layouts (all little-endian); see docs/serial-protocol.md.
U16_STRUCT = struct.Struct("<H")  # GET_CENTROIDS request: max count (0 = all)
U32_STRUCT = _U32  # SET_EXPOSURE (us), SET_GAIN (gain * 1000), READ answer's offset
ROI_STRUCT = struct.Struct("<HHHH")  # SET_ROI: x_px, y_px, width_px, height_px
READ_STRUCT = struct.Struct("<II")  # READ request: offset, length (bytes)
CENTROIDS_HEAD_STRUCT = struct.Struct("<IH")  # GET_CENTROIDS answer: frame_id, count
CENTROID_STRUCT = struct.Struct("<ffff")  # per centroid: x_px, y_px, flux_adu, peak_adu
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
    CAPTURE = 0x20
    READ = 0x21
    GET_CENTROIDS = 0x22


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

# Pixel formats on the wire: bits per pixel -> name.
PIXEL_FORMATS = {8: "mono8", 12: "mono12p", 16: "mono16"}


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


# --------------------------------------------------------------------------- pixels


def packed_size(n_pixels: int, bits: int) -> int:
    """Bytes that ``n_pixels`` occupy on the wire in the ``bits`` format."""
    if bits == 8:
        return n_pixels
    if bits == 16:
        return 2 * n_pixels
    if bits == 12:
        return 3 * ((n_pixels + 1) // 2)
    raise ProtocolError(f"unsupported pixel format {bits}-bit; allowed: 8, 12 (packed), 16")


def pack_pixels(image: NDArray, bits: int) -> bytes:
    """Pixels in row-major order in the wire format.

    ``8``: one byte per pixel.  ``16``: uint16 little-endian.  ``12``: GenICam
    ``Mono12p`` (LSB-first bit stream): pixels ``a, b`` occupy three bytes
    ``a[7:0]``, ``a[11:8] | b[3:0] << 4``, ``b[11:4]``; an odd count is padded
    with a zero pixel.  Values must fit in ``bits``.
    """
    flat = np.ascontiguousarray(image).reshape(-1)
    if flat.size and (int(flat.min()) < 0 or int(flat.max()) >= 1 << bits):
        raise ProtocolError(f"pixel values outside [0, {(1 << bits) - 1}] for {bits}-bit")
    if bits == 8:
        return flat.astype(np.uint8).tobytes()
    if bits == 16:
        return flat.astype("<u2").tobytes()
    if bits == 12:
        if flat.size % 2:
            flat = np.append(flat, 0)
        pairs = flat.reshape(-1, 2)
        # Two pixels as one little-endian word a | b << 12; its low three bytes.
        words = pairs[:, 0].astype("<u4")
        high = pairs[:, 1].astype("<u4")
        high <<= 12
        words |= high
        return words.view(np.uint8).reshape(-1, 4)[:, :3].tobytes()
    packed_size(0, bits)  # raises the error naming the allowed formats
    raise AssertionError  # pragma: no cover


def unpack_pixels(data: bytes, bits: int, width_px: int, height_px: int) -> NDArray:
    """Inverse of :func:`pack_pixels`: a ``(height_px, width_px)`` uint8/uint16 array."""
    n = int(width_px) * int(height_px)
    expected = packed_size(n, bits)
    if len(data) != expected:
        raise ProtocolError(
            f"{bits}-bit {width_px}x{height_px} image needs {expected} bytes, got {len(data)}"
        )
    if bits == 8:
        return np.frombuffer(data, dtype=np.uint8).reshape(height_px, width_px).copy()
    if bits == 16:
        arr = np.frombuffer(data, dtype="<u2").astype(np.uint16)
        return arr.reshape(height_px, width_px)
    raw = np.frombuffer(data, dtype=np.uint8).reshape(-1, 3).astype(np.uint16)
    out = np.empty(raw.shape[0] * 2, dtype=np.uint16)
    out[0::2] = raw[:, 0] | ((raw[:, 1] & 0x0F) << 8)
    out[1::2] = (raw[:, 1] >> 4) | (raw[:, 2] << 4)
    return out[:n].reshape(height_px, width_px)


# --------------------------------------------------------------------------- payloads


_INFO = struct.Struct("<BHHBBII")


@dataclass(frozen=True, kw_only=True)
class CameraInfo:
    """GET_INFO answer.

    Attributes
    ----------
    protocol_version : int
    sensor_width_px, sensor_height_px : int
        Full sensor size.
    bit_depth : int
        Native ADC bits (8..16).
    pixel_formats : tuple of int
        Wire formats the camera serves (subset of 8, 12, 16).
    max_payload_bytes : int
        Longest READ payload it sends (data plus the 4-byte offset).
    pixel_pitch_um : float
        Pixel pitch (0 when unknown).
    firmware, model : str
    """

    protocol_version: int
    sensor_width_px: int
    sensor_height_px: int
    bit_depth: int
    pixel_formats: tuple[int, ...]
    max_payload_bytes: int
    pixel_pitch_um: float
    firmware: str
    model: str

    def to_bytes(self) -> bytes:
        mask = sum(1 << i for i, b in enumerate((8, 12, 16)) if b in self.pixel_formats)
        fw = self.firmware.encode()[:255]
        model = self.model.encode()[:255]
        fixed = _INFO.pack(
            self.protocol_version,
            self.sensor_width_px,
            self.sensor_height_px,
            self.bit_depth,
            mask,
            self.max_payload_bytes,
            round(self.pixel_pitch_um * 1000),
        )
        return fixed + bytes([len(fw)]) + fw + bytes([len(model)]) + model

    @classmethod
    def from_bytes(cls, data: bytes) -> CameraInfo:
        try:
            version, w, h, depth, mask, max_payload, pitch_nm = _INFO.unpack_from(data, 0)
            pos = _INFO.size
            n_fw = data[pos]
            fw = data[pos + 1 : pos + 1 + n_fw].decode("utf-8", "replace")
            pos += 1 + n_fw
            n_model = data[pos]
            model = data[pos + 1 : pos + 1 + n_model].decode("utf-8", "replace")
        except (struct.error, IndexError) as exc:
            raise ProtocolError(f"malformed GET_INFO answer ({len(data)} bytes)") from exc
        formats = tuple(b for i, b in enumerate((8, 12, 16)) if mask >> i & 1)
        return cls(
            protocol_version=version,
            sensor_width_px=w,
            sensor_height_px=h,
            bit_depth=depth,
            pixel_formats=formats,
            max_payload_bytes=max_payload,
            pixel_pitch_um=pitch_nm / 1000.0,
            firmware=fw,
            model=model,
        )


_FRAME = struct.Struct("<IQIIHHHHBxxxII")


@dataclass(frozen=True, kw_only=True)
class FrameHeader:
    """CAPTURE answer: what the camera's frame buffer now holds.

    Attributes
    ----------
    frame_id : int
        Increments by one per capture.
    timestamp_us : int
        Start of exposure, microseconds since 1970-01-01T00:00:00 UTC.
    exposure_us, gain_milli : int
        Exposure (microseconds) and analog gain times 1000.
    x_px, y_px, width_px, height_px : int
        Region of interest on the sensor (top-left corner, size).
    bits : int
        Wire pixel format (8, 12 packed, 16).
    n_bytes : int
        Length of the packed image that READ serves.
    image_crc32 : int
        CRC-32 of the packed image (end-to-end check).
    """

    frame_id: int
    timestamp_us: int
    exposure_us: int
    gain_milli: int
    x_px: int
    y_px: int
    width_px: int
    height_px: int
    bits: int
    n_bytes: int
    image_crc32: int

    def to_bytes(self) -> bytes:
        return _FRAME.pack(
            self.frame_id,
            self.timestamp_us,
            self.exposure_us,
            self.gain_milli,
            self.x_px,
            self.y_px,
            self.width_px,
            self.height_px,
            self.bits,
            self.n_bytes,
            self.image_crc32,
        )

    @classmethod
    def from_bytes(cls, data: bytes) -> FrameHeader:
        if len(data) != _FRAME.size:
            raise ProtocolError(
                f"malformed CAPTURE answer: {len(data)} bytes, expected {_FRAME.size}"
            )
        f = _FRAME.unpack(data)
        header = cls(
            frame_id=f[0],
            timestamp_us=f[1],
            exposure_us=f[2],
            gain_milli=f[3],
            x_px=f[4],
            y_px=f[5],
            width_px=f[6],
            height_px=f[7],
            bits=f[8],
            n_bytes=f[9],
            image_crc32=f[10],
        )
        if header.n_bytes != packed_size(header.width_px * header.height_px, header.bits):
            raise ProtocolError(
                f"CAPTURE answer announces {header.n_bytes} bytes for a {header.bits}-bit "
                f"{header.width_px}x{header.height_px} image"
            )
        return header
