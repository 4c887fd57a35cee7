"""Sharpness: hot pixels and cosmic rays against the PSF.

Around a candidate's raw peak pixel, the mean of the two neighbours along
each of the four directions is divided by the peak (above background).  A
PSF of width sigma never goes below the centred-star ratio ``E(1)/E(0)``
(axes) or its square (diagonals), ``E(k)`` being the pixel-integrated
Gaussian; a hot pixel is near 0 in every direction, a cosmic-ray track
across its direction.  :func:`sharp_mask` flags candidates below half the
PSF's ratio minus twice the ratio's noise; :func:`classify_sharp` gives them
a second look with the peak pixel masked (a star under a hot pixel survives).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from startrack.centroid.background import Background
from startrack.pixel_gaussian import centred_fractions

if TYPE_CHECKING:
    from startrack.centroid.detect import Detections

__all__ = ["classify_sharp", "neighbour_ratios", "psf_neighbour_ratio", "sharp_mask"]


def neighbour_ratios(
    image: NDArray,
    px: NDArray,
    py: NDArray,
    peak_adu: NDArray,
    level_adu: NDArray,
    noise_adu: NDArray,
    gain_e_per_adu: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Smallest neighbour/peak ratios along the axes and the diagonals, and their noise.

    Parameters
    ----------
    image : ndarray, shape (H, W)
    px, py : ndarray of int
        Peak pixels (neighbours beyond the border are clamped to it).
    peak_adu, level_adu, noise_adu : ndarray
        Peak value, local background level and per-pixel noise.
    gain_e_per_adu : float

    Returns
    -------
    ratio_axis, ratio_diag, ratio_noise : ndarray
        ``ratio_noise``: 1-sigma noise of a pair mean over the peak (background
        plus the shot noise of neighbours at ~0.6 of the peak).
    """
    h, w = image.shape
    c = peak_adu - level_adu
    cpos = np.maximum(c, 1e-30)

    def pair(dy: int, dx: int) -> NDArray[np.float64]:
        ya = np.clip(py + dy, 0, h - 1)
        xa = np.clip(px + dx, 0, w - 1)
        yb = np.clip(py - dy, 0, h - 1)
        xb = np.clip(px - dx, 0, w - 1)
        return (0.5 * (image[ya, xa].astype(float) + image[yb, xb]) - level_adu) / cpos

    ratio_axis = np.minimum(pair(0, 1), pair(1, 0))
    ratio_diag = np.minimum(pair(1, 1), pair(1, -1))
    shot = 0.6 * np.maximum(c, 0.0) / gain_e_per_adu
    ratio_noise = np.sqrt(0.5 * (noise_adu**2 + shot)) / cpos
    return ratio_axis, ratio_diag, ratio_noise


def psf_neighbour_ratio(sigma_px: float) -> tuple[float, float]:
    """Neighbour/peak ratios ``(axis, diagonal)`` of a centred pixel-integrated Gaussian."""
    e0, e1 = centred_fractions(max(float(sigma_px), 1e-3), 2)
    r = float(e1 / e0)
    return r, r * r


def _is_sharp(r_axis, r_diag, r_noise, psf_sigma_px: float) -> NDArray[np.bool_]:
    e_axis, e_diag = psf_neighbour_ratio(psf_sigma_px)
    return (r_axis < 0.5 * e_axis - 2.0 * r_noise) | (r_diag < 0.5 * e_diag - 2.0 * r_noise)


def sharp_mask(
    det: Detections, psf_sigma_px: float, *, saturation_adu: float | None = None
) -> NDArray[np.bool_]:
    """Candidates whose peak pixel is sharper than a PSF of width ``psf_sigma_px``.

    A candidate is sharp when, along the axes or the diagonals, its smallest
    neighbour/peak ratio is below ``0.5 * expected - 2 * noise``.  Saturated
    peaks are never sharp (their flat tops have ratios near 1).
    """
    sharp = _is_sharp(det.ratio_axis, det.ratio_diag, det.ratio_noise, psf_sigma_px)
    if saturation_adu is not None:
        sharp &= det.peak_adu < saturation_adu
    return sharp


def classify_sharp(
    image: NDArray,
    det: Detections,
    background: Background,
    psf_sigma_px: float,
    *,
    saturation_adu: float | None = None,
    gain_e_per_adu: float = 1.0,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Hot pixels and cosmic rays to reject, and stars with a hot pixel on top.

    A sharp candidate gets a second look with its peak pixel masked: if the
    ring of its 8 neighbours holds a 5-sigma signal and the brightest of them
    is not sharp itself, the candidate is a star whose peak pixel is hot (kept, with
    that pixel masked); otherwise it is rejected.  A cosmic-ray track stays
    sharp across its direction at the second look.

    Returns
    -------
    reject, mask_peak : ndarray of bool
    """
    first = sharp_mask(det, psf_sigma_px, saturation_adu=saturation_adu)
    reject = first.copy()
    mask_peak = np.zeros_like(first)
    idx = np.flatnonzero(first)
    if idx.size == 0:
        return reject, mask_peak
    h, w = image.shape
    py, px = det.peak_y_px[idx], det.peak_x_px[idx]
    level, noise = background.at(px, py)
    d = np.arange(-2, 3)
    rows = np.clip(py[:, None] + d, 0, h - 1)
    cols = np.clip(px[:, None] + d, 0, w - 1)
    patch = image[rows[:, :, None], cols[:, None, :]].astype(np.float64) - level[:, None, None]
    patch[:, 2, 2] = np.nan
    inner = patch[:, 1:4, 1:4].reshape(idx.size, 9)
    k = np.nanargmax(inner, axis=1)
    qy, qx = 1 + k // 3, 1 + k % 3
    n = np.arange(idx.size)
    c2 = patch[n, qy, qx]
    c2pos = np.maximum(c2, 1e-30)

    def pair(dy: int, dx: int) -> NDArray[np.float64]:
        a = patch[n, qy + dy, qx + dx]
        b = patch[n, qy - dy, qx - dx]
        with np.errstate(invalid="ignore"):
            return np.nanmean(np.stack([a, b]), axis=0) / c2pos

    with np.errstate(invalid="ignore", divide="ignore"):
        r_axis = np.minimum(pair(0, 1), pair(1, 0))
        r_diag = np.minimum(pair(1, 1), pair(1, -1))
        r_noise = np.sqrt(noise**2 + 0.6 * np.maximum(c2, 0.0) / gain_e_per_adu) / c2pos
    # The ring of 8 pixels around the masked peak must hold a 5-sigma signal.
    ring = np.nansum(inner, axis=1)
    star = (ring > 5.0 * math.sqrt(8.0) * noise) & ~_is_sharp(
        r_axis, r_diag, r_noise, psf_sigma_px
    )
    reject[idx[star]] = False
    mask_peak[idx[star]] = True
    return reject, mask_peak
