"""Point-spread functions, drawn as pixel-integrated postage stamps.

Every PSF is an immutable object with an evaluable ``repr`` and ``with_*()``
copies (GalSim's style).  One interface:

* :meth:`PSF.profile` -- surface brightness of a unit-flux star, px^-2, at
  offsets from its centre;
* :meth:`PSF.draw` -- the fraction of the flux that falls in each pixel of a
  postage stamp, for many stars and sub-exposure positions at once (the
  smear of :mod:`startrack.render.smear`), never a full-frame evaluation;
* :meth:`PSF.width_px` -- the width parameter at a field angle, which may grow
  linearly with the angle from the boresight (defocus toward the field edge).

:class:`GaussianPSF` is integrated exactly over each pixel by differences of
the normal CDF (:mod:`startrack.pixel_gaussian`, shared with the centroiders;
separable, so a stamp is an outer product);
:class:`MoffatPSF` is integrated by Gauss-Legendre quadrature inside each pixel.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError
from startrack.pixel_gaussian import pixel_fractions, pixel_integrated_gaussian_1d

__all__ = ["PSF", "GaussianPSF", "MoffatPSF", "pixel_integrated_gaussian_1d"]

_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


def _positive(name: str, value: Any) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{name} must be finite and > 0, got {value!r}")
    return value


def _finite_non_negative(name: str, value: Any) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ConfigError(f"{name} must be finite and >= 0, got {value!r}")
    return value


@dataclass(frozen=True, kw_only=True)
class PSF(ABC):
    """Base class: a PSF shape with an optional linear growth with field angle.

    Subclasses define :meth:`_profile` (surface brightness of a unit-flux star
    of width ``w``) and :meth:`radius_for_width`; they may override
    :meth:`_draw` with an exact pixel integration.
    """

    #: Gauss-Legendre nodes per axis and pixel for the generic pixel integration.
    quadrature_order: int = 4

    # ------------------------------------------------------------- interface
    @property
    @abstractmethod
    def base_width_px(self) -> float:
        """Width parameter on the boresight, px."""

    @property
    def field_slope_px_per_deg(self) -> float:  # overridden by dataclass fields
        return 0.0

    def width_px(self, field_angle_deg: ArrayLike = 0.0) -> NDArray:
        """Width parameter at a field angle (deg from the boresight), px."""
        theta = np.asarray(field_angle_deg, float)
        return self.base_width_px + self.field_slope_px_per_deg * theta

    @abstractmethod
    def radius_for_width(self, width_px: float) -> float:
        """Half-size (px) of a stamp holding all but a negligible flux fraction."""

    def radius_px(self, field_angle_deg: ArrayLike = 0.0) -> float:
        """Stamp half-size (px) for the widest PSF among ``field_angle_deg``."""
        return self.radius_for_width(float(np.max(self.width_px(field_angle_deg))))

    def profile(
        self, dx_px: ArrayLike, dy_px: ArrayLike, *, field_angle_deg: ArrayLike = 0.0
    ) -> NDArray:
        """Surface brightness of a unit-flux star at offsets ``(dx, dy)`` px, in px^-2.

        Its integral over the plane is 1.
        """
        dx = np.asarray(dx_px, float)
        dy = np.asarray(dy_px, float)
        return self._profile(dx, dy, self.width_px(field_angle_deg))

    def draw(
        self,
        x_px: ArrayLike,
        y_px: ArrayLike,
        *,
        x0_px: ArrayLike,
        y0_px: ArrayLike,
        nx: int,
        ny: int,
        field_angle_deg: ArrayLike = 0.0,
        weights: ArrayLike | None = None,
    ) -> NDArray[np.float64]:
        """Pixel-integrated postage stamps of unit-flux stars.

        Parameters
        ----------
        x_px, y_px : array_like, shape (N,) or (N, K)
            Star centres (column, row) in frame pixels; K sub-exposure positions
            per star for a smeared star.
        x0_px, y0_px : array_like of int, shape (N,)
            Frame column/row of each stamp's pixel ``[0, 0]``.
        nx, ny : int
            Stamp size (columns, rows).
        field_angle_deg : array_like, shape (N,) or scalar
            Angle of each star from the boresight, deg (sets the width).
        weights : array_like, shape (N, K), optional
            Fraction of the flux at each sub-exposure position (default equal).

        Returns
        -------
        ndarray, shape (N, ny, nx)
            Fraction of each star's flux in each pixel.
        """
        x = np.atleast_1d(np.asarray(x_px, float))
        y = np.atleast_1d(np.asarray(y_px, float))
        if x.ndim == 1:
            x, y = x[:, None], y[:, None]
        if x.shape != y.shape or x.ndim != 2:
            raise ConfigError(
                f"x_px and y_px must have the same (N, K) shape: {x.shape}, {y.shape}"
            )
        n, k = x.shape
        w = np.full((n, k), 1.0 / k) if weights is None else np.asarray(weights, float)
        widths = np.broadcast_to(self.width_px(field_angle_deg), (n,)).astype(float)
        if np.any(widths <= 0):
            raise ConfigError("the PSF width must stay > 0 across the field")
        x0 = np.broadcast_to(np.asarray(x0_px), (n,)).astype(float)
        y0 = np.broadcast_to(np.asarray(y0_px), (n,)).astype(float)
        return self._draw(x - x0[:, None], y - y0[:, None], w, widths, int(nx), int(ny))

    # ------------------------------------------------------------- computing
    @abstractmethod
    def _profile(self, dx: NDArray, dy: NDArray, width: NDArray) -> NDArray: ...

    def _draw(
        self, x: NDArray, y: NDArray, w: NDArray, widths: NDArray, nx: int, ny: int
    ) -> NDArray:
        # Generic: Gauss-Legendre quadrature inside each pixel, for batches of
        # stars small enough to keep the evaluation grid near 2^20 values.
        q = int(self.quadrature_order)
        nodes, qw = np.polynomial.legendre.leggauss(q)
        nodes, qw = 0.5 * nodes, 0.5 * qw  # on [-1/2, 1/2]
        gx = (np.arange(nx)[:, None] + nodes[None, :]).ravel()  # (nx*q,)
        gy = (np.arange(ny)[:, None] + nodes[None, :]).ravel()
        n, k = x.shape
        out = np.empty((n, ny, nx))
        batch = max(1, (1 << 20) // (k * gx.size * gy.size))
        for s0 in range(0, n, batch):
            sl = slice(s0, s0 + batch)
            dx = gx[None, None, None, :] - x[sl, :, None, None]
            dy = gy[None, None, :, None] - y[sl, :, None, None]
            prof = self._profile(dx, dy, widths[sl, None, None, None])  # (B, K, ny*q, nx*q)
            # Sums over sub-exposures and quadrature nodes as einsum contractions
            # (numpy's own loops: no BLAS thread start-up, no strided reductions).
            img = np.einsum("bkyx,bk->byx", prof, w[sl]) if k > 1 else prof[:, 0] * w[sl, :1, None]
            img = np.einsum("byix,i->byx", img.reshape(-1, ny, q, nx * q), qw)
            out[sl] = np.einsum("byxj,j->byx", img.reshape(-1, ny, nx, q), qw)
        return out


@dataclass(frozen=True, kw_only=True)
class GaussianPSF(PSF):
    """Circular Gaussian PSF integrated exactly over each pixel.

    Parameters
    ----------
    sigma_px : float
        Standard deviation on the boresight, px (default 1.0, FWHM 2.35 px:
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
        object.__setattr__(self, "sigma_px", _positive("sigma_px", self.sigma_px))
        object.__setattr__(
            self,
            "field_slope_px_per_deg",
            _finite_non_negative("field_slope_px_per_deg", self.field_slope_px_per_deg),
        )
        object.__setattr__(
            self, "truncate_sigma", _positive("truncate_sigma", self.truncate_sigma)
        )

    @property
    def base_width_px(self) -> float:
        return self.sigma_px

    @property
    def fwhm_px(self) -> float:
        """Full width at half maximum on the boresight, px."""
        return self.sigma_px * _FWHM_PER_SIGMA

    def with_sigma(self, sigma_px: float) -> GaussianPSF:
        return dataclasses.replace(self, sigma_px=sigma_px)

    def with_field_slope(self, field_slope_px_per_deg: float) -> GaussianPSF:
        return dataclasses.replace(self, field_slope_px_per_deg=field_slope_px_per_deg)

    def radius_for_width(self, width_px: float) -> float:
        return self.truncate_sigma * width_px

    def _profile(self, dx: NDArray, dy: NDArray, width: NDArray) -> NDArray:
        s2 = np.asarray(width, float) ** 2
        return np.exp(-(dx * dx + dy * dy) / (2.0 * s2)) / (2.0 * math.pi * s2)

    def _draw(
        self, x: NDArray, y: NDArray, w: NDArray, widths: NDArray, nx: int, ny: int
    ) -> NDArray:
        # Separable: a pixel's flux is the product of two 1-D CDF differences,
        # and a smeared stamp is sum_k w_k cy_k (x) cx_k.
        s = widths[:, None]
        cx = pixel_fractions(np.arange(nx), x, s)  # (N, K, nx)
        cy = pixel_fractions(np.arange(ny), y, s)  # (N, K, ny)
        if x.shape[1] == 1:
            return (cy[:, 0, :, None] * w[:, :1, None]) * cx[:, 0, None, :]
        # einsum without `optimize` runs numpy's own loops (no BLAS threads).
        return np.einsum("nky,nkx->nyx", cy * w[:, :, None], cx)


@dataclass(frozen=True, kw_only=True)
class MoffatPSF(PSF):
    """Moffat PSF, ``I(r) = (beta - 1)/(pi a^2) (1 + r^2/a^2)^-beta`` (unit flux).

    Parameters
    ----------
    fwhm_px : float
        Full width at half maximum on the boresight, px (default 2.5);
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
        object.__setattr__(self, "fwhm_px", _positive("fwhm_px", self.fwhm_px))
        beta = _positive("beta", self.beta)
        if beta <= 1.0:
            raise ConfigError(f"beta must be > 1 (finite flux), got {beta!r}")
        object.__setattr__(self, "beta", beta)
        object.__setattr__(
            self,
            "field_slope_px_per_deg",
            _finite_non_negative("field_slope_px_per_deg", self.field_slope_px_per_deg),
        )
        if not 0 < self.flux_fraction < 1:
            raise ConfigError(f"flux_fraction must be within (0, 1), got {self.flux_fraction!r}")
        if int(self.quadrature_order) < 1:
            raise ConfigError(f"quadrature_order must be >= 1, got {self.quadrature_order!r}")

    @property
    def base_width_px(self) -> float:
        return self.fwhm_px

    def alpha_px(self, fwhm_px: ArrayLike | None = None) -> NDArray:
        """Core radius ``a`` (px) for a FWHM (default: the boresight FWHM)."""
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
