"""Host side of the serial camera protocol: :class:`SerialCamera`, one method per command.

:class:`SerialCamera` is a :class:`~startrack.hardware.serial.link.SerialLink`
with the commands of ``docs/serial-protocol.md``: settings, CAPTURE and the
fault-tolerant READ of the image (:mod:`startrack.hardware.serial.transfer`:
adaptive chunks, several READs in flight on a version-2 camera), TRIGGER (the
next exposure during the read-out), SET_WINDOWS (windowed read-out) and
GET_CENTROIDS.  The assembled image is checked against the CRC-32 the camera
sent with the CAPTURE answer, so a frame either arrives intact or fails loudly.
The frame source over a camera (``serial:DEVICE?...``) is
:class:`~startrack.hardware.serial.capture.SerialCameraSource`.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from startrack.errors import CameraDisconnected, CameraTimeout, ConfigError, ProtocolError
from startrack.hardware._frame import iso_utc, jyear_from_unix, make_frame
from startrack.hardware.serial.chunks import MIN_CHUNK_BYTES, ChunkSizer
from startrack.hardware.serial.link import DEFAULT_BAUD, LinkStats, SerialLink
from startrack.hardware.serial.payloads import (
    CAP_CENTROIDS,
    CAP_TRIGGER,
    CAP_WINDOWS,
    FLAG_PLAYBACK,
    ROI_STRUCT,
    U16_STRUCT,
    U32_STRUCT,
    U64_STRUCT,
    CameraInfo,
    FrameHeader,
    decode_centroids,
    decode_windows,
    encode_windows,
    split_window_image,
)
from startrack.hardware.serial.pixels import unpack_pixels
from startrack.hardware.serial.protocol import SUPPORTED_VERSIONS, Command
from startrack.hardware.serial.transfer import TransferStats, read_image_bytes

__all__ = ["DEFAULT_BAUD", "LinkStats", "SerialCamera"]

_DEFAULT_WINDOW = 1024


class SerialCamera(SerialLink):
    """Client of one camera speaking the startrack serial protocol.

    Parameters
    ----------
    port : str
        Device path or pyserial URL.
    **link
        ``baud, timeout_s, gap_s, retries, damaged_retries, rng, open`` of
        :class:`~startrack.hardware.serial.link.SerialLink`: ``retries``
        bounds the attempts that get no answer at all (of a command, or of the
        READs in flight), ``damaged_retries`` those that get damaged answers
        (of a command, or of one image offset at the smallest READ chunk,
        16 bytes; failures of larger chunks only make the chunks smaller).
    chunk_bytes : int, optional
        Largest READ chunk (default: what the camera allows).
    window : int, optional
        READs in flight (default 1024, at most what the camera announces; a
        version-1 camera gets one at a time).
    frame_timeout_s : float, optional
        Fail a frame whose image is not read after this long (default: no limit).
    camera : Camera, optional
        Attached to full-sensor frames of matching shape.

    Raises
    ------
    CameraDisconnected
        The port cannot be opened.
    """

    def __init__(
        self,
        port: str,
        *,
        chunk_bytes: int | None = None,
        window: int | None = None,
        frame_timeout_s: float | None = None,
        camera: Any = None,
        **link: Any,
    ) -> None:
        if chunk_bytes is not None and chunk_bytes < MIN_CHUNK_BYTES:
            raise ConfigError(f"chunk_bytes must be >= {MIN_CHUNK_BYTES}, got {chunk_bytes}")
        if window is not None and not 1 <= window <= 0xFFFF:
            raise ConfigError(f"window must be in 1..65535 requests, got {window}")
        if frame_timeout_s is not None and not frame_timeout_s > 0:
            raise ConfigError(f"frame_timeout_s must be > 0, got {frame_timeout_s}")
        self.chunk_limit = chunk_bytes
        self.window_limit = window
        self.frame_timeout_s = frame_timeout_s
        self.camera = camera
        self._info: CameraInfo | None = None
        self._sizer: ChunkSizer | None = None
        self._exposure_set_s: float | None = None
        self._gain_set: float | None = None
        self.last_transfer: TransferStats | None = None
        super().__init__(port, **link)

    def reconnect(self, *, wait_s: float = 5.0) -> CameraInfo:
        """Close and reopen the same port, retrying for ``wait_s`` seconds.

        Returns the camera's :class:`CameraInfo` (asked afresh).

        Raises
        ------
        CameraDisconnected
            The port did not come back in time.
        """
        self.close()
        deadline = time.monotonic() + wait_s
        while True:
            try:
                self.open()
                self._info = None
                self._sizer = None
                info = self.get_info()
                self.stats.reconnects += 1
                return info
            except (CameraDisconnected, CameraTimeout) as exc:
                self.close()
                if time.monotonic() >= deadline:
                    raise CameraDisconnected(
                        f"{self.port}: camera did not come back within {wait_s:g} s ({exc})"
                    ) from exc
                time.sleep(0.05)

    # ------------------------------------------------------------------ commands

    def ping(self, payload: bytes = b"startrack") -> float:
        """Round-trip time (s) of a PING; the echo is checked."""
        t0 = time.perf_counter()
        echo = self.transact(Command.PING, payload, answer_bytes=len(payload))
        if echo != payload:
            raise ProtocolError(f"{self.port}: PING echo differs from what was sent")
        return time.perf_counter() - t0

    def get_info(self) -> CameraInfo:
        """Sensor size, bit depth, formats, firmware, capabilities (cached until reconnect)."""
        if self._info is None:
            info = CameraInfo.from_bytes(self.transact(Command.GET_INFO, answer_bytes=600))
            if info.protocol_version not in SUPPORTED_VERSIONS:
                raise ProtocolError(
                    f"{self.port}: camera speaks protocol version {info.protocol_version}, "
                    f"this host speaks {', '.join(map(str, SUPPORTED_VERSIONS))}"
                )
            self._info = info
        return self._info

    @property
    def window(self) -> int:
        """READs kept in flight with this camera."""
        info = self.get_info()
        if info.protocol_version < 2:
            return 1
        limit = _DEFAULT_WINDOW if self.window_limit is None else self.window_limit
        return max(1, min(limit, info.max_requests_in_flight))

    def _u32_setting(self, command: Command, value: float, scale: float, what: str) -> float:
        """Send ``value * scale`` as a u32 setting; the applied value, unscaled."""
        raw = round(float(value) * scale)
        if not 1 <= raw <= 0xFFFFFFFF:
            raise ConfigError(
                f"{what} must be in [{1 / scale:g}, {0xFFFFFFFF / scale:.4g}], got {value}"
            )
        (applied,) = U32_STRUCT.unpack(self.transact(command, U32_STRUCT.pack(raw)))
        return applied / scale

    def set_exposure(self, exposure_s: float) -> float:
        """Set the exposure; returns the value the camera applied (s)."""
        self._exposure_set_s = self._u32_setting(
            Command.SET_EXPOSURE, exposure_s, 1e6, "exposure_s"
        )
        return self._exposure_set_s

    def set_gain(self, gain: float) -> float:
        """Set the analog gain (dimensionless factor); returns the applied value."""
        self._gain_set = self._u32_setting(Command.SET_GAIN, gain, 1000.0, "gain")
        return self._gain_set

    def set_roi(
        self, x_px: int = 0, y_px: int = 0, width_px: int = 0, height_px: int = 0
    ) -> tuple[int, int, int, int]:
        """Set the region of interest (all zeros: the full sensor); returns it."""
        values = tuple(int(v) for v in (x_px, y_px, width_px, height_px))
        if any(not 0 <= v <= 0xFFFF for v in values):
            raise ConfigError(f"ROI values must be in 0..65535, got {values}")
        return ROI_STRUCT.unpack(self.transact(Command.SET_ROI, ROI_STRUCT.pack(*values)))

    def set_pixel_format(self, bits: int) -> int:
        """Choose 8, 12 (packed) or 16-bit pixels on the wire."""
        if bits not in (8, 12, 16):
            raise ConfigError(f"pixel format must be 8, 12 or 16 bits, got {bits}")
        return self.transact(Command.SET_PIXEL_FORMAT, bytes([bits]))[0]

    def _require(self, capability: int, what: str) -> CameraInfo:
        info = self.get_info()
        if not info.has(capability):
            raise ProtocolError(
                f"{self.port}: the camera (protocol version {info.protocol_version}) has no {what}"
            )
        return info

    def set_windows(self, positions_px: ArrayLike, *, size_px: int | tuple[int, int] = 16):
        """Read the next captures as windows around these pixel positions.

        Parameters
        ----------
        positions_px : (N, 2) array_like
            ``(x_px, y_px)`` full-sensor positions (rounded to the nearest
            pixel); an empty array returns to full-frame (ROI) read-out.
        size_px : int or (width_px, height_px)

        Returns
        -------
        ndarray of int, (N, 2)
            Top-left corners of the windows the camera will cut (clamped
            inside the sensor).
        """
        info = self._require(CAP_WINDOWS, "windowed read-out (SET_WINDOWS)")
        w, h = (size_px, size_px) if np.isscalar(size_px) else tuple(size_px)
        pts = np.rint(np.asarray(positions_px, dtype=np.float64).reshape(-1, 2))
        if len(pts) > info.max_windows:
            raise ConfigError(f"{len(pts)} windows; the camera takes at most {info.max_windows}")
        if not np.all(np.isfinite(pts)):
            raise ConfigError("window positions must be finite")
        pts = np.clip(pts, 0, [info.sensor_width_px - 1, info.sensor_height_px - 1])
        answer = self.transact(
            Command.SET_WINDOWS, encode_windows((w, h), pts), answer_bytes=6 + 4 * len(pts)
        )
        _, corners = decode_windows(answer)
        return corners

    def clear_windows(self) -> None:
        """Back to full-frame (ROI) read-out."""
        if self.get_info().has(CAP_WINDOWS):
            self.set_windows(np.zeros((0, 2)))

    def trigger(self) -> float:
        """Start the next exposure now (it runs during the read-out); its start, s since 1970."""
        self._require(CAP_TRIGGER, "TRIGGER")
        (start_us,) = U64_STRUCT.unpack(self.transact(Command.TRIGGER, answer_bytes=8))
        return start_us / 1e6

    def capture(self, *, exposure_s: float = 0.0) -> FrameHeader:
        """End the running exposure (or take one) into the frame buffer; returns its header.

        ``exposure_s`` only lengthens the wait for the answer.
        """
        answer = self.transact(Command.CAPTURE, wait_s=self.timeout_s + float(exposure_s))
        return FrameHeader.from_bytes(answer)

    def read_bytes(
        self, header: FrameHeader, *, on_progress: Callable[[int, int], None] | None = None
    ) -> bytes:
        """The captured image as sent (CRC-checked; read twice before failing).

        Raises
        ------
        ProtocolError
            The link could not carry the frame (see
            :mod:`startrack.hardware.serial.transfer`) or its CRC-32 differs
            from the camera's after one full re-read.
        CameraTimeout, CameraDisconnected
        """
        info = self.get_info()
        largest = max(MIN_CHUNK_BYTES, info.max_payload_bytes - 4)
        if self.chunk_limit is not None:
            largest = min(largest, self.chunk_limit)
        if self._sizer is None or self._sizer.largest != largest:
            self._sizer = ChunkSizer(largest=largest)
        for _ in range(2):
            data, self.last_transfer = read_image_bytes(
                self,
                header.n_bytes,
                sizer=self._sizer,
                window=self.window,
                damaged_retries=self.damaged_retries,
                deadline_s=self.frame_timeout_s,
                on_progress=on_progress,
            )
            if zlib.crc32(data) == header.image_crc32:
                return data
        raise ProtocolError(f"{self.port}: frame {header.frame_id} failed its CRC-32 check twice")

    def read_image(self, header: FrameHeader, **kw: Any) -> np.ndarray:
        """The captured image as a (H, W) array; a window set as (N, h, w)."""
        data = self.read_bytes(header, **kw)
        if header.is_windows:
            _, pixels = split_window_image(data, header)
            n, w, h = header.window_count, header.width_px, header.height_px
            return unpack_pixels(pixels, header.bits, w, h * n).reshape(n, h, w)
        return unpack_pixels(data, header.bits, header.width_px, header.height_px)

    def get_centroids(self, *, max_count: int = 0):
        """Centroids the camera computed on board for the last capture.

        Returns an astropy Table with ``x_px, y_px`` (full-sensor pixels),
        ``flux`` and ``peak_adu``, brightest first; ``meta["frame_id"]``.
        """
        from astropy.table import Table

        self._require(CAP_CENTROIDS, "on-board centroids (GET_CENTROIDS)")
        answer = self.transact(
            Command.GET_CENTROIDS,
            U16_STRUCT.pack(max_count),
            answer_bytes=self.get_info().max_payload_bytes,
        )
        frame_id, rows = decode_centroids(answer)
        table = Table(
            [rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3]],
            names=("x_px", "y_px", "flux", "peak_adu"),
        )
        table.meta["frame_id"] = frame_id
        return table

    # ------------------------------------------------------------------ frames

    def _frame_meta(self, header: FrameHeader, info: CameraInfo) -> dict[str, Any]:
        return {
            "source": "serial",
            "port": self.port,
            "frame_id": header.frame_id,
            "roi_px": [header.x_px, header.y_px, header.width_px, header.height_px],
            "bits": header.bits,
            "sensor_bits": info.bit_depth,
            "analog_gain": header.gain_milli / 1000.0,
            "firmware": info.firmware,
            "model": info.model,
            "protocol_version": info.protocol_version,
            "exposure_set_s": self._exposure_set_s,
            "analog_gain_set": self._gain_set,
            # Recorded pixels (a playback camera) do not change with the settings;
            # a version-1 camera does not say.
            "settings_applied": (
                None if info.protocol_version < 2 else not header.flags & FLAG_PLAYBACK
            ),
        }

    def _timing(self, header: FrameHeader) -> dict[str, Any]:
        if not header.timestamp_us:
            return {"exposure_s": header.exposure_us / 1e6 if header.exposure_us else None}
        # The wire carries the start of exposure; Frame.timestamp is mid-exposure.
        unix_s = header.timestamp_us / 1e6 + header.exposure_us / 2e6
        return {
            "exposure_s": header.exposure_us / 1e6 if header.exposure_us else None,
            "timestamp": iso_utc(unix_s),
            "epoch_jyear": jyear_from_unix(unix_s),
        }

    def grab(
        self,
        *,
        exposure_s: float = 0.0,
        trigger_next: bool = False,
        on_progress: Callable[[int, int], None] | None = None,
    ) -> Any:
        """CAPTURE + READ: one :class:`startrack.frames.Frame`.

        Parameters
        ----------
        exposure_s : float
            Lengthens the wait for CAPTURE (the exposure set, s).
        trigger_next : bool
            Right after CAPTURE, start the next exposure (TRIGGER) so that it
            runs during this frame's read-out (version-2 cameras).
        on_progress : callable, optional
            ``on_progress(bytes_done, n_bytes)`` during the read.

        A window set (after :meth:`set_windows`) comes as a frame whose image
        is the windows one above the other, ``(N * h, w)``, with
        ``meta["windows"]`` (``size_px``, ``corners_px``, ``sensor_shape_px``);
        :meth:`startrack.hardware.windows.WindowSet.from_frame` reads it.
        """
        retries_before = self.stats.retries
        try:
            header = self.capture(exposure_s=exposure_s)
            info = self.get_info()
            if trigger_next and info.has(CAP_TRIGGER):
                self.trigger()
            data = self.read_bytes(header, on_progress=on_progress)
        except ProtocolError:
            self.stats.failed_frames += 1
            raise
        self.stats.frames += 1
        meta = self._frame_meta(header, info)
        meta["retries"] = self.stats.retries - retries_before
        meta["link"] = self.last_transfer.to_dict() if self.last_transfer else None
        cam = self.camera
        if header.is_windows:
            corners, pixels = split_window_image(data, header)
            n, w, h = header.window_count, header.width_px, header.height_px
            image = unpack_pixels(pixels, header.bits, w, h * n)
            meta["windows"] = {
                "size_px": [w, h],
                "corners_px": corners.tolist(),
                "sensor_shape_px": [info.sensor_height_px, info.sensor_width_px],
            }
            cam = None
        else:
            image = unpack_pixels(data, header.bits, header.width_px, header.height_px)
            full = (header.x_px, header.y_px, header.width_px, header.height_px) == (
                0,
                0,
                info.sensor_width_px,
                info.sensor_height_px,
            )
            if cam is not None and (not full or cam.shape != image.shape):
                cam = None
        return make_frame(image=image, units="adu", camera=cam, meta=meta, **self._timing(header))

    def grab_centroids(self, *, exposure_s: float = 0.0, max_count: int = 0) -> Any:
        """CAPTURE + GET_CENTROIDS, no pixels: a frame that carries on-board centroids.

        The frame's image is empty (shape ``(0, 0)``); ``meta["centroids"]``
        holds the columns ``x_px, y_px, flux, peak_adu`` (full-sensor pixels,
        brightest first) and ``meta["centroids_from"] == "camera"``;
        :func:`startrack.hardware.windows.frame_stars` returns them as a table.
        """
        header = self.capture(exposure_s=exposure_s)
        table = self.get_centroids(max_count=max_count)
        info = self.get_info()
        self.stats.frames += 1
        meta = self._frame_meta(header, info)
        meta["centroids_from"] = "camera"
        meta["centroids"] = {name: table[name].tolist() for name in table.colnames}
        meta["sensor_shape_px"] = [info.sensor_height_px, info.sensor_width_px]
        return make_frame(
            image=np.zeros((0, 0), np.uint16), units="adu", meta=meta, **self._timing(header)
        )


def __getattr__(name: str) -> Any:
    # The frame source lives in ``capture``; ``serial.camera.SerialCameraSource``
    # (the spec factory's path) keeps working.
    if name == "SerialCameraSource":
        from startrack.hardware.serial.capture import SerialCameraSource

        return SerialCameraSource
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
