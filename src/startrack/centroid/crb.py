"""Cramer-Rao bound on the position of a pixel-integrated Gaussian star.

The expected electrons in pixel ``i`` are ``mu_i = F E(u_i - x) E(v_i - y) + b``
(``E`` the pixel-integrated unit Gaussian of sigma ``s``, from
:mod:`startrack.pixel_gaussian`; ``b`` the background
electrons per pixel).  With Poisson shot noise and Gaussian read noise ``r``
the pixel variance is ``mu_i + r^2``, and the Fisher information of the
parameters ``theta = (x, y, F, b[, s])`` is

    I_jk = sum_i (d mu_i / d theta_j)(d mu_i / d theta_k) / (mu_i + r^2),

summed numerically over the pixels of a stamp (the Gaussian approximation of
the Poisson-Gaussian likelihood, exact for either noise alone at high counts).
The bound on ``x`` is ``sqrt((I^-1)_xx)``.  Flux and background (and
optionally the width) are nuisance parameters: estimating them too costs a
little position information off the pixel centre.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError
from startrack.pixel_gaussian import pixel_fractions_and_derivatives

__all__ = ["crb_position", "thompson_sigma_px"]


def crb_position(
    flux_e: ArrayLike,
    sigma_psf_px: ArrayLike,
    background_e: ArrayLike,
    read_noise_e: ArrayLike,
    *,
    x_px: ArrayLike = 0.0,
    y_px: ArrayLike = 0.0,
    half_px: int | None = None,
    fit_width: bool = True,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cramer-Rao bound (1 sigma, px) on the x and y position of Gaussian stars.

    Parameters
    ----------
    flux_e : array_like
        Total star electrons.
    sigma_psf_px : array_like
        Gaussian PSF sigma before pixel integration.
    background_e : array_like
        Background electrons per pixel (sky + dark; Poisson).
    read_noise_e : array_like
        Read noise, electrons RMS per pixel.
    x_px, y_px : array_like
        Star positions; only the sub-pixel phase matters.
    half_px : int, optional
        Stamp half-size for the sum; default ``ceil(5 * sigma) + 2`` (the
        information beyond is negligible).
    fit_width : bool
        Count the PSF width as an unknown too (as the Gaussian fit does).

    Returns
    -------
    sigma_x_px, sigma_y_px : ndarray
    """
    f, s, b, r, xs, ys = np.broadcast_arrays(
        *(
            np.atleast_1d(np.asarray(a, dtype=float))
            for a in (flux_e, sigma_psf_px, background_e, read_noise_e, x_px, y_px)
        )
    )
    if np.any(s <= 0) or np.any(f < 0) or np.any(b < 0) or np.any(r < 0):
        raise ConfigError("crb_position needs sigma > 0 and non-negative flux, background, noise")
    shape = f.shape
    f, s, b, r = f.ravel(), s.ravel(), b.ravel(), r.ravel()
    phase_x = (xs - np.rint(xs)).ravel()
    phase_y = (ys - np.rint(ys)).ravel()
    h = int(half_px) if half_px is not None else math.ceil(5.0 * float(s.max())) + 2
    u = np.arange(-h, h + 1, dtype=float)

    ex, dex, dsx = pixel_fractions_and_derivatives(u, phase_x, s)
    ey, dey, dsy = pixel_fractions_and_derivatives(u, phase_y, s)
    psf = ey[:, :, None] * ex[:, None, :]
    var = f[:, None, None] * psf + b[:, None, None] + r[:, None, None] ** 2
    grads = [
        f[:, None, None] * ey[:, :, None] * dex[:, None, :],
        f[:, None, None] * dey[:, :, None] * ex[:, None, :],
        psf,
        np.ones_like(psf),
    ]
    if fit_width:
        grads.append(
            f[:, None, None]
            * (dsy[:, :, None] * ex[:, None, :] + ey[:, :, None] * dsx[:, None, :])
        )
    g = np.stack(grads, axis=1).reshape(f.size, len(grads), -1)
    w = 1.0 / var.reshape(f.size, -1)
    fisher = np.einsum("npi,nqi,ni->npq", g, g, w)
    cov = np.linalg.inv(fisher)
    return np.sqrt(cov[:, 0, 0]).reshape(shape), np.sqrt(cov[:, 1, 1]).reshape(shape)


def thompson_sigma_px(
    flux_e: ArrayLike, sigma_psf_px: ArrayLike, background_noise_e: ArrayLike
) -> NDArray[np.float64]:
    """Mortensen et al. (2010) least-squares Gaussian-fit precision per axis (px).

    ``sigma^2 = (s_a^2 / N) (16/9 + 8 pi s_a^2 b^2 / (N a^2))`` with
    ``s_a^2 = s^2 + a^2/12`` (pixel size ``a = 1``), ``N`` the star electrons and
    ``b`` the background noise per pixel (electrons RMS, read noise included).
    A closed-form check of :func:`crb_position`, which it exceeds by the
    least-squares excess (16/9 in variance when photons dominate).
    """
    n = np.asarray(flux_e, dtype=float)
    sa2 = np.asarray(sigma_psf_px, dtype=float) ** 2 + 1.0 / 12.0
    b2 = np.asarray(background_noise_e, dtype=float) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(sa2 / n * (16.0 / 9.0 + 8.0 * math.pi * sa2 * b2 / n))
