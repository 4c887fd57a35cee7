"""Iteratively weighted centre of gravity (IWCoG), compiled per star.

The weight is the pixel-integrated Gaussian PSF ``P_i`` at the current
position (divided, ``noise_weighted``, by the pixel variance model
``n^2 + F P_i / g``), re-centred until ``sum w_i S_i (u_i - x) = 0``.  This is
the maximum-likelihood estimate for a Gaussian PSF, so it reaches the
Cramer-Rao bound when the background dominates and stays near it when photon
noise does.  Secant steps converge in 2-4 iterations.  The uncertainty comes
from implicit differentiation of the fixed point (the sandwich variance)
``var(x) = sum w_i^2 (u_i - x)^2 var_i / (dF/dx)^2``.

The kernels (numba, one star at a time, the separable profiles ``E(u)``
from :func:`startrack.pixel_gaussian.fill_fractions_tabulated`): :func:`_fixed_point`
the iteration, :func:`_sandwich` the variance and the width moment,
:func:`_measure_star` the whole measurement of one star, :func:`measure_into`
that of a stack of stamps with the method's ending (stamp flags, failed stars
blanked) written straight into the result arrays (the deblending's
re-measurement merges into them).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from startrack.centroid.flags import FLAG_FAILED, FLAG_NOT_CONVERGED
from startrack.centroid.moments import _finite, width_from_moment
from startrack.centroid.stamps import (
    MethodResult,
    Stamps,
    finish_star,
    per_star,
    stamp_flags,
)
from startrack.jit_options import NO_REFCOUNT
from startrack.pixel_gaussian import (
    fill_fractions_and_derivatives_tabulated,
    fill_fractions_tabulated,
)

__all__ = ["iwcog_positions", "measure_iwcog", "remeasure_iwcog"]

# measure_iwcog's defaults: iteration limit, convergence step (px).
_MAX_ITER, _TOL_PX = 12, 1e-4

# Reassociation lets the per-pixel sums vectorise (results change by rounding only).
_JIT = {"cache": True, "nogil": True, "error_model": "numpy", "fastmath": {"reassoc", "contract"}}
# The per-star kernels allocate nothing: without numba's reference counting
# (some hundred atomic increments a star, a fifth of the measurement's time).
_KERNEL = {**_JIT, **NO_REFCOUNT}


@numba.njit(**_KERNEL)
def _matched_flux(d, v, edges, x, y, psf, ex, ey):  # pragma: no cover - compiled
    """Matched-filter flux ``sum P S / sum P^2`` of a star at ``(x, y)``."""
    fill_fractions_tabulated(edges, x, psf, ex)
    fill_fractions_tabulated(edges, y, psf, ey)
    s = ex.size
    num = den = 0.0
    for i in range(s):
        for j in range(s):
            p = ey[i] * ex[j]
            num += p * d[i, j]
            if v[i, j]:
                den += p * p
    return _finite(num / den)


@numba.njit(**_KERNEL)
def _fixed_point(
    d, v, edges, u, x, y, psf, n2, inv_gain, nw, max_iter, tol, lim, flux, ex, ey, ready
):  # pragma: no cover - compiled
    """Fixed point of ``sum w S (u - x) = 0`` for one star by secant steps.

    ``ex, ey``: work arrays for the profiles; ``ready``: they already hold the
    profiles at the start ``(x, y)`` (one evaluation saved).  ``v``: the
    valid pixels as 0/1.

    Stops when a step is below ``tol``, fails beyond ``lim`` from the stamp
    centre.  The first step (and any ill-conditioned one) uses gain 1.5,
    which contracts both for the matched Gaussian weight (ideal gain 2) and a
    flat one (ideal gain 1); a step is at most one pixel (noise on a faint
    star must not throw it out).

    Returns
    -------
    x, y, flux, n_iter, active, failed
        ``active``: still moving after ``max_iter`` (not converged).
    """
    s = u.size
    n_iter = 0
    failed = False
    live = True
    first = True
    px = py = prx = pry = 0.0
    for it in range(max_iter):
        if it > 0 or not ready:
            fill_fractions_tabulated(edges, x, psf, ex)
            fill_fractions_tabulated(edges, y, psf, ey)
        a = max(flux, 0.0) * inv_gain
        m0 = m1 = m2 = wp = 0.0
        for i in range(s):
            eyi = ey[i]
            r0 = 0.0
            for j in range(s):
                # Branch-free (valid as 0/1) so that the row vectorises.
                p = eyi * ex[j]
                w = (p / (n2 + a * p) if nw else p) * v[i, j]
                wd = w * d[i, j]
                r0 += wd
                m1 += wd * u[j]
                wp += w * p
            m0 += r0
            m2 += r0 * u[i]
        ok = m0 > 0
        rx = m1 / m0 - x
        ry = m2 / m0 - y
        if ok:
            flux = m0 / wp
        ok = ok and math.isfinite(rx) and math.isfinite(ry)
        if not ok:
            rx = ry = 0.0
        if first:
            sx, sy = 1.5 * rx, 1.5 * ry
        else:
            gx = (x - px) / (prx - rx)
            gy = (y - py) / (pry - ry)
            sx = (gx if math.isfinite(gx) and 0.5 < gx < 4.0 else 1.5) * rx
            sy = (gy if math.isfinite(gy) and 0.5 < gy < 4.0 else 1.5) * ry
        first = False
        px, py, prx, pry = x, y, rx, ry
        sx = min(max(sx, -1.0), 1.0)
        sy = min(max(sy, -1.0), 1.0)
        x += sx
        y += sy
        n_iter += 1
        out = abs(x) > lim or abs(y) > lim
        failed = failed or not ok or out
        live = (sx * sx + sy * sy >= tol * tol) and ok and not out
        if not live:
            break
    return x, y, flux, n_iter, live, failed


@numba.njit(**_KERNEL)
def _start(d, h):  # pragma: no cover - compiled
    """Centre of gravity of the central 3 x 3 (saves ~2 iterations)."""
    tot = sx = sy = 0.0
    for i in range(-1, 2):
        for j in range(-1, 2):
            val = max(d[h + i, h + j], 0.0)
            tot += val
            sx += j * val
            sy += i * val
    x, y = sx / tot, sy / tot
    return (x if math.isfinite(x) else 0.0), (y if math.isfinite(y) else 0.0)


@numba.njit(**_KERNEL)
def _sandwich(d, v, edges, u, x, y, psf, n2, gain, flux, nw, bufs):  # pragma: no cover
    """Sandwich variances of the fixed point, ``sum w S``, and the width moment.

    ``F(x) = sum w S (u - x)``, ``dF/dx = sum S (w'(u - x) - w)``; the sums
    factor over rows and columns.  The width moment is the second moment
    under the plain Gaussian (PSF) weight.  ``v``: the valid pixels as 0/1
    (branch-free, so that the rows vectorise).
    """
    ex, dex, dsx, ey, dey, dsy, col_a, col_c, col_g, row_b, row_c, row_g = bufs
    fill_fractions_and_derivatives_tabulated(edges, x, psf, ex, dex, dsx)
    fill_fractions_and_derivatives_tabulated(edges, y, psf, ey, dey, dsy)
    s = u.size
    f = max(flux, 0.0)
    inv_gain = 1.0 / gain
    col_a[:] = 0.0
    col_c[:] = 0.0
    col_g[:] = 0.0
    wm = sws = 0.0
    for i in range(s):
        eyi = ey[i]
        rb = rc = rg = 0.0
        for j in range(s):
            vij = v[i, j]
            p = eyi * ex[j]
            model = f * p
            var = n2 + model * inv_gain
            if nw:
                w = p / var
                shrink = n2 / (var * var)
            else:
                w = p
                shrink = 1.0
            ms = model * shrink * vij
            c = w * w * var * vij
            g = p * d[i, j] * vij
            wm += model * w * vij
            sws += w * d[i, j] * vij
            col_a[j] += ms * eyi
            rb += ms * ex[j]
            col_c[j] += c
            rc += c
            col_g[j] += g
            rg += g
        row_b[i], row_c[i], row_g[i] = rb, rc, rg
    den_x = den_y = wm
    vx = vy = gx = gy = sg = 0.0
    for k in range(s):
        ux = u[k] - x
        vk = u[k] - y
        den_x -= col_a[k] * dex[k] * ux
        den_y -= row_b[k] * dey[k] * vk
        vx += col_c[k] * ux * ux
        vy += row_c[k] * vk * vk
        gx += col_g[k] * ux * ux
        gy += row_g[k] * vk * vk
        sg += col_g[k]
    return vx / (den_x * den_x), vy / (den_y * den_y), sws, 0.5 * (gx + gy) / sg


@numba.njit(**_KERNEL)
def _measure_star(
    d, v, vf, edges, u, psf, n2, gain, x0, y0, has_start, max_iter, tol, nw, full, phase, work
):  # pragma: no cover - compiled
    """IWCoG of one stamp ``d`` (valid pixels ``v``, as 0/1 in ``vf``, filled here).

    Returns ``(dx, dy, flux, n_iter, bits, var_x, var_y, width)``: dx NaN
    where failed, bits ``FLAG_NOT_CONVERGED``/``FLAG_FAILED``; the last three
    NaN unless ``full``.  With ``phase`` the sub-pixel-phase bias is removed:
    the same iteration runs (2 steps) on the noiseless model placed at the
    result, and its offset is subtracted.  ``work``: the buffers of
    :func:`_work_buffers`.
    """
    ex, ey, model, bufs = work
    s = d.shape[0]
    h = s // 2
    inv_gain = 1.0 / gain
    for i in range(s):
        for j in range(s):
            vf[i, j] = 1.0 if v[i, j] else 0.0
    if has_start:
        x0, y0 = _finite(x0), _finite(y0)
    else:
        x0, y0 = _start(d, h)
    f0 = _matched_flux(d, v, edges, x0, y0, psf, ex, ey)
    x, y, flux, n_iter, active, failed = _fixed_point(
        d, vf, edges, u, x0, y0, psf, n2, inv_gain, nw, max_iter, tol, h - 0.5, f0, ex, ey, True
    )
    if full and phase:
        f_model = max(_finite(flux), 0.0)
        fill_fractions_tabulated(edges, x, psf, ex)
        fill_fractions_tabulated(edges, y, psf, ey)
        for i in range(s):
            for j in range(s):
                model[i, j] = f_model * ey[i] * ex[j] * vf[i, j]
        mx, my, _, _, _, _ = _fixed_point(
            model,
            vf,
            edges,
            u,
            x,
            y,
            psf,
            n2,
            inv_gain,
            nw,
            2,
            1e-7,
            h + 0.5,
            f_model,
            ex,
            ey,
            True,
        )
        x, y = 2.0 * x - mx, 2.0 * y - my
    bits = FLAG_NOT_CONVERGED if active else 0
    if failed:
        bits |= FLAG_FAILED
    var_x = var_y = width = np.nan
    if full:
        var_x, var_y, sws, m2 = _sandwich(d, vf, edges, u, x, y, psf, n2, gain, flux, nw, bufs)
        if not (sws > 0 and flux > 0):
            bits |= FLAG_FAILED
        width = width_from_moment(m2, psf)
    return (np.nan if failed else x), y, flux, n_iter, bits, var_x, var_y, width


@numba.njit(**_JIT)
def _work_buffers(s):  # pragma: no cover - compiled
    """Work arrays of :func:`_measure_star` for stamps of size ``s``."""
    e = np.empty((10, s))
    ex, ey = np.empty(s), np.empty(s)
    bufs = (ex, e[0], e[1], ey, e[2], e[3], e[4], e[5], e[6], e[7], e[8], e[9])
    return ex, ey, np.empty((s, s)), bufs


@numba.njit(**_JIT)
def measure_into(
    data,
    valid,
    saturated,
    x_img,
    y_img,
    shape,
    noise2,
    psf,
    gain,
    start,
    settings,
    stamp_of,
    merge,
    res,
    flags,
    n_iter,
):  # pragma: no cover - compiled
    """:func:`measure_iwcog` of the stamps ``data`` (T, S, S), the whole ending
    (stamp flags, failed stars blanked) included, written into result arrays.

    ``data[t]`` is a version of stamp ``k = stamp_of[t]`` (valid and saturated
    pixels, centre ``x_img, y_img`` in an image of ``shape``, ``noise2``,
    ``psf``, start ``start[:, k]`` unless NaN: from the central 3 x 3) and
    its result goes to star ``k``: ``res`` (7, N) rows dx, dy, flux, width,
    sigma, sigma_x, sigma_y, ``flags`` (the stamp's own with the method's),
    ``n_iter``.  ``settings``: (max_iter, tol_px, noise_weighted,
    correct_phase, full); ``full`` False stops after the fixed point (dx NaN
    where it failed, the uncertainty rows NaN, no ending).  With ``merge`` a
    failed star that had a position keeps its old values (the deblending's
    re-measurement).
    """
    max_iter, tol, nw, phase, full = settings
    s = data.shape[1]
    h = s // 2
    u = np.arange(-h, h + 1).astype(np.float64)
    edges = np.arange(-h, h + 2).astype(np.float64) - 0.5
    work = _work_buffers(s)
    vf = np.empty((s, s))
    for t in range(data.shape[0]):
        k = stamp_of[t]
        x0, y0 = start[0, k], start[1, k]
        has_start = not math.isnan(x0)
        x, y, flux, its, bits, var_x, var_y, width = _measure_star(
            data[t],
            valid[k],
            vf,
            edges,
            u,
            psf[k],
            noise2[k],
            gain,
            x0,
            y0,
            has_start,
            max_iter,
            tol,
            nw,
            full,
            phase,
            work,
        )
        bad, sigma, sx, sy = False, np.nan, np.nan, np.nan
        if full:
            bad, x, y, flux, width, sigma, sx, sy = finish_star(h, x, y, flux, width, var_x, var_y)
        if merge and not math.isfinite(x) and math.isfinite(res[0, k]):
            continue
        bits |= stamp_flags(valid[k], saturated[k], x_img[k], y_img[k], shape[0], shape[1])
        flags[k] = bits | FLAG_FAILED if bad else bits
        n_iter[k] = its
        res[0, k], res[1, k], res[2, k], res[3, k] = x, y, flux, width
        res[4, k], res[5, k], res[6, k] = sigma, sx, sy


# The float rows of :func:`measure_into`'s result, as MethodResult fields.
_RESULT_ROWS = ("dx_px", "dy_px", "flux_adu", "width_px", "sigma_px", "sigma_x_px", "sigma_y_px")


def _nan_rows(rows: int, n: int) -> NDArray[np.float64]:
    """A (rows, n) array of NaN (``numpy.full`` costs twice as much, per call)."""
    out = np.empty((rows, n))
    out.fill(np.nan)
    return out


def _result(rows: NDArray, background: NDArray, flags: NDArray, n_iter: NDArray) -> MethodResult:
    """A MethodResult of :func:`measure_into`'s arrays (rows :data:`_RESULT_ROWS`)."""
    dx, dy, flux, width, sigma, sigma_x, sigma_y = rows
    return MethodResult(
        dx_px=dx, dy_px=dy, flux_adu=flux, width_px=width, sigma_px=sigma,
        sigma_x_px=sigma_x, sigma_y_px=sigma_y, background_adu=background,
        flags=flags, n_iter=n_iter,
    )  # fmt: skip


def _measure_stamps(stamps, data, psf_sigma_px, gain_e_per_adu, start, settings, *into) -> None:
    """:func:`measure_into` of the stamps' arrays (``data`` for their pixels);
    ``into``: its ``(stamp_of, merge, res, flags, n_iter)``.  (A few microseconds
    of argument conversions per call: it runs several times per frame.)"""
    rows, cols = stamps._image_shape
    measure_into(
        np.ascontiguousarray(data, dtype=np.float64),
        np.ascontiguousarray(stamps.valid),
        np.ascontiguousarray(stamps.saturated),
        np.asarray(stamps.x_px, dtype=np.int64),
        np.asarray(stamps.y_px, dtype=np.int64),
        (int(rows), int(cols)),
        np.square(np.asarray(stamps.noise_adu, dtype=np.float64)),
        per_star(psf_sigma_px, len(stamps)),
        float(gain_e_per_adu),
        start,
        settings,
        *into,
    )


def iwcog_positions(
    stamps: Stamps, *, psf_sigma_px: NDArray | float, gain_e_per_adu: float, max_iter: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """IWCoG fixed point only, from the stamp centres: ``(dx_px, dy_px, flux_adu)``,
    NaN where it failed.

    No sub-pixel-phase correction and no uncertainties: the cheap inner step
    of iterative deblending, where only the neighbours' model positions matter.
    """
    n = len(stamps)
    out = _nan_rows(7, n)
    settings = (int(max_iter), _TOL_PX, True, False, False)
    flags, n_iter = np.zeros((2, n), np.int64)
    _measure_stamps(
        stamps, stamps.data, psf_sigma_px, gain_e_per_adu, _nan_rows(2, n), settings,
        np.arange(n), False, out, flags, n_iter,
    )  # fmt: skip
    dx, dy, flux = out[0], out[1], out[2]
    bad = ~np.isfinite(dx) | ~(flux > 0)
    return np.where(bad, np.nan, dx), np.where(bad, np.nan, dy), flux


def measure_iwcog(
    stamps: Stamps,
    *,
    psf_sigma_px: NDArray | float,
    start: tuple[NDArray, NDArray] | None = None,
    gain_e_per_adu: float = 1.0,
    max_iter: int = _MAX_ITER,
    tol_px: float = _TOL_PX,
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
    is subtracted.  The
    uncertainty is the implicit-differentiation (sandwich) variance of the
    fixed point under the variance model.
    """
    n = len(stamps)
    res = _nan_rows(7, n)
    flags, n_iter = np.zeros((2, n), np.int64)
    if n:
        first = _nan_rows(2, n)
        if start is not None:
            # NaN in ``first`` means "from the central 3 x 3": a given start's
            # non-finite values become finite (numpy.nan_to_num) first.
            first[:] = np.nan_to_num(np.asarray(start, dtype=np.float64))
        settings = (int(max_iter), float(tol_px), bool(noise_weighted), bool(correct_phase), True)
        _measure_stamps(
            stamps, stamps.data, psf_sigma_px, gain_e_per_adu, first, settings,
            np.arange(n), False, res, flags, n_iter,
        )  # fmt: skip
    return _result(res, stamps.background_adu.copy(), flags, n_iter)


def remeasure_iwcog(
    res: MethodResult, stamps: Stamps, targets: NDArray[np.int64], data: NDArray[np.float64], /,
    psf_sigma_px: float, gain_e_per_adu: float,
) -> MethodResult:  # fmt: skip
    """``res`` with the stars ``targets`` measured again (:func:`measure_iwcog`,
    its defaults) on ``data``, new versions of their stamps (the deblending's
    neighbour-subtracted ones); a failed star that had a position keeps its
    old values."""
    n = len(stamps)
    rows = np.vstack([getattr(res, name) for name in _RESULT_ROWS])
    flags, n_iter = res.flags.astype(np.int64), res.n_iter.astype(np.int64)
    start = _nan_rows(2, n)
    settings = (_MAX_ITER, _TOL_PX, True, True, True)
    stamp_of = np.asarray(targets, dtype=np.int64)
    _measure_stamps(
        stamps, data, psf_sigma_px, gain_e_per_adu, start, settings,
        stamp_of, True, rows, flags, n_iter,
    )  # fmt: skip
    background = res.background_adu.copy()
    return _result(rows, background, flags, n_iter)
