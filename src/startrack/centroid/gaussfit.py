"""Least-squares fit of a pixel-integrated Gaussian star (the ``gauss`` method).

The model ``F P_i(x, y, s) + B`` is fitted to each stamp by the compiled
Levenberg-Marquardt loop of :mod:`startrack.centroid.gaussfit_kernels`
(all stars of a frame in one numba kernel, analytic Jacobian): a damped LM
with More's scaling (More, J. J., "The Levenberg-Marquardt algorithm:
implementation and theory", 1978) and Nielsen's damping update (Madsen,
Nielsen & Tingleff, "Methods for non-linear least squares problems", 2004),
stopped by MINPACK's ``ftol``/``xtol``/``gtol`` tests with the settings the
fit had under ``scipy.optimize.leastsq`` (``lmder``).  The damped form
replaces MINPACK's trust region because, from the IWCoG start, both reach the
same minimum within those tolerances, while the Python callbacks ``leastsq``
needs cost more than the fit itself (issue 16).
The fit is weighted by the variance model at the starting point (IWCoG);
saturated pixels are left out.  The uncertainty is the covariance
``(J^T J)^-1`` of the weighted Jacobian.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from startrack.centroid.flags import FLAG_FAILED, FLAG_NOT_CONVERGED, FLAG_SHARP
from startrack.centroid.gaussfit_kernels import FIT_FAILED, FIT_NOT_CONVERGED, fit_stamps
from startrack.centroid.iwcog import measure_iwcog
from startrack.centroid.stamps import (
    MethodResult,
    Stamps,
    finish_result,
    per_star,
    pixel_variance,
    psf_model,
)
from startrack.pixel_gaussian import pixel_edges

__all__ = ["HOT_PIXEL_WIDTH_PX", "measure_gauss"]

#: A fitted width (px) below this, and below half the PSF's, is a hot pixel or
#: a cosmic-ray hit, not a star (a pixel-integrated Gaussian of sigma 0.2 px
#: puts ~95 % of its flux in one pixel): flagged ``FLAG_SHARP``.
HOT_PIXEL_WIDTH_PX = 0.2

#: MINPACK's stopping tolerances, as the fit used them through ``leastsq``.
_FTOL, _XTOL, _GTOL = 1e-10, 1e-8, 1e-8


def measure_gauss(
    stamps: Stamps,
    *,
    psf_sigma_px: NDArray | float,
    start: MethodResult | None = None,
    gain_e_per_adu: float = 1.0,
    max_nfev: int = 60,
) -> MethodResult:
    """2-D pixel-integrated Gaussian least-squares fit (x, y, flux, sigma, background).

    A fit narrower than :data:`HOT_PIXEL_WIDTH_PX` (and half the PSF) is
    flagged ``FLAG_SHARP``; one narrower than 0.05 px, ``FLAG_FAILED``.
    """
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
    var = np.full((n, 2), np.nan)
    inv_all = np.where(fit, 1.0 / sigma_pix, 0.0)
    p0 = np.column_stack([x0, y0, np.maximum(f0, 1e-3), psf, np.zeros(n)])
    out, fisher, status, nfev = fit_stamps(
        np.ascontiguousarray(stamps.data, dtype=np.float64),
        inv_all,
        pixel_edges(u),
        p0,
        usable,
        max_nfev,
        _FTOL,
        _XTOL,
        _GTOL,
    )
    flags[status == FIT_FAILED] |= FLAG_FAILED
    flags[status == FIT_NOT_CONVERGED] |= FLAG_NOT_CONVERGED
    out[:, 3] = np.abs(out[:, 3])
    fitted = status != FIT_FAILED
    with np.errstate(invalid="ignore"):
        implausible = ~((out[:, 2] > 0) & (out[:, 3] > 0.05) & (out[:, 3] < stamps.half_px))
    flags[fitted & implausible] |= FLAG_FAILED
    with np.errstate(invalid="ignore"):
        sharp = out[:, 3] < np.minimum(HOT_PIXEL_WIDTH_PX, 0.5 * psf)
    flags[fitted & ~implausible & sharp] |= FLAG_SHARP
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
