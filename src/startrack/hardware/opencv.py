"""Cameras a user can plug in: a frame source over OpenCV's ``VideoCapture`` (``opencv:`` specs).

``opencv:0`` (a camera index), ``opencv:/dev/video0`` (a device) or
``opencv:PATH`` (a video file) yields :class:`startrack.frames.Frame` objects
through OpenCV (the optional extra ``pip install startrack[camera]``, package
``opencv-python-headless``).  Grey streams (``GREY``/``Y800``, 16-bit ``Y16``)
come through untouched as uint8 / uint16; colour streams become one channel
by :func:`startrack.frames.gray.to_gray` (BT.709 luminance, float32), as in
the file readers.

Exposure and gain are set through the capture properties where the backend
supports them: ``exposure_s`` with the V4L2 backend (manual exposure, in its
100 us units), ``gain`` as the device's raw ``CAP_PROP_GAIN``; a device or
backend that refuses, or a video file (recorded pixels cannot change), is a
:class:`~startrack.errors.ConfigError` that says so.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from startrack.checks import check_finite
from startrack.errors import CameraDisconnected, ConfigError
from startrack.frames.gray import to_gray
from startrack.hardware._frame import iso_utc, jyear_from_unix, make_frame, unix_from_iso
from startrack.hardware.source import BaseSource, opt_bool, opt_float, opt_int, option_schema

__all__ = ["OpenCVSource"]

# Pixel formats (fourcc of CAP_PROP_CODEC_PIXEL_FORMAT) that are one grey channel.
_GREY_FORMATS = {"Y800", "GREY", "Y8  ", "Y16 ", "Y1\x00\x10", "Y10 ", "Y12 "}
# V4L2's CAP_PROP_EXPOSURE is exposure_time_absolute, in units of 100 us.
_V4L2_EXPOSURE_UNITS_PER_S = 1e4
_V4L2_MANUAL_EXPOSURE = 1  # V4L2_EXPOSURE_MANUAL for CAP_PROP_AUTO_EXPOSURE


def _cv2() -> Any:
    try:
        import cv2
    except ImportError as exc:
        raise ConfigError(
            "opencv sources need OpenCV: pip install 'startrack[camera]' (opencv-python-headless)"
        ) from exc
    return cv2


def _fourcc(value: float) -> str:
    v = int(value)
    return "".join(chr((v >> (8 * i)) & 0xFF) for i in range(4))


def _format_name(fourcc: str) -> str | None:
    """A printable name of a pixel-format fourcc (FFmpeg's gray16le is ``Y1\\0\\x10``)."""
    if fourcc == "Y1\x00\x10":
        return "Y16"
    name = "".join(c for c in fourcc if c.isprintable()).strip()
    return name or None


class OpenCVSource(BaseSource):
    """Frames from an OpenCV ``VideoCapture``: a camera or a video file.

    Parameters
    ----------
    target : str or int
        Camera index (``0``), device path (``/dev/video0``) or video file.
    count : int, optional
        Stop after this many frames (default: the whole file; endless for a camera).
    start : str, optional
        ISO-8601 UTC time of a video file's first frame: frame timestamps are
        ``start`` plus the frame's presentation time.  Without it, a file's
        frames have no timestamp (``meta["video_time_s"]`` has the relative
        time); a camera's frames are stamped with the time they are read.
    exposure_s : float, optional
        Manual exposure (V4L2 backend only).
    gain : float, optional
        ``CAP_PROP_GAIN`` in the device's own units.
    width_px, height_px : int, optional
        Requested camera resolution.
    loop : bool
        Start a video file again at its end (endless).
    camera : Camera, optional
        Attached to frames of matching shape.

    Raises
    ------
    ConfigError
        OpenCV missing, an unsettable property, or settings for a file.
    CameraDisconnected
        The camera or file cannot be opened.

    Spec options (``opencv:TARGET?key=value&...``): ``count, start,
    exposure_s, gain, width_px, height_px, loop``.
    """

    name = "opencv"
    spec_options = option_schema(
        (opt_int, "count width_px height_px"),
        (opt_float, "exposure_s gain"),
        (opt_bool, "loop"),
        (str, "start"),
    )

    def __init__(
        self,
        target: str | int,
        *,
        count: int | None = None,
        start: str | None = None,
        exposure_s: float | None = None,
        gain: float | None = None,
        width_px: int | None = None,
        height_px: int | None = None,
        loop: bool = False,
        camera: Any = None,
    ) -> None:
        super().__init__(count=count)
        cv2 = _cv2()
        self.target = target
        text = str(target)
        self.is_device = isinstance(target, int) or text.isdigit() or text.startswith("/dev/")
        if not self.is_device and not Path(text).is_file():
            raise CameraDisconnected(f"opencv:{text}: no such video file or camera")
        self.name = f"opencv:{text}"
        self.start_unix_s = None if start is None else unix_from_iso(start)
        self.loop = bool(loop)
        self.camera = camera
        self.exposure_set_s: float | None = None
        self.gain_set: float | None = None
        self._open_target: Any = int(text) if text.isdigit() else text
        self._cap = self._open(cv2)
        try:
            if not self.is_device and (exposure_s is not None or gain is not None):
                raise ConfigError(
                    f"{self.name}: a video file's pixels were recorded and cannot change: "
                    "exposure_s and gain apply to cameras only"
                )
            if width_px is not None:
                self._set(cv2.CAP_PROP_FRAME_WIDTH, width_px, "width_px")
            if height_px is not None:
                self._set(cv2.CAP_PROP_FRAME_HEIGHT, height_px, "height_px")
            if exposure_s is not None:
                self._set_exposure(cv2, float(exposure_s))
            if gain is not None:
                self._set(cv2.CAP_PROP_GAIN, float(gain), "gain")
                self.gain_set = float(self._cap.get(cv2.CAP_PROP_GAIN))
        except BaseException:
            self._cap.release()
            raise

    # ------------------------------------------------------------------ capture

    def _open(self, cv2: Any) -> Any:
        api = cv2.CAP_ANY if self.is_device else cv2.CAP_FFMPEG
        cap = cv2.VideoCapture(self._open_target, api)
        if not cap.isOpened():
            raise CameraDisconnected(f"{self.name}: OpenCV cannot open it")
        self.pixel_format = _fourcc(cap.get(cv2.CAP_PROP_CODEC_PIXEL_FORMAT))
        self.grey = self.pixel_format in _GREY_FORMATS
        if self.grey:
            # Grey streams untouched (16-bit ones would be cut to 8 by BGR
            # conversion); OpenCV warns that this is "at your own risk" for
            # formats other than grey, which these are not.
            cap.release()
            level = cv2.utils.logging.getLogLevel()
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
            try:
                cap = cv2.VideoCapture(self._open_target, api, [cv2.CAP_PROP_CONVERT_RGB, 0])
            finally:
                cv2.utils.logging.setLogLevel(level)
            if not cap.isOpened():
                raise CameraDisconnected(f"{self.name}: OpenCV cannot open it")
        self.backend = cap.getBackendName()
        return cap

    def _set(self, prop: int, value: float, what: str) -> None:
        if not self._cap.set(prop, value):
            raise ConfigError(
                f"{self.name}: the {self.backend} backend or the device does not let "
                f"OpenCV set {what} (capture property {prop})"
            )

    def _set_exposure(self, cv2: Any, exposure_s: float) -> None:
        check_finite(f"{self.name}: exposure_s", exposure_s, low=0.0, strict=True)
        if self.backend != "V4L2":
            raise ConfigError(
                f"{self.name}: exposure in seconds is known for the V4L2 backend only "
                f"(this is {self.backend})"
            )
        self._set(cv2.CAP_PROP_AUTO_EXPOSURE, _V4L2_MANUAL_EXPOSURE, "manual exposure")
        self._set(cv2.CAP_PROP_EXPOSURE, exposure_s * _V4L2_EXPOSURE_UNITS_PER_S, "exposure_s")
        applied = self._cap.get(cv2.CAP_PROP_EXPOSURE)
        self.exposure_set_s = applied / _V4L2_EXPOSURE_UNITS_PER_S if applied > 0 else None

    def _grey(self, image: np.ndarray) -> np.ndarray:
        if image.ndim == 2:
            return image
        if image.ndim == 3 and image.shape[2] == 1:
            return image[..., 0]
        # OpenCV delivers BGR(A); to_gray takes RGB.
        return to_gray(image[..., 2::-1])

    def _frames(self) -> Iterator[Any]:
        cv2 = _cv2()
        cap = self._cap
        index = 0
        while True:
            ok, image = cap.read()
            read_unix_s = time.time()
            if not ok:
                if self.is_device:
                    raise CameraDisconnected(f"{self.name}: the camera stopped delivering frames")
                if not self.loop or index == 0:
                    return
                cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                continue
            video_time_s = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            if self.start_unix_s is not None:
                unix_s: float | None = self.start_unix_s + video_time_s
            else:
                unix_s = read_unix_s if self.is_device else None
            pixels = np.ascontiguousarray(self._grey(image))
            cam = (
                self.camera
                if self.camera is not None and self.camera.shape == pixels.shape
                else None
            )
            yield make_frame(
                image=pixels,
                units="adu",
                timestamp=None if unix_s is None else iso_utc(unix_s),
                epoch_jyear=None if unix_s is None else jyear_from_unix(unix_s),
                camera=cam,
                meta={
                    "source": "opencv",
                    "target": str(self.target),
                    "index": index,
                    "video_time_s": video_time_s,
                    "backend": self.backend,
                    "pixel_format": _format_name(self.pixel_format),
                    "exposure_set_s": self.exposure_set_s,
                    "gain_set": self.gain_set,
                },
            )
            index += 1

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._cap.release()
        super().close()
