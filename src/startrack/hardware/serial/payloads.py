"""Payload layouts of the serial protocol: INFO, FRAME header, windows, centroids.

Every layout is little-endian and fixed by ``docs/serial-protocol.md`` (section
4); this module is the one place that packs and unpacks them, for both the host
(:mod:`startrack.hardware.serial.camera`) and the emulated camera
(:mod:`startrack.hardware.serial.emulator`).  Decoders raise
:class:`~startrack.errors.ProtocolError` on any malformed payload, never
``struct.error`` or ``IndexError``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from startrack.errors import ProtocolError
from startrack.hardware.serial.pixels import packed_size

__all__ = [
    "CAP_CENTROIDS",
    "CAP_TRIGGER",
    "CAP_WINDOWS",
    "CENTROIDS_HEAD_STRUCT",
    "CENTROID_STRUCT",
    "FLAG_PLAYBACK",
    "FLAG_WINDOWS",
    "READ_STRUCT",
    "ROI_STRUCT",
    "U16_STRUCT",
    "U32_STRUCT",
    "U64_STRUCT",
    "WINDOWS_HEAD_STRUCT",
    "CameraInfo",
    "FrameHeader",
    "decode_centroids",
    "decode_windows",
    "encode_centroids",
    "encode_windows",
    "split_window_image",
    "window_corners",
]

U16_STRUCT = struct.Struct("<H")  # GET_CENTROIDS request: max count (0 = all)
U32_STRUCT = struct.Struct("<I")  # SET_EXPOSURE (us), SET_GAIN (gain * 1000), READ offset
U64_STRUCT = struct.Struct("<Q")  # TRIGGER answer: start of exposure, us since 1970
ROI_STRUCT = struct.Struct("<HHHH")  # SET_ROI: x_px, y_px, width_px, height_px
READ_STRUCT = struct.Struct("<II")  # READ request: offset, length (bytes)
CENTROIDS_HEAD_STRUCT = struct.Struct("<IH")  # GET_CENTROIDS answer: frame_id, count
CENTROID_STRUCT = struct.Struct("<ffff")  # per centroid: x_px, y_px, flux_adu, peak_adu
WINDOWS_HEAD_STRUCT = struct.Struct("<HHH")  # SET_WINDOWS: width_px, height_px, count
_XY_DTYPE = np.dtype("<u2")

# INFO capability bits (protocol version 2).
CAP_TRIGGER = 0x01  # TRIGGER: the next exposure runs while the last frame is read out
CAP_WINDOWS = 0x02  # SET_WINDOWS: windowed read-out
CAP_CENTROIDS = 0x04  # GET_CENTROIDS: on-board centroids
# FRAME header flags (byte 29).
FLAG_WINDOWS = 0x01  # the image is a window set (corner table, then the windows' pixels)
FLAG_PLAYBACK = 0x02  # recorded pixels: exposure and gain settings did not change them

_INFO = struct.Struct("<BHHBBII")
_INFO_V2 = struct.Struct("<HBH")  # max requests in flight, capabilities, max windows


def _text(data: bytes, pos: int, what: str) -> tuple[str, int]:
    if pos >= len(data):
        raise ProtocolError(f"malformed GET_INFO answer: {what} missing ({len(data)} bytes)")
    n = data[pos]
    if pos + 1 + n > len(data):
        raise ProtocolError(f"malformed GET_INFO answer: {what} longer than the payload")
    return data[pos + 1 : pos + 1 + n].decode("utf-8", "replace"), pos + 1 + n


@dataclass(frozen=True, kw_only=True)
class CameraInfo:
    """GET_INFO answer.

    Attributes
    ----------
    protocol_version : int
        1 or 2.
    sensor_width_px, sensor_height_px : int
        Full sensor size, px.
    bit_depth : int
        Native ADC bits (8..16).
    pixel_formats : tuple of int
        Wire formats the camera serves (subset of 8, 12, 16).
    max_payload_bytes : int
        Longest answer payload it sends (a READ chunk plus its 4-byte offset).
    pixel_pitch_um : float
        Pixel pitch, um (0 when unknown).
    firmware, model : str
    max_requests_in_flight : int
        Requests the camera accepts before answering the first (version 2;
        version 1 cameras take one at a time).
    capabilities : int
        ``CAP_*`` bits (version 2; version 1 cameras have GET_CENTROIDS only).
    max_windows : int
        Most windows one SET_WINDOWS may ask for (0: no windowed read-out).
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
    max_requests_in_flight: int = 1
    capabilities: int = CAP_CENTROIDS
    max_windows: int = 0

    def has(self, capability: int) -> bool:
        """Whether the camera announces a ``CAP_*`` capability."""
        return bool(self.capabilities & capability)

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
        out = fixed + bytes([len(fw)]) + fw + bytes([len(model)]) + model
        if self.protocol_version >= 2:
            out += _INFO_V2.pack(self.max_requests_in_flight, self.capabilities, self.max_windows)
        return out

    @classmethod
    def from_bytes(cls, data: bytes) -> CameraInfo:
        if len(data) < _INFO.size:
            raise ProtocolError(f"malformed GET_INFO answer ({len(data)} bytes)")
        version, w, h, depth, mask, max_payload, pitch_nm = _INFO.unpack_from(data, 0)
        fw, pos = _text(data, _INFO.size, "firmware")
        model, pos = _text(data, pos, "model")
        extra = {}
        if version >= 2:
            if len(data) < pos + _INFO_V2.size:
                raise ProtocolError("malformed GET_INFO answer: version 2 fields missing")
            in_flight, caps, max_windows = _INFO_V2.unpack_from(data, pos)
            extra = {
                "max_requests_in_flight": max(1, in_flight),
                "capabilities": caps,
                "max_windows": max_windows,
            }
        return cls(
            protocol_version=version,
            sensor_width_px=w,
            sensor_height_px=h,
            bit_depth=depth,
            pixel_formats=tuple(b for i, b in enumerate((8, 12, 16)) if mask >> i & 1),
            max_payload_bytes=max_payload,
            pixel_pitch_um=pitch_nm / 1000.0,
            firmware=fw,
            model=model,
            **extra,
        )


_FRAME = struct.Struct("<IQIIHHHHBBHII")
# The FRAME header's fields in wire order (docs/serial-protocol.md, section 4).
_FRAME_FIELDS = (
    "frame_id",
    "timestamp_us",
    "exposure_us",
    "gain_milli",
    "x_px",
    "y_px",
    "width_px",
    "height_px",
    "bits",
    "flags",
    "window_count",
    "n_bytes",
    "image_crc32",
)


@dataclass(frozen=True, kw_only=True)
class FrameHeader:
    """CAPTURE answer: what the camera's frame buffer now holds.

    Attributes
    ----------
    frame_id : int
        Increments by one per capture.
    timestamp_us : int
        Start of exposure, microseconds since 1970-01-01T00:00:00 UTC (0: unknown).
    exposure_us, gain_milli : int
        Exposure of the pixels (microseconds) and analog gain times 1000.
    x_px, y_px, width_px, height_px : int
        Region of interest on the sensor (top-left corner, size); for a window
        set, ``x_px = y_px = 0`` and the size of one window.
    bits : int
        Wire pixel format (8, 12 packed, 16).
    n_bytes : int
        Length of the image that READ serves.
    image_crc32 : int
        CRC-32 of that image (end-to-end check).
    flags : int
        ``FLAG_WINDOWS`` (the image is a window set), ``FLAG_PLAYBACK`` (recorded
        pixels that exposure and gain did not change).  Version 1: always 0.
    window_count : int
        Number of windows of a window set (0 otherwise).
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
    flags: int = 0
    window_count: int = 0

    @property
    def is_windows(self) -> bool:
        return bool(self.flags & FLAG_WINDOWS)

    def expected_bytes(self) -> int:
        """The image length that the other fields imply."""
        if self.is_windows:
            n_px = self.window_count * self.width_px * self.height_px
            return 4 * self.window_count + packed_size(n_px, self.bits)
        return packed_size(self.width_px * self.height_px, self.bits)

    def to_bytes(self) -> bytes:
        return _FRAME.pack(*(getattr(self, name) for name in _FRAME_FIELDS))

    @classmethod
    def from_bytes(cls, data: bytes) -> FrameHeader:
        if len(data) != _FRAME.size:
            raise ProtocolError(
                f"malformed CAPTURE answer: {len(data)} bytes, expected {_FRAME.size}"
            )
        header = cls(**dict(zip(_FRAME_FIELDS, _FRAME.unpack(data), strict=True)))
        if header.bits not in (8, 12, 16):
            raise ProtocolError(f"CAPTURE answer announces a {header.bits}-bit pixel format")
        if header.n_bytes != header.expected_bytes():
            shape = f"{header.width_px}x{header.height_px}"
            if header.is_windows:
                shape = f"{header.window_count} windows of {shape}"
            raise ProtocolError(
                f"CAPTURE answer announces {header.n_bytes} bytes for a {header.bits}-bit "
                f"{shape} image"
            )
        return header


# --------------------------------------------------------------------------- windows


def window_corners(
    centres_px: NDArray, size_px: tuple[int, int], sensor_px: tuple[int, int]
) -> NDArray[np.int64]:
    """Top-left corners of windows around integer pixel positions, inside the sensor.

    ``x0 = clip(x - w // 2, 0, W - w)`` (and likewise in y), the rule every
    camera applies to a SET_WINDOWS request.

    Parameters
    ----------
    centres_px : (N, 2) int array
        ``(x, y)`` pixel positions (column, row).
    size_px : (w, h)
        Window size, px.
    sensor_px : (W, H)
        Sensor size, px.
    """
    w, h = size_px
    width, height = sensor_px
    c = np.asarray(centres_px, dtype=np.int64).reshape(-1, 2)
    x0 = np.clip(c[:, 0] - w // 2, 0, width - w)
    y0 = np.clip(c[:, 1] - h // 2, 0, height - h)
    return np.column_stack([x0, y0])


def encode_windows(size_px: tuple[int, int], points_px: NDArray) -> bytes:
    """SET_WINDOWS payload (request: centres; answer: the corners applied)."""
    pts = np.asarray(points_px, dtype=np.int64).reshape(-1, 2)
    if pts.size and (pts.min() < 0 or pts.max() > 0xFFFF):
        raise ProtocolError("window positions must be in 0..65535 px")
    w, h = (int(v) for v in size_px)
    return WINDOWS_HEAD_STRUCT.pack(w, h, len(pts)) + pts.astype(_XY_DTYPE).tobytes()


def decode_windows(data: bytes) -> tuple[tuple[int, int], NDArray[np.int64]]:
    """Inverse of :func:`encode_windows`: ``((w, h), (N, 2) points)``."""
    if len(data) < WINDOWS_HEAD_STRUCT.size:
        raise ProtocolError(f"malformed SET_WINDOWS payload ({len(data)} bytes)")
    w, h, n = WINDOWS_HEAD_STRUCT.unpack_from(data, 0)
    body = data[WINDOWS_HEAD_STRUCT.size :]
    if len(body) != 4 * n:
        raise ProtocolError(
            f"malformed SET_WINDOWS payload: {n} windows need {4 * n} bytes, got {len(body)}"
        )
    pts = np.frombuffer(body, dtype=_XY_DTYPE).astype(np.int64).reshape(n, 2)
    return (w, h), pts


def split_window_image(data: bytes, header: FrameHeader) -> tuple[NDArray[np.int64], bytes]:
    """A window-set image: its ``(N, 2)`` corner table and the packed pixels after it."""
    n = header.window_count
    corners = np.frombuffer(data[: 4 * n], dtype=_XY_DTYPE).astype(np.int64).reshape(n, 2)
    return corners, data[4 * n :]


# --------------------------------------------------------------------------- centroids


def encode_centroids(frame_id: int, rows: NDArray) -> bytes:
    """GET_CENTROIDS answer: frame id, count, then ``(x_px, y_px, flux, peak)`` float32 rows."""
    arr = np.asarray(rows, dtype="<f4").reshape(-1, 4)
    return CENTROIDS_HEAD_STRUCT.pack(frame_id, len(arr)) + arr.tobytes()


def decode_centroids(data: bytes) -> tuple[int, NDArray[np.float64]]:
    """Inverse of :func:`encode_centroids`: ``(frame_id, (N, 4) float64 rows)``."""
    if len(data) < CENTROIDS_HEAD_STRUCT.size:
        raise ProtocolError(f"malformed GET_CENTROIDS answer ({len(data)} bytes)")
    frame_id, n = CENTROIDS_HEAD_STRUCT.unpack_from(data, 0)
    body = data[CENTROIDS_HEAD_STRUCT.size :]
    if len(body) != n * CENTROID_STRUCT.size:
        raise ProtocolError(
            f"malformed GET_CENTROIDS answer: {n} centroids need "
            f"{n * CENTROID_STRUCT.size} bytes, got {len(body)}"
        )
    rows = np.frombuffer(body, dtype="<f4").reshape(n, 4).astype(np.float64)
    return frame_id, rows
