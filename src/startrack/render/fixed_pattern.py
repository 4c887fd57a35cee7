"""A sensor's fixed pattern: PRNU, dark-signal non-uniformity, hot pixels, column offsets.

The photo-response map also carries the optics' relative illumination
(vignetting, :func:`relative_illumination`): both multiply stars and sky.

The maps come from the sensor's seed alone (``Detector.sensor_seed``), one
child stream per map, so the same sensor has the same pattern in every frame
whatever the frame's ``rng``, and changing one map's settings never changes
another.  They are cached per process and read-only.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["FixedPattern", "column_offsets_e", "fixed_pattern_maps", "relative_illumination"]


@dataclass(frozen=True)
class FixedPattern:
    """A sensor's fixed-pattern maps (float32, shape (H, W)); None where switched off.

    Attributes
    ----------
    prnu : ndarray or None
        Photo-response gain per pixel (mean ~1), times the vignetting.
    dark_e_per_s : ndarray or None
        Dark current per pixel, e-/s (DSNU and hot pixels included).
    hot_pixels : ndarray of bool or None
        Which pixels are hot.
    """

    prnu: NDArray[np.float32] | None
    dark_e_per_s: NDArray[np.float32] | None
    hot_pixels: NDArray[np.bool_] | None


@functools.lru_cache(maxsize=4)
def fixed_pattern_maps(
    shape: tuple[int, int],
    prnu_rms: float,
    dark_current_e_per_s: float,
    dsnu_rms: float,
    hot_fraction: float,
    hot_dark_e_per_s: float,
    sensor_seed: int,
    *,
    vignetting: tuple[float, ...] = (),
) -> FixedPattern:
    """The fixed-pattern maps of one sensor (cached; the arrays are read-only).

    Parameters
    ----------
    shape : (int, int)
        Detector ``(height, width)``, px.
    prnu_rms : float
        PRNU, fractional rms: gain ``1 + prnu_rms * N(0, 1)`` (clipped at 0).
    dark_current_e_per_s, dsnu_rms : float
        Mean dark current, e-/s, and its non-uniformity (fraction rms, clipped at 0).
    hot_fraction, hot_dark_e_per_s : float
        Fraction of hot pixels and their dark current, e-/s.
    sensor_seed : int
        Which physical sensor.
    vignetting : tuple of float
        Coefficients of :func:`relative_illumination` (empty: none).
    """
    # One child stream per map: changing one map's settings never changes another.
    prnu_ss, dsnu_ss, hot_ss = np.random.SeedSequence([sensor_seed, 0x5EED]).spawn(3)
    prnu = None
    if prnu_rms > 0:
        g = np.random.default_rng(prnu_ss).standard_normal(shape, dtype=np.float32)
        prnu = np.clip(1.0 + np.float32(prnu_rms) * g, 0.0, None).astype(np.float32)
    if any(a != 0.0 for a in vignetting):
        v = relative_illumination(shape, vignetting)
        prnu = v if prnu is None else (prnu * v).astype(np.float32)
    dark = None
    hot = None
    if dsnu_rms > 0 or hot_fraction > 0:
        dark = np.full(shape, dark_current_e_per_s, np.float32)
        if dsnu_rms > 0:
            g = np.random.default_rng(dsnu_ss).standard_normal(shape, dtype=np.float32)
            dark *= np.clip(1.0 + np.float32(dsnu_rms) * g, 0.0, None)
        if hot_fraction > 0:
            hot = np.random.default_rng(hot_ss).random(shape, dtype=np.float32) < hot_fraction
            dark[hot] = hot_dark_e_per_s
    for arr in (prnu, dark, hot):
        if arr is not None:
            arr.flags.writeable = False
    return FixedPattern(prnu=prnu, dark_e_per_s=dark, hot_pixels=hot)


@functools.lru_cache(maxsize=4)
def column_offsets_e(width: int, rms_e: float, sensor_seed: int) -> NDArray[np.float32]:
    """Fixed offset of each column (column amplifiers), e-: ``rms_e * N(0, 1)`` (read-only).

    From its own child stream of the sensor's seed: the other maps do not change.
    """
    ss = np.random.SeedSequence([sensor_seed, 0xC01])
    g = np.random.default_rng(ss).standard_normal(width, np.float32)
    out = (np.float32(rms_e) * g).astype(np.float32)
    out.flags.writeable = False
    return out


def relative_illumination(
    shape: tuple[int, int], coefficients: tuple[float, ...]
) -> NDArray[np.float32]:
    """Vignetting ``V = 1 + a1 rho^2 + a2 rho^4 + ...`` (clipped at 0) over a detector.

    ``rho`` is the distance of a pixel centre from the detector centre over
    the half-diagonal (1 in the corners); ``coefficients`` are ``(a1, a2, ...)``.
    """
    h, w = int(shape[0]), int(shape[1])
    half_diag = 0.5 * float(np.hypot(w, h))
    x = (np.arange(w) - (w - 1) / 2) / half_diag
    y = (np.arange(h) - (h - 1) / 2) / half_diag
    rho2 = y[:, None] ** 2 + x[None, :] ** 2
    v = np.polynomial.polynomial.polyval(rho2, [1.0, *coefficients])
    return np.clip(v, 0.0, None).astype(np.float32)
