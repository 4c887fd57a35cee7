"""What :func:`~startrack.centroid.core.find_stars` accepts as an image.

A 2-D integer or float array, an RGB(A) array (converted to luminance), or a
:class:`startrack.frames.Frame` (duck-typed: the centroiders do not import
the frame codecs), whose gain, saturation level and PRNU become the defaults.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from startrack.errors import FrameFormatError
from startrack.frames.gray import to_gray as to_luminance  # the one colour -> grey

__all__ = ["check_image", "frame_defaults", "to_luminance"]


def frame_defaults(image: Any) -> tuple[Any, dict[str, Any]]:
    """Unwrap a :class:`startrack.frames.Frame` (duck-typed) into pixels and settings."""
    if hasattr(image, "image") and hasattr(image, "units"):
        info: dict[str, Any] = {}
        if getattr(image, "units", "adu") == "adu":
            gain = getattr(image, "gain_e_per_adu", None)
            if gain is not None and math.isfinite(gain) and gain > 0:
                info["gain_e_per_adu"] = float(gain)
        meta = getattr(image, "meta", None) or {}
        sat = meta.get("saturation_adu")
        det = meta.get("detector")
        if sat is None and isinstance(det, dict):
            sat = _detector_saturation_adu(det, getattr(image, "units", "adu"))
        if sat is not None:
            info["saturation_adu"] = float(sat)
        prnu = det.get("prnu_rms") if isinstance(det, dict) else None
        if prnu is not None and math.isfinite(float(prnu)) and float(prnu) >= 0:
            info["prnu_rms"] = float(prnu)
        return image.image, info
    return image, {}


def _detector_saturation_adu(det: dict[str, Any], units: str) -> float | None:
    """Saturation level of a rendered frame from its ``meta['detector']`` settings."""
    try:
        gain = float(det.get("gain_e_per_adu") or 1.0)
        bias = float(det.get("bias_adu") or 0.0)
        limits = []
        if det.get("full_well_e") is not None:
            # A full well reads FW (1 - b) under the quadratic non-linearity.
            full = float(det["full_well_e"]) * (
                1.0 - float(det.get("nonlinearity_at_full_well") or 0.0)
            )
            limits.append(full / gain + bias if units == "adu" else full)
        bits = det.get("adc_bits")
        if bits is not None and units == "adu":
            limits.append(float((1 << int(bits)) - 1))
    except (TypeError, ValueError):
        return None
    return min(limits) if limits else None


def check_image(image: Any) -> NDArray:
    """The pixels as a 2-D integer or float array in native byte order (RGB to
    luminance), or FrameFormatError."""
    img = to_luminance(np.asarray(image))
    if img.dtype == bool or not (
        np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)
    ):
        raise FrameFormatError(f"image must be an integer or float array, got dtype {img.dtype}")
    if img.ndim != 2:
        raise FrameFormatError(f"image must be 2-D (H, W) or RGB (H, W, 3), got shape {img.shape}")
    if not img.dtype.isnative:
        # FITS data is big-endian; the compiled kernels take native byte order.
        img = img.astype(img.dtype.newbyteorder("="))
    return img
