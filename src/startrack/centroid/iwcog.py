"""Iteratively weighted centre of gravity (IWCoG), vectorised over stars.

The weight is the pixel-integrated Gaussian PSF ``P_i`` at the current
position (divided, ``noise_weighted``, by the pixel variance model
``n^2 + F P_i / g``), re-centred until ``sum w_i S_i (u_i - x) = 0``.  This is
the maximum-likelihood estimate for a Gaussian PSF, so it reaches the
Cramer-Rao bound when the background dominates and stays near it when photon
noise does.  Secant steps converge in 2-4 iterations.  The uncertainty comes
from implicit differentiation of the fixed point (the sandwich variance)
``var(x) = sum w_i^2 (u_i - x)^2 var_i / (dF/dx)^2``.

:func:`_iterate_iwcog` is the kernel (arrays in, arrays out, no Python
objects): the part a compiled version replaces.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from startrack.centroid.flags import FLAG_FAILED, FLAG_NOT_CONVERGED
from startrack.centroid.moments import width_from_moment
from startrack.centroid.stamps import (
    MethodResult,
    Stamps,
    finish_result,
    per_star,
    psf_model,
)
from startrack.pixel_gaussian import (
    pixel_edges,
    pixel_fractions,
    pixel_fractions_and_derivatives,
    pixel_fractions_f32,
)

__all__ = ["iwcog_positions", "measure_iwcog"]

_SQRT2 = float(np.sqrt(2.0))


class _Iteration(NamedTuple):
    """Settings of one IWCoG iteration (a plain tuple: a compiled kernel takes it)."""

    noise_weighted: bool
    max_iter: int
    tol_px: float
    lim_px: float


def _iterate_iwcog(
    data: NDArray,
    valid: NDArray,
    u: NDArray,
    dx: NDArray,
    dy: NDArray,
    psf: NDArray,
    noise2: NDArray,
    gain: float,
    it: _Iteration,
    flux0: NDArray | None = None,
):
    """Fixed point of ``sum w S (u - x) = 0`` by secant steps, vectorised over stars.

    Stops a star when its step is below ``it.tol_px``, fails it beyond
    ``it.lim_px`` from the stamp centre.  ``flux0`` is the starting flux when
    known (default: the matched-filter estimate ``sum P S / sum P^2``).

    Works on a compacted copy of the still-active stars (flattened stamps,
    x and y side by side), so an iteration costs a fixed handful of array
    operations whatever the star count; the moments come from one matrix
    product with the stamp columns ``(1, u, v)``.  The per-pixel arrays are
    float32 (twice as fast; sums of <= 31^2 terms stay good to ~1e-6, far
    below the 1e-4 px tolerance), positions and steps float64.

    Returns
    -------
    dx, dy, flux, n_iter, active, failed : ndarray, shape (N,)
        ``active``: still moving after ``it.max_iter`` (not converged).
    """
    n = data.shape[0]
    dx, dy = dx.copy(), dy.copy()
    with np.errstate(invalid="ignore", divide="ignore"):
        if flux0 is None:
            p = pixel_fractions(u, dy, psf)[:, :, None] * pixel_fractions(u, dx, psf)[:, None, :]
            flux = np.nan_to_num((p * data).sum(axis=(1, 2)) / (p * p * valid).sum(axis=(1, 2)))
        else:
            flux = np.array(flux0, dtype=float)
        n_iter = np.zeros(n, dtype=np.int64)
        active = np.ones(n, dtype=bool)
        failed = np.zeros(n, dtype=bool)
        f32 = np.float32
        s = u.size
        edges = pixel_edges(u).astype(f32)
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
        for _ in range(it.max_iter):
            if not live.all():
                done = np.flatnonzero(~live)
                g = ia[done]
                dx[g], dy[g] = q[done, 0], q[done, 1]
                flux[g], n_iter[g] = f_a[done], it_a[done]
                failed[g] |= fail_a[done]
                active[g] = False
                keep = np.flatnonzero(live)
                if keep.size == 0:
                    return dx, dy, flux, n_iter, active, failed
                ia, d_a, v_a, q = ia[keep], d_a[keep], v_a[keep], q[keep]
                f_a, it_a, fail_a = f_a[keep], it_a[keep], fail_a[keep]
                n2_a, scale_a = n2_a[keep], scale_a[keep]
                prev = (prev[0][keep], prev[1][keep])
            e = pixel_fractions_f32(edges, q, scale_a)  # (m, 2, S): x and y profiles
            p = (e[:, 1, :, None] * e[:, 0, None, :]).reshape(q.shape[0], -1)
            if it.noise_weighted:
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
            out = (np.abs(q) > it.lim_px).any(axis=1)
            fail_a = fail_a | ~ok | out
            live = ((step * step).sum(axis=1) >= it.tol_px**2) & ok & ~out
        dx[ia], dy[ia] = q[:, 0], q[:, 1]
        flux[ia], n_iter[ia] = f_a, it_a
        failed[ia] |= fail_a
        active[ia[~live]] = False
        return dx, dy, flux, n_iter, active, failed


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
    psf = per_star(psf_sigma_px, n)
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
    it = _Iteration(noise_weighted, max_iter, tol_px, h - 0.5)
    noise2, g = stamps.noise_adu**2, float(gain_e_per_adu)
    out = _iterate_iwcog(stamps.data, stamps.valid, stamps.offsets, dx0, dy0, psf, noise2, g, it)
    return (*out, psf)


def iwcog_positions(
    stamps: Stamps, *, psf_sigma_px: NDArray | float, gain_e_per_adu: float, max_iter: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """IWCoG fixed point only, from the stamp centres: ``(dx_px, dy_px, flux_adu)``,
    NaN where it failed.

    No sub-pixel-phase correction and no uncertainties: the cheap inner step
    of iterative deblending, where only the neighbours' model positions matter.
    """
    dx, dy, flux, _, _, failed, _ = _iwcog_fixed_point(
        stamps, psf_sigma_px, None, gain_e_per_adu, max_iter, 1e-4, True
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
    u = stamps.offsets
    noise2 = stamps.noise_adu**2
    valid = stamps.valid
    g = float(gain_e_per_adu)
    h = stamps.half_px
    dx, dy, flux, n_iter, active, failed, psf = _iwcog_fixed_point(
        stamps, psf_sigma_px, start, g, max_iter, tol_px, noise_weighted
    )
    if correct_phase:
        # The model's matched-filter flux is f_model exactly: start from it.
        f_model = np.maximum(np.nan_to_num(flux), 0.0)
        model = f_model[:, None, None] * psf_model(stamps, dx, dy, psf) * valid
        it = _Iteration(noise_weighted, 2, 1e-7, h + 0.5)
        mx, my, *_ = _iterate_iwcog(model, valid, u, dx, dy, psf, noise2, g, it, f_model)
        dx, dy = 2.0 * dx - mx, 2.0 * dy - my
    # Sandwich variance: F(x) = sum w S (u - x), dF/dx = sum S (w'(u - x) - w).
    ex, dex, _ = pixel_fractions_and_derivatives(u, dx, psf)
    ey, dey, _ = pixel_fractions_and_derivatives(u, dy, psf)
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
    width = width_from_moment(m2, psf)
    flags = stamps.base_flags()
    flags[active] |= FLAG_NOT_CONVERGED
    flags[failed | ~(sws > 0) | ~(flux > 0)] |= FLAG_FAILED
    dx = np.where(failed, np.nan, dx)
    return finish_result(stamps, dx, dy, flux, width, var_x, var_y, flags, n_iter)
