"""Moment centroids: thresholded centre of gravity (CoG), one-pass Gaussian-weighted
CoG (WCoG) and adaptive Gaussian moments (the PSF width).

* ``cog``: centre of gravity of the pixels above ``threshold_sigma * n``.
  Its uncertainty is the linear propagation ``sum (u_i - x)^2 var_i / (sum S_i)^2``;
  the threshold makes its error depend on the sub-pixel phase (the S-curve).
* ``wcog``: one pass of a Gaussian weight ``w_i = exp(-r_i^2 / (2 s_w^2))``
  centred on the ``cog`` result, with the analytic bias correction for a
  Gaussian star of effective width ``s_e`` (``s_e^2 = s^2 + 1/12``): the weighted
  centroid moves only ``s_w^2 / (s_e^2 + s_w^2)`` of the way to the star.
* :func:`adaptive_width`: the weight width follows ``s_w^2 <- 2 m`` (``m`` the
  weighted second moment per axis) to its fixed point ``s_w = s_e``.

Notation as in :mod:`startrack.centroid.methods`.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from startrack.centroid.flags import FLAG_FAILED
from startrack.centroid.stamps import (
    PIXEL_VAR,
    MethodResult,
    Stamps,
    finish_result,
    per_star,
    pixel_variance,
    psf_model,
)

__all__ = ["adaptive_width", "measure_cog", "measure_wcog", "width_from_moment"]


def _cog_core(data, valid, noise, u, threshold_sigma):
    sel = valid & (data > threshold_sigma * noise[:, None, None])
    wts = np.where(sel, data, 0.0)
    total = wts.sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        dx = (wts.sum(axis=1) * u[None, :]).sum(axis=1) / total
        dy = (wts.sum(axis=2) * u[None, :]).sum(axis=1) / total
    return dx, dy, total, sel, wts


def measure_cog(
    stamps: Stamps,
    *,
    threshold_sigma: float = 3.0,
    gain_e_per_adu: float = 1.0,
    psf_sigma_px: NDArray | float | None = None,
) -> MethodResult:
    """Thresholded centre of gravity (pixels above ``threshold_sigma`` noise).

    With ``psf_sigma_px`` the systematic error of the threshold and the pixel
    grid (the S-curve versus sub-pixel phase) is removed by running the same
    estimator on the noiseless pixel-integrated Gaussian model at the result
    and subtracting its offset; without it the raw CoG is returned.
    """
    u = stamps.offsets
    s = stamps.data
    dx, dy, total, sel, wts = _cog_core(s, stamps.valid, stamps.noise_adu, u, threshold_sigma)
    if psf_sigma_px is not None:
        n = s.shape[0]
        psf = per_star(psf_sigma_px, n)
        x0, y0 = np.nan_to_num(dx), np.nan_to_num(dy)
        # Flux of the model: the thresholded sum is a known fraction of it.
        p = psf_model(stamps, x0, y0, psf)
        with np.errstate(invalid="ignore", divide="ignore"):
            flux = total / np.where(sel, p, 0.0).sum(axis=(1, 2))
        model = np.nan_to_num(flux)[:, None, None] * p
        mx, my, *_ = _cog_core(model, stamps.valid, stamps.noise_adu, u, threshold_sigma)
        dx, dy = dx - (mx - x0), dy - (my - y0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = u[None, None, :] - dx[:, None, None]
        vy = u[None, :, None] - dy[:, None, None]
        var = pixel_variance(stamps, wts, gain_e_per_adu) * sel
        var_x = (ux**2 * var).sum(axis=(1, 2)) / total**2
        var_y = (vy**2 * var).sum(axis=(1, 2)) / total**2
        m2 = 0.5 * ((wts * (ux**2 + vy**2)).sum(axis=(1, 2))) / total
        width = np.sqrt(np.maximum(m2 - PIXEL_VAR, 0.0))
    # Pixels above threshold in a single column (row) carry no x (y)
    # information: the propagated variance is zero, or a rounding residue
    # that used to decide whether the star failed.  They fail, always.
    var_x[sel.any(axis=1).sum(axis=1) < 2] = 0.0
    var_y[sel.any(axis=2).sum(axis=1) < 2] = 0.0
    flags = stamps.base_flags()
    flags[~(total > 0)] |= FLAG_FAILED
    return finish_result(stamps, dx, dy, total, width, var_x, var_y, flags, np.ones_like(flags))


def _weighted_terms(stamps, dx, dy, sigma_w):
    u = stamps.offsets
    ux = u[None, None, :] - dx[:, None, None]
    vy = u[None, :, None] - dy[:, None, None]
    w = np.exp(-(ux**2 + vy**2) / (2.0 * sigma_w[:, None, None] ** 2)) * stamps.valid
    return ux, vy, w


def _weighted_outputs(
    stamps: Stamps,
    dx: NDArray,
    dy: NDArray,
    sigma_w: NDArray,
    psf_sigma: NDArray,
    gain: float,
    step_gain: NDArray,
    fixed_point: bool,
):
    """Flux, width and variances of a Gaussian-weighted centroid at (dx, dy)."""
    ux, vy, w = _weighted_terms(stamps, dx, dy, sigma_w)
    s = stamps.data
    ws = w * s
    sws = ws.sum(axis=(1, 2))
    p = psf_model(stamps, dx, dy, psf_sigma)
    with np.errstate(invalid="ignore", divide="ignore"):
        flux = sws / (w * p).sum(axis=(1, 2))
        model = flux[:, None, None] * p
        var = pixel_variance(stamps, model, gain)
        sw2 = sigma_w[:, None, None] ** 2
        w2var = w**2 * var
        if fixed_point:
            den_x = (w * model * (1.0 - ux**2 / sw2)).sum(axis=(1, 2))
            den_y = (w * model * (1.0 - vy**2 / sw2)).sum(axis=(1, 2))
            var_x = (w2var * ux**2).sum(axis=(1, 2)) / den_x**2
            var_y = (w2var * vy**2).sum(axis=(1, 2)) / den_y**2
        else:
            den = (w * model).sum(axis=(1, 2))
            var_x = step_gain**2 * (w2var * ux**2).sum(axis=(1, 2)) / den**2
            var_y = step_gain**2 * (w2var * vy**2).sum(axis=(1, 2)) / den**2
        # Weighted second moment m = s_e^2 s_w^2 / (s_e^2 + s_w^2) for a Gaussian.
        m2 = 0.5 * (ws * (ux**2 + vy**2)).sum(axis=(1, 2)) / sws
        se2 = m2 * sigma_w**2 / (sigma_w**2 - m2)
        width = np.where((m2 > 0) & (m2 < sigma_w**2), np.sqrt(np.abs(se2 - PIXEL_VAR)), np.nan)
    return flux, width, var_x, var_y, sws


def measure_wcog(
    stamps: Stamps,
    *,
    psf_sigma_px: NDArray | float,
    start: MethodResult | None = None,
    gain_e_per_adu: float = 1.0,
    cog_threshold_sigma: float = 3.0,
) -> MethodResult:
    """Gaussian-weighted centre of gravity, one pass, bias-corrected for a Gaussian star."""
    n = stamps.data.shape[0]
    psf = per_star(psf_sigma_px, n)
    se = np.sqrt(psf**2 + PIXEL_VAR)
    sigma_w = se
    if start is None:
        start = measure_cog(
            stamps, threshold_sigma=cog_threshold_sigma, gain_e_per_adu=gain_e_per_adu
        )
    x0 = np.nan_to_num(start.dx_px, nan=0.0)
    y0 = np.nan_to_num(start.dy_px, nan=0.0)
    ux, vy, w = _weighted_terms(stamps, x0, y0, sigma_w)
    ws = w * stamps.data
    sws = ws.sum(axis=(1, 2))
    gain_step = (se**2 + sigma_w**2) / sigma_w**2
    with np.errstate(invalid="ignore", divide="ignore"):
        dx = x0 + gain_step * (ws * ux).sum(axis=(1, 2)) / sws
        dy = y0 + gain_step * (ws * vy).sum(axis=(1, 2)) / sws
    flux, width, var_x, var_y, _ = _weighted_outputs(
        stamps, x0, y0, sigma_w, psf, gain_e_per_adu, gain_step, fixed_point=False
    )
    flags = stamps.base_flags()
    flags[~(sws > 0)] |= FLAG_FAILED
    n_iter = np.ones(n, dtype=np.int64)
    return finish_result(stamps, dx, dy, flux, width, var_x, var_y, flags, n_iter)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def width_from_moment(m2: float, psf: float) -> float:  # pragma: no cover - compiled
    """Star sigma from the second moment under a Gaussian weight of the PSF's width.

    For a Gaussian weight of variance ``s_w^2`` and a star of ``s_e^2``:
    ``m = s_e^2 s_w^2 / (s_e^2 + s_w^2)``; NaN when ``m`` is out of range.
    """
    sw2 = psf**2 + PIXEL_VAR
    se2 = m2 * sw2 / (sw2 - m2)
    if m2 > 0 and m2 < sw2 and se2 > PIXEL_VAR:
        return math.sqrt(abs(se2 - PIXEL_VAR))
    return np.nan


@numba.njit(cache=True, nogil=True, inline="always")
def _row_moments(i, h, dy, wy, rs, rx, rxx, sws, mx, my, mr):  # pragma: no cover - compiled
    """Row ``i``'s sums (weight, x, x^2 moments) added to the stamp's, weighted by ``wy[i]``."""
    vy = i - h - dy
    return (
        sws + wy[i] * rs,
        mx + wy[i] * rx,
        my + wy[i] * rs * vy,
        mr + wy[i] * (rxx + rs * vy * vy),
    )


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _adaptive_widths(data, valid, start_sigma_px, n_iter, out):  # pragma: no cover - compiled
    """Adaptive moments of every stamp (one star at a time; separable weights)."""
    n, s = data.shape[0], data.shape[1]
    h = s // 2
    lim = float(h)
    wx = np.empty(s)
    wy = np.empty(s)
    ux = np.empty(s)
    vf = np.empty((s, s))
    for k in range(n):
        d = data[k]
        for i in range(s):
            for j in range(s):
                vf[i, j] = d[i, j] if valid[k, i, j] else 0.0
        sw = start_sigma_px
        dx = dy = 0.0
        m2 = np.nan
        for _ in range(n_iter):
            _gaussian_row(h + dx, sw, wx)
            _gaussian_row(h + dy, sw, wy)
            for j in range(s):
                ux[j] = j - h - dx
            sws = mx = my = mr = 0.0
            # Three rows at a time: each row's sums are the same chain of
            # additions as alone (the same values), three chains in flight.
            for i in range(0, s - s % 3, 3):
                ra = rb = rc = xa = xb = xc = qa = qb = qc = 0.0
                for j in range(s):
                    u = ux[j]
                    wa, wb, wc = wx[j] * vf[i, j], wx[j] * vf[i + 1, j], wx[j] * vf[i + 2, j]
                    ra += wa
                    rb += wb
                    rc += wc
                    xa += wa * u
                    xb += wb * u
                    xc += wc * u
                    qa += wa * u * u
                    qb += wb * u * u
                    qc += wc * u * u
                sws, mx, my, mr = _row_moments(i, h, dy, wy, ra, xa, qa, sws, mx, my, mr)
                sws, mx, my, mr = _row_moments(i + 1, h, dy, wy, rb, xb, qb, sws, mx, my, mr)
                sws, mx, my, mr = _row_moments(i + 2, h, dy, wy, rc, xc, qc, sws, mx, my, mr)
            for i in range(s - s % 3, s):
                rs = rx = rxx = 0.0
                for j in range(s):
                    u = ux[j]
                    ws = wx[j] * vf[i, j]
                    rs += ws
                    rx += ws * u
                    rxx += ws * u * u
                sws, mx, my, mr = _row_moments(i, h, dy, wy, rs, rx, rxx, sws, mx, my, mr)
            dx = min(max(_finite(dx + 2.0 * mx / sws), -lim), lim)
            dy = min(max(_finite(dy + 2.0 * my / sws), -lim), lim)
            m2 = 0.5 * mr / sws
            sw = math.sqrt(abs(2.0 * m2))
            if not math.isnan(sw):
                sw = min(max(sw, 0.3), lim / 2.0)
        se2 = sw * sw
        good = math.isfinite(m2) and m2 > 0 and sw < lim / 2.0 and se2 > PIXEL_VAR
        out[k] = math.sqrt(abs(se2 - PIXEL_VAR)) if good else np.nan


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _gaussian_row(c, sigma, out):  # pragma: no cover - compiled
    """``out[i] = exp(-(i - c)^2 / (2 sigma^2))`` by the recurrence of consecutive
    ratios from the pixel nearest ``c`` outwards (four exponentials instead of
    one per pixel; far pixels underflow harmlessly)."""
    a = 0.5 / (sigma * sigma)
    i0 = min(max(round(c), 0), out.size - 1)
    t = i0 - c
    q = math.exp(-2.0 * a)  # ratio of consecutive ratios
    g0 = math.exp(-a * t * t)
    g, r = g0, math.exp(-a * (2.0 * t + 1.0))  # g(i + 1) / g(i) at i0
    for i in range(i0, out.size):
        out[i] = g
        g *= r
        r *= q
    g, r = g0, math.exp(-a * (1.0 - 2.0 * t))  # g(i - 1) / g(i) at i0
    for i in range(i0, -1, -1):
        out[i] = g
        g *= r
        r *= q


@numba.njit(cache=True, nogil=True)
def _finite(x):  # pragma: no cover - compiled
    """``numpy.nan_to_num`` of a scalar."""
    if math.isnan(x):
        return 0.0
    if math.isinf(x):
        return 1.7976931348623157e308 if x > 0 else -1.7976931348623157e308
    return x


def adaptive_width(
    stamps: Stamps, *, start_sigma_px: float = 1.5, n_iter: int = 12
) -> NDArray[np.float64]:
    """Gaussian sigma (before pixel integration) of each star by adaptive moments.

    The weight width follows ``s_w^2 <- 2 m`` (``m`` the weighted second moment
    per axis), whose fixed point for a Gaussian star is ``s_w = s_e``; returns
    ``sqrt(s_e^2 - 1/12)`` or NaN when it does not settle.
    """
    out = np.empty(stamps.data.shape[0])
    _adaptive_widths(
        np.ascontiguousarray(stamps.data, dtype=np.float64),
        np.ascontiguousarray(stamps.valid),
        float(start_sigma_px),
        int(n_iter),
        out,
    )
    return out
