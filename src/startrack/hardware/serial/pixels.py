"""Pixel formats on the wire: 8-bit, 12-bit packed (GenICam ``Mono12p``) and 16-bit.

Pixels are sent row by row, left to right, top row first.  ``8``: one byte per
pixel.  ``16``: uint16 little-endian.  ``12``: two pixels ``a, b`` in three
bytes, the 24-bit little-endian word ``a | b << 12`` (an odd count is padded
with one zero pixel).  See ``docs/serial-protocol.md``, section 4.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from startrack.errors import ProtocolError

__all__ = ["PIXEL_FORMATS", "pack_pixels", "packed_size", "unpack_pixels"]

# Pixel formats on the wire: bits per pixel -> name.
PIXEL_FORMATS = {8: "mono8", 12: "mono12p", 16: "mono16"}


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
