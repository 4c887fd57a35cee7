"""Analytic PSFs: the circular Gaussian and the Moffat profile.

:class:`GaussianPSF` is integrated exactly over each pixel by differences of
the normal CDF (:mod:`startrack.pixel_gaussian`, shared with the centroiders;
separable, so a stamp is an outer product);
:class:`MoffatPSF` is integrated by Gauss-Legendre quadrature inside each
pixel.  Their widths may grow linearly with the field angle (defocus toward
the field edge).  Both draw into the frame with compiled kernels
(:mod:`~startrack.render.psf.kernels`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError
from startrack.pixel_gaussian import pixel_fractions
from startrack.render.psf import kernels
from startrack.render.psf.base import PSF, finite_non_negative, positive

__all__ = ["FWHM_PER_SIGMA", "GaussianPSF", "MoffatPSF"]

#: FWHM of a Gaussian over its sigma, ``2 sqrt(2 ln 2)``.
FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


@dataclass(frozen=True, kw_only=True)
class GaussianPSF(PSF):
    """Circular Gaussian PSF integrated exactly over each pixel.

    Parameters
    ----------
    sigma_px : float
        Standard deviation on the optical axis, px (default 1.0, FWHM 2.35 px:
        a star tracker's slight defocus).
    field_slope_px_per_deg : float
        Growth of sigma with field angle, px per deg (default 0: uniform).
    truncate_sigma : float
        Stamp half-size in sigmas (default 5: the square stamp misses
        < 1.2e-6 of the flux).
    """

    sigma_px: float = 1.0
    field_slope_px_per_deg: float = 0.0
    truncate_sigma: float = 5.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "sigma_px", positive("sigma_px", self.sigma_px))
        object.__setattr__(
            self,
            "field_slope_px_per_deg",
            finite_non_negative("field_slope_px_per_deg", self.field_slope_px_per_deg),
        )
        object.__setattr__(self, "truncate_sigma", positive("truncate_sigma", self.truncate_sigma))

    @property
    def base_width_px(self) -> float:
        return self.sigma_px

    @property
    def fwhm_px(self) -> float:
        """Full width at half maximum on the optical axis, px."""
        return self.sigma_px * FWHM_PER_SIGMA

    def with_sigma(self, sigma_px: float) -> GaussianPSF:
        return dataclasses.replace(self, sigma_px=sigma_px)

    def with_field_slope(self, field_slope_px_per_deg: float) -> GaussianPSF:
        return dataclasses.replace(self, field_slope_px_per_deg=field_slope_px_per_deg)

    def radius_for_width(self, width_px: float) -> float:
        return self.truncate_sigma * width_px

    def _profile(self, dx: NDArray, dy: NDArray, width: NDArray) -> NDArray:
        s2 = np.asarray(width, float) ** 2
        return np.exp(-(dx * dx + dy * dy) / (2.0 * s2)) / (2.0 * math.pi * s2)

    def _fractions(self, x, y, widths, nx, ny):
        s = widths[:, None]
        return pixel_fractions(np.arange(nx), x, s), pixel_fractions(np.arange(ny), y, s)

    def _draw(self, x, y, w, widths, nx, ny, field) -> NDArray:
        # Separable: a pixel's flux is the product of two 1-D CDF differences,
        # and a smeared stamp is sum_k w_k cy_k (x) cx_k.
        cx, cy = self._fractions(x, y, widths, nx, ny)  # (N, K, nx), (N, K, ny)
        if x.shape[1] == 1:
            return (cy[:, 0, :, None] * w[:, :1, None]) * cx[:, 0, None, :]
        # einsum without `optimize` runs numpy's own loops (no BLAS threads).
        return np.einsum("nky,nkx->nyx", cy * w[:, :, None], cx)

    def _add(self, canvas, x, y, w, widths, nx, ny, field, electrons, x0, y0, peak) -> None:
        cx, cy = self._fractions(x, y, widths, nx, ny)
        kernels.add_separable(canvas, cx, cy, np.ascontiguousarray(w), electrons, x0, y0, peak)


@dataclass(frozen=True, kw_only=True)
class MoffatPSF(PSF):
    """Moffat PSF, ``I(r) = (beta - 1)/(pi a^2) (1 + r^2/a^2)^-beta`` (unit flux).

    Parameters
    ----------
    fwhm_px : float
        Full width at half maximum on the optical axis, px (default 2.5);
        ``a = fwhm / (2 sqrt(2^(1/beta) - 1))``.
    beta : float
        Power-law index, > 1 (default 3: wings like a real lens's halo).
    field_slope_px_per_deg : float
        Growth of the FWHM with field angle, px per deg (default 0).
    flux_fraction : float
        The stamp radius encloses this fraction of the flux (default 0.999;
        the wings beyond are not drawn).
    quadrature_order : int
        Gauss-Legendre nodes per axis inside each pixel (default 4).
    """

    fwhm_px: float = 2.5
    beta: float = 3.0
    field_slope_px_per_deg: float = 0.0
    flux_fraction: float = 0.999

    def __post_init__(self) -> None:
        object.__setattr__(self, "fwhm_px", positive("fwhm_px", self.fwhm_px))
        beta = positive("beta", self.beta)
        if beta <= 1.0:
            raise ConfigError(f"beta must be > 1 (finite flux), got {beta!r}")
        object.__setattr__(self, "beta", beta)
        object.__setattr__(
            self,
            "field_slope_px_per_deg",
            finite_non_negative("field_slope_px_per_deg", self.field_slope_px_per_deg),
        )
        if not 0 < self.flux_fraction < 1:
            raise ConfigError(f"flux_fraction must be within (0, 1), got {self.flux_fraction!r}")
        if int(self.quadrature_order) < 1:
            raise ConfigError(f"quadrature_order must be >= 1, got {self.quadrature_order!r}")

    @property
    def base_width_px(self) -> float:
        return self.fwhm_px

    def alpha_px(self, fwhm_px: ArrayLike | None = None) -> NDArray:
        """Core radius ``a`` (px) for a FWHM (default: the on-axis FWHM)."""
        fwhm = self.fwhm_px if fwhm_px is None else np.asarray(fwhm_px, float)
        return fwhm / (2.0 * math.sqrt(2.0 ** (1.0 / self.beta) - 1.0))

    def with_fwhm(self, fwhm_px: float) -> MoffatPSF:
        return dataclasses.replace(self, fwhm_px=fwhm_px)

    def with_beta(self, beta: float) -> MoffatPSF:
        return dataclasses.replace(self, beta=beta)

    def with_field_slope(self, field_slope_px_per_deg: float) -> MoffatPSF:
        return dataclasses.replace(self, field_slope_px_per_deg=field_slope_px_per_deg)

    def radius_for_width(self, width_px: float) -> float:
        # Enclosed flux within r: 1 - (1 + r^2/a^2)^(1 - beta).
        a = float(self.alpha_px(width_px))
        return a * math.sqrt((1.0 - self.flux_fraction) ** (1.0 / (1.0 - self.beta)) - 1.0)

    def _profile(self, dx: NDArray, dy: NDArray, width: NDArray) -> NDArray:
        a2 = self.alpha_px(width) ** 2
        # dx, dy broadcast (e.g. a row and a column): square and scale them small.
        t = np.array((dx * dx) / a2 + (dy * dy) / a2, dtype=np.float64, copy=None)
        t += 1.0
        if float(self.beta).is_integer() and self.beta <= 8:
            # Integer beta: repeated multiplication is much faster than pow().
            np.reciprocal(t, out=t)
            p = t.copy()
            for _ in range(int(self.beta) - 1):
                p *= t
        else:
            p = t ** (-self.beta)
        p *= (self.beta - 1.0) / (math.pi * a2)
        return p

    def _add(self, canvas, x, y, w, widths, nx, ny, field, electrons, x0, y0, peak) -> None:
        q = int(self.quadrature_order)
        nodes, qw = np.polynomial.legendre.leggauss(q)
        a2 = np.asarray(self.alpha_px(widths), float) ** 2
        ibeta = int(self.beta) if float(self.beta).is_integer() and self.beta <= 8 else 0
        kernels.add_moffat(
            canvas,
            np.ascontiguousarray(x),
            np.ascontiguousarray(y),
            np.ascontiguousarray(w),
            1.0 / a2,
            (self.beta - 1.0) / (math.pi * a2),
            float(self.beta),
            ibeta,
            0.5 * nodes,
            0.5 * qw,
            electrons,
            x0,
            y0,
            nx,
            ny,
            peak,
        )
