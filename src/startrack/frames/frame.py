"""The :class:`Frame`: one image plus what is known about it (exposure, camera, attitude, truth).

A frame is what the renderer (or a real camera) produces and what the
centroid, identify and calibrate stages consume.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.camera import CAMERA_MODELS, CameraModel, is_camera
from startrack.checks import check_choice
from startrack.columns import LazyTable
from startrack.errors import FrameFormatError

__all__ = ["STAR_COLUMNS", "UNITS", "Frame"]

#: Columns every truth star table has (more may follow).
STAR_COLUMNS = ("hip", "mag", "x_px", "y_px", "electrons", "in_frame", "saturated")
#: Units a frame's pixels may be in.
UNITS = ("adu", "electron")


# The :attr:`Frame.stars` field: a renderer's truth has a dozen columns, and
# most frames of a run are only ever read column by column (:attr:`Frame.star_columns`).
_STARS = LazyTable()


@dataclass(frozen=True, kw_only=True)
class Frame:
    """One image with its (truth) metadata.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        Pixels in numpy ``(row, col)`` order: ``uint16``/``uint8`` ADU from a
        camera or the renderer's ADC, or ``float32`` electrons.
    units : {"adu", "electron"}
        Unit of ``image``.
    exposure_s : float, optional
        Exposure time, s.
    timestamp : str, optional
        Mid-exposure time, ISO-8601 UTC (e.g. ``"2026-01-01T00:00:00.000Z"``).
    epoch_jyear : float, optional
        Epoch (Julian year) of the catalog positions used for the truth.
    camera : CameraModel, optional
        Camera model, any of :data:`startrack.camera.CAMERA_MODELS` (the
        truth for rendered frames).
    attitude : scipy.spatial.transform.Rotation, optional
        ``R_cam_from_icrs`` (truth when known).
    stars : astropy.table.Table or mapping of arrays, optional
        Truth stars, at least :data:`STAR_COLUMNS`: ``hip``, ``mag`` (mag),
        ``x_px``, ``y_px`` (mid-exposure position, px), ``electrons`` (total
        signal, e-), ``in_frame`` (centre on the detector), ``saturated``.
        Given as columns (a dict), the attribute is their Table, made on
        first access; :attr:`star_columns` reads them without one.
    gain_e_per_adu : float, optional
        Conversion gain, e-/ADU.
    bias_adu : float, optional
        Bias (offset) level, ADU.
    meta : dict
        Anything else (render settings, sensor info); JSON-serialisable values.
    """

    image: NDArray
    units: str = "adu"
    exposure_s: float | None = None
    timestamp: str | None = None
    epoch_jyear: float | None = None
    camera: CameraModel | None = None
    attitude: Rotation | None = None
    stars: Any = _STARS
    gain_e_per_adu: float | None = None
    bias_adu: float | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        image = np.asarray(self.image)
        if image.ndim != 2:
            raise FrameFormatError(f"frame image must be 2-D (H, W), got shape {image.shape}")
        if image.dtype.kind not in "uif":
            raise FrameFormatError(
                f"frame image must be integer or float, got dtype {image.dtype}"
            )
        object.__setattr__(self, "image", image)
        check_choice("units", self.units, UNITS, error=FrameFormatError)
        for name in ("exposure_s", "epoch_jyear", "gain_e_per_adu", "bias_adu"):
            value = getattr(self, name)
            if value is None:
                continue
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise FrameFormatError(f"{name} must be a number, got {value!r}") from None
            if not math.isfinite(value):
                raise FrameFormatError(f"{name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        if self.exposure_s is not None and self.exposure_s < 0:
            raise FrameFormatError(f"exposure_s must be >= 0, got {self.exposure_s!r}")
        if self.gain_e_per_adu is not None and self.gain_e_per_adu <= 0:
            raise FrameFormatError(f"gain_e_per_adu must be > 0, got {self.gain_e_per_adu!r}")
        if self.camera is not None and not is_camera(self.camera):
            raise FrameFormatError(
                f"camera must be a camera model ({', '.join(CAMERA_MODELS)}), "
                f"got {type(self.camera).__name__}"
            )
        if self.attitude is not None:
            if not isinstance(self.attitude, Rotation) or not self.attitude.single:
                raise FrameFormatError("attitude must be a single scipy Rotation")
            if not np.all(np.isfinite(self.attitude.as_quat())):
                raise FrameFormatError("attitude must be finite")
        if self.camera is not None and self.camera.shape != image.shape:
            raise FrameFormatError(
                f"image shape {image.shape} does not match the camera's (H, W) {self.camera.shape}"
            )
        columns = self.star_columns
        if columns is not None:
            missing = [c for c in STAR_COLUMNS if c not in columns]
            if missing:
                raise FrameFormatError(f"stars table lacks column(s) {', '.join(missing)}")
        if not isinstance(self.meta, dict):
            raise FrameFormatError(f"meta must be a dict, got {type(self.meta).__name__}")

    # ------------------------------------------------------------------ helpers
    @property
    def star_columns(self) -> Mapping[str, Any] | None:
        """The truth stars' columns by name (None without truth), no Table made."""
        return _STARS.columns_of(self)

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape ``(height_px, width_px)``."""
        return self.image.shape

    @property
    def height_px(self) -> int:
        return int(self.image.shape[0])

    @property
    def width_px(self) -> int:
        return int(self.image.shape[1])

    def replace(self, **changes: Any) -> Frame:
        """A copy with some fields changed (``dataclasses.replace``)."""
        changes.setdefault("stars", _STARS.raw(self))  # columns stay columns
        return dataclasses.replace(self, **changes)

    def electrons(self) -> NDArray[np.float32]:
        """The image in electrons, ``(image - bias_adu) * gain_e_per_adu`` (float32).

        An ``"electron"`` frame is returned as float32 unchanged.  Without a
        known gain or bias, 1 e-/ADU and 0 ADU are assumed.
        """
        if self.units == "electron":
            return self.image.astype(np.float32, copy=False)
        gain = 1.0 if self.gain_e_per_adu is None else self.gain_e_per_adu
        bias = 0.0 if self.bias_adu is None else self.bias_adu
        return ((self.image.astype(np.float32) - np.float32(bias)) * np.float32(gain)).astype(
            np.float32, copy=False
        )

    def __eq__(self, other: object) -> bool:  # arrays and Rotations need care
        if not isinstance(other, Frame):
            return NotImplemented
        from startrack.frames.sidecar import frame_to_sidecar

        return frame_to_sidecar(self) == frame_to_sidecar(other) and np.array_equal(
            self.image, other.image
        )

    __hash__ = None  # type: ignore[assignment]
