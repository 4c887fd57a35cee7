"""The one projector: catalog -> apparent directions -> attitude -> camera pixels.

For one frame or many at once (a stack of attitudes):

1. catalog stars in a cone about each boresight (a k-d tree query, wide
   enough for every star that can land on the detector grown by
   ``margin_px``, plus the proper motion to the epoch and, with an observer
   time, the aberration), optionally brighter than a limit;
2. their directions at the observation epoch
   (:meth:`~startrack.catalog.Catalog.vectors_at_epoch`, the linear space
   motion of ``Catalog.at_epoch``);
3. the directions the observer sees (:func:`~startrack.sky.apparent_directions`);
4. rotated into the camera frame by ``R_cam_from_icrs``;
5. projected by the camera model's ``vector_to_pixel`` (any model with that
   method: :class:`~startrack.camera.Camera`, the eq. 2 ``PolynomialCamera``),
   one model for all frames or one per frame (a drifting focal length), and
   kept where they fall within the detector grown (or, with a negative
   margin, shrunk) by ``margin_px``.

The result is a :class:`ProjectedStars` of parallel arrays (skyfield style).
"""

from __future__ import annotations

import functools
import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from startrack.catalog import Catalog, vectors_to_radec
from startrack.columns import RowColumns
from startrack.errors import ConfigError
from startrack.sky.apparent import apparent_directions
from startrack.sky.observer import Observer

__all__ = ["ProjectedStars", "field_radius_rad", "project_stars"]

_MAS_TO_RAD = math.pi / (180.0 * 3600.0 * 1000.0)
# Cone allowance for the apparent-place shift with an observer time: annual
# aberration (20.5") + orbital (5") + solar deflection away from the Sun's limb
# (< 0.1" at > 5 deg) + parallax (< 1"), rounded up to 1 arcmin.
_APPARENT_MARGIN_RAD = math.radians(1.0 / 60.0)
# Largest proper motion per catalog (mas/yr), computed once per catalog object.
_MAX_PM_MAS_PER_YR: weakref.WeakKeyDictionary[Catalog, float] = weakref.WeakKeyDictionary()


class _CameraModel(Protocol):
    """What the projector needs of a camera model."""

    width_px: int
    height_px: int

    def vector_to_pixel(self, s: ArrayLike) -> tuple[NDArray, NDArray, NDArray]: ...

    def pixel_to_vector(self, x_px: ArrayLike, y_px: ArrayLike) -> NDArray[np.float64]: ...


@dataclass(frozen=True, kw_only=True, eq=False)
class ProjectedStars(RowColumns):
    """Catalog stars projected into one or many frames (parallel arrays of length N).

    Rows are grouped by frame (ascending); within a frame they are brightest
    first (ties in catalog order).  ``len(stars)``, ``stars[rows]`` (an index
    array or a boolean mask) and ``ProjectedStars.concat`` act on the rows
    (:class:`startrack.columns.RowColumns`).

    Attributes
    ----------
    frame : ndarray of int64
        Frame (attitude) index of each row; all 0 for one attitude.
    index : ndarray of int64
        Row of the star in the catalog that was projected.
    hip : ndarray of int64
        Catalog id (HIP number).
    mag, bv_mag : ndarray
        Catalog magnitude and B-V colour (NaN when unknown), mag.
    u_icrs : ndarray, shape (N, 3)
        Catalog unit vector at the observation epoch (ICRS).
    u_app : ndarray, shape (N, 3)
        Apparent unit vector, ICRS axes (equal to ``u_icrs`` without an
        observer time).
    s_cam : ndarray, shape (N, 3)
        Apparent direction in the camera frame, ``R_cam_from_icrs @ u_app``.
    x_px, y_px : ndarray
        Projected (distorted) pixel position, px.
    in_frame : ndarray of bool
        Centre on the detector itself (``-0.5 <= x_px <= W - 0.5``, same in y).
    n_frames : int
        Number of attitudes projected (frames may have no rows).
    epoch_jyear : float
        Epoch of ``u_icrs`` (Julian year).
    """

    frame: NDArray[np.int64]
    index: NDArray[np.int64]
    hip: NDArray[np.int64]
    mag: NDArray[np.float64]
    bv_mag: NDArray[np.float64]
    u_icrs: NDArray[np.float64]
    u_app: NDArray[np.float64]
    s_cam: NDArray[np.float64]
    x_px: NDArray[np.float64]
    y_px: NDArray[np.float64]
    in_frame: NDArray[np.bool_]
    n_frames: int
    epoch_jyear: float

    @functools.cached_property
    def _radec_rad(self) -> tuple[NDArray, NDArray]:
        return vectors_to_radec(self.u_icrs)

    @property
    def ra_deg(self) -> NDArray[np.float64]:
        """ICRS right ascension of the catalog direction at the epoch, deg."""
        return np.degrees(self._radec_rad[0])

    @property
    def dec_deg(self) -> NDArray[np.float64]:
        """ICRS declination of the catalog direction at the epoch, deg."""
        return np.degrees(self._radec_rad[1])

    @functools.cached_property
    def field_angle_deg(self) -> NDArray[np.float64]:
        """Angle between each star's direction and the optical axis (camera +z), deg."""
        s = self.s_cam
        norm = np.linalg.norm(s, axis=1)
        return np.degrees(np.arccos(np.clip(s[:, 2] / np.where(norm > 0, norm, 1.0), -1.0, 1.0)))


def field_radius_rad(camera: _CameraModel, *, margin_px: float = 0.0) -> float:
    """Largest angle (rad) between the optical axis and the detector grown by ``margin_px``.

    The boundary of the rectangle ``[-0.5 - m, W - 0.5 + m] x [-0.5 - m, H - 0.5 + m]``
    is sampled densely and mapped through the model's ``pixel_to_vector``, so
    the principal-point offset and distortion are accounted for.  Cached per
    (camera, margin) for hashable models.
    """
    try:
        return _field_radius_cached(camera, float(margin_px))
    except TypeError:  # an unhashable camera model
        return _field_radius(camera, float(margin_px))


@functools.lru_cache(maxsize=64)
def _field_radius_cached(camera: _CameraModel, margin_px: float) -> float:
    return _field_radius(camera, margin_px)


def _field_radius(camera: _CameraModel, m: float) -> float:
    v = camera.pixel_to_vector(*_boundary_px(int(camera.width_px), int(camera.height_px), m))
    cos_angle = np.clip(v[:, 2] / np.linalg.norm(v, axis=1), -1.0, 1.0)
    # Barrel distortion makes the boundary the extreme; a small factor covers
    # the curvature between samples.
    return float(np.arccos(np.nanmin(cos_angle))) * 1.002


@functools.lru_cache(maxsize=16)
def _boundary_px(width_px: int, height_px: int, m: float) -> tuple[NDArray, NDArray]:
    """129 points a side on the edge of the detector grown by ``m`` px (corners included)."""
    n = 129
    xs = np.linspace(-0.5 - m, width_px - 0.5 + m, n)
    ys = np.linspace(-0.5 - m, height_px - 0.5 + m, n)
    bx = np.concatenate([xs, xs, np.full(n, xs[0]), np.full(n, xs[-1])])
    by = np.concatenate([np.full(n, ys[0]), np.full(n, ys[-1]), ys, ys])
    bx.flags.writeable = by.flags.writeable = False
    return bx, by


def project_stars(
    catalog: Catalog,
    camera: _CameraModel | Sequence[_CameraModel],
    attitude: Rotation,
    *,
    observer: Observer | None = None,
    epoch_jyear: float | None = None,
    margin_px: float = 0.0,
    mag_limit_mag: float | None = None,
    radius_rad: float | None = None,
    extra_radius_rad: float = 0.0,
) -> ProjectedStars:
    """Catalog stars that land on the detector of each frame, and where.

    Parameters
    ----------
    catalog : Catalog
        Stars at any epoch.
    camera : camera model or sequence of them
        One model for every frame, or one per frame (``len == n_frames``, e.g.
        a focal length that drifts); any model with ``vector_to_pixel``,
        ``pixel_to_vector``, ``width_px`` and ``height_px``.
    attitude : Rotation
        ``R_cam_from_icrs``: one rotation (one frame) or a stack (one per frame).
    observer : Observer, optional
        When and from where (for apparent directions); without a time the
        apparent directions are the catalog's.
    epoch_jyear : float, optional
        Observation epoch for proper motion, Julian year; default the
        observer's time (the mid-point of its times: one epoch per call),
        else the catalog's own epoch (no propagation).
    margin_px : float
        Keep stars within the detector grown by this many pixels on every
        side (PSF stamps, streaks); negative shrinks it (edge exclusion).
    mag_limit_mag : float, optional
        Keep stars with ``mag <= mag_limit_mag``.
    radius_rad : float, optional
        The field radius (:func:`field_radius_rad` at ``max(margin_px, 0)``),
        rad; computed (and cached) from the camera(s) when not given.  Give it
        with thousands of distinct per-frame cameras.
    extra_radius_rad : float
        Further cone allowance (e.g. half a smear angle), rad.

    Returns
    -------
    ProjectedStars
        Stars in front of the camera within the grown detector, grouped by
        frame, brightest first; ``in_frame`` tells which lie on the detector.
    """
    if not isinstance(attitude, Rotation):
        raise ConfigError(f"attitude must be a scipy Rotation, got {type(attitude).__name__}")
    mats = attitude.as_matrix().reshape(-1, 3, 3)
    n_frames = mats.shape[0]
    runs = _camera_runs(camera, n_frames)
    epoch = _epoch(catalog, observer, epoch_jyear, n_frames)
    margin = float(margin_px)
    if not math.isfinite(margin):
        raise ConfigError(f"margin_px must be finite, got {margin_px!r}")
    if radius_rad is None:
        radius_rad = max(field_radius_rad(c, margin_px=max(margin, 0.0)) for c, _, _ in runs)
    cone = radius_rad + float(extra_radius_rad) + _pm_margin_rad(catalog, epoch)
    if observer is not None and observer.has_time:
        cone += _APPARENT_MARGIN_RAD
    # The boresight in ICRS is R^T e_z, the third row of R.
    frame, index = _cone_pairs(catalog, mats[:, 2, :], min(cone, math.pi))
    if mag_limit_mag is not None:
        bright = catalog.mag[index] <= float(mag_limit_mag)
        frame, index = frame[bright], index[bright]
    order = np.lexsort((index, catalog.mag[index], frame))
    frame, index = frame[order], index[order]
    u_icrs = _directions_at_epoch(catalog, index, epoch, distinct=n_frames == 1)
    u_app = apparent_directions(
        u_icrs, observer=observer, parallax_mas=catalog.parallax_mas[index], frame=frame
    )
    s_cam = np.einsum("nij,nj->ni", mats[frame], u_app) if n_frames > 1 else u_app @ mats[0].T
    x, y, in_frame, keep = _pixels(runs, frame, s_cam, margin)
    return ProjectedStars(
        frame=frame[keep],
        index=index[keep],
        hip=catalog.hip[index[keep]],
        mag=catalog.mag[index[keep]],
        bv_mag=catalog.bv_mag[index[keep]],
        u_icrs=u_icrs[keep],
        u_app=u_app[keep],
        s_cam=s_cam[keep],
        x_px=x[keep],
        y_px=y[keep],
        in_frame=in_frame[keep],
        n_frames=n_frames,
        epoch_jyear=epoch,
    )


def _camera_runs(
    camera: _CameraModel | Sequence[_CameraModel], n_frames: int
) -> list[tuple[_CameraModel, int, int]]:
    """``(model, first_frame, end_frame)`` for each run of frames sharing one model."""
    if not isinstance(camera, Sequence):
        return [(camera, 0, n_frames)]
    if len(camera) != n_frames:
        raise ConfigError(
            f"give one camera for all frames or one per frame ({n_frames}), got {len(camera)}"
        )
    runs: list[tuple[_CameraModel, int, int]] = []
    for k, cam in enumerate(camera):
        if runs and (runs[-1][0] is cam or runs[-1][0] == cam):
            runs[-1] = (runs[-1][0], runs[-1][1], k + 1)
        else:
            runs.append((cam, k, k + 1))
    return runs


def _epoch(
    catalog: Catalog, observer: Observer | None, epoch_jyear: float | None, n_frames: int
) -> float:
    if observer is not None and observer.n_frames not in (None, n_frames):
        raise ConfigError(
            f"the observer holds {observer.n_frames} frames, the attitudes {n_frames}"
        )
    if epoch_jyear is not None:
        epoch = float(epoch_jyear)
        if not math.isfinite(epoch):
            raise ConfigError(f"epoch_jyear must be finite, got {epoch_jyear!r}")
        return epoch
    if observer is not None and observer.has_time:
        return float(observer.epoch_jyear)
    return catalog.epoch_jyear


def _pm_margin_rad(catalog: Catalog, epoch: float) -> float:
    """Largest angle any star moves between the catalog's epoch and ``epoch``, rad."""
    dt = abs(epoch - catalog.epoch_jyear)
    if dt == 0.0 or len(catalog) == 0:
        return 0.0
    if catalog not in _MAX_PM_MAS_PER_YR:
        pm = np.hypot(catalog.pm_ra_mas_per_yr, catalog.pm_dec_mas_per_yr)
        _MAX_PM_MAS_PER_YR[catalog] = float(np.max(pm))
    # Linear space motion moves a star by atan(dt |mu|) <= dt |mu|.
    return dt * _MAX_PM_MAS_PER_YR[catalog] * _MAS_TO_RAD * 1.001 + 1e-12


def _cone_pairs(
    catalog: Catalog, boresights: NDArray, radius_rad: float
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(frame, catalog row) of every star within ``radius_rad`` of each boresight.

    A superset is fine (the detector bounds decide), so the chord query needs
    no exact angular test.
    """
    if len(catalog) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    chord = 2.0 * math.sin(radius_rad / 2.0) * (1.0 + 1e-9)
    hits = catalog.tree.query_ball_point(boresights, chord)
    counts = np.fromiter(map(len, hits), dtype=np.int64, count=len(hits))
    index = (
        np.concatenate([np.asarray(h, dtype=np.int64) for h in hits])
        if counts.any()
        else (np.zeros(0, np.int64))
    )
    return np.repeat(np.arange(len(hits), dtype=np.int64), counts), index


def _directions_at_epoch(
    catalog: Catalog, index: NDArray[np.int64], epoch: float, *, distinct: bool
) -> NDArray:
    """Catalog unit vectors of rows ``index`` at ``epoch`` (each star propagated once)."""
    if epoch == catalog.epoch_jyear or index.size == 0:
        return catalog.vectors[index]
    if distinct:  # one frame: every star once already
        return catalog.vectors_at_epoch(epoch, rows=index)
    stars, inverse = np.unique(index, return_inverse=True)
    return catalog.vectors_at_epoch(epoch, rows=stars)[inverse]


def _pixels(
    runs: list[tuple[_CameraModel, int, int]], frame: NDArray, s_cam: NDArray, margin: float
) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Pixel position, on-detector flag and the grown-detector mask of each row."""
    n = frame.shape[0]
    x, y = np.full(n, np.nan), np.full(n, np.nan)
    in_frame, keep = np.zeros(n, bool), np.zeros(n, bool)
    # Rows are sorted by frame, so each run of frames is one slice of rows.
    bounds = np.searchsorted(frame, [(lo, hi) for _, lo, hi in runs])
    for (cam, _, _), (r0, r1) in zip(runs, bounds, strict=True):
        if r1 == r0:
            continue
        xs, ys, inside = cam.vector_to_pixel(s_cam[r0:r1])
        x[r0:r1], y[r0:r1], in_frame[r0:r1] = xs, ys, inside
        with np.errstate(invalid="ignore"):
            keep[r0:r1] = (
                (xs >= -0.5 - margin)
                & (xs <= cam.width_px - 0.5 + margin)
                & (ys >= -0.5 - margin)
                & (ys <= cam.height_px - 0.5 + margin)
            )
    return x, y, in_frame, keep
