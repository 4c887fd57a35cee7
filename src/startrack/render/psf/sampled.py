"""A PSF given as oversampled, pixel-integrated stamps at a grid of field positions.

The stamps are *effective* PSFs (Anderson & King 2000): the optical PSF
already convolved with the pixel's response (a unit box), sampled at
``1 / oversampling`` px.  A detector pixel whose centre is at offset ``d``
from a star then receives the fraction ``epsf(d)`` of its flux: no
integration is left to do at render time, and the sum over any pixel
lattice equals the stamp's flux whatever the sub-pixel phase (the pixel
box's transfer function vanishes at 1 cycle/px and its multiples).

Between samples the stamp is the cubic B-spline interpolant (coefficients by
:func:`scipy.ndimage.spline_filter`): it passes through every sample
exactly, is twice continuously differentiable, and its error falls as
``h^4`` with the sample spacing ``h``.  Between field nodes (a rectilinear
grid in image-space field angle, deg, or in detector pixels) the stamps
are blended bilinearly, as photutils' ``GriddedPSFModel`` does: a node is
reproduced exactly, and the PSF varies continuously between nodes.  Outside
the grid the nearest edge is used.  Drawing runs in the compiled kernels of
:mod:`~startrack.render.psf.kernels`.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from startrack.errors import ConfigError
from startrack.render.psf import kernels
from startrack.render.psf.analytic import FWHM_PER_SIGMA
from startrack.render.psf.base import PSF, FieldPositions, positive

__all__ = ["COORDINATES", "SampledPSF", "half_max_width_px"]

#: Coordinates a node grid may be given in: image-space field angle
#: components (deg, :class:`~startrack.render.psf.base.FieldPositions`) or
#: detector pixels.
COORDINATES = ("field_deg", "px")
# Zero samples added around each stamp before the spline prefilter, so the
# interpolant decays to zero inside the coefficient array.
_PAD = 3


def half_max_width_px(stamp: NDArray, oversampling: float) -> float:
    """Gaussian-equivalent sigma of a sampled PSF from the area above half its peak, px.

    A Gaussian of sigma ``s`` is above half its peak over ``pi (FWHM/2)^2``;
    for any shape, ``FWHM_eq = 2 sqrt(area / pi)`` and the sigma is
    ``FWHM_eq / 2.3548`` (of the stamp as given: pixel-integrated stamps
    include the pixel).
    """
    s = np.asarray(stamp, float)
    area_px2 = np.count_nonzero(s >= 0.5 * s.max()) / oversampling**2
    return 2.0 * math.sqrt(area_px2 / math.pi) / FWHM_PER_SIGMA


class SampledPSF(PSF):
    """Oversampled effective-PSF stamps on a rectilinear grid of field nodes.

    Parameters
    ----------
    stamps : array_like, shape (M, M), (n_y, n_x, M, M)
        Pixel-integrated PSF samples at ``1 / oversampling`` px; the reference
        (chief-ray) point of every stamp is its centre, sample ``(M - 1) / 2``
        on both axes.  A pixel centred at offset ``d`` from the star holds the
        fraction ``stamp(d)`` of its flux, so ``stamp.sum() / oversampling**2``
        is the flux the stamp holds (<= 1).
    oversampling : float
        Samples per detector pixel (> 0; need not be an integer).
    node_x, node_y : array_like, shape (n_x,), (n_y,)
        Increasing node coordinates (default: one node at 0).
    coordinates : {"field_deg", "px"}
        Field angle components (deg) or detector pixels.
    node_angle_deg : array_like, shape (n_y, n_x), optional
        Each node's angle from the optical axis, deg (for :meth:`width_px`);
        default from the coordinates when they are field angles.
    source : str
        What the stamps are (shown by ``repr``).
    """

    def __init__(
        self,
        stamps: ArrayLike,
        *,
        oversampling: float,
        node_x: ArrayLike = (0.0,),
        node_y: ArrayLike = (0.0,),
        coordinates: str = "field_deg",
        node_angle_deg: ArrayLike | None = None,
        source: str = "",
    ) -> None:
        super().__init__()
        data = np.array(stamps, dtype=np.float64)
        if data.ndim == 2:
            data = data[None, None]
        nx_nodes, ny_nodes = np.size(node_x), np.size(node_y)
        if data.ndim != 4 or data.shape[:2] != (ny_nodes, nx_nodes):
            raise ConfigError(
                f"stamps must have shape (n_y, n_x, M, M) = ({ny_nodes}, {nx_nodes}, M, M) "
                f"for {ny_nodes} x {nx_nodes} nodes, got {data.shape}"
            )
        if data.shape[2] != data.shape[3] or data.shape[2] < 5:
            raise ConfigError(f"stamps must be square and >= 5 samples, got {data.shape[2:]}")
        if not np.all(np.isfinite(data)):
            raise ConfigError("PSF stamps must be finite")
        if coordinates not in COORDINATES:
            raise ConfigError(f"coordinates must be one of {COORDINATES}, got {coordinates!r}")
        axes = []
        for name, axis in (("node_x", node_x), ("node_y", node_y)):
            a = np.atleast_1d(np.asarray(axis, dtype=np.float64))
            if a.ndim != 1 or not np.all(np.isfinite(a)) or np.any(np.diff(a) <= 0):
                raise ConfigError(f"{name} must be finite and strictly increasing, got {axis!r}")
            axes.append(a)
        flat = data.reshape(-1, *data.shape[2:])
        os_ = positive("oversampling", oversampling)
        if node_angle_deg is None and coordinates == "field_deg":
            tx, ty = np.tan(np.radians(np.meshgrid(*axes)))
            node_angle_deg = np.degrees(np.arctan(np.hypot(tx, ty)))
        angles = None
        if node_angle_deg is not None:
            angles = np.asarray(node_angle_deg, float).reshape(-1)
            if angles.size != flat.shape[0]:
                raise ConfigError(
                    f"node_angle_deg needs {flat.shape[0]} values, got {angles.size}"
                )
        # Prefiltered cubic B-spline coefficients: the interpolant passes through
        # every sample (mirror boundary on a zero-padded stamp: exact at the nodes).
        coef = np.stack(
            [ndimage.spline_filter(np.pad(s, _PAD), order=3, mode="mirror") for s in flat]
        )
        set_ = functools.partial(object.__setattr__, self)
        set_("oversampling", os_)
        set_("coordinates", coordinates)
        set_("node_x", axes[0])
        set_("node_y", axes[1])
        set_("stamps", data)
        set_("source", str(source))
        set_("centre", (data.shape[2] - 1) / 2.0 + _PAD)
        set_("coef", np.ascontiguousarray(coef))
        set_("flux", flat.sum(axis=(1, 2)) / os_**2)
        set_("node_width_px", np.array([half_max_width_px(s, os_) for s in flat]))
        set_("node_angle_deg", angles)
        for a in (self.stamps, self.coef, self.node_x, self.node_y):
            a.flags.writeable = False

    # ------------------------------------------------------------- identity
    def __repr__(self) -> str:
        ny, nx, m, _ = self.stamps.shape
        src = f", source={self.source!r}" if self.source else ""
        return (
            f"SampledPSF({ny}x{nx} nodes in {self.coordinates}, {m}x{m} samples at "
            f"{self.oversampling:g}/px{src})"
        )

    # Arrays inside: equal only to itself (hashable for render caches).
    def __eq__(self, other: object) -> bool:
        return self is other

    def __hash__(self) -> int:
        return id(self)

    # ------------------------------------------------------------- geometry
    @property
    def shape_nodes(self) -> tuple[int, int]:
        """Nodes along (y, x)."""
        return self.stamps.shape[0], self.stamps.shape[1]

    @property
    def half_size_px(self) -> float:
        """Half-size of the sampled area, px (the PSF is zero beyond)."""
        return (self.stamps.shape[2] - 1) / 2.0 / self.oversampling

    @property
    def base_width_px(self) -> float:
        return float(self.width_px(0.0))

    def width_px(self, field_angle_deg: ArrayLike = 0.0) -> NDArray:
        """Gaussian-equivalent sigma (:func:`half_max_width_px`) at a field angle, px.

        Interpolated over the nodes' angles from the optical axis (nodes at
        the same angle averaged); the median over nodes when their angles are
        unknown (a pixel grid not yet bound to a camera).
        """
        theta = np.asarray(field_angle_deg, float)
        if self.node_angle_deg is None:
            return np.full(theta.shape, float(np.median(self.node_width_px)))
        ang = np.round(self.node_angle_deg, 9)
        uniq, inv = np.unique(ang, return_inverse=True)
        mean_w = np.bincount(inv, weights=self.node_width_px) / np.bincount(inv)
        return np.interp(theta, uniq, mean_w)

    def radius_for_width(self, width_px: float) -> float:
        # The sampled area, whatever the width: beyond it the PSF is zero.
        return self.half_size_px

    def for_camera(self, camera: Any, *, f_number: float | None = None) -> SampledPSF:
        """Self, with the nodes' field angles when the grid is in pixels."""
        if self.coordinates != "px" or self.node_angle_deg is not None:
            return self
        gx, gy = np.meshgrid(self.node_x, self.node_y)
        v = camera.pixel_to_vector(gx.ravel(), gy.ravel())
        ang = np.degrees(np.arccos(np.clip(v[:, 2], -1.0, 1.0)))
        return SampledPSF(
            self.stamps,
            oversampling=self.oversampling,
            node_x=self.node_x,
            node_y=self.node_y,
            coordinates="px",
            node_angle_deg=ang,
            source=self.source,
        )

    # ------------------------------------------------------------- evaluation
    def node_weights(self, field: FieldPositions | None, n: int) -> tuple[NDArray, NDArray]:
        """Indices (N, 4) of the nodes each star blends and their bilinear weights."""
        if field is None:
            u = np.zeros(n)
            v = np.zeros(n)
        elif self.coordinates == "field_deg":
            u, v = np.asarray(field.x_deg, float), np.asarray(field.y_deg, float)
        else:
            # Unknown pixel positions (NaN): the grid's centre.
            u = np.where(np.isfinite(field.x_px), field.x_px, self.node_x.mean())
            v = np.where(np.isfinite(field.y_px), field.y_px, self.node_y.mean())
        ix, tx = _axis_cells(self.node_x, u)
        iy, ty = _axis_cells(self.node_y, v)
        nxn = self.node_x.size
        jx = np.minimum(ix + 1, nxn - 1)
        jy = np.minimum(iy + 1, self.node_y.size - 1)
        nodes = np.stack([iy * nxn + ix, iy * nxn + jx, jy * nxn + ix, jy * nxn + jx], axis=1)
        weights = np.stack([(1 - ty) * (1 - tx), (1 - ty) * tx, ty * (1 - tx), ty * tx], axis=1)
        return nodes.astype(np.int64), np.ascontiguousarray(weights)

    def effective(
        self, dx_px: ArrayLike, dy_px: ArrayLike, *, field: FieldPositions | None = None
    ) -> NDArray:
        """The effective PSF at offsets ``(dx, dy)`` px: the flux fraction of a pixel
        centred there (one field position for all offsets; default the grid's centre)."""
        dx, dy = np.broadcast_arrays(np.asarray(dx_px, float), np.asarray(dy_px, float))
        nodes, weights = self.node_weights(field, 1)
        n = dx.size
        out = np.empty((n, 1, 1))
        kernels.sampled_stamps(
            out,
            self.coef,
            self.centre,
            self.oversampling,
            np.repeat(nodes, n, 0),
            np.repeat(weights, n, 0),
            -dx.reshape(n, 1),
            -dy.reshape(n, 1),
            np.ones((n, 1)),
        )
        return out.reshape(dx.shape)

    def _profile(self, dx: NDArray, dy: NDArray, width: NDArray) -> NDArray:
        raise ConfigError(
            "a SampledPSF holds the pixel-integrated (effective) PSF only: use effective()"
        )

    def _kernel_args(self, x, y, w, field) -> tuple:
        """The compiled kernels' common arguments: spline, nodes and weights, positions."""
        nodes, weights = self.node_weights(field, x.shape[0])
        c = np.ascontiguousarray
        return (self.coef, self.centre, self.oversampling, nodes, weights, c(x), c(y), c(w))

    def _draw(self, x, y, w, widths, nx, ny, field) -> NDArray:
        out = np.empty((x.shape[0], ny, nx))
        kernels.sampled_stamps(out, *self._kernel_args(x, y, w, field))
        return out

    def _add(self, canvas, x, y, w, widths, nx, ny, field, electrons, x0, y0, peak) -> None:
        args = self._kernel_args(x, y, w, field)
        kernels.add_sampled(canvas, *args, electrons, x0, y0, nx, ny, peak)


def _axis_cells(axis: NDArray, u: NDArray) -> tuple[NDArray, NDArray]:
    """Cell index and fractional position of ``u`` on a node axis (clamped to its ends)."""
    if axis.size == 1:
        return np.zeros(u.shape, np.int64), np.zeros(u.shape)
    uc = np.clip(u, axis[0], axis[-1])
    i = np.clip(np.searchsorted(axis, uc, side="right") - 1, 0, axis.size - 2)
    t = (uc - axis[i]) / (axis[i + 1] - axis[i])
    return i.astype(np.int64), t
