"""What every camera model is: the :class:`CameraModel` protocol and the detector they share.

A camera model maps measured pixels to unit vectors in the camera frame and
back (conventions: ``docs/conventions.md``).  Two models exist:

* ``"pinhole-radial"``: :class:`startrack.camera.Camera`, the physical model
  (pinhole, principal point, eq. 4 radial + tangential distortion, tilt,
  image rotation);
* ``"polynomial"``: :class:`startrack.camera.PolynomialCamera`, the seed
  paper's eq. (2) coefficient model.

Every stage that projects (render, centroid truth, identify, solve, run,
dataset) needs only what :class:`CameraModel` lists.  Code that needs the
physical parameters (``f_mm`` as a parameter to fit, ``x0_mm``, ``k1_per_mm2``:
on-orbit calibration, ground-calibration truth, focal-length search) asks for
a ``Camera`` with :func:`startrack.camera.require_model`.

:class:`DetectorGeometry` holds the code both models share: the detector
(pixels <-> focal-plane mm from the detector centre), ``in_frame``, the
fields of view and the plate scale, ``replace`` and ``to_toml``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.camera.toml import check_keys, model_name, read_toml
from startrack.errors import CameraError

__all__ = ["CameraModel", "DetectorGeometry", "as_vectors", "as_xy", "check_int"]


def as_xy(x: ArrayLike, y: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``x`` and ``y`` as broadcast float64 arrays, or a :class:`CameraError`."""
    xa = np.asarray(x, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    try:
        xa, ya = np.broadcast_arrays(xa, ya)
    except ValueError as exc:
        raise CameraError(
            f"x and y must have the same shape, got {xa.shape} and {ya.shape}"
        ) from exc
    return xa, ya


def as_vectors(s: ArrayLike) -> NDArray[np.float64]:
    """Vectors of shape ``(..., 3)`` as float64, or a :class:`CameraError`."""
    sa = np.asarray(s, dtype=np.float64)
    if sa.shape[-1:] != (3,):
        raise CameraError(f"vectors must have shape (N, 3) or (3,), got {sa.shape}")
    return sa


def check_int(name: str, value: Any) -> int:
    """A positive integer field, or a :class:`CameraError` naming it."""
    try:
        ok = not isinstance(value, bool) and float(value).is_integer() and value > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise CameraError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


class CameraModel(Protocol):
    """The interface every camera model offers (and all that the stages use).

    Attributes
    ----------
    model : str
        The TOML ``model`` key of this model (``"pinhole-radial"``, ``"polynomial"``).
    width_px, height_px : int
        Detector size, px (columns, rows).
    pitch_mm : float
        Pixel pitch, mm (square pixels).
    """

    model: ClassVar[str]
    width_px: int
    height_px: int
    pitch_mm: float

    @property
    def shape(self) -> tuple[int, int]:
        """Image array shape ``(height_px, width_px)``."""

    @property
    def centre_px(self) -> tuple[float, float]:
        """Detector centre ``((W-1)/2, (H-1)/2)``, px."""

    @property
    def principal_point_px(self) -> tuple[float, float]:
        """Pixel where the optical axis ``(0, 0, 1)`` images, px."""

    @property
    def f_mm(self) -> float:
        """Focal length, mm (a derived, equivalent focal length for non-pinhole models)."""

    @property
    def fov_deg(self) -> float:
        """Horizontal field of view, deg."""

    @property
    def fov_y_deg(self) -> float:
        """Vertical field of view, deg."""

    @property
    def fov_diagonal_deg(self) -> float:
        """Diagonal field of view, deg."""

    @property
    def plate_scale_arcsec_per_px(self) -> float:
        """Plate scale at the optical axis, arcsec per px."""

    def pixel_to_focal(self, x_px: ArrayLike, y_px: ArrayLike) -> tuple[NDArray, NDArray]:
        """Pixels -> focal-plane mm from the detector centre."""

    def focal_to_pixel(self, x_mm: ArrayLike, y_mm: ArrayLike) -> tuple[NDArray, NDArray]:
        """Focal-plane mm from the detector centre -> pixels."""

    def pixel_to_vector(self, x_px: ArrayLike, y_px: ArrayLike) -> NDArray[np.float64]:
        """Measured pixels -> unit vectors in the camera frame, shape (..., 3)."""

    def vector_to_pixel(self, s: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """Camera-frame vectors -> ``(x_px, y_px, in_frame)``; NaN where not imaged."""

    def replace(self, **changes: Any) -> CameraModel:
        """A copy with some parameters changed."""

    def to_dict(self) -> dict[str, Any]:
        """Parameters as a JSON-ready dict that :func:`startrack.camera.camera_from_dict` reads."""

    def toml_keys(self) -> dict[str, Any]:
        """The keys of the camera's TOML file as a dict, ``model`` first."""

    def to_toml_string(self) -> str:
        """The model as TOML text (with its ``model`` key)."""

    def to_toml(self, path: str | Path) -> None:
        """Write :meth:`to_toml_string` to ``path`` atomically."""


class DetectorGeometry:
    """Code shared by the camera models (a mixin of the frozen dataclasses).

    Needs ``width_px``, ``height_px``, ``pitch_mm``, ``f_mm``,
    ``pixel_to_vector`` and ``to_toml_string`` from the model, and the class
    attributes ``model`` (its TOML ``model`` key) and ``required`` (the keys a
    file must give).
    """

    model: ClassVar[str]
    required: ClassVar[tuple[str, ...]]
    width_px: int
    height_px: int
    pitch_mm: float

    # ------------------------------------------------------------------ detector
    @property
    def shape(self) -> tuple[int, int]:
        """Image array shape ``(height_px, width_px)``."""
        return (self.height_px, self.width_px)

    @property
    def centre_px(self) -> tuple[float, float]:
        """Detector centre ``((W-1)/2, (H-1)/2)`` in pixels."""
        return ((self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0)

    def pixel_to_focal(self, x_px: ArrayLike, y_px: ArrayLike) -> tuple[NDArray, NDArray]:
        """Pixel coordinates -> focal-plane mm from the detector centre."""
        x, y = as_xy(x_px, y_px)
        cx, cy = self.centre_px
        return (x - cx) * self.pitch_mm, (y - cy) * self.pitch_mm

    def focal_to_pixel(self, x_mm: ArrayLike, y_mm: ArrayLike) -> tuple[NDArray, NDArray]:
        """Focal-plane mm from the detector centre -> pixel coordinates."""
        x, y = as_xy(x_mm, y_mm)
        cx, cy = self.centre_px
        return x / self.pitch_mm + cx, y / self.pitch_mm + cy

    def in_frame(self, x_px: ArrayLike, y_px: ArrayLike) -> NDArray[np.bool_]:
        """``-0.5 <= x_px <= W - 0.5`` and the same for y (False for NaN)."""
        x, y = as_xy(x_px, y_px)
        with np.errstate(invalid="ignore"):
            return (
                (x >= -0.5)
                & (x <= self.width_px - 0.5)
                & (y >= -0.5)
                & (y <= self.height_px - 0.5)
            )

    # ------------------------------------------------------------------ field of view
    def _fov_between(self, a: tuple[float, float], b: tuple[float, float]) -> float:
        # Kept in the instance dictionary: the models are frozen, and
        # identification asks for the field of view on every frame (a
        # projection of two points each time costs ~0.1 ms).
        cache = self.__dict__.setdefault("_fov_cache", {})
        hit = cache.get((a, b))
        if hit is None:
            v = self.pixel_to_vector(np.array([a[0], b[0]]), np.array([a[1], b[1]]))
            hit = cache[(a, b)] = math.degrees(math.acos(float(np.clip(v[0] @ v[1], -1.0, 1.0))))
        return hit

    @property
    def fov_deg(self) -> float:
        """Horizontal field of view (deg): angle between the left and right edge midpoints."""
        _, cy = self.centre_px
        return self._fov_between((-0.5, cy), (self.width_px - 0.5, cy))

    @property
    def fov_y_deg(self) -> float:
        """Vertical field of view (deg)."""
        cx, _ = self.centre_px
        return self._fov_between((cx, -0.5), (cx, self.height_px - 0.5))

    @property
    def fov_diagonal_deg(self) -> float:
        """Field of view along the diagonal (deg), corner to corner."""
        return self._fov_between((-0.5, -0.5), (self.width_px - 0.5, self.height_px - 0.5))

    @property
    def plate_scale_arcsec_per_px(self) -> float:
        """Plate scale at the optical axis (arcsec per pixel): ``atan(pitch / f)``."""
        return math.degrees(math.atan(self.pitch_mm / self.f_mm)) * 3600.0  # type: ignore[attr-defined]

    # ------------------------------------------------------------------ copies, files
    def replace(self, **changes: Any):
        """A copy with some parameters changed (``dataclasses.replace``).

        Raises
        ------
        CameraError
            A name that is not a parameter of this model.
        """
        allowed = [f.name for f in dataclasses.fields(self) if f.init]  # type: ignore[arg-type]
        unknown = sorted(set(changes) - set(allowed))
        if unknown:
            raise CameraError(
                f"a {self.model!r} camera has no parameter {', '.join(unknown)}; "
                f"its parameters: {', '.join(allowed)}"
            )
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    def toml_keys(self) -> dict[str, Any]:
        """The keys of the camera's TOML file as a dict, ``model`` first.

        ``to_dict()`` plus the ``model`` key (which a pinhole-radial camera's
        ``to_dict`` leaves out, see :meth:`startrack.camera.Camera.to_dict`).
        """
        params = {k: v for k, v in self.to_dict().items() if k != "model"}  # type: ignore[attr-defined]
        return {"model": self.model, **params}

    def to_toml(self, path: str | Path) -> None:
        """Write the camera to a TOML file (atomically)."""
        from startrack.fileio import atomic_write_text

        atomic_write_text(path, self.to_toml_string())  # type: ignore[attr-defined]

    @classmethod
    def check_value(cls, key: str, value: Any, source: str = "camera") -> None:
        """A file value of the right type (a number), or a :class:`CameraError`."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CameraError(f"{source}: {key} must be a number, got {value!r}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = "camera"):
        """Build from a mapping of the model's parameters; unknown or missing keys are errors.

        A ``model`` key, if present, must be this class's (use
        :func:`startrack.camera.camera_from_dict` to dispatch on it).
        """
        name = model_name(data, source=source)
        if name != cls.model:
            raise CameraError(
                f"{source}: a {name!r} camera model, not {cls.model!r}; "
                "read it with startrack.camera.load_camera"
            )
        allowed = [f.name for f in dataclasses.fields(cls) if f.init]  # type: ignore[arg-type]
        params = check_keys(data, allowed=allowed, required=cls.required, source=source)
        for key, value in params.items():
            cls.check_value(key, value, source)
        try:
            return cls(**params)
        except CameraError as exc:
            raise CameraError(f"{source}: {exc}") from None

    @classmethod
    def from_toml(cls, path: str | Path):
        """Read a camera of this model from TOML (top-level keys or a ``[camera]`` table)."""
        return cls.from_dict(read_toml(path), source=str(path))
