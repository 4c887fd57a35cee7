"""The physical camera model ``"pinhole-radial"``: :class:`Camera`.

Conventions (see ``docs/conventions.md``):

* a point is ``(x_px, y_px) = (col, row)``; the centre of the top-left pixel
  is ``(0, 0)``;
* focal-plane coordinates are measured from the detector centre,
  ``x_mm = (x_px - (W - 1)/2) * pitch_mm``;
* an undistorted focal-plane point sees ``s = (-(x - x0), -(y - y0), f) / norm``;
* radial distortion follows the seed paper's eq. (4):
  ``x_u - x0 = (x_d - x0) (1 + k1 r^2 + k2 r^4)`` with ``r`` the distance of the
  *measured* (distorted) point from the principal point, plus optional
  Brown-Conrady tangential terms ``p1, p2`` in the same direction.

Two extra physical errors that the ground-calibration procedures estimate are
modelled as well: an image rotation ``rotation_rad`` of the detector about the
optical axis and a detector tilt ``tilt_rad`` about an in-plane axis at
azimuth ``tilt_azimuth_rad``, both through the principal point.  With all of
them zero the model is exactly the paper's pinhole + eq. (4).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.camera.model import DetectorGeometry, as_vectors, as_xy, check_int
from startrack.camera.toml import DEFAULT_MODEL, format_toml
from startrack.checks import check_finite
from startrack.errors import CameraError

__all__ = ["Camera"]

# Newton solve of the distortion inverse: stop when the step is below this
# (mm); 1e-12 mm is 7e-11 px for 15 um pixels, far below the 1e-6 px contract.
_NEWTON_TOL_MM = 1e-12
_NEWTON_MAX_ITER = 50

# Fields that must be > 0 (the others: any finite number).
_POSITIVE_FIELDS = ("pitch_mm", "f_mm")
_FLOAT_FIELDS = (
    "pitch_mm",
    "f_mm",
    "x0_mm",
    "y0_mm",
    "k1_per_mm2",
    "k2_per_mm4",
    "p1",
    "p2",
    "tilt_rad",
    "tilt_azimuth_rad",
    "rotation_rad",
)
_INT_FIELDS = ("width_px", "height_px")


@dataclass(frozen=True, kw_only=True)
class Camera(DetectorGeometry):
    """A physical star-camera model: pinhole, principal point, distortion.

    Parameters
    ----------
    width_px, height_px : int
        Detector size in pixels (columns, rows).
    pitch_mm : float
        Pixel pitch in mm (square pixels).
    f_mm : float
        Focal length in mm.
    x0_mm, y0_mm : float
        Principal point in focal-plane mm, measured from the detector centre.
    k1_per_mm2, k2_per_mm4 : float
        Radial distortion coefficients of eq. (4), mm^-2 and mm^-4.
    p1, p2 : float
        Brown-Conrady tangential coefficients, mm^-1.
    tilt_rad : float
        Detector tilt: angle between the detector normal and the optical axis, rad.
    tilt_azimuth_rad : float
        Direction (from focal-plane +x toward +y) of the in-plane axis about
        which the detector is tilted, rad.
    rotation_rad : float
        Image rotation of the detector about the optical axis, rad.

    Notes
    -----
    All methods are vectorised over points.  ``(x_px, y_px)`` are (column,
    row), not numpy order.
    """

    width_px: int
    height_px: int
    pitch_mm: float
    f_mm: float
    x0_mm: float = 0.0
    y0_mm: float = 0.0
    k1_per_mm2: float = 0.0
    k2_per_mm4: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    tilt_rad: float = 0.0
    tilt_azimuth_rad: float = 0.0
    rotation_rad: float = 0.0
    model: ClassVar[str] = DEFAULT_MODEL
    required: ClassVar[tuple[str, ...]] = ("width_px", "height_px", "pitch_mm", "f_mm")
    _tilt_matrix: NDArray[np.float64] | None = field(
        default=None, init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        for name in _INT_FIELDS:
            object.__setattr__(self, name, check_int(name, getattr(self, name)))
        for name in _FLOAT_FIELDS:
            low = 0.0 if name in _POSITIVE_FIELDS else None
            value = check_finite(
                name, getattr(self, name), low=low, strict=True, error=CameraError
            )
            object.__setattr__(self, name, value)
        if abs(self.tilt_rad) >= math.radians(30.0):
            raise CameraError(f"tilt_rad must be within +-30 deg, got {self.tilt_rad!r} rad")
        if self.tilt_rad != 0.0:
            from scipy.spatial.transform import Rotation

            axis = np.array([math.cos(self.tilt_azimuth_rad), math.sin(self.tilt_azimuth_rad), 0])
            matrix = Rotation.from_rotvec(self.tilt_rad * axis).as_matrix()
            object.__setattr__(self, "_tilt_matrix", matrix)

    # ------------------------------------------------------------------ factories
    @classmethod
    def seed_default(cls) -> Camera:
        """The seed paper's simulated sensor (the truth of its section 4).

        1024 x 1024 pixels of 15 um, f = 43.3 mm, principal point
        (x0, y0) = (0.075, 0.045) mm, no distortion: a 20.1 deg square field.
        """
        return cls(
            width_px=1024, height_px=1024, pitch_mm=0.015, f_mm=43.3, x0_mm=0.075, y0_mm=0.045
        )

    @classmethod
    def seed_initial_guess(cls) -> Camera:
        """The seed paper's initial (uncalibrated) values: f = 41 mm, (0.045, 0.015) mm."""
        return cls(
            width_px=1024, height_px=1024, pitch_mm=0.015, f_mm=41.0, x0_mm=0.045, y0_mm=0.015
        )

    @classmethod
    def from_fov(
        cls, *, fov_deg: float, width_px: int, height_px: int, pitch_mm: float, **kwargs: Any
    ) -> Camera:
        """A camera whose horizontal field of view is ``fov_deg`` (pinhole)."""
        if not 0 < fov_deg < 180:
            raise CameraError(f"fov_deg must be in (0, 180), got {fov_deg!r}")
        f_mm = 0.5 * width_px * pitch_mm / math.tan(math.radians(fov_deg) / 2)
        return cls(width_px=width_px, height_px=height_px, pitch_mm=pitch_mm, f_mm=f_mm, **kwargs)

    # ------------------------------------------------------------------ geometry
    @property
    def principal_point_px(self) -> tuple[float, float]:
        """Principal point in pixel coordinates."""
        cx, cy = self.centre_px
        return (cx + self.x0_mm / self.pitch_mm, cy + self.y0_mm / self.pitch_mm)

    @property
    def has_distortion(self) -> bool:
        """Any of the distortion coefficients ``k1, k2, p1, p2`` non-zero."""
        return any(v != 0.0 for v in (self.k1_per_mm2, self.k2_per_mm4, self.p1, self.p2))

    # ------------------------------------------------------------------ distortion
    def undistort(self, x_mm: ArrayLike, y_mm: ArrayLike) -> tuple[NDArray, NDArray]:
        """Measured (distorted) focal-plane mm -> undistorted mm (eq. 4, explicit)."""
        x, y = as_xy(x_mm, y_mm)
        if not self.has_distortion:
            return x.copy(), y.copy()
        dx, dy = x - self.x0_mm, y - self.y0_mm
        ux, uy = self._undistort_offsets(dx, dy)
        return ux + self.x0_mm, uy + self.y0_mm

    def _undistort_offsets(self, dx: NDArray, dy: NDArray) -> tuple[NDArray, NDArray]:
        r2 = dx * dx + dy * dy
        g = 1.0 + self.k1_per_mm2 * r2 + self.k2_per_mm4 * r2 * r2
        ux = dx * g + 2.0 * self.p1 * dx * dy + self.p2 * (r2 + 2.0 * dx * dx)
        uy = dy * g + self.p1 * (r2 + 2.0 * dy * dy) + 2.0 * self.p2 * dx * dy
        return ux, uy

    def distort(self, x_mm: ArrayLike, y_mm: ArrayLike) -> tuple[NDArray, NDArray]:
        """Undistorted focal-plane mm -> measured (distorted) mm.

        The exact inverse of :meth:`undistort`, solved by 2-D Newton iteration
        with the analytic Jacobian to 1e-12 mm.  Points where it does not
        converge (distortion folding over, far outside the field) are NaN.
        """
        x, y = as_xy(x_mm, y_mm)
        if not self.has_distortion:
            return x.copy(), y.copy()
        ux, uy = x - self.x0_mm, y - self.y0_mm
        k1, k2, p1, p2 = self.k1_per_mm2, self.k2_per_mm4, self.p1, self.p2
        # Start from the first-order inverse, good to O(k^2).
        r2 = ux * ux + uy * uy
        g0 = 1.0 + k1 * r2 + k2 * r2 * r2
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = np.where(g0 > 0, ux / g0, ux)
            dy = np.where(g0 > 0, uy / g0, uy)
        active = np.isfinite(dx) & np.isfinite(dy)
        converged = np.zeros(dx.shape, dtype=bool)
        for _ in range(_NEWTON_MAX_ITER):
            fx, fy = self._undistort_offsets(dx, dy)
            rx, ry = fx - ux, fy - uy
            r2 = dx * dx + dy * dy
            g = 1.0 + k1 * r2 + k2 * r2 * r2
            h = k1 + 2.0 * k2 * r2
            j11 = g + 2.0 * dx * dx * h + 2.0 * p1 * dy + 6.0 * p2 * dx
            j12 = 2.0 * dx * dy * h + 2.0 * p1 * dx + 2.0 * p2 * dy
            j21 = 2.0 * dx * dy * h + 2.0 * p1 * dx + 2.0 * p2 * dy
            j22 = g + 2.0 * dy * dy * h + 6.0 * p1 * dy + 2.0 * p2 * dx
            det = j11 * j22 - j12 * j21
            with np.errstate(divide="ignore", invalid="ignore"):
                sx = (j22 * rx - j12 * ry) / det
                sy = (-j21 * rx + j11 * ry) / det
            step = np.hypot(sx, sy)
            update = active & ~converged
            dx = np.where(update, dx - sx, dx)
            dy = np.where(update, dy - sy, dy)
            converged |= update & (step < _NEWTON_TOL_MM)
            active &= np.isfinite(dx) & np.isfinite(dy)
            if np.all(converged | ~active):
                break
        # A root where the Jacobian determinant changes sign is a fold of the
        # distortion, not a physical image point.
        fold = det <= 0
        bad = ~converged | fold
        dx = np.where(bad, np.nan, dx)
        dy = np.where(bad, np.nan, dy)
        return dx + self.x0_mm, dy + self.y0_mm

    # ------------------------------------------------------------------ vectors
    def focal_to_vector(self, x_mm: ArrayLike, y_mm: ArrayLike) -> NDArray[np.float64]:
        """Measured focal-plane mm -> unit vectors in the camera frame, shape (..., 3)."""
        x, y = as_xy(x_mm, y_mm)
        dx, dy = x - self.x0_mm, y - self.y0_mm
        if self.has_distortion:
            dx, dy = self._undistort_offsets(dx, dy)
        if self.rotation_rad != 0.0:
            c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
            dx, dy = c * dx - s * dy, s * dx + c * dy
        if self._tilt_matrix is None:
            v = np.stack([-dx, -dy, np.full_like(dx, self.f_mm)], axis=-1)
        else:
            # Detector point in the camera frame: lens centre at the origin,
            # detector behind it at z = -f, tilted about the principal point.
            m = self._tilt_matrix
            p = np.stack([dx, dy, np.zeros_like(dx)], axis=-1) @ m.T
            p[..., 2] -= self.f_mm
            v = -p
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    def vector_to_focal(self, s: ArrayLike) -> tuple[NDArray, NDArray]:
        """Camera-frame vectors (any norm) -> measured focal-plane mm.

        Vectors with ``s_z <= 0`` (behind the camera) give NaN.
        """
        v = as_vectors(s)
        sx, sy, sz = v[..., 0], v[..., 1], v[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            if self._tilt_matrix is None:
                dx = -self.f_mm * sx / sz
                dy = -self.f_mm * sy / sz
            else:
                # Intersect the ray -t*s with the tilted detector plane.
                m = self._tilt_matrix
                n = m[:, 2]
                t = self.f_mm * n[2] / (v @ n)
                p = -t[..., None] * v
                p[..., 2] += self.f_mm
                local = p @ m  # = M^T p
                dx, dy = local[..., 0], local[..., 1]
                dx = np.where(t > 0, dx, np.nan)
            dx = np.where(sz > 0, dx, np.nan)
            dy = np.where(np.isfinite(dx), dy, np.nan)
        if self.rotation_rad != 0.0:
            c, s_ = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
            dx, dy = c * dx + s_ * dy, -s_ * dx + c * dy
        x, y = dx + self.x0_mm, dy + self.y0_mm
        if self.has_distortion:
            x, y = self.distort(x, y)
        return x, y

    def pixel_to_vector(self, x_px: ArrayLike, y_px: ArrayLike) -> NDArray[np.float64]:
        """Measured pixel coordinates -> unit vectors in the camera frame.

        Parameters
        ----------
        x_px, y_px : array_like
            Column and row of the measured (distorted) image points, px.

        Returns
        -------
        ndarray, shape (N, 3)
            Unit vectors (for scalar input, shape (3,)).
        """
        x_mm, y_mm = self.pixel_to_focal(x_px, y_px)
        return self.focal_to_vector(x_mm, y_mm)

    def vector_to_pixel(self, s: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """Camera-frame vectors -> measured pixel coordinates.

        Parameters
        ----------
        s : array_like, shape (N, 3) or (3,)
            Directions in the camera frame (need not be unit).

        Returns
        -------
        x_px, y_px : ndarray
            Column and row; NaN for directions behind the camera.
        in_frame : ndarray of bool
            True where the point falls on the detector,
            ``-0.5 <= x_px <= W - 0.5`` and the same for y.
        """
        x_mm, y_mm = self.vector_to_focal(s)
        x, y = self.focal_to_pixel(x_mm, y_mm)
        return x, y, self.in_frame(x, y)

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict[str, float | int]:
        """Parameters as a plain dict whose keys are the field names.

        No ``model`` key: a camera dict without one is this model, so sidecars
        and dataset manifests written before other models existed still load.
        """
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}

    def to_toml_string(self) -> str:
        """TOML text: ``model = "pinhole-radial"`` and one key per field."""
        return format_toml(
            self.model,
            self.to_dict(),
            comments=["startrack camera model (units in the key names; see docs/conventions.md)"],
        )
