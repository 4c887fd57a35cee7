"""Least-squares fit of a pixel-integrated Gaussian star (the ``gauss`` method).

The model ``F P_i(x, y, s) + B`` is fitted to each stamp with MINPACK's
Levenberg-Marquardt (``lmder``, analytic Jacobian) through
:func:`scipy.optimize.leastsq` -- the routine ``least_squares(method="lm")``
calls, with its settings (``diag`` from the Jacobian, ``gtol`` 1e-8), without
its per-call wrapping (0.4 ms a star in scipy 1.17) -- weighted by the
variance model at the starting point (IWCoG);
saturated pixels are left out.  The uncertainty is the covariance
``(J^T J)^-1`` of the weighted Jacobian.  :func:`_gauss_one` is the per-star
inner loop (the part a compiled version replaces).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import leastsq

from startrack.centroid.flags import FLAG_FAILED, FLAG_NOT_CONVERGED
from startrack.centroid.iwcog import measure_iwcog
from startrack.centroid.stamps import (
    MethodResult,
    Stamps,
    finish_result,
    per_star,
    pixel_variance,
    psf_model,
)
from startrack.pixel_gaussian import derivatives_many, pixel_edges

__all__ = ["measure_gauss"]


def _gauss_one(data: NDArray, inv_sigma: NDArray, u: NDArray, p0: NDArray, max_nfev: int):
    """Fit one stamp (pixels with ``inv_sigma == 0`` are ignored).

    Returns (params, J^T J at the solution (5, 5), success, nfev).
    """
    iy, ix = np.nonzero(inv_sigma)
    d = data[iy, ix]
    inv = inv_sigma[iy, ix]
    edges = pixel_edges(u)
    # Both axes' profiles, x then y (rows), refilled in place.
    prof = np.empty((3, 2, u.size))
    centre, sig = np.empty(2), np.empty(2)
    last = [b""]

    def parts(p):
        # MINPACK asks for the residual and the Jacobian at the same point.
        key = p.tobytes()  # cheaper than np.array_equal for 5 numbers
        if last[0] != key:
            last[0] = key
            centre[:] = p[:2]
            sig[:] = abs(p[3]) + 1e-9
            derivatives_many(edges, centre, sig, prof[0], prof[1], prof[2])
        e, de, ds = prof
        return e[0], de[0], ds[0], e[1], de[1], ds[1]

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

    if iy.size < p0.size or not np.isfinite(fun(p0)).all():
        raise ValueError("too few pixels or residuals not finite at the start")
    x, _, info, _, ier = leastsq(
        fun, p0, Dfun=jac, full_output=True, ftol=1e-10, xtol=1e-8, gtol=1e-8, maxfev=max_nfev
    )
    j = jac(x)
    return x, j.T @ j, ier in (1, 2, 3, 4), int(info["nfev"])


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
    psf = per_star(psf_sigma_px, n)
    if start is None:
        start = measure_iwcog(stamps, psf_sigma_px=psf, gain_e_per_adu=gain_e_per_adu)
    x0 = np.nan_to_num(start.dx_px, nan=0.0)
    y0 = np.nan_to_num(start.dy_px, nan=0.0)
    f0 = np.where(np.isfinite(start.flux_adu) & (start.flux_adu > 0), start.flux_adu, 0.0)
    # Fixed weights from the starting model keep the Jacobian exact and the
    # weights independent of the noise in each pixel.
    model0 = f0[:, None, None] * psf_model(stamps, x0, y0, psf)
    sigma_pix = np.sqrt(pixel_variance(stamps, model0, gain_e_per_adu))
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
    return finish_result(
        stamps, out[:, 0], out[:, 1], out[:, 2], out[:, 3], var[:, 0], var[:, 1], flags, nfev, bkg
    )
