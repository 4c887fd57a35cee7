"""Windowed read-out and on-board centroids on the host: what tracking gets from a camera.

A star tracker that knows roughly where its stars are (tracking, from the
previous attitude) reads only small windows around them, which is how it beats
a slow link.  A camera source yields such a read-out as a frame whose image is
the windows one above the other, ``(N * h, w)``, with ``meta["windows"]``
(``size_px`` = ``[w, h]``, ``corners_px`` = the top-left corner of each window
on the sensor, ``sensor_shape_px``).  :class:`WindowSet` is that read-out as
windows with their offsets; :meth:`WindowSet.find_stars` centroids them in
full-sensor pixels.  :func:`frame_stars` is the one call a pipeline needs for
any frame a source yields: full frame, window set, or on-board centroids
(``meta["centroids"]``, a camera that sends no pixels).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import FrameFormatError

__all__ = ["WindowSet", "frame_stars", "predicted_positions"]


@dataclass(frozen=True)
class WindowSet:
    """Windows of one exposure and where they are on the sensor.

    Attributes
    ----------
    images : ndarray, (N, h, w)
        The windows' pixels.
    corners_px : ndarray of int, (N, 2)
        ``(x0, y0)``: sensor column and row of each window's top-left pixel.
    sensor_shape_px : (height_px, width_px)
        The sensor the windows were cut from.
    """

    images: NDArray
    corners_px: NDArray[np.int64]
    sensor_shape_px: tuple[int, int]

    def __post_init__(self) -> None:
        images = np.asarray(self.images)
        corners = np.asarray(self.corners_px, dtype=np.int64).reshape(-1, 2)
        if images.ndim != 3 or images.shape[0] != corners.shape[0]:
            raise FrameFormatError(
                f"a window set needs (N, h, w) images and (N, 2) corners, got "
                f"{images.shape} and {corners.shape}"
            )
        object.__setattr__(self, "images", images)
        object.__setattr__(self, "corners_px", corners)
        object.__setattr__(self, "sensor_shape_px", tuple(int(v) for v in self.sensor_shape_px))

    @property
    def n(self) -> int:
        return int(self.images.shape[0])

    @property
    def size_px(self) -> tuple[int, int]:
        """``(w, h)`` of each window."""
        return int(self.images.shape[2]), int(self.images.shape[1])

    @classmethod
    def from_frame(cls, frame: Any) -> WindowSet | None:
        """The window set a frame carries (``meta["windows"]``), or None for a full frame."""
        meta = getattr(frame, "meta", None) or {}
        spec = meta.get("windows")
        if not spec:
            return None
        try:
            w, h = (int(v) for v in spec["size_px"])
            corners = np.asarray(spec["corners_px"], dtype=np.int64).reshape(-1, 2)
            sensor = tuple(int(v) for v in spec["sensor_shape_px"])
        except (KeyError, TypeError, ValueError) as exc:
            raise FrameFormatError(f"malformed meta['windows'] ({exc})") from None
        image = np.asarray(frame.image)
        if image.shape != (len(corners) * h, w):
            raise FrameFormatError(
                f"window-set image of shape {image.shape} does not hold {len(corners)} "
                f"windows of {w}x{h} px"
            )
        return cls(
            images=image.reshape(len(corners), h, w), corners_px=corners, sensor_shape_px=sensor
        )

    def to_sensor_image(self, *, fill: float = 0) -> NDArray:
        """The windows pasted into a sensor-sized image (``fill`` elsewhere), e.g. to look at."""
        out = np.full(self.sensor_shape_px, fill, dtype=self.images.dtype)
        w, h = self.size_px
        for (x0, y0), img in zip(self.corners_px, self.images, strict=True):
            out[y0 : y0 + h, x0 : x0 + w] = img
        return out

    def find_stars(self, frame: Any = None, **options: Any):
        """Centroids of the stars in the windows, in full-sensor pixels.

        Runs :func:`startrack.centroid.find_stars` once over the windows
        stacked one above the other (with ``box_px`` the window size, so the
        background is estimated per window unless ``options`` says otherwise),
        keeps each detection whose centroid lies in its own window, and adds the
        window's corner.  A detection is the same whether its window is read
        alone or with others, except that a star within a PSF width of a window
        edge is cut by the edge, as on the sensor.

        Parameters
        ----------
        frame : Frame, optional
            The frame the windows came from: its gain and saturation reach the
            centroider, as for a full frame.
        **options
            Passed to :func:`startrack.centroid.find_stars`.

        Returns
        -------
        astropy.table.Table
            The centroider's columns, plus ``window`` (index of the window),
            brightest first.
        """
        from startrack.centroid import find_stars

        w, h = self.size_px
        stack = self.images.reshape(self.n * h, w)
        options.setdefault("box_px", max(w, h))
        target: Any = stack if frame is None else frame.replace(image=stack, camera=None)
        table = find_stars(target, **options)
        if not len(table):
            table["window"] = np.zeros(0, dtype=np.int64)
            return table
        y = np.asarray(table["y_px"], dtype=np.float64)
        k = np.floor((y + 0.5) / h).astype(np.int64)
        keep = (k >= 0) & (k < self.n)
        table = table[keep]
        k = k[keep]
        table["x_px"] = np.asarray(table["x_px"], dtype=np.float64) + self.corners_px[k, 0]
        table["y_px"] = np.asarray(table["y_px"], dtype=np.float64) - k * h + self.corners_px[k, 1]
        table["window"] = k
        return table


def _onboard_table(centroids: Mapping[str, Any]):
    from astropy.table import Table

    try:
        columns = {name: np.asarray(centroids[name], dtype=np.float64) for name in centroids}
        table = Table(columns)
    except (TypeError, ValueError) as exc:
        raise FrameFormatError(f"malformed meta['centroids'] ({exc})") from None
    if "x_px" not in table.colnames or "y_px" not in table.colnames:
        raise FrameFormatError("meta['centroids'] needs columns x_px and y_px")
    return table


def frame_stars(frame: Any, **options: Any):
    """The star centroids of any frame a source yields, in full-sensor pixels.

    * on-board centroids (``meta["centroids"]``, e.g. ``serial:...?centroids=onboard``):
      the camera's table, as sent (``options`` do not apply);
    * a window set (``meta["windows"]``): :meth:`WindowSet.find_stars`;
    * a full frame: :func:`startrack.centroid.find_stars` on the frame.

    Parameters
    ----------
    frame : startrack.frames.Frame
    **options
        Passed to :func:`startrack.centroid.find_stars`.

    Returns
    -------
    astropy.table.Table
        At least ``x_px, y_px, flux``, brightest first.
    """
    meta = getattr(frame, "meta", None) or {}
    if meta.get("centroids") is not None:
        return _onboard_table(meta["centroids"])
    windows = WindowSet.from_frame(frame)
    if windows is not None:
        return windows.find_stars(frame, **options)
    from startrack.centroid import find_stars

    return find_stars(frame, **options)


def predicted_positions(
    camera: Any,
    attitude: Any,
    catalog_vectors: ArrayLike,
    *,
    margin_px: float = 0.0,
) -> NDArray[np.float64]:
    """Where catalog stars fall on the sensor at an attitude: the windows to read next.

    Parameters
    ----------
    camera : Camera
    attitude : scipy Rotation
        Predicted ``R_cam_from_icrs`` at the next exposure.
    catalog_vectors : (N, 3) array_like
        ICRS unit vectors of the tracked stars.
    margin_px : float
        Keep stars up to this far outside the sensor (their windows are
        clamped inside it).

    Returns
    -------
    ndarray, (M, 2)
        ``(x_px, y_px)`` of the stars in front of the camera and on the
        sensor (with the margin), in input order.
    """
    v = np.asarray(catalog_vectors, dtype=np.float64).reshape(-1, 3)
    cam_v = attitude.apply(v)
    front = cam_v[:, 2] > 0
    x, y, _ = camera.vector_to_pixel(cam_v[front])
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    inside = (
        (x >= -0.5 - margin_px)
        & (x <= camera.width_px - 0.5 + margin_px)
        & (y >= -0.5 - margin_px)
        & (y <= camera.height_px - 0.5 + margin_px)
    )
    return np.column_stack([x[inside], y[inside]])
