"""The PSF interface: pixel-integrated, flux-normalised postage stamps.

Every PSF is an immutable object with an evaluable ``repr`` and ``with_*()``
copies (GalSim's style).  One interface:

* :meth:`PSF.profile` -- surface brightness of a unit-flux star, px^-2, at
  offsets from its centre (before pixel integration);
* :meth:`PSF.draw` -- the fraction of the flux that falls in each pixel of a
  postage stamp, for many stars and sub-exposure positions at once (the
  smear of :mod:`startrack.render.smear`), never a full-frame evaluation;
* :meth:`PSF.width_px` -- the width parameter at a field angle;
* :meth:`PSF.for_camera` -- the PSF bound to a camera (pixel pitch, focal
  length, field of view): analytic PSFs are their own, an optical or
  file-based PSF becomes a :class:`~startrack.render.psf.sampled.SampledPSF`;
* :meth:`PSF.add_to_canvas` -- what the renderer calls: the stamps of many
  stars scaled by their electrons and added into the frame by a compiled
  kernel (:mod:`~startrack.render.psf.kernels`).

A star's field position comes as :class:`FieldPositions`: its angle from the
optical axis, its image-space field angle components and its pixel position.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError
from startrack.render.psf import kernels

__all__ = ["PSF", "FieldPositions", "field_positions"]


def positive(name: str, value: Any) -> float:
    """``value`` as a finite float > 0, or a ConfigError naming ``name``."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{name} must be finite and > 0, got {value!r}")
    return value


def finite_non_negative(name: str, value: Any) -> float:
    """``value`` as a finite float >= 0, or a ConfigError naming ``name``."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(value) or value < 0:
        raise ConfigError(f"{name} must be finite and >= 0, got {value!r}")
    return value


@dataclass(frozen=True)
class FieldPositions:
    """Where stars are in the field (arrays of length N).

    Attributes
    ----------
    angle_deg : ndarray
        Angle from the optical axis, deg.
    x_deg, y_deg : ndarray
        Image-space field angle components, deg: ``atan`` of the undistorted
        focal-plane offset from the principal point over the focal length,
        positive toward +x_px and +y_px (Zemax-style ``tan`` angles, but
        image-space: an object-space field angle has the opposite sign).
    x_px, y_px : ndarray
        Pixel position (mid-exposure), px.
    """

    angle_deg: NDArray[np.float64]
    x_deg: NDArray[np.float64]
    y_deg: NDArray[np.float64]
    x_px: NDArray[np.float64]
    y_px: NDArray[np.float64]

    def __len__(self) -> int:
        return int(np.size(self.angle_deg))

    def take(self, index: NDArray) -> FieldPositions:
        """The positions of the stars ``index``."""
        arrays = (self.angle_deg, self.x_deg, self.y_deg, self.x_px, self.y_px)
        return FieldPositions(*(np.asarray(a)[index] for a in arrays))


def field_positions(
    s_cam: ArrayLike, x_px: ArrayLike, y_px: ArrayLike, *, angle_deg: ArrayLike | None = None
) -> FieldPositions:
    """:class:`FieldPositions` of stars from camera-frame directions and pixel positions.

    The camera frame has ``x - x0 = -f s_x / s_z`` (``docs/conventions.md``), so
    the image-space field angle components are ``atan(-s_x / s_z)`` and
    ``atan(-s_y / s_z)``.
    """
    s = np.atleast_2d(np.asarray(s_cam, float))
    if angle_deg is None:
        angle_deg = np.degrees(np.arccos(np.clip(s[:, 2], -1.0, 1.0)))
    return FieldPositions(
        angle_deg=np.asarray(angle_deg, float),
        x_deg=np.degrees(np.arctan2(-s[:, 0], s[:, 2])),
        y_deg=np.degrees(np.arctan2(-s[:, 1], s[:, 2])),
        x_px=np.asarray(x_px, float),
        y_px=np.asarray(y_px, float),
    )


@dataclass(frozen=True, kw_only=True)
class PSF(ABC):
    """Base class: a PSF shape with an optional growth with field angle.

    Subclasses define :meth:`_profile` (surface brightness of a unit-flux star
    of width ``w``) and :meth:`radius_for_width`; they may override
    :meth:`_draw` with an exact pixel integration and :meth:`_add` with a
    compiled kernel.
    """

    #: Gauss-Legendre nodes per axis and pixel for the generic pixel integration.
    quadrature_order: int = 4

    # ------------------------------------------------------------- interface
    @property
    @abstractmethod
    def base_width_px(self) -> float:
        """Width parameter on the optical axis, px."""

    @property
    def field_slope_px_per_deg(self) -> float:  # overridden by dataclass fields
        return 0.0

    def width_px(self, field_angle_deg: ArrayLike = 0.0) -> NDArray:
        """Width parameter at a field angle (deg from the optical axis), px."""
        theta = np.asarray(field_angle_deg, float)
        return self.base_width_px + self.field_slope_px_per_deg * theta

    @abstractmethod
    def radius_for_width(self, width_px: float) -> float:
        """Half-size (px) of a stamp holding all but a negligible flux fraction."""

    def radius_px(self, field_angle_deg: ArrayLike = 0.0) -> float:
        """Stamp half-size (px) for the widest PSF among ``field_angle_deg``."""
        return self.radius_for_width(float(np.max(self.width_px(field_angle_deg))))

    def for_camera(self, camera: Any, *, f_number: float | None = None) -> PSF:
        """This PSF bound to ``camera`` (analytic PSFs need nothing: themselves).

        ``f_number`` is the optics' focal ratio where the PSF does not set its
        own (the renderer passes its photometry's).
        """
        return self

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
        field: FieldPositions | None = None,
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
            Angle of each star from the optical axis, deg (sets the width).
        weights : array_like, shape (N, K), optional
            Fraction of the flux at each sub-exposure position (default equal).
        field : FieldPositions, optional
            Full field positions (field-dependent PSFs; default: from
            ``field_angle_deg`` alone, on the +x axis of the field).

        Returns
        -------
        ndarray, shape (N, ny, nx)
            Fraction of each star's flux in each pixel.
        """
        x, y, w, widths, x0, y0 = self._prepare(x_px, y_px, x0_px, y0_px, field_angle_deg, weights)
        xr, yr = x - x0[:, None], y - y0[:, None]
        fld = field if field is not None else _from_angle(widths.size, field_angle_deg)
        return self._draw(xr, yr, w, widths, int(nx), int(ny), fld)

    def add_to_canvas(
        self,
        canvas: NDArray[np.float32],
        x_px: NDArray,
        y_px: NDArray,
        *,
        x0_px: NDArray,
        y0_px: NDArray,
        nx: int,
        ny: int,
        electrons: NDArray,
        field: FieldPositions,
        weights: NDArray | None = None,
    ) -> NDArray[np.float64]:
        """Add the stamps of stars with ``electrons`` into ``canvas`` (float32, in place).

        Arguments as :meth:`draw`; pixels off the canvas are skipped.

        Returns
        -------
        ndarray, shape (N,)
            Each star's largest expected electrons in an on-canvas pixel (0 if none).
        """
        x, y, w, widths, x0, y0 = self._prepare(x_px, y_px, x0_px, y0_px, field.angle_deg, weights)
        peak = np.zeros(x.shape[0])
        if x.shape[0]:
            e = np.ascontiguousarray(electrons, dtype=np.float64)
            xr, yr = x - x0[:, None], y - y0[:, None]
            x0i, y0i = x0.astype(np.int64), y0.astype(np.int64)
            self._add(canvas, xr, yr, w, widths, int(nx), int(ny), field, e, x0i, y0i, peak)
        return peak

    # ------------------------------------------------------------- computing
    def _prepare(self, x_px, y_px, x0_px, y0_px, field_angle_deg, weights):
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
        return x, y, w, widths, x0, y0

    @abstractmethod
    def _profile(self, dx: NDArray, dy: NDArray, width: NDArray) -> NDArray: ...

    def _draw(
        self,
        x: NDArray,
        y: NDArray,
        w: NDArray,
        widths: NDArray,
        nx: int,
        ny: int,
        field: FieldPositions,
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
            img = np.einsum("bkyx,bk->byx", prof, w[sl]) if k > 1 else prof[:, 0] * w[sl, :1, None]
            img = np.einsum("byix,i->byx", img.reshape(-1, ny, q, nx * q), qw)
            out[sl] = np.einsum("byxj,j->byx", img.reshape(-1, ny, nx, q), qw)
        return out

    def _add(self, canvas, x, y, w, widths, nx, ny, field, electrons, x0, y0, peak) -> None:
        # Generic: draw the stamps, then one compiled scatter-add.
        stamps = self._draw(x, y, w, widths, nx, ny, field)
        kernels.add_stamps(canvas, np.ascontiguousarray(stamps), electrons, x0, y0, peak)


def _from_angle(n: int, field_angle_deg: ArrayLike) -> FieldPositions:
    # Only the angle is known: on the +x axis of the field, pixel position unknown (NaN).
    a = np.broadcast_to(np.asarray(field_angle_deg, float), (n,)).astype(float)
    nan = np.full(n, np.nan)
    return FieldPositions(a, a, np.zeros(n), nan, nan)
