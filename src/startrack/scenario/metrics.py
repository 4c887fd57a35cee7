"""Star-tracker performance in the terms of ECSS-E-ST-60-20C: error terms and availability.

Error terms
-----------
Per axis of the sensor frame (x and y cross-boresight, z = roll about the
boresight), over the frames with a valid attitude, of the error
``e(t)`` (the rotation vector of ``R_est R_true^T``, arcsec):

* **bias**: the mean of ``e``;
* **low-frequency error** (LFE): the part of ``e - bias`` slower than the
  low-pass cut ``T`` (default 60 s): its centred running mean over a window
  of ``T`` seconds (a boxcar, whose transfer function first vanishes at
  ``1/T``), computed over the valid frames only; the LFE is its RMS;
* **temporal noise** (noise-equivalent angle, NEA): the RMS of what remains,
  ``e - bias - lfe(t)``;
* ``total_3sigma = |bias| + 3 sqrt(lfe^2 + noise^2)``.

The uncertainty of the bias is ``sqrt(noise^2 / N + lfe^2 T / T_span)``
(``N`` frames; the low-frequency part has about ``T_span / T`` independent
values).  The cross-boresight entry combines x and y: its bias is the length
of the bias vector ``hypot(bias_x, bias_y)`` and its LFE and noise are the
per-axis RMS ``sqrt((s_x^2 + s_y^2) / 2)``, the per-axis figures datasheets
quote for "X/Y".

Analytic NEA (point level)
--------------------------
For ``N`` stars with independent isotropic centroid noise ``sigma`` (px) at
focal-plane positions ``p_i`` (px from the boresight), the least-squares
attitude (weighted Wahba, ``(a, b, phi)`` = image shift and roll, ``dx_i =
a - phi y_i``, ``dy_i = b + phi x_i``) has the information matrix
``[[N, 0, -Sy], [0, N, Sx], [-Sy, Sx, Srr]] / sigma^2`` (``Sx = sum x_i``...),
whose inverse gives

    NEA_cross = sigma IFOV / sqrt(N) * sqrt(1 + pbar^2 / s^2)   (per axis)
    NEA_roll  = sigma / (sqrt(N) s)                           (rad)

with ``IFOV = pitch / f`` (rad/px), ``pbar`` the mean star position's offset
along the other axis and ``s^2 = sum |p_i - pbar|^2 / N`` the stars' spread
about their mean.  The correction ``pbar^2 / s^2`` is ~1/N on average; the
field's off-axis plate-scale change (``cos^2`` of the field angle, -4 % at
the seed sensor's corners) goes the other way.  Over frames the expected
NEA is the RMS of the per-frame values.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "AXES",
    "analytic_nea_arcsec",
    "availability",
    "error_terms",
    "low_frequency",
]

#: Axes of the error terms, in sensor axes.
AXES = ("x", "y", "roll")
_ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0


def low_frequency(t_s: NDArray, values: NDArray, window_s: float) -> NDArray[np.float64]:
    """Centred running mean of ``values`` over ``window_s`` seconds (times increasing)."""
    t = np.asarray(t_s, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if t.size == 0:
        return np.zeros(0)
    csum = np.concatenate([[0.0], np.cumsum(v)])
    lo = np.searchsorted(t, t - 0.5 * window_s, side="left")
    hi = np.searchsorted(t, t + 0.5 * window_s, side="right")
    return (csum[hi] - csum[lo]) / (hi - lo)


def _axis_terms(t: NDArray, e: NDArray, window_s: float) -> dict[str, float]:
    n = e.size
    if n == 0:
        nan = math.nan
        return {
            "bias": nan,
            "low_frequency": nan,
            "noise": nan,
            "total_3sigma": nan,
            "bias_sigma": nan,
        }
    bias = float(np.mean(e))
    rest = e - bias
    lf = low_frequency(t, rest, window_s)
    lfe = float(np.sqrt(np.mean(lf**2)))
    noise = float(np.sqrt(np.mean((rest - lf) ** 2)))
    span = float(t[-1] - t[0]) if n > 1 else 0.0
    lf_share = min(1.0, window_s / span) if span > 0 else 1.0
    return {
        "bias": bias,
        "low_frequency": lfe,
        "noise": noise,
        "total_3sigma": abs(bias) + 3.0 * math.hypot(lfe, noise),
        "bias_sigma": math.sqrt(noise**2 / n + lfe**2 * lf_share),
    }


def error_terms(
    t_s: NDArray, error_rad: NDArray, valid: NDArray, *, low_pass_s: float = 60.0
) -> dict[str, Any]:
    """ECSS error terms per axis and the combined cross-boresight entry, arcsec.

    Parameters
    ----------
    t_s : ndarray, shape (N,)
        Frame times, increasing, s.
    error_rad : ndarray, shape (N, 3)
        Error rotation vectors (x, y, roll), rad.
    valid : ndarray of bool, shape (N,)
        Frames with a valid attitude.
    low_pass_s : float
        Low-pass cut of the low-frequency error, s.

    Returns
    -------
    dict
        ``x``, ``y``, ``roll`` and ``cross_boresight``: each ``{bias,
        low_frequency, noise, total_3sigma, bias_sigma}``, arcsec; ``frames``.
    """
    ok = np.asarray(valid, bool) & np.all(np.isfinite(error_rad), axis=1)
    t = np.asarray(t_s, dtype=np.float64)[ok]
    e = np.asarray(error_rad, dtype=np.float64)[ok] * _ARCSEC_PER_RAD
    out: dict[str, Any] = {
        name: _axis_terms(t, e[:, k], float(low_pass_s)) for k, name in enumerate(AXES)
    }
    x, y = out["x"], out["y"]
    lfe = math.sqrt(0.5 * (x["low_frequency"] ** 2 + y["low_frequency"] ** 2))
    noise = math.sqrt(0.5 * (x["noise"] ** 2 + y["noise"] ** 2))
    bias = math.hypot(x["bias"], y["bias"])
    out["cross_boresight"] = {
        "bias": bias,
        "low_frequency": lfe,
        "noise": noise,
        "total_3sigma": bias + 3.0 * math.hypot(lfe, noise),
        "bias_sigma": math.sqrt(0.5 * (x["bias_sigma"] ** 2 + y["bias_sigma"] ** 2)),
    }
    out["frames"] = int(ok.sum())
    out["low_pass_s"] = float(low_pass_s)
    return out


def availability(causes: NDArray, names: tuple[str, ...]) -> dict[str, Any]:
    """Fraction of frames with a valid attitude and of those without, by cause.

    Parameters
    ----------
    causes : ndarray of int
        Index into ``names`` per frame (0: valid).
    names : tuple of str
        Cause names, ``names[0]`` the valid one.
    """
    c = np.asarray(causes, dtype=np.int64)
    n = c.size
    counts = np.bincount(c, minlength=len(names)) if n else np.zeros(len(names), np.int64)
    frac = counts / n if n else np.full(len(names), math.nan)
    return {
        "availability": float(frac[0]),
        "unavailable": {name: float(frac[k]) for k, name in enumerate(names) if k},
        "unavailable_frames": {name: int(counts[k]) for k, name in enumerate(names) if k},
    }


def analytic_nea_arcsec(
    sigma_px: NDArray, n_stars: NDArray, spread_px: NDArray, ifov_rad: float
) -> dict[str, float]:
    """The leading-order analytic NEA (module notes), RMS over frames, arcsec.

    ``cross = sqrt(mean(sigma^2 IFOV^2 / N))``, ``roll = sqrt(mean(sigma^2 / (N s^2)))``
    over the frames with ``N >= 3`` and a finite spread.
    """
    s = np.asarray(sigma_px, dtype=np.float64)
    n = np.asarray(n_stars, dtype=np.float64)
    spread = np.asarray(spread_px, dtype=np.float64)
    ok = (n >= 3) & np.isfinite(s) & np.isfinite(spread) & (spread > 0)
    if not np.any(ok):
        return {"cross_boresight": math.nan, "roll": math.nan, "frames": 0}
    cross = math.sqrt(float(np.mean(s[ok] ** 2 / n[ok]))) * ifov_rad * _ARCSEC_PER_RAD
    roll = math.sqrt(float(np.mean(s[ok] ** 2 / (n[ok] * spread[ok] ** 2)))) * _ARCSEC_PER_RAD
    return {"cross_boresight": cross, "roll": roll, "frames": int(ok.sum())}
