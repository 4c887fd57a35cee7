"""Cramer-Rao bound on a star's position for any PSF (optical, sampled, analytic).

As :mod:`startrack.centroid.crb` for the Gaussian: the expected electrons in
pixel ``i`` are ``mu_i = F P_i(x, y) + b`` with ``P_i`` the PSF's pixel
fractions (:meth:`~startrack.render.psf.base.PSF.draw`), the variance
``mu_i + r^2``, and the Fisher information of ``(x, y, F, b)``

    I_jk = sum_i (d mu_i / d theta_j)(d mu_i / d theta_k) / (mu_i + r^2).

The position derivatives are central differences of drawn stamps (the
sampled PSFs are twice continuously differentiable B-splines; the step,
1e-3 px, leaves a relative error of ~1e-6).  The PSF's shape is known
(flux and background are the nuisance parameters), the bound a fit of the
true PSF reaches.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError
from startrack.render.psf.base import PSF, FieldPositions

__all__ = ["crb_position_psf"]


def crb_position_psf(
    psf: PSF,
    flux_e: ArrayLike,
    background_e: float,
    read_noise_e: float,
    *,
    x_px: ArrayLike,
    y_px: ArrayLike,
    field: FieldPositions | None = None,
    half_px: int | None = None,
    step_px: float = 1e-3,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cramer-Rao bound (1 sigma, px) on the x and y position of stars of ``psf``.

    Parameters
    ----------
    psf : PSF
        A PSF bound to its camera where it needs one (``for_camera``).
    flux_e : array_like, shape (N,)
        Total star electrons.
    background_e, read_noise_e : float
        Background electrons per pixel (Poisson) and read noise (e- RMS).
    x_px, y_px : array_like, shape (N,)
        Star positions (the sub-pixel phase and, for a field-dependent PSF,
        ``field``'s position matter).
    field : FieldPositions, optional
        Field positions of the stars (default: the PSF's default).
    half_px : int, optional
        Stamp half-size (default: the PSF's stamp radius + 1).
    step_px : float
        Central-difference step, px.

    Returns
    -------
    sigma_x_px, sigma_y_px : ndarray, shape (N,)
    """
    x = np.atleast_1d(np.asarray(x_px, float))
    y = np.atleast_1d(np.asarray(y_px, float))
    f = np.broadcast_to(np.asarray(flux_e, float), x.shape)
    if np.any(f < 0) or background_e < 0 or read_noise_e < 0:
        raise ConfigError("crb_position_psf needs non-negative flux, background and noise")
    angle = np.zeros(x.size) if field is None else field.angle_deg
    h = int(half_px) if half_px is not None else math.ceil(psf.radius_px(angle)) + 1
    x0 = np.rint(x).astype(int) - h
    y0 = np.rint(y).astype(int) - h
    size = 2 * h + 1

    def stamps(dx: float, dy: float) -> NDArray:
        kw = {"field": field} if field is not None else {"field_angle_deg": angle}
        return psf.draw(x + dx, y + dy, x0_px=x0, y0_px=y0, nx=size, ny=size, **kw)

    p = stamps(0.0, 0.0)
    ddx = (stamps(step_px, 0.0) - stamps(-step_px, 0.0)) / (2 * step_px)
    ddy = (stamps(0.0, step_px) - stamps(0.0, -step_px)) / (2 * step_px)
    fc = f[:, None, None]
    grads = np.stack([fc * ddx, fc * ddy, p, np.ones_like(p)], axis=1).reshape(x.size, 4, -1)
    w = 1.0 / (fc * p + background_e + read_noise_e**2).reshape(x.size, -1)
    fisher = np.einsum("npi,nqi,ni->npq", grads, grads, w)
    cov = np.linalg.inv(fisher)
    return np.sqrt(cov[:, 0, 0]), np.sqrt(cov[:, 1, 1])
