"""A camera emulator: serves any frame source through the serial protocol.

:class:`CameraEmulator` is the camera side of ``docs/serial-protocol.md`` as a
state machine (one request in, one answer out), fed from any
:class:`~startrack.hardware.source.FrameSource`.  :meth:`CameraEmulator.serve`
runs it on a byte transport with fault injection (:class:`FaultConfig`):
dropped and corrupted bytes, garbage between packets, a response delay, and a
hang-up after N frames.  :class:`PtyEmulator` runs it in a thread behind a
real pseudo-terminal, so host code talks to it through pyserial exactly as it
would to a USB-CDC or UART camera; ``startrack hardware emulate`` is the same
from the command line.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import threading
import time
import tty
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from startrack.errors import ConfigError, HardwareError
from startrack.hardware._frame import unix_from_iso
from startrack.hardware.serial.protocol import (
    ANY_SEQ,
    CENTROID_STRUCT,
    CENTROIDS_HEAD_STRUCT,
    MAX_PAYLOAD_BYTES,
    PROTOCOL_VERSION,
    READ_STRUCT,
    ROI_STRUCT,
    U16_STRUCT,
    U32_STRUCT,
    BadPacket,
    CameraInfo,
    Command,
    Decoder,
    FrameHeader,
    Kind,
    NakCode,
    Packet,
    encode_packet,
    pack_pixels,
)

__all__ = [
    "CameraEmulator",
    "EmulatorConfig",
    "EmulatorStats",
    "FaultConfig",
    "PtyEmulator",
]

# The emulator gives up on a partial packet after this much silence (s); a
# pty delivers a packet's bytes back to back, so a few ms is plenty.
_GAP_S = 0.005
_IDLE_POLL_S = 0.05
_WRITE_TIMEOUT_S = 2.0


@dataclass(frozen=True, kw_only=True)
class FaultConfig:
    """Faults the emulator injects on its link.

    Attributes
    ----------
    drop_rate : float
        Probability that each byte the camera transmits is lost.
    rx_drop_rate : float
        Probability that each byte the camera receives is lost.
    corrupt_rate : float
        Probability that an answer packet (e.g. one READ chunk) has one byte
        altered.
    garbage_rate : float
        Probability that an answer is preceded by 1-32 random bytes.
    delay_ms : float
        Delay before every answer (milliseconds).
    disconnect_after : int or None
        Serve this many CAPTUREs per connection, then hang up when asked for
        the next one (the pty closes; a reconnect finds a fresh line).
    """

    drop_rate: float = 0.0
    rx_drop_rate: float = 0.0
    corrupt_rate: float = 0.0
    garbage_rate: float = 0.0
    delay_ms: float = 0.0
    disconnect_after: int | None = None

    def __post_init__(self) -> None:
        for name in ("drop_rate", "rx_drop_rate", "corrupt_rate", "garbage_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"{name} must be a probability in [0, 1], got {value}")
        if not (self.delay_ms >= 0.0 and np.isfinite(self.delay_ms)):
            raise ConfigError(f"delay_ms must be finite and >= 0, got {self.delay_ms}")
        if self.disconnect_after is not None and self.disconnect_after < 0:
            raise ConfigError(f"disconnect_after must be >= 0, got {self.disconnect_after}")

    @property
    def any(self) -> bool:
        return bool(
            self.drop_rate
            or self.rx_drop_rate
            or self.corrupt_rate
            or self.garbage_rate
            or self.delay_ms
        )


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
    firmware, model : str
    """

    sensor_bits: int | None = None
    pixel_format: int | None = None
    max_payload_bytes: int = 65536
    pixel_pitch_um: float | None = None
    loop: bool = True
    firmware: str = "startrack-emulator 1.0"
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


class _Nak(Exception):
    def __init__(self, code: NakCode, message: str) -> None:
        super().__init__(message)
        self.code = code


class _Hangup(Exception):
    """Raised inside :meth:`CameraEmulator.serve` to hang up the line."""


@dataclass
class _Buffer:
    header: FrameHeader
    data: bytes
    image: np.ndarray  # the served pixels (ROI, wire format values)
    centroids: bytes | None = None


class CameraEmulator:
    """The camera side of the protocol over a frame source.

    Parameters
    ----------
    source : FrameSource
        Frames to serve, in order (restarted when exhausted if ``config.loop``).
    config : EmulatorConfig
    faults : FaultConfig
    rng : Generator, int or None
        Drives the fault injection.

    Notes
    -----
    The sensor size is the first frame's shape.  The answer to the last
    request is cached: a request repeated with the same sequence number,
    command and payload gets the cached answer again without being executed
    twice (so a retried CAPTURE does not skip a frame).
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
        self.stats = EmulatorStats()
        self._frames: Iterator[Any] = iter(source)
        try:
            first = next(self._frames)
        except StopIteration:
            raise ConfigError("the emulator's source yields no frames") from None
        self._peeked: Any | None = first
        image = np.asarray(first.image)
        if image.ndim != 2:
            raise ConfigError(f"the emulator serves 2-D images, got shape {image.shape}")
        self.height_px, self.width_px = image.shape
        bits = self.config.sensor_bits
        if bits is None:
            # A rendered frame says what ADC it came from; otherwise its dtype decides.
            detector = (getattr(first, "meta", None) or {}).get("detector") or {}
            adc_bits = detector.get("adc_bits") if isinstance(detector, dict) else None
            if isinstance(adc_bits, int) and 8 <= adc_bits <= 16:
                bits = adc_bits
            else:
                bits = 8 if image.dtype == np.uint8 else 16
        self.sensor_bits = int(bits)
        fmt = self.config.pixel_format
        if fmt is None:
            fmt = 8 if self.sensor_bits <= 8 else 12 if self.sensor_bits <= 12 else 16
        self.pixel_format = int(fmt)
        pitch = self.config.pixel_pitch_um
        cam = getattr(first, "camera", None)
        if pitch is None:
            pitch = 1000.0 * cam.pitch_mm if cam is not None else 0.0
        self.info = CameraInfo(
            protocol_version=PROTOCOL_VERSION,
            sensor_width_px=self.width_px,
            sensor_height_px=self.height_px,
            bit_depth=self.sensor_bits,
            pixel_formats=(8, 12, 16),
            max_payload_bytes=self.config.max_payload_bytes,
            pixel_pitch_um=float(pitch),
            firmware=self.config.firmware,
            model=self.config.model,
        )
        self.roi = (0, 0, self.width_px, self.height_px)
        self.exposure_us: int | None = None
        self.gain_milli = 1000
        self.frame_id = 0
        self._buffer: _Buffer | None = None
        self._last: tuple[tuple[int, int, bytes], bytes] | None = None
        self._captures_this_connection = 0
        self.served: list[np.ndarray] = []  # served images, kept when keep_served
        self.keep_served = False

    # ------------------------------------------------------------------ state machine

    def new_connection(self) -> None:
        """A host (re)connected: reset per-connection state."""
        self._captures_this_connection = 0
        self._last = None

    def respond(self, packet: Packet) -> bytes:
        """The encoded answer to one request packet.

        Raises
        ------
        _Hangup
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
            raise _Hangup
        self.stats.requests += 1
        try:
            kind, payload = Kind.ACK, self._dispatch(packet)
        except _Nak as nak:
            kind, payload = Kind.NAK, bytes([nak.code]) + str(nak).encode()[:200]
        out = encode_packet(kind, packet.command, packet.seq, payload)
        self._last = (key, out)
        return out

    def _dispatch(self, packet: Packet) -> bytes:
        cmd, data = packet.command, packet.payload
        if cmd == Command.PING:
            if len(data) > 256:
                raise _Nak(NakCode.BAD_LENGTH, "PING payload longer than 256 bytes")
            return data
        if cmd == Command.GET_INFO:
            self._expect_len(data, 0, "GET_INFO")
            return self.info.to_bytes()
        if cmd == Command.SET_EXPOSURE:
            self._expect_len(data, 4, "SET_EXPOSURE")
            (us,) = U32_STRUCT.unpack(data)
            if us == 0:
                raise _Nak(NakCode.BAD_ARGUMENT, "exposure must be >= 1 us")
            self.exposure_us = us
            return U32_STRUCT.pack(us)
        if cmd == Command.SET_GAIN:
            self._expect_len(data, 4, "SET_GAIN")
            (milli,) = U32_STRUCT.unpack(data)
            if milli == 0:
                raise _Nak(NakCode.BAD_ARGUMENT, "gain must be > 0")
            self.gain_milli = milli
            return U32_STRUCT.pack(milli)
        if cmd == Command.SET_ROI:
            self._expect_len(data, 8, "SET_ROI")
            x, y, w, h = ROI_STRUCT.unpack(data)
            if w == 0 and h == 0:
                x, y, w, h = 0, 0, self.width_px, self.height_px
            if w < 1 or h < 1 or x + w > self.width_px or y + h > self.height_px:
                raise _Nak(
                    NakCode.BAD_ARGUMENT,
                    f"ROI x={x} y={y} w={w} h={h} outside the {self.width_px}x{self.height_px} "
                    "sensor",
                )
            self.roi = (x, y, w, h)
            return ROI_STRUCT.pack(*self.roi)
        if cmd == Command.SET_PIXEL_FORMAT:
            self._expect_len(data, 1, "SET_PIXEL_FORMAT")
            if data[0] not in self.info.pixel_formats:
                raise _Nak(NakCode.UNSUPPORTED, f"pixel format {data[0]}; allowed 8, 12, 16")
            self.pixel_format = data[0]
            return data
        if cmd == Command.CAPTURE:
            self._expect_len(data, 0, "CAPTURE")
            return self._capture().to_bytes()
        if cmd == Command.READ:
            self._expect_len(data, 8, "READ")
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
        if cmd == Command.GET_CENTROIDS:
            if len(data) not in (0, 2):
                raise _Nak(NakCode.BAD_LENGTH, "GET_CENTROIDS takes 0 or 2 payload bytes")
            max_count = U16_STRUCT.unpack(data)[0] if data else 0
            return self._centroids(self._need_buffer(), max_count)
        raise _Nak(NakCode.UNKNOWN_COMMAND, f"unknown command 0x{cmd:02x}")

    @staticmethod
    def _expect_len(data: bytes, n: int, name: str) -> None:
        if len(data) != n:
            raise _Nak(NakCode.BAD_LENGTH, f"{name} takes {n} payload bytes, got {len(data)}")

    def _need_buffer(self) -> _Buffer:
        if self._buffer is None:
            raise _Nak(NakCode.NO_FRAME, "no frame captured yet")
        return self._buffer

    def _next_frame(self) -> Any:
        if self._peeked is not None:
            frame, self._peeked = self._peeked, None
            return frame
        try:
            return next(self._frames)
        except StopIteration:
            if not self.config.loop:
                raise _Nak(NakCode.NO_FRAME, "the frame source is exhausted") from None
            self._frames = iter(self.source)
            try:
                return next(self._frames)
            except StopIteration:
                raise _Nak(NakCode.NO_FRAME, "the frame source is empty") from None

    def sensor_pixels(self, image: np.ndarray) -> np.ndarray:
        """Source pixels as the sensor's ``sensor_bits`` integers (uint16)."""
        top = (1 << self.sensor_bits) - 1
        arr = np.asarray(image)
        if np.issubdtype(arr.dtype, np.floating):
            arr = np.rint(np.nan_to_num(arr, nan=0.0))
        return np.clip(arr, 0, top).astype(np.uint16)

    def _capture(self) -> FrameHeader:
        try:
            frame = self._next_frame()
            image = np.asarray(frame.image)
            if image.shape != (self.height_px, self.width_px):
                raise _Nak(
                    NakCode.INTERNAL,
                    f"source frame shape {image.shape} differs from the sensor's "
                    f"{(self.height_px, self.width_px)}",
                )
        except _Nak:
            raise
        except Exception as exc:  # a source failure must not kill the link
            raise _Nak(NakCode.INTERNAL, f"frame source failed: {exc}") from exc
        x, y, w, h = self.roi
        pixels = self.sensor_pixels(image)[y : y + h, x : x + w]
        shift = max(0, self.sensor_bits - self.pixel_format)
        if shift:
            pixels = pixels >> shift
        data = pack_pixels(pixels, self.pixel_format)
        exposure_s = getattr(frame, "exposure_s", None)
        # Report what the pixels really had; the set value only when unknown.
        exposure_us = round(1e6 * exposure_s) if exposure_s else self.exposure_us or 0
        stamp = getattr(frame, "timestamp", None)
        # Frame timestamps are mid-exposure; the wire carries the start.
        unix_s = unix_from_iso(stamp) - exposure_us / 2e6 if stamp else time.time()
        self.frame_id += 1
        header = FrameHeader(
            frame_id=self.frame_id,
            timestamp_us=round(unix_s * 1e6),
            exposure_us=int(exposure_us),
            gain_milli=self.gain_milli,
            x_px=x,
            y_px=y,
            width_px=w,
            height_px=h,
            bits=self.pixel_format,
            n_bytes=len(data),
            image_crc32=zlib.crc32(data),
        )
        served = pixels.astype(np.uint8) if self.pixel_format == 8 else pixels
        self._buffer = _Buffer(header=header, data=data, image=served)
        if self.keep_served:
            self.served.append(served.copy())
        self._captures_this_connection += 1
        self.stats.frames += 1
        return header

    def _centroids(self, buf: _Buffer, max_count: int) -> bytes:
        if buf.centroids is None:
            x_px, y_px, flux, peak = _find_centroids(buf.image)
            x_px = x_px + buf.header.x_px
            y_px = y_px + buf.header.y_px
            rows = [CENTROID_STRUCT.pack(*v) for v in zip(x_px, y_px, flux, peak, strict=True)]
            buf.centroids = b"".join(rows)
        limit = (self.config.max_payload_bytes - CENTROIDS_HEAD_STRUCT.size) // 16
        n = len(buf.centroids) // CENTROID_STRUCT.size
        n = min(n, limit, max_count or n)
        return CENTROIDS_HEAD_STRUCT.pack(buf.header.frame_id, n) + buf.centroids[: 16 * n]

    # ------------------------------------------------------------------ the link

    def _transmit(self, transport: Any, packet: bytes) -> None:
        f = self.faults
        rng = self.rng
        out = packet
        if f.corrupt_rate and rng.random() < f.corrupt_rate:
            arr = bytearray(out)
            i = int(rng.integers(len(arr)))
            arr[i] ^= int(rng.integers(1, 256))
            out = bytes(arr)
            self.stats.corrupted += 1
        if f.drop_rate:
            keep = rng.random(len(out)) >= f.drop_rate
            self.stats.dropped_bytes += int(len(out) - keep.sum())
            out = np.frombuffer(out, dtype=np.uint8)[keep].tobytes()
        if f.garbage_rate and rng.random() < f.garbage_rate:
            out = rng.integers(0, 256, int(rng.integers(1, 33)), dtype=np.uint8).tobytes() + out
        if f.delay_ms:
            time.sleep(f.delay_ms / 1000.0)
        transport.write(out)
        self.stats.answers += 1
        self.stats.bytes_sent += len(out)

    def serve(self, transport: Any, *, stop: threading.Event) -> str:
        """Answer requests on ``transport`` until ``stop`` is set or the line drops.

        Parameters
        ----------
        transport
            Object with ``read(max_bytes, timeout_s) -> bytes`` and
            ``write(data)``; ``read`` raises ``ConnectionError`` when the line drops.
        stop : threading.Event

        Returns
        -------
        str
            ``"stopped"``, ``"hangup"`` (fault injection) or ``"lost"`` (the
            line went away).
        """
        decoder = Decoder(max_payload_bytes=MAX_PAYLOAD_BYTES)
        self.new_connection()
        f = self.faults
        dirty = False  # bytes arrived that did not (yet) make a packet
        while not stop.is_set():
            try:
                data = transport.read(65536, _GAP_S if dirty else _IDLE_POLL_S)
            except ConnectionError:
                return "lost"
            if data:
                if f.rx_drop_rate:
                    keep = self.rng.random(len(data)) >= f.rx_drop_rate
                    data = np.frombuffer(data, dtype=np.uint8)[keep].tobytes()
                events = decoder.feed(data)
                dirty = bool(decoder.pending) or not events
            elif dirty:
                dirty = False
                events = decoder.expire()
                if not events:
                    # Unframed bytes then silence: tell a waiting host to resend.
                    self._send(
                        transport,
                        encode_packet(Kind.NAK, 0, ANY_SEQ, bytes([NakCode.FRAMING]) + b"garbage"),
                    )
                    continue
            else:
                continue
            for event in events:
                try:
                    self._handle(transport, event)
                except _Hangup:
                    self.stats.hangups += 1
                    return "hangup"
                except (ConnectionError, TimeoutError):
                    return "lost"
        return "stopped"

    def _send(self, transport: Any, packet: bytes) -> None:
        with contextlib.suppress(ConnectionError, TimeoutError):
            self._transmit(transport, packet)

    def _handle(self, transport: Any, event: Packet | BadPacket) -> None:
        if event.kind != Kind.REQUEST:
            return  # hosts send only requests; ignore anything else
        if isinstance(event, BadPacket):
            self.stats.bad_requests += 1
            code = NakCode.BAD_CRC if event.reason == "crc" else NakCode.TRUNCATED
            nak = encode_packet(Kind.NAK, event.command, event.seq, bytes([code]) + b"resend")
            self._transmit(transport, nak)
            return
        self._transmit(transport, self.respond(event))


def _find_centroids(image: np.ndarray) -> tuple[np.ndarray, ...]:
    """On-board centroiding: ``startrack.centroid.find_stars`` when available."""
    img = image.astype(np.float32)
    try:
        from startrack.centroid import find_stars
    except ImportError:
        find_stars = None
    if find_stars is not None:
        try:
            table = find_stars(img)
            peak = (
                np.asarray(table["peak_adu"], dtype=np.float64)
                if "peak_adu" in table.colnames
                else np.full(len(table), np.nan)
            )
            return (
                np.asarray(table["x_px"], dtype=np.float64),
                np.asarray(table["y_px"], dtype=np.float64),
                np.asarray(table["flux"], dtype=np.float64),
                peak,
            )
        except Exception:  # fall back to the simple detector below
            pass
    from scipy import ndimage

    # Simple detector: median background, robust sigma, 5-sigma connected blobs,
    # intensity-weighted centroid of each blob (brightest first).
    background = float(np.median(img))
    sigma = 1.4826 * float(np.median(np.abs(img - background))) or 1.0
    signal = img - background
    labels, n = ndimage.label(signal > 5.0 * sigma)
    if n == 0:
        empty = np.zeros(0)
        return empty, empty, empty, empty
    index = np.arange(1, n + 1)
    weights = np.clip(signal, 0.0, None)
    com = np.array(ndimage.center_of_mass(weights, labels, index)).reshape(-1, 2)
    flux = np.asarray(ndimage.sum(weights, labels, index), dtype=np.float64)
    peak = np.asarray(ndimage.maximum(img, labels, index), dtype=np.float64)
    order = np.argsort(-flux)
    return com[order, 1], com[order, 0], flux[order], peak[order]


# --------------------------------------------------------------------------- transports


class _FdTransport:
    """Non-blocking byte transport on a file descriptor (a pty master)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        os.set_blocking(fd, False)

    def read(self, max_bytes: int, timeout_s: float) -> bytes:
        ready, _, _ = select.select([self.fd], [], [], timeout_s)
        if not ready:
            return b""
        try:
            data = os.read(self.fd, max_bytes)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:
                raise ConnectionError("the pty's other side closed") from exc
            raise
        if not data:
            raise ConnectionError("end of file on the pty")
        return data

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + _WRITE_TIMEOUT_S
        while view:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("the host stopped reading")
            _, ready, _ = select.select([], [self.fd], [], left)
            if not ready:
                continue
            try:
                n = os.write(self.fd, view)
            except BlockingIOError:
                continue
            except OSError as exc:
                raise ConnectionError(str(exc)) from exc
            view = view[n:]


class _SerialTransport:
    """Byte transport on a pyserial port (``--port DEVICE``)."""

    def __init__(self, port: Any) -> None:
        self.port = port

    def read(self, max_bytes: int, timeout_s: float) -> bytes:
        import serial

        try:
            self.port.timeout = timeout_s
            first = self.port.read(1)
            if not first:
                return b""
            waiting = self.port.in_waiting
            return first + (self.port.read(min(waiting, max_bytes - 1)) if waiting else b"")
        except serial.SerialException as exc:
            raise ConnectionError(str(exc)) from exc

    def write(self, data: bytes) -> None:
        import serial

        try:
            self.port.write(data)
        except serial.SerialTimeoutException as exc:
            raise TimeoutError(str(exc)) from exc
        except serial.SerialException as exc:
            raise ConnectionError(str(exc)) from exc


# --------------------------------------------------------------------------- runners


@dataclass
class _Pty:
    master: int
    slave: int
    name: str


def _open_pty() -> _Pty:
    master, slave = os.openpty()
    # Raw mode at once: no echo or line editing before a host configures it.
    tty.setraw(slave)
    return _Pty(master=master, slave=slave, name=os.ttyname(slave))


class PtyEmulator:
    """Run a :class:`CameraEmulator` in a thread behind a pseudo-terminal.

    Parameters
    ----------
    source : FrameSource
    config, faults, rng
        As for :class:`CameraEmulator`.
    link : path, optional
        Also make this symlink point at the pty (re-pointed after each
        hang-up, like a USB camera that re-enumerates under the same name).
    port : str, optional
        Serve on this existing serial device or pyserial URL instead of a pty.
    baud : int
        Baud rate for ``port``.

    Examples
    --------
    >>> with PtyEmulator(ArraySource([img])) as emu:     # doctest: +SKIP
    ...     with SerialCamera(emu.port) as cam:
    ...         frame = cam.grab()
    """

    def __init__(
        self,
        source: Any,
        *,
        config: EmulatorConfig | None = None,
        faults: FaultConfig | None = None,
        rng: np.random.Generator | int | None = None,
        link: str | os.PathLike[str] | None = None,
        port: str | None = None,
        baud: int = 921600,
        on_port: Any = None,
    ) -> None:
        self.emulator = CameraEmulator(source, config=config, faults=faults, rng=rng)
        self.link = None if link is None else os.fspath(link)
        self.device = port
        self.baud = int(baud)
        self.on_port = on_port
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pty: _Pty | None = None
        self._serial: Any = None
        self._ready = threading.Event()
        self._lock = threading.Lock()
        self.error: BaseException | None = None
        self.connections = 0
        if self.device is None:
            self._new_pty()
        else:
            self._open_device()

    @property
    def stats(self) -> EmulatorStats:
        return self.emulator.stats

    @property
    def port(self) -> str:
        """The path a host opens: the symlink if any, else the pty's slave name."""
        if self.link is not None:
            return self.link
        if self.device is not None:
            return self.device
        with self._lock:
            assert self._pty is not None
            return self._pty.name

    def _new_pty(self) -> None:
        pty = _open_pty()
        with self._lock:
            self._pty = pty
        if self.link is not None:
            tmp = f"{self.link}.tmp{os.getpid()}"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(pty.name, tmp)
            os.replace(tmp, self.link)
        self.connections += 1
        if self.on_port is not None:
            self.on_port(pty.name)

    def _close_pty(self) -> None:
        with self._lock:
            pty, self._pty = self._pty, None
        if pty is not None:
            os.close(pty.master)  # the host's reads now fail: a hang-up
            os.close(pty.slave)

    def _open_device(self) -> None:
        import serial

        try:
            self._serial = serial.serial_for_url(
                self.device, baudrate=self.baud, timeout=_IDLE_POLL_S, write_timeout=2.0
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise HardwareError(f"cannot open serial port {self.device!r}: {exc}") from exc
        self.connections += 1
        if self.on_port is not None:
            self.on_port(self.device)

    def _transport(self) -> Any:
        if self.device is not None:
            return _SerialTransport(self._serial)
        assert self._pty is not None
        return _FdTransport(self._pty.master)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                outcome = self.emulator.serve(self._transport(), stop=self._stop)
                if outcome == "stopped":
                    break
                if self.device is None:
                    self._close_pty()
                    self._new_pty()
                else:
                    self._serial.close()
                    self._stop.wait(0.5)
                    self._open_device()
        except BaseException as exc:  # surfaced by stop()
            self.error = exc

    def start(self) -> PtyEmulator:
        """Start serving in a daemon thread; returns ``self``."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="camera-emulator", daemon=True)
            self._thread.start()
        return self

    def run_forever(self) -> None:
        """Serve in the calling thread until :meth:`stop` (or Ctrl-C)."""
        self._run()
        if self.error is not None:
            raise self.error

    def stop(self) -> None:
        """Stop serving, close the line and remove the symlink."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self.device is None:
            self._close_pty()
        elif self._serial is not None:
            self._serial.close()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)

    def __enter__(self) -> PtyEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
