"""The emulated camera's sensor: frames from a source, exposed with the camera's settings.

:class:`EmulatedSensor` turns a :class:`~startrack.hardware.source.FrameSource`
into exposures.  With a simulated source (``sim``) the exposure time and the
analog gain set over the link change the rendered signal and noise: each
exposure is rendered by a :class:`~startrack.hardware.simulated.SimulatedSource`
with that exposure and with the conversion gain divided by the analog gain
(:meth:`~startrack.hardware.simulated.SimulatedSource.with_settings`: same
camera, attitude profile, catalog and seed).  Any other source is
*playback*: its pixels were recorded and cannot change, so the settings are
only reported (FRAME flag ``PLAYBACK``).

With ``timed=True`` an exposure takes its exposure time, as on a real sensor:
:meth:`EmulatedSensor.trigger` starts one (the frame is prepared in a worker
thread meanwhile) and :meth:`EmulatedSensor.latch` waits for its end, so an
exposure can run while the previous frame is being read out.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from startrack.errors import ConfigError
from startrack.hardware._frame import unix_from_iso

__all__ = ["EmulatedSensor", "Exposure", "SourceExhausted"]

log = logging.getLogger(__name__)


class SourceExhausted(Exception):
    """The frame source has no more frames (and does not loop)."""


@dataclass(frozen=True)
class Exposure:
    """One latched exposure.

    Attributes
    ----------
    pixels : ndarray of uint16, (H, W)
        Full-sensor values in the sensor's native bits.
    start_unix_s : float
        Start of exposure, s since 1970 (UTC).
    exposure_s : float
        Exposure of the pixels, s (0: unknown).
    playback : bool
        Recorded pixels: the exposure and gain settings did not change them.
    """

    pixels: np.ndarray
    start_unix_s: float
    exposure_s: float
    playback: bool


def _is_simulated(source: Any) -> bool:
    from startrack.hardware.simulated import SimulatedSource

    return isinstance(source, SimulatedSource)


class EmulatedSensor:
    """Exposures from a frame source (see the module docstring).

    Parameters
    ----------
    source : FrameSource
        Frames in order; restarted when exhausted if ``loop``.
    sensor_bits : int or None
        Native ADC bits; ``None``: the renderer's ``meta["detector"]["adc_bits"]``
        when the first frame has it, else 8 for uint8 frames and 16 otherwise.
    loop : bool
    timed : bool
        Exposures take their exposure time (see the module docstring).
    """

    def __init__(
        self, source: Any, *, sensor_bits: int | None, loop: bool, timed: bool = False
    ) -> None:
        self.source = source
        self.loop = bool(loop)
        self.timed = bool(timed)
        self.simulated = _is_simulated(source)
        self._index = 0
        self._frames: Iterator[Any] | None = None if self.simulated else iter(source)
        self._variants: dict[tuple[int, int], Any] = {}
        try:
            first = self._next_frame(None, None)
        except SourceExhausted:
            raise ConfigError("the emulator's source yields no frames") from None
        self._peeked: Any | None = first
        image = np.asarray(first.image)
        if image.ndim != 2:
            raise ConfigError(f"the emulator serves 2-D images, got shape {image.shape}")
        self.height_px, self.width_px = image.shape
        bits = sensor_bits
        if bits is None:
            detector = (getattr(first, "meta", None) or {}).get("detector") or {}
            adc_bits = detector.get("adc_bits") if isinstance(detector, dict) else None
            if isinstance(adc_bits, int) and 8 <= adc_bits <= 16:
                bits = adc_bits
            else:
                bits = 8 if image.dtype == np.uint8 else 16
        self.sensor_bits = int(bits)
        cam = getattr(first, "camera", None)
        self.pixel_pitch_um = 1000.0 * cam.pitch_mm if cam is not None else 0.0
        self.exposure_us: int | None = None
        self.gain_milli = 1000
        self._pool: ThreadPoolExecutor | None = None
        self._pending: tuple[float, float, Future] | None = None

    # ------------------------------------------------------------------ frames

    def _variant(self, exposure_us: int | None, gain_milli: int) -> Any:
        """The simulated source rendering with this exposure and analog gain."""
        if exposure_us is None and gain_milli == 1000:
            return self.source
        key = (exposure_us or 0, gain_milli)
        variant = self._variants.get(key)
        if variant is None:
            src = self.source
            overrides: dict[str, float] = {}
            if exposure_us:
                overrides["exposure_s"] = exposure_us / 1e6
            if gain_milli != 1000:
                overrides["gain_e_per_adu"] = src.gain_e_per_adu * 1000.0 / gain_milli
            variant = src.with_settings(**overrides)
            if len(self._variants) > 16:
                self._variants.clear()
            self._variants[key] = variant
        return variant

    def _next_frame(self, exposure_us: int | None, gain_milli: int | None) -> Any:
        if self.simulated:
            count = self.source.count
            if count is not None and self._index >= count:
                if not self.loop:
                    raise SourceExhausted
                self._index = 0
            frame = self._variant(exposure_us, gain_milli or 1000).frame(self._index)
            self._index += 1
            return frame
        assert self._frames is not None
        try:
            return next(self._frames)
        except StopIteration:
            if not self.loop:
                raise SourceExhausted from None
            self._frames = iter(self.source)
            try:
                return next(self._frames)
            except StopIteration:
                raise SourceExhausted from None

    def _take(self, exposure_us: int | None, gain_milli: int) -> Any:
        if self._peeked is not None:
            frame, self._peeked = self._peeked, None
            if not self.simulated or (exposure_us is None and gain_milli == 1000):
                return frame
            self._index -= 1  # render the peeked index again with the settings
        return self._next_frame(exposure_us, gain_milli)

    def sensor_pixels(self, image: np.ndarray) -> np.ndarray:
        """Source pixels as the sensor's ``sensor_bits`` integers (uint16)."""
        top = (1 << self.sensor_bits) - 1
        arr = np.asarray(image)
        if np.issubdtype(arr.dtype, np.floating):
            arr = np.rint(np.nan_to_num(arr, nan=0.0))
        return np.clip(arr, 0, top).astype(np.uint16)

    # ------------------------------------------------------------------ exposures

    def _wait_s(self) -> float:
        return (self.exposure_us or 0) / 1e6 if self.timed else 0.0

    def trigger(self) -> float:
        """Start the next exposure now (no-op while one runs); its start, s since 1970."""
        if self._pending is not None:
            return self._pending[0]
        start = time.time()
        settings = (self.exposure_us, self.gain_milli)
        if self.timed:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(1, thread_name_prefix="sensor")
            job = self._pool.submit(self._take, *settings)
        else:
            job = Future()
            try:
                job.set_result(self._take(*settings))
            except Exception as exc:  # raised again by latch(), where the camera reports it
                job.set_exception(exc)
        self._pending = (start, start + self._wait_s(), job)
        return start

    def latch(self) -> Exposure:
        """End the running exposure (starting one if none runs) and return it.

        Raises
        ------
        SourceExhausted
        Exception
            Whatever the source raised for this frame.
        """
        if self._pending is None:
            self.trigger()
        assert self._pending is not None
        start, end, job = self._pending
        self._pending = None
        delay = end - time.time()
        if delay > 0:
            time.sleep(delay)
        frame = job.result()
        image = np.asarray(frame.image)
        if image.shape != (self.height_px, self.width_px):
            raise ValueError(
                f"source frame shape {image.shape} differs from the sensor's "
                f"{(self.height_px, self.width_px)}"
            )
        exposure_s = getattr(frame, "exposure_s", None)
        playback = not self.simulated
        if not exposure_s:
            exposure_s = (self.exposure_us or 0) / 1e6
        stamp = getattr(frame, "timestamp", None)
        # Frame timestamps are mid-exposure; the wire carries the start.
        start_unix = unix_from_iso(stamp) - exposure_s / 2 if stamp else start
        return Exposure(
            pixels=self.sensor_pixels(image),
            start_unix_s=start_unix,
            exposure_s=float(exposure_s),
            playback=playback,
        )

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._pending = None
