"""Sharpness: hot pixels and cosmic rays against the PSF.

Around a candidate's raw peak pixel, the mean of the two neighbours along
each of the four directions is divided by the peak (above background).  A
PSF of width sigma never goes below the centred-star ratio ``E(1)/E(0)``
(axes) or its square (diagonals), ``E(k)`` being the pixel-integrated
Gaussian; a hot pixel is near 0 in every direction, a cosmic-ray track
across its direction.  The sum of all 8 neighbours over the peak (the ring
ratio) is the sharper test of a lone hot pixel on a noisy background: it
averages 8 pixels instead of taking the smaller of two pairs, and a PSF
never puts less than the centred star's ring in it.  :func:`sharp_mask`
flags candidates below half the PSF's ratio minus twice the ratio's noise,
in any direction or in the ring; :func:`classify_sharp` gives them a second
look with the peak pixel masked (a star under a hot pixel survives).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING

import numba
import numpy as np
from numpy.typing import NDArray

from startrack.centroid.background import Background
from startrack.pixel_gaussian import centred_fractions

if TYPE_CHECKING:
    from startrack.centroid.detect import Detections

__all__ = ["classify_sharp", "neighbour_ratios", "psf_neighbour_ratio", "sharp_mask"]


@numba.njit(cache=True, nogil=True)
def _pair_ratio(image, px, py, dy, dx, level, cpos):  # pragma: no cover - compiled
    """Mean of the two neighbours along ``(dy, dx)`` above background, over the peak."""
    h, w = image.shape
    ya, xa = min(max(py + dy, 0), h - 1), min(max(px + dx, 0), w - 1)
    yb, xb = min(max(py - dy, 0), h - 1), min(max(px - dx, 0), w - 1)
    return (0.5 * (float(image[ya, xa]) + float(image[yb, xb])) - level) / cpos


@numba.njit(cache=True, nogil=True)
def _neighbour_ratios(image, px, py, peak, level, noise, gain, out):  # pragma: no cover
    for k in range(px.size):
        c = peak[k] - level[k]
        cpos = max(c, 1e-30)
        x, y, lv = px[k], py[k], level[k]
        out[0, k] = min(
            _pair_ratio(image, x, y, 0, 1, lv, cpos), _pair_ratio(image, x, y, 1, 0, lv, cpos)
        )
        out[1, k] = min(
            _pair_ratio(image, x, y, 1, 1, lv, cpos), _pair_ratio(image, x, y, 1, -1, lv, cpos)
        )
        shot = 0.6 * max(c, 0.0) / gain
        out[2, k] = math.sqrt(0.5 * (noise[k] ** 2 + shot)) / cpos
        ring = ring_shot = 0.0
        for dy in range(-1, 2):
            for dx in range(-1, 2):
                if dy != 0 or dx != 0:
                    yy = min(max(y + dy, 0), image.shape[0] - 1)
                    xx = min(max(x + dx, 0), image.shape[1] - 1)
                    v = float(image[yy, xx]) - lv
                    ring += v
                    ring_shot += max(v, 0.0)
        out[3, k] = ring / cpos
        out[4, k] = math.sqrt(8.0 * noise[k] ** 2 + ring_shot / gain) / cpos


def neighbour_ratios(
    image: NDArray,
    px: NDArray,
    py: NDArray,
    peak_adu: NDArray,
    level_adu: NDArray,
    noise_adu: NDArray,
    gain_e_per_adu: float,
) -> tuple[NDArray[np.float64], ...]:
    """Smallest neighbour/peak ratios along the axes and the diagonals, the ring ratio,
    and their noise.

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
    ratio_axis, ratio_diag, ratio_noise, ratio_ring, ring_noise : ndarray
        ``ratio_noise``: 1-sigma noise of a pair mean over the peak (background
        plus the shot noise of neighbours at ~0.6 of the peak); ``ratio_ring``:
        the sum of the 8 neighbours (above background) over the peak, and
        ``ring_noise`` its 1-sigma noise.
    """
    out = np.empty((5, np.size(px)))
    _neighbour_ratios(
        image,
        np.ascontiguousarray(px, dtype=np.int64),
        np.ascontiguousarray(py, dtype=np.int64),
        np.ascontiguousarray(peak_adu, dtype=np.float64),
        np.ascontiguousarray(level_adu, dtype=np.float64),
        np.ascontiguousarray(noise_adu, dtype=np.float64),
        float(gain_e_per_adu),
        out,
    )
    return out[0], out[1], out[2], out[3], out[4]


def psf_neighbour_ratio(sigma_px: float) -> tuple[float, float]:
    """Neighbour/peak ratios ``(axis, diagonal)`` of a centred pixel-integrated Gaussian."""
    return _neighbour_ratio(max(float(sigma_px), 1e-3))


@lru_cache(maxsize=64)
def _neighbour_ratio(sigma_px: float) -> tuple[float, float]:
    # Asked for several times per frame with the frame's PSF width (~20 us each).
    e0, e1 = centred_fractions(sigma_px, 2)
    r = float(e1 / e0)
    return r, r * r


@numba.njit(cache=True, nogil=True)
def _is_sharp(r_axis, r_diag, r_noise, e_axis, e_diag, ring, ring_noise):  # pragma: no cover
    """Whether one candidate's ratios are below half the PSF's ``(e_axis, e_diag)``
    minus twice their noise (the ring too unless ``ring`` is NaN)."""
    sharp = (r_axis < 0.5 * e_axis - 2.0 * r_noise) | (r_diag < 0.5 * e_diag - 2.0 * r_noise)
    if not math.isnan(ring):
        # A centred star has the smallest ring: 4 axis and 4 diagonal neighbours.
        e_ring = 4.0 * (e_axis + e_diag)
        sharp |= ring < 0.5 * e_ring - 2.0 * ring_noise
    return sharp


@numba.njit(cache=True, nogil=True)
def _sharp_flags(ra, rd, rn, ring, ring_noise, peak, e_axis, e_diag, sat, out):  # pragma: no cover
    """:func:`_is_sharp` of every candidate; with a saturation level ``sat`` (a
    1-element array, or empty for none), only peaks below it."""
    for k in range(out.size):
        out[k] = _is_sharp(ra[k], rd[k], rn[k], e_axis, e_diag, ring[k], ring_noise[k])
        if sat.size:
            out[k] &= peak[k] < sat[0]


def sharp_mask(
    det: Detections, psf_sigma_px: float, *, saturation_adu: float | None = None
) -> NDArray[np.bool_]:
    """Candidates whose peak pixel is sharper than a PSF of width ``psf_sigma_px``.

    A candidate is sharp when, along the axes or the diagonals, its smallest
    neighbour/peak ratio, or its ring ratio, is below ``0.5 * expected - 2 * noise``.  Saturated
    peaks are never sharp (their flat tops have ratios near 1).
    """
    e_axis, e_diag = psf_neighbour_ratio(psf_sigma_px)
    out = np.empty(len(det), dtype=bool)
    _sharp_flags(
        det.ratio_axis,
        det.ratio_diag,
        det.ratio_noise,
        det.ratio_ring,
        det.ring_noise,
        det.peak_adu,
        e_axis,
        e_diag,
        np.array([] if saturation_adu is None else [saturation_adu], dtype=np.float64),
        out,
    )
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _second_look(image, px, py, level, noise, gain, e_axis, e_diag, star):  # pragma: no cover
    """Which sharp candidates are stars under a hot peak pixel (into ``star``).

    With the peak masked: the ring of its 8 neighbours (above background)
    holds a 5-sigma signal, and the ratios around the brightest of them are
    not sharp for the PSF's ``(e_axis, e_diag)``.
    """
    h, w = image.shape
    patch = np.empty((5, 5))
    for k in range(px.size):
        for i in range(5):
            for j in range(5):
                r = min(max(py[k] + i - 2, 0), h - 1)
                c = min(max(px[k] + j - 2, 0), w - 1)
                patch[i, j] = float(image[r, c]) - level[k]
        patch[2, 2] = np.nan
        qy = qx = -1
        ring = 0.0
        for i in range(1, 4):
            for j in range(1, 4):
                if i == 2 and j == 2:
                    continue
                ring += patch[i, j]
                if qy < 0 or patch[i, j] > patch[qy, qx]:
                    qy, qx = i, j
        c2 = patch[qy, qx]
        c2pos = max(c2, 1e-30)
        ratios = np.empty(4)
        for m, (dy, dx) in enumerate(((0, 1), (1, 0), (1, 1), (1, -1))):
            a, b = patch[qy + dy, qx + dx], patch[qy - dy, qx - dx]
            if math.isnan(a):
                mean = b
            elif math.isnan(b):
                mean = a
            else:
                mean = 0.5 * (a + b)
            ratios[m] = mean / c2pos
        r_noise = math.sqrt(noise[k] ** 2 + 0.6 * max(c2, 0.0) / gain) / c2pos
        r_axis, r_diag = min(ratios[0], ratios[1]), min(ratios[2], ratios[3])
        sharp = _is_sharp(r_axis, r_diag, r_noise, e_axis, e_diag, np.nan, 0.0)
        star[k] = (ring > 5.0 * math.sqrt(8.0) * noise[k]) & (not sharp)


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
    reject = sharp_mask(det, psf_sigma_px, saturation_adu=saturation_adu)
    mask_peak = np.zeros_like(reject)
    idx = np.flatnonzero(reject)
    if idx.size == 0:
        return reject, mask_peak
    py, px = det.peak_y_px[idx], det.peak_x_px[idx]
    level, noise = background.at(px, py)
    e_axis, e_diag = psf_neighbour_ratio(psf_sigma_px)
    star = np.empty(idx.size, dtype=bool)
    _second_look(image, px, py, level, noise, float(gain_e_per_adu), e_axis, e_diag, star)
    reject[idx[star]] = False
    mask_peak[idx[star]] = True
    return reject, mask_peak
