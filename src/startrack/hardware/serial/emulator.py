"""The emulated camera: the camera side of the serial protocol as a state machine.

:class:`CameraEmulator` answers one request packet with one answer
(:meth:`CameraEmulator.respond`): settings, CAPTURE into a frame buffer, READ
of any byte range of it, windows around given pixels, on-board centroids.
Its frames come from an :class:`~startrack.hardware.serial.sensor.EmulatedSensor`
over any frame source.  The byte link around it (decoding, fault injection,
pacing, a pty or a serial port) is :mod:`startrack.hardware.serial.transport`;
``startrack hardware emulate`` runs both from the command line.  The
specification it implements is ``docs/serial-protocol.md``.
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from startrack.checks import check_choice
from startrack.errors import ConfigError, StartrackError
from startrack.hardware.serial.faults import FaultConfig, FaultInjector
from startrack.hardware.serial.payloads import (
    CAP_CENTROIDS,
    CAP_TRIGGER,
    CAP_WINDOWS,
    CENTROID_STRUCT,
    CENTROIDS_HEAD_STRUCT,
    FLAG_PLAYBACK,
    FLAG_WINDOWS,
    READ_STRUCT,
    ROI_STRUCT,
    U16_STRUCT,
    U32_STRUCT,
    U64_STRUCT,
    CameraInfo,
    FrameHeader,
    decode_windows,
    encode_centroids,
    encode_windows,
    window_corners,
)
from startrack.hardware.serial.pixels import pack_pixels
from startrack.hardware.serial.protocol import (
    MAX_PAYLOAD_BYTES,
    PROTOCOL_VERSION,
    SUPPORTED_VERSIONS,
    Command,
    Kind,
    NakCode,
    Packet,
    encode_packet,
)
from startrack.hardware.serial.sensor import EmulatedSensor, SourceExhausted

__all__ = ["CameraEmulator", "EmulatorConfig", "EmulatorStats", "Hangup"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class EmulatorConfig:
    """What the emulated camera reports and how it converts source pixels.

    Attributes
    ----------
    sensor_bits : int or None
        Native ADC depth (8..16).  Source pixels are rounded and clipped to
        ``[0, 2**sensor_bits - 1]``; a narrower wire format keeps the most
        significant bits (``value >> (sensor_bits - bits)``), as cameras do.
        ``None``: the renderer's ``meta["detector"]["adc_bits"]`` when the
        first frame has it, else 8 for uint8 sources and 16 otherwise.
    pixel_format : int or None
        Wire format at power-up (8, 12, 16); ``None``: the narrowest that
        holds ``sensor_bits``.
    max_payload_bytes : int
        Longest answer payload (a READ chunk plus its 4-byte offset).
    pixel_pitch_um : float
        Reported in GET_INFO (0: unknown; default from the source's camera).
    loop : bool
        Restart the source when it runs out (otherwise CAPTURE gets NO_FRAME).
    protocol_version : int
        1 (one request at a time, no TRIGGER or SET_WINDOWS) or 2.
    max_requests_in_flight : int
        Requests the camera accepts before answering (version 2): what its
        receive buffer holds while it transmits.  128 requests are 3.3 KB,
        within the 4 KiB a pty buffers while the emulator writes.
    max_windows : int
        Most windows per SET_WINDOWS (version 2).
    timed_exposures : bool
        CAPTURE waits for the exposure time and TRIGGER starts an exposure
        that runs during the read-out, as on a real sensor (default: frames
        are ready at once).
    firmware, model : str
    """

    sensor_bits: int | None = None
    pixel_format: int | None = None
    max_payload_bytes: int = 65536
    pixel_pitch_um: float | None = None
    loop: bool = True
    protocol_version: int = PROTOCOL_VERSION
    max_requests_in_flight: int = 128
    max_windows: int = 64
    timed_exposures: bool = False
    firmware: str = "startrack-emulator 2.0"
    model: str = "startrack emulated camera"

    def __post_init__(self) -> None:
        if self.sensor_bits is not None and not 8 <= self.sensor_bits <= 16:
            raise ConfigError(f"sensor_bits must be in 8..16, got {self.sensor_bits}")
        if self.pixel_format not in (None, 8, 12, 16):
            raise ConfigError(f"pixel_format must be 8, 12 or 16, got {self.pixel_format}")
        if not 64 <= self.max_payload_bytes <= MAX_PAYLOAD_BYTES:
            raise ConfigError(
                f"max_payload_bytes must be in 64..{MAX_PAYLOAD_BYTES}, "
                f"got {self.max_payload_bytes}"
            )
        check_choice("protocol_version", self.protocol_version, SUPPORTED_VERSIONS)
        if not 1 <= self.max_requests_in_flight <= 0xFFFF:
            raise ConfigError(
                f"max_requests_in_flight must be in 1..65535, got {self.max_requests_in_flight}"
            )
        if not 0 <= self.max_windows <= 0xFFFF:
            raise ConfigError(f"max_windows must be in 0..65535, got {self.max_windows}")


@dataclass
class EmulatorStats:
    """Counters of one emulator (all connections)."""

    requests: int = 0
    duplicates: int = 0
    bad_requests: int = 0
    answers: int = 0
    frames: int = 0
    bytes_sent: int = 0
    hangups: int = 0
    corrupted: int = 0
    dropped_bytes: int = 0
    source_errors: int = 0
    internal_errors: int = 0


class _Nak(Exception):
    def __init__(self, code: NakCode, message: str) -> None:
        super().__init__(message)
        self.code = code


class Hangup(Exception):
    """Raised by :meth:`CameraEmulator.respond` when fault injection hangs up the line."""


@dataclass
class _Buffer:
    header: FrameHeader
    data: bytes
    pixels: np.ndarray  # the exposure in native bits, cropped to the ROI
    roi: tuple[int, int, int, int]
    centroids: bytes | None = None


def _expect_len(data: bytes, n: int, name: str) -> None:
    if len(data) != n:
        raise _Nak(NakCode.BAD_LENGTH, f"{name} takes {n} payload bytes, got {len(data)}")


class CameraEmulator:
    """The camera side of the protocol over a frame source.

    Parameters
    ----------
    source : FrameSource
        Frames to serve, in order (restarted when exhausted if ``config.loop``).
    config : EmulatorConfig
    faults : FaultConfig
        Applied by the transport loop through :attr:`injector`.
    rng : Generator, int or None
        Drives the fault injection.

    Notes
    -----
    The sensor size is the first frame's shape.  The answer to the last
    request is cached: a request repeated with the same sequence number,
    command and payload gets the cached answer again without being executed
    twice (so a retried CAPTURE does not skip a frame).  Requests are answered
    in the order they arrive.
    """

    def __init__(
        self,
        source: Any,
        *,
        config: EmulatorConfig | None = None,
        faults: FaultConfig | None = None,
        rng: np.random.Generator | int | None = None,
    ) -> None:
        self.source = source
        self.config = config or EmulatorConfig()
        self.faults = faults or FaultConfig()
        self.rng = np.random.default_rng(rng)
        self.injector = FaultInjector(self.faults, self.rng)
        self.stats = EmulatorStats()
        cfg = self.config
        self.sensor = EmulatedSensor(
            source, sensor_bits=cfg.sensor_bits, loop=cfg.loop, timed=cfg.timed_exposures
        )
        self.height_px, self.width_px = self.sensor.height_px, self.sensor.width_px
        self.sensor_bits = self.sensor.sensor_bits
        fmt = cfg.pixel_format
        if fmt is None:
            fmt = 8 if self.sensor_bits <= 8 else 12 if self.sensor_bits <= 12 else 16
        self.pixel_format = int(fmt)
        v2 = cfg.protocol_version >= 2
        pitch = (
            cfg.pixel_pitch_um if cfg.pixel_pitch_um is not None else self.sensor.pixel_pitch_um
        )
        self.info = CameraInfo(
            protocol_version=cfg.protocol_version,
            sensor_width_px=self.width_px,
            sensor_height_px=self.height_px,
            bit_depth=self.sensor_bits,
            pixel_formats=(8, 12, 16),
            max_payload_bytes=cfg.max_payload_bytes,
            pixel_pitch_um=float(pitch),
            firmware=cfg.firmware,
            model=cfg.model,
            max_requests_in_flight=cfg.max_requests_in_flight if v2 else 1,
            capabilities=CAP_CENTROIDS | (CAP_TRIGGER | CAP_WINDOWS if v2 else 0),
            max_windows=cfg.max_windows if v2 else 0,
        )
        self.roi = (0, 0, self.width_px, self.height_px)
        # Windowed read-out: (size_px, corners) or None for the ROI.
        self.windows: tuple[tuple[int, int], np.ndarray] | None = None
        self.frame_id = 0
        self._buffer: _Buffer | None = None
        self._last: tuple[tuple[int, int, bytes], bytes] | None = None
        self._captures_this_connection = 0
        self.served: list[np.ndarray] = []  # served images, kept when keep_served
        self.keep_served = False
        self._handlers: dict[int, Callable[[bytes], bytes]] = {
            Command.PING: self._ping,
            Command.GET_INFO: self._get_info,
            Command.SET_EXPOSURE: self._set_exposure,
            Command.SET_GAIN: self._set_gain,
            Command.SET_ROI: self._set_roi,
            Command.SET_PIXEL_FORMAT: self._set_pixel_format,
            Command.CAPTURE: self._capture,
            Command.READ: self._read,
            Command.GET_CENTROIDS: self._get_centroids,
        }
        if v2:
            self._handlers[Command.SET_WINDOWS] = self._set_windows
            self._handlers[Command.TRIGGER] = self._trigger

    @property
    def exposure_us(self) -> int | None:
        """Exposure set over the link (None: the source's own)."""
        return self.sensor.exposure_us

    @property
    def gain_milli(self) -> int:
        """Analog gain set over the link, times 1000."""
        return self.sensor.gain_milli

    # ------------------------------------------------------------------ requests

    def new_connection(self) -> None:
        """A host (re)connected: reset per-connection state."""
        self._captures_this_connection = 0
        self._last = None

    def respond(self, packet: Packet) -> bytes:
        """The encoded answer to one request packet.

        Raises
        ------
        Hangup
            When fault injection says to hang up instead of answering.
        """
        key = (packet.seq, packet.command, packet.payload)
        if self._last is not None and self._last[0] == key:
            self.stats.duplicates += 1
            return self._last[1]
        limit = self.faults.disconnect_after
        if (
            packet.command == Command.CAPTURE
            and limit is not None
            and self._captures_this_connection >= limit
        ):
            raise Hangup
        self.stats.requests += 1
        handler = self._handlers.get(packet.command)
        try:
            if handler is None:
                raise _Nak(NakCode.UNKNOWN_COMMAND, f"unknown command 0x{packet.command:02x}")
            kind, payload = Kind.ACK, handler(packet.payload)
        except _Nak as nak:
            kind, payload = Kind.NAK, bytes([nak.code]) + str(nak).encode()[:200]
        except Exception as exc:
            # A bug or an unexpected failure behind one command: the host gets
            # NAK INTERNAL with the reason and the link stays up; the traceback
            # goes to the log.
            self.stats.internal_errors += 1
            log.exception("camera emulator: %s failed", _command_name(packet.command))
            message = f"{type(exc).__name__}: {exc}".encode()[:200]
            kind, payload = Kind.NAK, bytes([NakCode.INTERNAL]) + message
        out = encode_packet(kind, packet.command, packet.seq, payload)
        self._last = (key, out)
        return out

    def _ping(self, data: bytes) -> bytes:
        if len(data) > 256:
            raise _Nak(NakCode.BAD_LENGTH, "PING payload longer than 256 bytes")
        return data

    def _get_info(self, data: bytes) -> bytes:
        _expect_len(data, 0, "GET_INFO")
        return self.info.to_bytes()

    def _u32_setting(self, data: bytes, name: str, what: str) -> int:
        _expect_len(data, 4, name)
        (value,) = U32_STRUCT.unpack(data)
        if value == 0:
            raise _Nak(NakCode.BAD_ARGUMENT, f"{what} must be >= 1")
        return value

    def _set_exposure(self, data: bytes) -> bytes:
        self.sensor.exposure_us = self._u32_setting(data, "SET_EXPOSURE", "exposure (us)")
        return U32_STRUCT.pack(self.sensor.exposure_us)

    def _set_gain(self, data: bytes) -> bytes:
        self.sensor.gain_milli = self._u32_setting(data, "SET_GAIN", "gain (x1000)")
        return U32_STRUCT.pack(self.sensor.gain_milli)

    def _set_roi(self, data: bytes) -> bytes:
        _expect_len(data, 8, "SET_ROI")
        x, y, w, h = ROI_STRUCT.unpack(data)
        if w == 0 and h == 0:
            x, y, w, h = 0, 0, self.width_px, self.height_px
        if w < 1 or h < 1 or x + w > self.width_px or y + h > self.height_px:
            raise _Nak(
                NakCode.BAD_ARGUMENT,
                f"ROI x={x} y={y} w={w} h={h} outside the {self.width_px}x{self.height_px} sensor",
            )
        self.roi = (x, y, w, h)
        return ROI_STRUCT.pack(*self.roi)

    def _set_pixel_format(self, data: bytes) -> bytes:
        _expect_len(data, 1, "SET_PIXEL_FORMAT")
        if data[0] not in self.info.pixel_formats:
            raise _Nak(NakCode.UNSUPPORTED, f"pixel format {data[0]}; allowed 8, 12, 16")
        self.pixel_format = data[0]
        return data

    def _set_windows(self, data: bytes) -> bytes:
        try:
            (w, h), centres = decode_windows(data)
        except StartrackError as exc:
            raise _Nak(NakCode.BAD_LENGTH, str(exc)) from None
        n = len(centres)
        if n == 0:
            self.windows = None
            return encode_windows((0, 0), centres)
        if n > self.info.max_windows:
            raise _Nak(NakCode.BAD_ARGUMENT, f"{n} windows; at most {self.info.max_windows}")
        if not (1 <= w <= self.width_px and 1 <= h <= self.height_px):
            raise _Nak(
                NakCode.BAD_ARGUMENT,
                f"window size {w}x{h} outside 1..{self.width_px} x 1..{self.height_px}",
            )
        corners = window_corners(centres, (w, h), (self.width_px, self.height_px))
        self.windows = ((w, h), corners)
        return encode_windows((w, h), corners)

    def _trigger(self, data: bytes) -> bytes:
        _expect_len(data, 0, "TRIGGER")
        return U64_STRUCT.pack(round(self.sensor.trigger() * 1e6))

    def _read(self, data: bytes) -> bytes:
        _expect_len(data, 8, "READ")
        buf = self._need_buffer()
        offset, length = READ_STRUCT.unpack(data)
        if length == 0 or offset >= buf.header.n_bytes:
            raise _Nak(
                NakCode.BAD_ARGUMENT,
                f"READ offset={offset} length={length} outside the "
                f"{buf.header.n_bytes}-byte image",
            )
        length = min(length, self.config.max_payload_bytes - 4, buf.header.n_bytes - offset)
        return U32_STRUCT.pack(offset) + buf.data[offset : offset + length]

    def _need_buffer(self) -> _Buffer:
        if self._buffer is None:
            raise _Nak(NakCode.NO_FRAME, "no frame captured yet")
        return self._buffer

    # ------------------------------------------------------------------ frames

    def _expose(self):
        try:
            return self.sensor.latch()
        except SourceExhausted:
            raise _Nak(NakCode.NO_FRAME, "the frame source is exhausted") from None
        except (StartrackError, OSError, ValueError) as exc:
            # A file that cannot be read, a frame of the wrong shape: the host
            # hears why (NAK INTERNAL) and may ask for the next frame.
            self.stats.source_errors += 1
            log.warning("camera emulator: frame source failed: %s", exc)
            raise _Nak(NakCode.INTERNAL, f"frame source failed: {exc}") from exc

    def _capture(self, data: bytes) -> bytes:
        _expect_len(data, 0, "CAPTURE")
        exposure = self._expose()
        shift = max(0, self.sensor_bits - self.pixel_format)
        flags = FLAG_PLAYBACK if exposure.playback and self.info.protocol_version >= 2 else 0
        x, y, w, h = self.roi
        n_windows = 0
        if self.windows is not None:
            (w, h), corners = self.windows
            x = y = 0
            stack = np.stack([exposure.pixels[cy : cy + h, cx : cx + w] for cx, cy in corners])
            served = stack >> shift
            data_out = corners.astype("<u2").tobytes() + pack_pixels(served, self.pixel_format)
            flags |= FLAG_WINDOWS
            n_windows = len(corners)
        else:
            served = exposure.pixels[y : y + h, x : x + w] >> shift
            data_out = pack_pixels(served, self.pixel_format)
        self.frame_id += 1
        header = FrameHeader(
            frame_id=self.frame_id,
            timestamp_us=round(exposure.start_unix_s * 1e6),
            exposure_us=round(exposure.exposure_s * 1e6),
            gain_milli=self.sensor.gain_milli,
            x_px=x,
            y_px=y,
            width_px=w,
            height_px=h,
            bits=self.pixel_format,
            n_bytes=len(data_out),
            image_crc32=zlib.crc32(data_out),
            flags=flags,
            window_count=n_windows,
        )
        rx, ry, rw, rh = self.roi
        self._buffer = _Buffer(
            header=header,
            data=data_out,
            pixels=exposure.pixels[ry : ry + rh, rx : rx + rw],
            roi=self.roi,
        )
        if self.keep_served:
            self.served.append(served.astype(np.uint8 if self.pixel_format == 8 else np.uint16))
        self._captures_this_connection += 1
        self.stats.frames += 1
        return header.to_bytes()

    def _get_centroids(self, data: bytes) -> bytes:
        if len(data) not in (0, 2):
            raise _Nak(NakCode.BAD_LENGTH, "GET_CENTROIDS takes 0 or 2 payload bytes")
        max_count = U16_STRUCT.unpack(data)[0] if data else 0
        buf = self._need_buffer()
        if buf.centroids is None:
            rows = _on_board_centroids(buf.pixels)
            rows[:, 0] += buf.roi[0]
            rows[:, 1] += buf.roi[1]
            buf.centroids = rows.astype("<f4").tobytes()
        limit = (
            self.config.max_payload_bytes - CENTROIDS_HEAD_STRUCT.size
        ) // CENTROID_STRUCT.size
        n = len(buf.centroids) // CENTROID_STRUCT.size
        n = min(n, limit, max_count or n)
        rows = np.frombuffer(buf.centroids, dtype="<f4").reshape(-1, 4)[:n]
        return encode_centroids(buf.header.frame_id, rows)


def _command_name(code: int) -> str:
    try:
        return Command(code).name
    except ValueError:
        return f"command 0x{code:02x}"


def _on_board_centroids(pixels: np.ndarray) -> np.ndarray:
    """``(N, 4)`` rows ``x_px, y_px, flux, peak_adu`` by ``startrack.centroid.find_stars``.

    Raises ``_Nak(INTERNAL)`` when the centroider rejects the image (the host
    is told why; nothing is silently replaced).
    """
    from startrack.centroid import find_stars

    try:
        table = find_stars(pixels.astype(np.float32))
    except (StartrackError, ValueError) as exc:
        log.warning("camera emulator: on-board centroiding failed: %s", exc)
        raise _Nak(NakCode.INTERNAL, f"on-board centroiding failed: {exc}") from exc
    peak = (
        np.asarray(table["peak_adu"], dtype=np.float64)
        if "peak_adu" in table.colnames
        else np.full(len(table), np.nan)
    )
    return np.column_stack(
        [
            np.asarray(table["x_px"], dtype=np.float64),
            np.asarray(table["y_px"], dtype=np.float64),
            np.asarray(table["flux"], dtype=np.float64),
            peak,
        ]
    ).reshape(-1, 4)


def __getattr__(name: str) -> Any:
    # The pty runner moved to the transport module; old imports keep working.
    if name == "PtyEmulator":
        from startrack.hardware.serial.transport import PtyEmulator

        return PtyEmulator
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
