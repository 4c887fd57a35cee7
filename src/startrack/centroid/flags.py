"""Bit flags of the centroid table's ``flags`` column.

A star's ``flags`` is the bitwise OR of these constants; 0 means a clean,
isolated, fully measured star.  Per-star failures are flags (and NaN values),
never exceptions.
"""

from __future__ import annotations

__all__ = [
    "FLAG_BLENDED",
    "FLAG_EDGE",
    "FLAG_FAILED",
    "FLAG_LOW_SNR",
    "FLAG_MASKED_PIXELS",
    "FLAG_NAMES",
    "FLAG_NOT_CONVERGED",
    "FLAG_SATURATED",
    "FLAG_SHARP",
    "flag_names",
]

#: The measurement stamp reaches the image border (pixels outside are missing).
FLAG_EDGE = 1
#: At least one stamp pixel is at or above the saturation level.
FLAG_SATURATED = 2
#: The detection shares its connected region with another local maximum.
FLAG_BLENDED = 4
#: The measurement failed (values are NaN).
FLAG_FAILED = 8
#: The iterative method or the fit did not converge within its iteration limit.
FLAG_NOT_CONVERGED = 16
#: The stamp contains invalid (NaN/inf) pixels, ignored in the measurement.
FLAG_MASKED_PIXELS = 32
#: Sharper than the PSF (hot pixel or cosmic-ray hit): a candidate kept with
#: ``keep_sharp``, or a Gaussian fit narrower than 0.2 px (``gauss`` method).
FLAG_SHARP = 64
#: The measured signal-to-noise ratio is below 3 (a marginal detection).
FLAG_LOW_SNR = 128

FLAG_NAMES = {
    FLAG_EDGE: "edge",
    FLAG_SATURATED: "saturated",
    FLAG_BLENDED: "blended",
    FLAG_FAILED: "failed",
    FLAG_NOT_CONVERGED: "not_converged",
    FLAG_MASKED_PIXELS: "masked_pixels",
    FLAG_SHARP: "sharp",
    FLAG_LOW_SNR: "low_snr",
}


def flag_names(flags: int) -> list[str]:
    """The names of the bits set in ``flags`` (e.g. ``["edge", "blended"]``)."""
    return [name for bit, name in FLAG_NAMES.items() if int(flags) & bit]
