"""Sub-pixel centroid methods on postage stamps, vectorised over stars.

Every method takes :class:`Stamps` (background already subtracted) and returns
a :class:`MethodResult` of positions relative to each stamp's centre pixel,
flux, fitted width, per-star 1-sigma position uncertainty and flags.

Notation: ``S_i`` the background-subtracted pixel values, ``u_i, v_i`` pixel
offsets (x, y) from the stamp centre, ``n`` the background noise per pixel,
``g`` the gain (e-/ADU), ``P_i`` the unit-flux pixel-integrated Gaussian
``E(u) E(v)`` with ``E(u) = (erf((u + 1/2 - x)/(sqrt(2) s)) - erf((u - 1/2 - x)/(sqrt(2) s)))/2``.
The per-pixel variance model is ``n^2 + max(F P_i, 0) / g``.

* ``cog``: centre of gravity of the pixels above ``cog_threshold_sigma * n``.
  Its uncertainty is the linear propagation ``sum (u_i - x)^2 var_i / (sum S_i)^2``;
  the threshold makes its error depend on the sub-pixel phase (the S-curve).
* ``wcog``: one pass of a Gaussian weight ``w_i = exp(-r_i^2 / (2 s_w^2))``
  centred on the ``cog`` result, with the analytic bias correction for a
  Gaussian star of effective width ``s_e`` (``s_e^2 = s^2 + 1/12``): the weighted
  centroid moves only ``s_w^2 / (s_e^2 + s_w^2)`` of the way to the star.
* ``iwcog``: the same weight re-centred until ``sum w_i S_i (u_i - x) = 0``,
  with ``s_w = s_e`` of the frame's PSF.  This is the maximum-likelihood
  estimate for a Gaussian PSF under uniform noise, so it reaches the
  Cramer-Rao bound when the background dominates and is within 1.15x of it
  when photon noise dominates.  Each step is scaled by ``(s_e^2 + s_w^2)/s_w^2``
  (exact for a Gaussian star), so it converges in 2-4 iterations.  Its
  uncertainty comes from implicit differentiation of the fixed point:
  ``var(x) = sum w_i^2 (u_i - x)^2 var_i / (sum w_i F P_i (1 - (u_i - x)^2 / s_w^2))^2``.
* ``gauss``: least-squares fit of ``F P_i(x, y, s) + B`` with
  :func:`scipy.optimize.least_squares` (Levenberg-Marquardt, analytic
  Jacobian), weighted by the variance model at the starting point (IWCoG);
  saturated pixels are left out.  Its uncertainty is the covariance
  ``(J^T J)^-1`` of the weighted Jacobian.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.special import erf

from startrack.centroid.flags import (
    FLAG_EDGE,
    FLAG_FAILED,
    FLAG_MASKED_PIXELS,
    FLAG_NOT_CONVERGED,
    FLAG_SATURATED,
)

__all__ = [
    "METHODS",
    "MethodResult",
    "Stamps",
    "adaptive_width",
    "extract_stamps",
    "iwcog_positions",
    "measure_cog",
    "measure_gauss",
    "measure_iwcog",
    "measure_wcog",
    "pixel_gaussian_1d",
]

METHODS = ("cog", "wcog", "iwcog", "gauss")

_SQRT2 = math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_PIXEL_VAR = 1.0 / 12.0


@dataclass(frozen=True, kw_only=True)
class Stamps:
    """Background-subtracted postage stamps around integer centres.

    Attributes
    ----------
    data : ndarray, shape (N, S, S)
        Pixel values minus the local background (0 where invalid).
    valid : ndarray of bool, shape (N, S, S)
        Inside the image and finite.
    saturated : ndarray of bool, shape (N, S, S)
    x_px, y_px : ndarray of int, shape (N,)
        Image column and row of each stamp's centre pixel.
    background_adu, noise_adu : ndarray, shape (N,)
        Local background (already subtracted) and per-pixel noise.
    half_px : int
        Stamp half-size; ``S = 2 * half_px + 1``.
    """

    data: NDArray[np.float64]
    valid: NDArray[np.bool_]
    saturated: NDArray[np.bool_]
    x_px: NDArray[np.int64]
    y_px: NDArray[np.int64]
    background_adu: NDArray[np.float64]
    noise_adu: NDArray[np.float64]
    half_px: int

    @property
    def offsets(self) -> NDArray[np.float64]:
        """Pixel offsets ``-half .. half`` of the stamp columns (and rows)."""
        return np.arange(-self.half_px, self.half_px + 1, dtype=np.float64)

    def base_flags(self) -> NDArray[np.int64]:
        """Edge, saturation and masked-pixel flags of each stamp."""
        n = self.data.shape[0]
        flags = np.zeros(n, dtype=np.int64)
        flags[self.saturated.reshape(n, -1).any(axis=1)] |= FLAG_SATURATED
        flags[self.outside.reshape(n, -1).any(axis=1)] |= FLAG_EDGE
        masked = ~self.valid & ~self.outside
        flags[masked.reshape(n, -1).any(axis=1)] |= FLAG_MASKED_PIXELS
        return flags

    @property
    def outside(self) -> NDArray[np.bool_]:
        h = self.half_px
        u = np.arange(-h, h + 1)
        shape = self._image_shape
        cols = self.x_px[:, None] + u[None, :]
        rows = self.y_px[:, None] + u[None, :]
        out_c = (cols < 0) | (cols >= shape[1])
        out_r = (rows < 0) | (rows >= shape[0])
        return out_r[:, :, None] | out_c[:, None, :]

    _image_shape: tuple[int, int] = (0, 0)


@dataclass(frozen=True, kw_only=True)
class MethodResult:
    """Per-star output of a centroid method (positions relative to stamp centres).

    Attributes
    ----------
    dx_px, dy_px : ndarray
        Position minus the stamp centre pixel.
    flux_adu : ndarray
        Total flux above background.
    width_px : ndarray
        Gaussian sigma of the star before pixel integration.
    sigma_px : ndarray
        1-sigma position uncertainty per axis (RMS of the x and y values).
    sigma_x_px, sigma_y_px : ndarray
    background_adu : ndarray
        Background used (fitted for ``gauss``).
    flags : ndarray of int
    n_iter : ndarray of int
    """

    dx_px: NDArray[np.float64]
    dy_px: NDArray[np.float64]
    flux_adu: NDArray[np.float64]
    width_px: NDArray[np.float64]
    sigma_px: NDArray[np.float64]
    sigma_x_px: NDArray[np.float64]
    sigma_y_px: NDArray[np.float64]
    background_adu: NDArray[np.float64]
    flags: NDArray[np.int64]
    n_iter: NDArray[np.int64]


def extract_stamps(
    image: NDArray,
    x_px: NDArray,
    y_px: NDArray,
    half_px: int,
    *,
    background_adu: NDArray,
    noise_adu: NDArray,
    invalid: NDArray[np.bool_] | None = None,
    saturation_adu: float | None = None,
) -> Stamps:
    """Cut ``(2*half_px + 1)^2`` stamps centred on integer pixels ``(x_px, y_px)``.

    Pixels outside the image or flagged ``invalid`` get ``valid = False`` and value 0.
    """
    h = int(half_px)
    xi = np.asarray(x_px, dtype=np.int64)
    yi = np.asarray(y_px, dtype=np.int64)
    rows_img, cols_img = image.shape
    u = np.arange(-h, h + 1)
    cols = xi[:, None] + u[None, :]
    rows = yi[:, None] + u[None, :]
    inside = ((rows >= 0) & (rows < rows_img))[:, :, None] & ((cols >= 0) & (cols < cols_img))[
        :, None, :
    ]
    rc = np.clip(rows, 0, rows_img - 1)[:, :, None]
    cc = np.clip(cols, 0, cols_img - 1)[:, None, :]
    raw = image[rc, cc].astype(np.float64)
    valid = inside & np.isfinite(raw)
    if invalid is not None:
        valid &= ~invalid[rc, cc]
    if saturation_adu is not None:
        saturated = valid & (raw >= saturation_adu)
    else:
        saturated = np.zeros(raw.shape, dtype=bool)
    bkg = np.asarray(background_adu, dtype=np.float64)
    data = np.where(valid, raw - bkg[:, None, None], 0.0)
    return Stamps(
        data=data,
        valid=valid,
        saturated=saturated,
        x_px=xi,
        y_px=yi,
        background_adu=bkg,
        noise_adu=np.asarray(noise_adu, dtype=np.float64),
        half_px=h,
        _image_shape=(rows_img, cols_img),
    )


def pixel_gaussian_1d(
    u: NDArray[np.float64], mu: NDArray[np.float64], sigma: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Fraction of a unit 1-D Gaussian ``(mu, sigma)`` falling in pixels ``[u-1/2, u+1/2]``.

    ``u`` has shape (S,), ``mu`` and ``sigma`` shape (N,); returns (N, S).
    """
    return _edge_profile(u, np.asarray(mu, dtype=float), np.asarray(sigma, dtype=float))


def _variance(stamps: Stamps, model: NDArray[np.float64], gain: float) -> NDArray[np.float64]:
    return stamps.noise_adu[:, None, None] ** 2 + np.maximum(model, 0.0) / gain


def _psf_model(stamps: Stamps, dx: NDArray, dy: NDArray, sigma_px: NDArray) -> NDArray[np.float64]:
    u = stamps.offsets
    ex = pixel_gaussian_1d(u, dx, sigma_px)
    ey = pixel_gaussian_1d(u, dy, sigma_px)
    return ey[:, :, None] * ex[:, None, :]


def _finish(
    stamps: Stamps,
    dx: NDArray,
    dy: NDArray,
    flux: NDArray,
    width: NDArray,
    var_x: NDArray,
    var_y: NDArray,
    flags: NDArray,
    n_iter: NDArray,
    background: NDArray | None = None,
) -> MethodResult:
    h = stamps.half_px
    bad = ~(np.isfinite(dx) & np.isfinite(dy)) | (np.abs(dx) > h) | (np.abs(dy) > h)
    bad |= ~(np.isfinite(var_x) & np.isfinite(var_y)) | (var_x <= 0) | (var_y <= 0)
    flags = flags.copy()
    flags[bad] |= FLAG_FAILED
    nan = np.where(bad, np.nan, 1.0)
    sx, sy = np.sqrt(np.abs(var_x)) * nan, np.sqrt(np.abs(var_y)) * nan
    return MethodResult(
        dx_px=dx * nan,
        dy_px=dy * nan,
        flux_adu=np.where(bad, np.nan, flux),
        width_px=np.where(bad, np.nan, width),
        sigma_px=np.sqrt(0.5 * (sx**2 + sy**2)),
        sigma_x_px=sx,
        sigma_y_px=sy,
        background_adu=stamps.background_adu.copy() if background is None else background,
        flags=flags,
        n_iter=n_iter,
    )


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
        psf = np.broadcast_to(np.asarray(psf_sigma_px, dtype=float), (n,)).copy()
        x0, y0 = np.nan_to_num(dx), np.nan_to_num(dy)
        # Flux of the model: the thresholded sum is a known fraction of it.
        p = _psf_model(stamps, x0, y0, psf)
        with np.errstate(invalid="ignore", divide="ignore"):
            flux = total / np.where(sel, p, 0.0).sum(axis=(1, 2))
        model = np.nan_to_num(flux)[:, None, None] * p
        mx, my, *_ = _cog_core(model, stamps.valid, stamps.noise_adu, u, threshold_sigma)
        dx, dy = dx - (mx - x0), dy - (my - y0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = u[None, None, :] - dx[:, None, None]
        vy = u[None, :, None] - dy[:, None, None]
        var = _variance(stamps, wts, gain_e_per_adu) * sel
        var_x = (ux**2 * var).sum(axis=(1, 2)) / total**2
        var_y = (vy**2 * var).sum(axis=(1, 2)) / total**2
        m2 = 0.5 * ((wts * (ux**2 + vy**2)).sum(axis=(1, 2))) / total
        width = np.sqrt(np.maximum(m2 - _PIXEL_VAR, 0.0))
    flags = stamps.base_flags()
    flags[~(total > 0)] |= FLAG_FAILED
    return _finish(stamps, dx, dy, total, width, var_x, var_y, flags, np.ones_like(flags))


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
    p = _psf_model(stamps, dx, dy, psf_sigma)
    with np.errstate(invalid="ignore", divide="ignore"):
        flux = sws / (w * p).sum(axis=(1, 2))
        model = flux[:, None, None] * p
        var = _variance(stamps, model, gain)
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
        width = np.where((m2 > 0) & (m2 < sigma_w**2), np.sqrt(np.abs(se2 - _PIXEL_VAR)), np.nan)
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
    psf = np.broadcast_to(np.asarray(psf_sigma_px, dtype=float), (n,)).copy()
    se = np.sqrt(psf**2 + _PIXEL_VAR)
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
    return _finish(stamps, dx, dy, flux, width, var_x, var_y, flags, np.ones(n, dtype=np.int64))


def _profiles(u: NDArray, d: NDArray, sigma: NDArray):
    """Pixel-integrated unit Gaussian per axis and its derivative w.r.t. the centre."""
    sc = sigma[:, None]
    a = (u[None, :] + 0.5 - d[:, None]) / sc
    b = (u[None, :] - 0.5 - d[:, None]) / sc
    e = 0.5 * (erf(a / _SQRT2) - erf(b / _SQRT2))
    de = -(np.exp(-0.5 * a**2) - np.exp(-0.5 * b**2)) * (_INV_SQRT_2PI / sc)
    return e, de


def _edge_profile(u: NDArray, d: NDArray, sigma: NDArray) -> NDArray:
    """Pixel-integrated unit Gaussian, (N, S): one erf per pixel edge, differenced."""
    edges = np.append(u - 0.5, u[-1] + 0.5)
    c = erf((edges[None, :] - d[:, None]) / (_SQRT2 * sigma[:, None]))
    return 0.5 * (c[:, 1:] - c[:, :-1])


def _iwcog_weights(u, dx, dy, psf, noise2, flux, gain, valid, noise_weighted):
    ex = _edge_profile(u, dx, psf)
    ey = _edge_profile(u, dy, psf)
    p = ey[:, :, None] * ex[:, None, :]
    if not noise_weighted:
        return p * valid, p, None
    var = noise2[:, None, None] + np.maximum(flux, 0.0)[:, None, None] * p / gain
    return p / var * valid, p, var


def _iterate_iwcog(
    data: NDArray,
    valid: NDArray,
    u: NDArray,
    dx: NDArray,
    dy: NDArray,
    psf: NDArray,
    noise2: NDArray,
    gain: float,
    *,
    noise_weighted: bool,
    max_iter: int,
    tol_px: float,
    lim_px: float,
    flux0: NDArray | None = None,
):
    """Fixed point of ``sum w S (u - x) = 0`` by secant steps, vectorised over stars.

    ``flux0`` is the starting flux when known (default: the matched-filter estimate).
    """
    n = data.shape[0]
    dx, dy = dx.copy(), dy.copy()
    if flux0 is None:
        # Starting flux: the matched-filter estimate sum P S / sum P^2.
        _, p, _ = _iwcog_weights(u, dx, dy, psf, noise2, np.zeros(n), gain, valid, False)
        with np.errstate(invalid="ignore", divide="ignore"):
            flux = np.nan_to_num((p * data).sum(axis=(1, 2)) / (p * p * valid).sum(axis=(1, 2)))
    else:
        flux = np.array(flux0, dtype=float)
    n_iter = np.zeros(n, dtype=np.int64)
    active = np.ones(n, dtype=bool)
    failed = np.zeros(n, dtype=bool)
    with np.errstate(invalid="ignore", divide="ignore"):
        _secant_loop(
            data,
            valid,
            u,
            dx,
            dy,
            psf,
            noise2,
            gain,
            flux,
            n_iter,
            active,
            failed,
            noise_weighted=noise_weighted,
            max_iter=max_iter,
            tol_px=tol_px,
            lim_px=lim_px,
        )
    return dx, dy, flux, n_iter, active, failed


def _secant_loop(
    data,
    valid,
    u,
    dx,
    dy,
    psf,
    noise2,
    gain,
    flux,
    n_iter,
    active,
    failed,
    *,
    noise_weighted,
    max_iter,
    tol_px,
    lim_px,
):
    """The iterations of :func:`_iterate_iwcog`, updating its arrays in place.

    Works on a compacted copy of the still-active stars (flattened stamps, x
    and y side by side), so an iteration costs a fixed handful of array
    operations whatever the star count; the moments come from one matrix
    product with the stamp columns ``(1, u, v)``.  The per-pixel arrays are
    float32 (twice as fast; sums of <= 31^2 terms stay good to ~1e-6, far
    below the 1e-4 px tolerance), positions and steps float64.
    """
    f32 = np.float32
    n, s = data.shape[0], u.size
    edges = np.append(u - 0.5, u[-1] + 0.5).astype(f32)
    # Flattened (row-major) stamp: the column offset u varies fastest.
    moments = np.column_stack([np.ones(s * s), np.tile(u, s), np.repeat(u, s)]).astype(f32)
    ia = np.arange(n)
    d_a = data.reshape(n, -1).astype(f32)
    v_a = valid.reshape(n, -1).astype(f32)
    q = np.column_stack([dx, dy])  # (m, 2) current position
    f_a = flux.copy()
    it_a = n_iter.copy()
    fail_a = np.zeros(n, dtype=bool)
    n2_a = noise2.astype(f32)
    scale_a = (1.0 / (_SQRT2 * psf))[:, None, None].astype(f32)
    inv_gain = 1.0 / gain
    prev = None
    live = np.ones(n, dtype=bool)
    for _ in range(max_iter):
        if not live.all():
            done = np.flatnonzero(~live)
            g = ia[done]
            dx[g], dy[g] = q[done, 0], q[done, 1]
            flux[g], n_iter[g] = f_a[done], it_a[done]
            failed[g] |= fail_a[done]
            active[g] = False
            keep = np.flatnonzero(live)
            if keep.size == 0:
                return
            ia, d_a, v_a, q = ia[keep], d_a[keep], v_a[keep], q[keep]
            f_a, it_a, fail_a = f_a[keep], it_a[keep], fail_a[keep]
            n2_a, scale_a = n2_a[keep], scale_a[keep]
            prev = (prev[0][keep], prev[1][keep])
        c = erf((edges[None, None, :] - q[:, :, None].astype(f32)) * scale_a)
        e = 0.5 * (c[:, :, 1:] - c[:, :, :-1])  # (m, 2, S): x and y profiles
        p = (e[:, 1, :, None] * e[:, 0, None, :]).reshape(q.shape[0], -1)
        if noise_weighted:
            a = (np.maximum(f_a, 0.0) * inv_gain).astype(f32)
            w = p / (n2_a[:, None] + a[:, None] * p) * v_a
        else:
            w = p * v_a
        mom = ((w * d_a) @ moments).astype(np.float64)
        sws = mom[:, 0]
        ok = sws > 0
        r = mom[:, 1:] / sws[:, None] - q
        f_a = np.where(ok, sws / np.einsum("ij,ij->i", w, p).astype(np.float64), f_a)
        ok &= np.isfinite(r).all(axis=1)
        r[~ok] = 0.0
        # Secant step on the residual r(x) = c(x) - x; the first step (and any
        # ill-conditioned one) uses gain 1.5, which contracts both for the
        # matched Gaussian weight (ideal gain 2) and a flat one (ideal gain 1).
        if prev is None:
            step = 1.5 * r
        else:
            sec = (q - prev[0]) / (prev[1] - r)
            step = np.where(np.isfinite(sec) & (sec > 0.5) & (sec < 4.0), sec, 1.5) * r
        prev = (q, r)
        # Limit a step to one pixel: noise on a faint star must not throw it out.
        step = np.minimum(np.maximum(step, -1.0), 1.0)
        q = q + step
        it_a = it_a + 1
        out = (np.abs(q) > lim_px).any(axis=1)
        fail_a = fail_a | ~ok | out
        live = ((step * step).sum(axis=1) >= tol_px * tol_px) & ok & ~out
    dx[ia], dy[ia] = q[:, 0], q[:, 1]
    flux[ia], n_iter[ia] = f_a, it_a
    failed[ia] |= fail_a
    active[ia[~live]] = False


def _iwcog_fixed_point(
    stamps: Stamps,
    psf_sigma_px: NDArray | float,
    start: tuple[NDArray, NDArray] | None,
    gain_e_per_adu: float,
    max_iter: int,
    tol_px: float,
    noise_weighted: bool,
):
    """The IWCoG iteration from ``start`` (default: CoG of the central 3 x 3)."""
    n = stamps.data.shape[0]
    psf = np.broadcast_to(np.asarray(psf_sigma_px, dtype=float), (n,)).copy()
    h = stamps.half_px
    if start is None:
        # Start from the centre of gravity of the central 3 x 3 (saves ~2 iterations).
        core3 = np.maximum(stamps.data[:, h - 1 : h + 2, h - 1 : h + 2], 0.0)
        tot = core3.sum(axis=(1, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            dx0 = (core3.sum(axis=1) @ np.array([-1.0, 0.0, 1.0])) / tot
            dy0 = (core3.sum(axis=2) @ np.array([-1.0, 0.0, 1.0])) / tot
        dx0 = np.where(np.isfinite(dx0), dx0, 0.0)
        dy0 = np.where(np.isfinite(dy0), dy0, 0.0)
    else:
        dx0 = np.nan_to_num(np.asarray(start[0], dtype=float), nan=0.0)
        dy0 = np.nan_to_num(np.asarray(start[1], dtype=float), nan=0.0)
    u = stamps.offsets
    lim = h - 0.5
    noise2 = stamps.noise_adu**2
    valid = stamps.valid
    g = float(gain_e_per_adu)
    dx, dy, flux, n_iter, active, failed = _iterate_iwcog(
        stamps.data,
        valid,
        u,
        dx0,
        dy0,
        psf,
        noise2,
        g,
        noise_weighted=noise_weighted,
        max_iter=max_iter,
        tol_px=tol_px,
        lim_px=lim,
    )
    return dx, dy, flux, n_iter, active, failed, psf


def iwcog_positions(
    stamps: Stamps,
    *,
    psf_sigma_px: NDArray | float,
    start: tuple[NDArray, NDArray] | None = None,
    gain_e_per_adu: float = 1.0,
    max_iter: int = 12,
    tol_px: float = 1e-4,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """IWCoG fixed point only: ``(dx_px, dy_px, flux_adu)``, NaN where it failed.

    No sub-pixel-phase correction and no uncertainties: the cheap inner step
    of iterative deblending, where only the neighbours' model positions matter.
    """
    dx, dy, flux, _, _, failed, _ = _iwcog_fixed_point(
        stamps, psf_sigma_px, start, gain_e_per_adu, max_iter, tol_px, True
    )
    bad = failed | ~(flux > 0)
    return np.where(bad, np.nan, dx), np.where(bad, np.nan, dy), flux


def measure_iwcog(
    stamps: Stamps,
    *,
    psf_sigma_px: NDArray | float,
    start: tuple[NDArray, NDArray] | None = None,
    gain_e_per_adu: float = 1.0,
    max_iter: int = 12,
    tol_px: float = 1e-4,
    noise_weighted: bool = True,
    correct_phase: bool = True,
) -> MethodResult:
    """Iteratively weighted centre of gravity with a Gaussian weight of the PSF's width.

    The weight is the pixel-integrated Gaussian PSF ``P_i`` at the current
    position, divided (``noise_weighted``) by the pixel variance model
    ``n^2 + F P_i / g``: the maximum-likelihood weighting, which is the
    Gaussian when the background dominates and flat (plain CoG) when photon
    noise does, so the estimator stays near the Cramer-Rao bound in both
    regimes (a pure Gaussian weight loses a factor 4/3 in RMS to photon noise).
    With ``correct_phase`` the sub-pixel-phase bias of a weighted centroid of
    a pixel-integrated star (~0.01 px for sigma 0.7 px) is removed: the same
    iteration runs on the noiseless model placed at the result and its offset
    is subtracted.  The uncertainty is the implicit-differentiation
    (sandwich) variance of the fixed point under the variance model.
    """
    h = stamps.half_px
    u = stamps.offsets
    lim = h - 0.5
    noise2 = stamps.noise_adu**2
    valid = stamps.valid
    g = float(gain_e_per_adu)
    dx, dy, flux, n_iter, active, failed, psf = _iwcog_fixed_point(
        stamps, psf_sigma_px, start, g, max_iter, tol_px, noise_weighted
    )
    if correct_phase:
        f_model = np.maximum(np.nan_to_num(flux), 0.0)
        model = f_model[:, None, None] * _psf_model(stamps, dx, dy, psf) * valid
        mx, my, *_ = _iterate_iwcog(
            model,
            valid,
            u,
            dx,
            dy,
            psf,
            noise2,
            g,
            noise_weighted=noise_weighted,
            max_iter=2,
            tol_px=1e-7,
            lim_px=lim + 1.0,
            flux0=f_model,  # the model's matched-filter flux, exactly
        )
        dx, dy = 2.0 * dx - mx, 2.0 * dy - my
    # Sandwich variance: F(x) = sum w S (u - x), dF/dx = sum S (w'(u - x) - w).
    ex, dex = _profiles(u, dx, psf)
    ey, dey = _profiles(u, dy, psf)
    p = ey[:, :, None] * ex[:, None, :]
    model = np.maximum(flux, 0.0)[:, None, None] * p
    var = noise2[:, None, None] + model / g
    # Per-axis offsets (n, S); the sums below factor over rows and columns.
    ux = u[None, :] - dx[:, None]
    vy = u[None, :] - dy[:, None]
    if noise_weighted:
        w = p / var * valid
        shrink = noise2[:, None, None] / var**2 * valid  # d(P/var)/dP with F fixed
    else:
        w = p * valid
        shrink = valid.astype(float)
    ms = model * shrink
    c = w * w * var
    wg = p * valid * stamps.data
    with np.errstate(invalid="ignore", divide="ignore"):
        wm = (model * w).sum(axis=(1, 2))
        # sum model shrink ey_i dex_j ux_j (and the y counterpart).
        den_x = wm - (np.einsum("nij,ni->nj", ms, ey) * dex * ux).sum(axis=1)
        den_y = wm - (np.einsum("nij,nj->ni", ms, ex) * dey * vy).sum(axis=1)
        var_x = (c.sum(axis=1) * ux**2).sum(axis=1) / den_x**2
        var_y = (c.sum(axis=2) * vy**2).sum(axis=1) / den_y**2
        sws = (w * stamps.data).sum(axis=(1, 2))
        # Width from the second moment under the plain Gaussian (PSF) weight.
        m2 = (
            0.5
            * ((wg.sum(axis=1) * ux**2).sum(axis=1) + (wg.sum(axis=2) * vy**2).sum(axis=1))
            / wg.sum(axis=(1, 2))
        )
    width = _width_from_moment(m2, psf)
    flags = stamps.base_flags()
    flags[active] |= FLAG_NOT_CONVERGED
    flags[failed | ~(sws > 0) | ~(flux > 0)] |= FLAG_FAILED
    dx = np.where(failed, np.nan, dx)
    return _finish(stamps, dx, dy, flux, width, var_x, var_y, flags, n_iter)


def _width_from_moment(m2: NDArray, psf: NDArray) -> NDArray:
    """Star sigma from the second moment under a Gaussian weight of the PSF's width.

    For a Gaussian weight of variance ``s_w^2`` and a star of ``s_e^2``:
    ``m = s_e^2 s_w^2 / (s_e^2 + s_w^2)``.
    """
    sw2 = psf**2 + _PIXEL_VAR
    with np.errstate(invalid="ignore", divide="ignore"):
        se2 = m2 * sw2 / (sw2 - m2)
        ok = (m2 > 0) & (m2 < sw2) & (se2 > _PIXEL_VAR)
        return np.where(ok, np.sqrt(np.abs(se2 - _PIXEL_VAR)), np.nan)


def adaptive_width(
    stamps: Stamps, *, start_sigma_px: float = 1.5, n_iter: int = 12
) -> NDArray[np.float64]:
    """Gaussian sigma (before pixel integration) of each star by adaptive moments.

    The weight width follows ``s_w^2 <- 2 m`` (``m`` the weighted second moment
    per axis), whose fixed point for a Gaussian star is ``s_w = s_e``; returns
    ``sqrt(s_e^2 - 1/12)`` or NaN when it does not settle.
    """
    n = stamps.data.shape[0]
    sw = np.full(n, float(start_sigma_px))
    dx = np.zeros(n)
    dy = np.zeros(n)
    s = stamps.data
    lim = float(stamps.half_px)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for _ in range(n_iter):
            ux, vy, w = _weighted_terms(stamps, dx, dy, sw)
            ws = w * s
            sws = ws.sum(axis=(1, 2))
            dx = dx + 2.0 * (ws * ux).sum(axis=(1, 2)) / sws
            dy = dy + 2.0 * (ws * vy).sum(axis=(1, 2)) / sws
            dx = np.clip(np.nan_to_num(dx), -lim, lim)
            dy = np.clip(np.nan_to_num(dy), -lim, lim)
            m2 = 0.5 * (ws * (ux**2 + vy**2)).sum(axis=(1, 2)) / sws
            sw = np.clip(np.sqrt(np.abs(2.0 * m2)), 0.3, lim / 2.0)
        se2 = sw**2
        good = np.isfinite(m2) & (m2 > 0) & (sw < lim / 2.0) & (se2 > _PIXEL_VAR)
    return np.where(good, np.sqrt(np.abs(se2 - _PIXEL_VAR)), np.nan)


def _profile_1d(edges: NDArray, centre: float, sigma: float):
    """1-D pixel-integrated unit Gaussian over pixels with ``edges`` (S + 1), and its
    derivatives w.r.t. centre and sigma (the edge terms are shared by neighbours)."""
    z = (edges - centre) / sigma
    c = 0.5 * erf(z / _SQRT2)
    phi = np.exp(-0.5 * z * z) * _INV_SQRT_2PI
    zphi = z * phi
    e = c[1:] - c[:-1]
    de = -(phi[1:] - phi[:-1]) / sigma
    ds = -(zphi[1:] - zphi[:-1]) / sigma
    return e, de, ds


def _gauss_one(data: NDArray, inv_sigma: NDArray, u: NDArray, p0: NDArray, max_nfev: int):
    """Fit one stamp (pixels with ``inv_sigma == 0`` are ignored).

    Returns (params, J^T J at the solution (5, 5), success, nfev).
    """
    iy, ix = np.nonzero(inv_sigma)
    d = data[iy, ix]
    inv = inv_sigma[iy, ix]
    edges = np.append(u - 0.5, u[-1] + 0.5)
    cache: dict[str, object] = {"p": None}

    def parts(p):
        # MINPACK asks for the residual and the Jacobian at the same point.
        key = p.tobytes()  # cheaper than np.array_equal for 5 numbers
        if cache["p"] != key:
            s = abs(p[3]) + 1e-9
            cache["p"] = key
            cache["v"] = (*_profile_1d(edges, p[0], s), *_profile_1d(edges, p[1], s))
        return cache["v"]

    def fun(p):
        ex, _, _, ey, _, _ = parts(p)
        return (p[2] * ey[iy] * ex[ix] + p[4] - d) * inv

    def jac(p):
        ex, dex, dsx, ey, dey, dsy = parts(p)
        exi, eyi = ex[ix], ey[iy]
        j = np.empty((iy.size, 5))
        j[:, 0] = p[2] * eyi * dex[ix]
        j[:, 1] = p[2] * dey[iy] * exi
        j[:, 2] = eyi * exi
        j[:, 3] = p[2] * np.sign(p[3]) * (dsy[iy] * exi + eyi * dsx[ix])
        j[:, 4] = 1.0
        return j * inv[:, None]

    res = least_squares(fun, p0, jac=jac, method="lm", xtol=1e-8, ftol=1e-10, max_nfev=max_nfev)
    j = jac(res.x)
    return res.x, j.T @ j, bool(res.status > 0), int(res.nfev)


def measure_gauss(
    stamps: Stamps,
    *,
    psf_sigma_px: NDArray | float,
    start: MethodResult | None = None,
    gain_e_per_adu: float = 1.0,
    max_nfev: int = 60,
) -> MethodResult:
    """2-D pixel-integrated Gaussian least-squares fit (x, y, flux, sigma, background)."""
    n = stamps.data.shape[0]
    psf = np.broadcast_to(np.asarray(psf_sigma_px, dtype=float), (n,)).copy()
    if start is None:
        start = measure_iwcog(stamps, psf_sigma_px=psf, gain_e_per_adu=gain_e_per_adu)
    x0 = np.nan_to_num(start.dx_px, nan=0.0)
    y0 = np.nan_to_num(start.dy_px, nan=0.0)
    f0 = np.where(np.isfinite(start.flux_adu) & (start.flux_adu > 0), start.flux_adu, 0.0)
    # Fixed weights from the starting model keep the Jacobian exact and the
    # weights independent of the noise in each pixel.
    model0 = f0[:, None, None] * _psf_model(stamps, x0, y0, psf)
    sigma_pix = np.sqrt(_variance(stamps, model0, gain_e_per_adu))
    fit = stamps.valid & ~stamps.saturated
    u = stamps.offsets
    flags = stamps.base_flags()
    usable = fit.reshape(n, -1).sum(axis=1) >= 8
    flags[~usable] |= FLAG_FAILED
    out = np.full((n, 5), np.nan)
    var = np.full((n, 2), np.nan)
    nfev = np.zeros(n, dtype=np.int64)
    inv_all = np.where(fit, 1.0 / sigma_pix, 0.0)
    fisher = np.full((n, 5, 5), np.nan)
    for k in np.flatnonzero(usable):
        p0 = np.array([x0[k], y0[k], max(f0[k], 1e-3), psf[k], 0.0])
        try:
            p, fisher[k], ok, nfev[k] = _gauss_one(stamps.data[k], inv_all[k], u, p0, max_nfev)
        except (ValueError, np.linalg.LinAlgError):
            flags[k] |= FLAG_FAILED
            continue
        if not ok:
            flags[k] |= FLAG_NOT_CONVERGED
        p[3] = abs(p[3])
        if not (p[2] > 0 and 0.05 < p[3] < stamps.half_px):
            flags[k] |= FLAG_FAILED
        out[k] = p
    # Covariances (J^T J)^-1 of all stars in one batched inversion.
    good = np.isfinite(fisher).all(axis=(1, 2))
    if good.any():
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            det = np.linalg.det(fisher[good])
        inv_ok = np.flatnonzero(good)[np.abs(det) > 0]
        if inv_ok.size:
            cov = np.linalg.inv(fisher[inv_ok])
            var[inv_ok, 0], var[inv_ok, 1] = cov[:, 0, 0], cov[:, 1, 1]
    bkg = stamps.background_adu + np.nan_to_num(out[:, 4])
    return _finish(
        stamps, out[:, 0], out[:, 1], out[:, 2], out[:, 3], var[:, 0], var[:, 1], flags, nfev, bkg
    )
