"""Frames from a serial camera: the ``serial:DEVICE?...`` frame source.

:class:`SerialCameraSource` yields :class:`startrack.frames.Frame` objects from
a :class:`~startrack.hardware.serial.camera.SerialCamera`: full frames, window
sets around given star positions (tracking: :meth:`SerialCameraSource.track`),
or on-board centroids without pixels (``centroids=onboard``).  It sends the
settings after every (re)connect and survives hang-ups by reopening the port.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from startrack.checks import check_choice
from startrack.errors import CameraDisconnected, CameraTimeout, ConfigError, ProtocolError
from startrack.hardware.serial.camera import SerialCamera
from startrack.hardware.serial.link import LinkStats
from startrack.hardware.source import (
    BaseSource,
    opt_bool,
    opt_float,
    opt_int,
    opt_ints,
    option_schema,
)

__all__ = ["CENTROID_MODES", "SerialCameraSource"]

CENTROID_MODES = ("ground", "onboard")


class SerialCameraSource(BaseSource):
    """Frames from a serial camera (the ``serial:DEVICE?...`` source).

    Parameters
    ----------
    port : str
        Device path or pyserial URL.
    count : int, optional
        Stop after this many frames (default: endless).
    bits : int, optional
        Wire pixel format to request (8, 12, 16).
    roi : (x_px, y_px, width_px, height_px), optional
    exposure_s, gain : float, optional
        Sent to the camera once after (re)connecting.
    reconnects : int
        Hang-ups survived by reopening the port (0: raise CameraDisconnected).
    reconnect_wait_s : float
        How long each reconnect waits for the port to come back.
    on_error : {"raise", "skip"}
        What a frame that fails after its retries does: raise, or get recorded
        in :attr:`failures` and skipped (a skipped frame counts toward ``count``).
    centroids : {"ground", "onboard"}
        ``onboard``: no pixels, each frame carries the camera's GET_CENTROIDS
        (see :meth:`SerialCamera.grab_centroids`).
    window_px : int
        Size of the windows :meth:`track` asks for, px.
    overlap : bool
        Start each exposure (TRIGGER) as the previous frame's read-out starts,
        as a real sensor does (version-2 cameras).
    on_progress : callable, optional
        ``on_progress(bytes_done, n_bytes)`` while a frame is read (also
        settable as the attribute of that name).
    prefetch : bool
        Read the next frame in a thread while the caller works on this one
        (the host's processing overlaps the read-out, as in a flight tracker).
        :meth:`track` then applies from the frame after the one being read,
        so positions must be predicted two frames ahead.
    **link
        ``baud, timeout_s, gap_s, retries, damaged_retries, chunk_bytes, window,
        frame_timeout_s, camera, rng`` of :class:`SerialCamera`.

    Spec options (``serial:DEVICE?key=value&...``): ``baud, timeout_s, gap_s,
    retries, damaged_retries, chunk_bytes, window, frame_timeout_s, count, bits,
    roi=x,y,w,h, exposure_s, gain, reconnects, reconnect_wait_s,
    skip_failed=0|1, centroids=ground|onboard, window_px, overlap=0|1,
    prefetch=0|1``.
    """

    name = "serial"
    spec_options = option_schema(
        # The link options of SerialCamera, then the source's own.
        (opt_int, "baud retries damaged_retries chunk_bytes window"),
        (opt_float, "timeout_s gap_s frame_timeout_s"),
        (opt_int, "count bits reconnects window_px"),
        (opt_float, "exposure_s gain reconnect_wait_s"),
        (opt_bool, "skip_failed overlap prefetch"),
        (opt_ints(4), "roi"),
        (str, "centroids"),
    )

    def __init__(
        self,
        port: str,
        *,
        count: int | None = None,
        bits: int | None = None,
        roi: tuple[int, int, int, int] | None = None,
        exposure_s: float | None = None,
        gain: float | None = None,
        reconnects: int = 3,
        reconnect_wait_s: float = 5.0,
        on_error: str = "raise",
        centroids: str = "ground",
        window_px: int = 16,
        overlap: bool = False,
        on_progress: Callable[[int, int], None] | None = None,
        prefetch: bool = False,
        **link: Any,
    ) -> None:
        super().__init__(count=count)
        if on_error not in ("raise", "skip"):
            raise ConfigError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        check_choice("centroids", centroids, CENTROID_MODES)
        if not 1 <= int(window_px) <= 4096:
            raise ConfigError(f"window_px must be in 1..4096, got {window_px}")
        self.name = f"serial:{port}"
        self.bits = bits
        self.roi = roi
        self.exposure_s = exposure_s
        self.gain = gain
        self.reconnects = int(reconnects)
        self.reconnect_wait_s = float(reconnect_wait_s)
        self.on_error = on_error
        self.centroids = centroids
        self.window_px = int(window_px)
        self.overlap = bool(overlap)
        self.on_progress = on_progress
        self.prefetch = bool(prefetch)
        self._reader: _Prefetcher | None = None
        self.failures: list[str] = []
        self._wanted: np.ndarray | None = None  # window centres for the next frames
        self._applied: np.ndarray | None = None
        self._grab_windows: np.ndarray | None = None  # prefetch: positions for the frame read
        self.camera = SerialCamera(port, **link)
        try:
            self._configure()
        except BaseException:
            self.camera.close()
            raise

    @classmethod
    def _spec_keywords(cls, opts: dict[str, Any], *, rng: Any) -> dict[str, Any]:
        """``skip_failed=1`` is ``on_error="skip"``; ``rng`` seeds the link."""
        if opts.pop("skip_failed", False):
            opts["on_error"] = "skip"
        return {**opts, "rng": rng}

    def _configure(self) -> None:
        cam = self.camera
        cam.get_info()
        if self.bits is not None:
            cam.set_pixel_format(self.bits)
        if self.roi is not None:
            cam.set_roi(*self.roi)
        if self.exposure_s is not None:
            cam.set_exposure(self.exposure_s)
        if self.gain is not None:
            cam.set_gain(self.gain)
        self._applied = None

    @property
    def stats(self) -> LinkStats:
        return self.camera.stats

    def track(self, positions_px: ArrayLike | None) -> None:
        """Read the next frames as windows around these positions (None: full frames).

        Parameters
        ----------
        positions_px : (N, 2) array_like or None
            Predicted ``(x_px, y_px)`` of the tracked stars in the next frame
            (full-sensor pixels); ``window_px`` square windows are read around
            them.  ``None`` (or no positions) returns to full frames, e.g. for
            lost-in-space.
        """
        if positions_px is None:
            self._wanted = None
            return
        pts = np.asarray(positions_px, dtype=np.float64).reshape(-1, 2)
        self._wanted = pts if len(pts) else None

    def reconnect(self) -> None:
        """Reopen the port and send the settings again."""
        self.camera.reconnect(wait_s=self.reconnect_wait_s)
        self._configure()

    def _apply_windows(self) -> None:
        wanted = self._grab_windows if self.prefetch else self._wanted
        applied = self._applied
        same = (wanted is None and applied is None) or (
            wanted is not None
            and applied is not None
            and wanted.shape == applied.shape
            and np.array_equal(np.rint(wanted), np.rint(applied))
        )
        if same:
            return
        if wanted is None:
            self.camera.clear_windows()
        else:
            self.camera.set_windows(wanted, size_px=self.window_px)
        self._applied = wanted

    def _grab(self) -> Any:
        cam = self.camera
        exposure = self.exposure_s or 0.0
        if self.centroids == "onboard":
            return cam.grab_centroids(exposure_s=exposure)
        self._apply_windows()
        return cam.grab(
            exposure_s=exposure, trigger_next=self.overlap, on_progress=self.on_progress
        )

    def __iter__(self) -> Iterator[Any]:
        if not self.prefetch:
            return super().__iter__()
        if self._reader is not None:
            self._reader.stop()
        self._reader = _Prefetcher(super().__iter__(), self)
        return iter(self._reader)

    def _frames(self) -> Iterator[Any]:
        reconnects_left = self.reconnects
        attempts = 0
        # A skipped (failed) frame counts toward ``count``, so the loop ends.
        while self.count is None or attempts < self.count:
            attempts += 1
            try:
                if not self.camera.is_open:
                    self.reconnect()
                yield self._grab()
            except CameraDisconnected:
                if reconnects_left <= 0:
                    raise
                reconnects_left -= 1
                attempts -= 1  # the frame was not taken; ask again on the new line
                self.reconnect()
            except (CameraTimeout, ProtocolError) as exc:
                if self.on_error == "raise":
                    raise
                self.failures.append(str(exc))

    def close(self) -> None:
        if self._reader is not None:
            self._reader.stop()
            self._reader = None
        self.camera.close()
        super().close()


class _Prefetcher:
    """Reads frame n + 1 in a thread while the caller works on frame n.

    The caller asks for each frame when it takes the previous one, with the
    window positions as they are at that moment, so a :meth:`track` call
    after receiving frame n applies from frame n + 2, whatever the threads'
    timing.  Errors of the reader thread are raised in the caller.
    """

    _END = object()
    _STOP = object()

    def __init__(self, frames: Iterator[Any], source: SerialCameraSource) -> None:
        self._frames = frames
        self._source = source
        self._requests: queue.Queue = queue.Queue()
        self._slot: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="serial-prefetch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            wanted = self._requests.get()
            if wanted is self._STOP:
                return
            self._source._grab_windows = wanted
            try:
                frame = next(self._frames)
            except StopIteration:
                self._slot.put((self._END, None))
                return
            except BaseException as exc:  # handed to the consumer, raised there
                self._slot.put((None, exc))
                return
            self._slot.put((frame, None))

    def __iter__(self) -> Iterator[Any]:
        self._requests.put(self._source._wanted)
        while True:
            frame, error = self._slot.get()
            if error is not None:
                raise error
            if frame is self._END:
                return
            self._requests.put(self._source._wanted)  # read the next one meanwhile
            yield frame

    def stop(self) -> None:
        self._requests.put(self._STOP)
        self._thread.join(timeout=10.0)
