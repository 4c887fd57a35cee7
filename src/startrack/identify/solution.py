"""Python side of the compiled search: camera geometry, kernel contexts, results.

The kernels see a camera only through the *ideal pixels* of its centroids
(:mod:`startrack.identify.verify`): this module turns a camera and a centroid
field into those arrays (through the camera's own ``pixel_to_vector``, so
every camera model works), and a kernel's answer into an
:class:`~startrack.identify.result.Identification`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from numba import njit
from numpy.typing import NDArray

from startrack.camera import Camera
from startrack.errors import IdentificationError
from startrack.identify.centroid_field import CentroidField
from startrack.identify.result import Identification
from startrack.medians import median_of

__all__ = [
    "CameraGeometry",
    "Stage",
    "camera_geometry",
    "identified",
    "identified_packed",
    "image_context",
    "raw_ideal_pixels",
    "to_identification",
]

_RAD_TO_ARCSEC = 180.0 / math.pi * 3600.0


@dataclass(frozen=True)
class Stage:
    """Camera uncertainty assumed in one search stage.

    Attributes
    ----------
    focal_uncertainty : float
        Relative focal-length uncertainty (scale of all angles).
    principal_point_px : float
        Principal-point uncertainty, px.
    model_error_px : float
        Other camera-model errors (distortion), px.
    fit_focal : bool
        Estimate the plate scale.
    """

    focal_uncertainty: float
    principal_point_px: float
    model_error_px: float
    fit_focal: bool

    def array(self) -> NDArray[np.float64]:
        """``[focal_uncertainty, principal_point_px, model_error_px, fit_focal]`` (kernels)."""
        return _stage_array(self)


@lru_cache(maxsize=64)
def _stage_array(stage: Stage) -> NDArray[np.float64]:
    arr = np.array(
        [
            stage.focal_uncertainty,
            stage.principal_point_px,
            stage.model_error_px,
            1.0 if stage.fit_focal else 0.0,
        ]
    )
    return arr


@dataclass(frozen=True)
class CameraGeometry:
    """What the kernels need of a camera.

    Attributes
    ----------
    f_px : float
        Focal length in pixels (``f_mm / pitch_mm``; for a model without one,
        the inverse angular size of the central pixel).
    t_max : float
        Largest tangent of the angle from the boresight to an image corner.
    aff : ndarray (2, 3)
        Affine map from ideal to measured pixels (exact for a pinhole camera).
    inv_aff : ndarray (2, 3) or None
        Affine map from measured to ideal pixels when the camera is one (a
        pinhole without distortion or tilt: checked to 1e-6 px), else None
        (the camera's ``pixel_to_vector`` is used).
    width_px, height_px : int
        Detector size.
    has_focal_length : bool
        The model has a focal length that a plate-scale search may change.
    """

    f_px: float
    t_max: float
    aff: NDArray[np.float64]
    inv_aff: NDArray[np.float64] | None
    width_px: int
    height_px: int
    has_focal_length: bool

    @cached_property
    def kernel_arrays(self) -> tuple:
        """``(inv_aff or aff, aff, [f_px, t_max, W, H])``: the tracking kernel's camera."""
        dims = np.array([self.f_px, self.t_max, float(self.width_px), float(self.height_px)])
        return (self.aff if self.inv_aff is None else self.inv_aff, self.aff, dims)

    def fov_deg(self, k: float = 1.0) -> float:
        """Horizontal field of view for plate-scale factor ``k`` (focal length / k), deg."""
        return math.degrees(2.0 * math.atan(0.5 * self.width_px * k / self.f_px))


_GEOMETRY_CACHE: dict = {}
# The camera of the last call and its geometry: a sequence asks for one camera
# frame after frame (hashing a camera costs more than the lookup).
_LAST_GEOMETRY: list = [None, None]


def _ideal(camera, x_px, y_px, f_px: float) -> NDArray[np.float64]:
    v = np.asarray(camera.pixel_to_vector(x_px, y_px), dtype=np.float64).reshape(-1, 3)
    return f_px * v[:, :2] / v[:, 2:3]


def raw_ideal_pixels(camera, x_px: NDArray, y_px: NDArray, geo: CameraGeometry) -> NDArray:
    """Ideal pixels (N, 2) of input rows through the camera's model (NaN rows stay NaN)."""
    q = np.full((x_px.shape[0], 2), np.nan)
    ok = np.isfinite(x_px) & np.isfinite(y_px)
    q[ok] = _ideal(camera, x_px[ok], y_px[ok], geo.f_px)
    return q


def _affine_fit(src: NDArray, dst: NDArray) -> tuple[NDArray, float]:
    design = np.column_stack([src, np.ones(len(src))])
    sol, *_ = np.linalg.lstsq(design, dst, rcond=None)
    return np.ascontiguousarray(sol.T), float(np.max(np.abs(design @ sol - dst)))


def camera_geometry(camera) -> CameraGeometry:
    """The :class:`CameraGeometry` of a camera model (memoised per camera)."""
    if _LAST_GEOMETRY[0] is camera:
        return _LAST_GEOMETRY[1]
    try:
        key = hash(camera)
    except TypeError:
        key = id(camera)
    hit = _GEOMETRY_CACHE.get(key)
    if hit is not None and hit[0] == camera:
        _LAST_GEOMETRY[:] = [camera, hit[1]]
        return hit[1]
    w, h = int(camera.width_px), int(camera.height_px)
    # Only the pinhole's focal length is a parameter a plate-scale search may
    # change (a coefficient camera's f_mm is derived from its coefficients).
    has_f = isinstance(camera, Camera)
    if has_f:
        f_px = float(camera.f_mm) / float(camera.pitch_mm)
    else:
        cx, cy = 0.5 * (w - 1), 0.5 * (h - 1)
        v = np.asarray(camera.pixel_to_vector(np.array([cx, cx + 1.0]), np.array([cy, cy])))
        f_px = 1.0 / math.acos(min(1.0, float(np.dot(v[0], v[1]))))
    gx, gy = np.meshgrid(np.linspace(-0.5, w - 0.5, 7), np.linspace(-0.5, h - 0.5, 7))
    pix = np.column_stack([gx.ravel(), gy.ravel()])
    q = _ideal(camera, pix[:, 0], pix[:, 1], f_px)
    if not np.all(np.isfinite(q)):
        raise IdentificationError("the camera model does not map the whole detector to directions")
    aff, _ = _affine_fit(q, pix)
    inv_aff, err = _affine_fit(pix, q)
    t_max = float(np.max(np.hypot(q[:, 0], q[:, 1]))) / f_px
    geo = CameraGeometry(
        f_px=f_px,
        t_max=t_max,
        aff=aff,
        inv_aff=inv_aff if err < 1e-6 else None,
        width_px=w,
        height_px=h,
        has_focal_length=has_f,
    )
    if len(_GEOMETRY_CACHE) > 64:
        _GEOMETRY_CACHE.clear()
    _GEOMETRY_CACHE[key] = (camera, geo)
    _LAST_GEOMETRY[:] = [camera, geo]
    return geo


@njit(cache=True, nogil=True)
def _context_arrays(x, y, sigma, flux, has_flux, q_in, inv_aff):
    """Ideal pixels (affine map or given), instrumental magnitudes, median sigma."""
    n = x.shape[0]
    if q_in.shape[0] == n:
        q = q_in
    else:
        q = np.empty((n, 2))
        for i in range(n):
            q[i, 0] = inv_aff[0, 0] * x[i] + inv_aff[0, 1] * y[i] + inv_aff[0, 2]
            q[i, 1] = inv_aff[1, 0] * x[i] + inv_aff[1, 1] * y[i] + inv_aff[1, 2]
    inst = np.full(n, np.nan)
    if has_flux:
        for i in range(n):
            if flux[i] > 0.0:
                inst[i] = -2.5 * math.log10(flux[i])
    med = median_of(sigma) if n else 0.0
    return q, inst, med


_NO_Q = np.zeros((0, 2))
_NO_FLUX = np.zeros(0)


def image_context(field: CentroidField, camera, geo: CameraGeometry) -> tuple:
    """The kernels' image tuple ``(q, sigma_px, inst_mag, aff, geom)`` of a field."""
    if geo.inv_aff is not None:
        q_in, inv = _NO_Q, geo.inv_aff
    else:
        q_in, inv = np.ascontiguousarray(_ideal(camera, field.x_px, field.y_px, geo.f_px)), geo.aff
    has_flux = field.flux is not None
    q, inst, med = _context_arrays(
        field.x_px, field.y_px, field.sigma_px, field.flux if has_flux else _NO_FLUX,
        has_flux, q_in, inv,
    )  # fmt: skip
    geom = np.array([geo.f_px, geo.t_max, float(geo.width_px), float(geo.height_px), med])
    return (q, field.sigma_px, inst, geo.aff, geom)


def to_identification(
    fin: tuple,
    *,
    fmp: float,
    field: CentroidField,
    hip: NDArray[np.int64],
    vectors: NDArray[np.float64],
    geo: CameraGeometry,
    mode: str,
    t0: float,
    apparent: NDArray[np.float64] | None = None,
    observer=None,
    observer_frame: int | None = None,
    n_centroids: int | None = None,
) -> Identification:
    """An identified result from a finalize tuple ``(ok, M, k, cen, star, res, n_pred, b)``.

    ``vectors`` are the catalog directions of the database stars; ``apparent``
    (when matched against them) their apparent directions, seen by ``observer``
    (at its entry ``observer_frame`` when it holds several).
    ``n_centroids`` is the number given (default ``field.n``).
    """
    _, m, k, cen, stars, res, n_pred, b = fin
    return identified(
        m=m, k=k, fmp=fmp, centroid_index=field.order[cen], hip=hip[stars],
        x_px=field.x_px[cen], y_px=field.y_px[cen], sigma_px=field.sigma_px[cen],
        icrs_vectors=vectors[stars], cam_vectors=b, residual_arcsec=res * _RAD_TO_ARCSEC,
        n_predicted=n_pred, n_centroids=field.n if n_centroids is None else n_centroids,
        geo=geo, mode=mode, t0=t0,
        apparent_vectors=None if apparent is None else apparent[stars],
        observer=observer, observer_frame=observer_frame,
    )  # fmt: skip


def identified(
    *,
    m: NDArray[np.float64],
    k: float,
    fmp: float,
    centroid_index: NDArray[np.int64],
    hip: NDArray[np.int64],
    x_px: NDArray[np.float64],
    y_px: NDArray[np.float64],
    sigma_px: NDArray[np.float64],
    icrs_vectors: NDArray[np.float64],
    cam_vectors: NDArray[np.float64],
    residual_arcsec: NDArray[np.float64],
    n_predicted: int,
    n_centroids: int,
    geo: CameraGeometry,
    mode: str,
    t0: float,
    apparent_vectors: NDArray[np.float64] | None = None,
    observer=None,
    observer_frame: int | None = None,
    radec_roll: tuple[float, float, float] | None = None,
) -> Identification:
    """The identified :class:`Identification` of matched pairs (arrays in match order).

    ``m, k`` are the kernels' attitude and plate-scale factor; with
    ``apparent_vectors`` the pairs were matched against apparent directions
    seen by ``observer`` (at its entry ``observer_frame``); ``radec_roll`` are
    the boresight angles of ``m`` (deg) when the caller computed them.
    """
    values = _scalar_values(
        m=m, k=k, fmp=fmp, n_predicted=n_predicted, n_centroids=n_centroids, geo=geo,
        mode=mode, t0=t0, seen=apparent_vectors is not None, observer=observer,
        observer_frame=observer_frame, radec_roll=radec_roll,
    )  # fmt: skip
    values.update(
        centroid_index=centroid_index, hip=hip, x_px=x_px, y_px=y_px, sigma_px=sigma_px,
        icrs_vectors=icrs_vectors, cam_vectors=cam_vectors, residual_arcsec=residual_arcsec,
    )  # fmt: skip
    if apparent_vectors is not None:
        values["apparent_vectors"] = apparent_vectors
    return Identification._fast(values)


def identified_packed(
    *,
    m: NDArray[np.float64],
    k: float,
    fmp: float,
    packed: tuple,
    n_predicted: int,
    n_centroids: int,
    geo: CameraGeometry,
    mode: str,
    t0: float,
    observer=None,
    observer_frame: int | None = None,
    radec_roll: tuple[float, float, float] | None = None,
) -> Identification:
    """:func:`identified` with the per-match arrays made on first read.

    ``packed = (function, args)``: ``function(*args)`` returns the dict of
    every :data:`~startrack.identify.result.MATCH_ARRAYS` field (in match
    order); ``observer`` is given when the pairs were matched against
    apparent directions.
    """
    values = _scalar_values(
        m=m, k=k, fmp=fmp, n_predicted=n_predicted, n_centroids=n_centroids, geo=geo,
        mode=mode, t0=t0, seen=observer is not None, observer=observer,
        observer_frame=observer_frame, radec_roll=radec_roll,
    )  # fmt: skip
    return Identification._fast(values, packed)


def _scalar_values(
    *, m, k, fmp, n_predicted, n_centroids, geo, mode, t0, seen, observer, observer_frame,
    radec_roll,
) -> dict:  # fmt: skip
    """The fields of an identified result but the per-match arrays (``seen``: the observer's)."""
    k = float(k)
    values = {
        "status": "identified",
        "attitude_matrix": m,
        "false_match_probability": float(fmp),
        "focal_scale": 1.0 / k,
        "time_ms": (time.perf_counter() - t0) * 1e3,
        "mode": mode,
        "n_centroids": int(n_centroids),
        "n_predicted": int(n_predicted),
        "fov_deg": geo.fov_deg(k),
    }
    if seen:
        values["observer"] = observer
        values["observer_frame"] = observer_frame
    if radec_roll is not None:
        values["_radec_roll_cache"] = radec_roll
    return values
