"""Host side of the serial camera protocol: :class:`SerialCamera` and its frame source.

:class:`SerialCamera` talks to one camera through pyserial (a device such as
``/dev/ttyACM0`` or any ``serial_for_url`` URL: ``loop://``,
``socket://HOST:PORT``, ``rfc2217://...``).  Every request waits for the answer
with the same sequence number; a corrupt, truncated or missing answer, or a
retryable NAK, makes it resend the same packet (the camera answers a repeat
from its cache, so nothing runs twice), up to ``retries`` times.  Images are
read in chunks whose size halves after a failed chunk and doubles after a good
one, and the assembled image is checked against the CRC-32 the camera sent
with the CAPTURE answer, so a frame either arrives intact or fails loudly.

:class:`SerialCameraSource` is the :class:`~startrack.hardware.source.FrameSource`
over a camera (``serial:DEVICE?...`` specs) and reconnects after a hang-up.
"""

from __future__ import annotations

import contextlib
import time
import zlib
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from startrack.errors import CameraDisconnected, CameraTimeout, ConfigError, ProtocolError
from startrack.hardware._frame import iso_utc, jyear_from_unix, make_frame
from startrack.hardware.serial.protocol import (
    ANY_SEQ,
    CENTROID_STRUCT,
    CENTROIDS_HEAD_STRUCT,
    HEADER_BYTES,
    OVERHEAD_BYTES,
    PROTOCOL_VERSION,
    READ_STRUCT,
    RETRYABLE_NAKS,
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
    unpack_pixels,
)
from startrack.hardware.source import (
    BaseSource,
    opt_bool,
    opt_float,
    opt_int,
    opt_ints,
    take_options,
)

__all__ = ["DEFAULT_BAUD", "LinkStats", "SerialCamera", "SerialCameraSource"]

DEFAULT_BAUD = 921600
_MIN_CHUNK_BYTES = 16
# Bits on the wire per byte (8N1 UART framing); used to stretch timeouts.
_BITS_PER_BYTE = 10


def _reason(exc: BaseException) -> str:
    """A short reason: the OS error text when there is one, else the first line."""
    import os

    errno_ = getattr(exc, "errno", None)
    if isinstance(errno_, int) and errno_ > 0:
        return os.strerror(errno_)
    text = str(exc).splitlines()[0] if str(exc) else ""
    return text or type(exc).__name__


class _LinkFault(ProtocolError):
    """Retries exhausted on a corrupt or truncated line (not a silent one)."""


@dataclass
class LinkStats:
    """Counters of one :class:`SerialCamera` (since it was created)."""

    requests: int = 0
    retries: int = 0
    timeouts: int = 0
    corrupt_answers: int = 0
    truncated_answers: int = 0
    naks: int = 0
    stale_packets: int = 0
    garbage_bytes: int = 0
    bytes_received: int = 0
    frames: int = 0
    failed_frames: int = 0
    reconnects: int = 0


class SerialCamera:
    """Client of one camera speaking the startrack serial protocol.

    Parameters
    ----------
    port : str
        Device path or pyserial URL.
    baud : int
        Line rate (ignored by ptys and ``loop://``; used to stretch timeouts
        by the time an answer takes on the wire).
    timeout_s : float
        How long to wait for the first byte of an answer (CAPTURE adds the
        exposure time).
    gap_s : float
        Silence after which a partly received answer counts as lost.
    retries : int
        Resends of one request (or failed chunks at one image offset) before
        giving up.
    chunk_bytes : int, optional
        Largest READ chunk (default: what the camera allows).
    camera : Camera, optional
        Attached to full-sensor frames of matching shape.
    rng : Generator, int or None
        Picks the first sequence number.
    open : bool
        Open the port now (otherwise call :meth:`open`).

    Raises
    ------
    CameraDisconnected
        The port cannot be opened (absent device, busy, no permission).
    """

    def __init__(
        self,
        port: str,
        *,
        baud: int = DEFAULT_BAUD,
        timeout_s: float = 1.0,
        gap_s: float = 0.02,
        retries: int = 8,
        chunk_bytes: int | None = None,
        camera: Any = None,
        rng: np.random.Generator | int | None = None,
        open: bool = True,
    ) -> None:
        if not (timeout_s > 0 and gap_s > 0):
            raise ConfigError(f"timeout_s and gap_s must be > 0, got {timeout_s}, {gap_s}")
        if retries < 0:
            raise ConfigError(f"retries must be >= 0, got {retries}")
        if chunk_bytes is not None and chunk_bytes < _MIN_CHUNK_BYTES:
            raise ConfigError(f"chunk_bytes must be >= {_MIN_CHUNK_BYTES}, got {chunk_bytes}")
        self.port = str(port)
        self.baud = int(baud)
        self.timeout_s = float(timeout_s)
        self.gap_s = float(gap_s)
        self.retries = int(retries)
        self.chunk_limit = chunk_bytes
        self.camera = camera
        self.stats = LinkStats()
        self._rng = np.random.default_rng(rng)
        self._seq = int(self._rng.integers(0, ANY_SEQ))
        self._decoder = Decoder()
        self._events: deque[Packet | BadPacket] = deque()
        self._serial: Any = None
        self._info: CameraInfo | None = None
        self._chunk: int | None = None
        if open:
            self.open()

    # ------------------------------------------------------------------ port

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    def open(self) -> SerialCamera:
        """Open the port (no traffic yet)."""
        import serial

        if self._serial is not None:
            return self
        try:
            ser = serial.serial_for_url(
                self.port,
                baudrate=self.baud,
                timeout=self.timeout_s,
                write_timeout=max(self.timeout_s, 1.0),
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise CameraDisconnected(
                f"cannot open serial port {self.port!r}: {_reason(exc)}"
            ) from exc
        with contextlib.suppress(serial.SerialException, OSError):
            ser.reset_input_buffer()
        self._serial = ser
        self._decoder.reset()
        self._events.clear()
        return self

    def close(self) -> None:
        """Close the port; idempotent."""
        ser, self._serial = self._serial, None
        if ser is not None:
            # Closing a dead port may fail; it is closed either way.
            with contextlib.suppress(Exception):
                ser.close()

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
                self._chunk = None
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

    def __enter__(self) -> SerialCamera:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "open" if self.is_open else "closed"
        return f"<SerialCamera {self.port} {self.baud} baud, {state}>"

    def _lost(self, exc: BaseException) -> CameraDisconnected:
        self.close()
        return CameraDisconnected(f"{self.port}: camera disconnected ({_reason(exc)})")

    def _require_open(self) -> Any:
        if self._serial is None:
            raise CameraDisconnected(f"{self.port}: port is closed (call reconnect())")
        return self._serial

    def _write(self, data: bytes) -> None:
        import serial

        ser = self._require_open()
        try:
            ser.write(data)
        except serial.SerialTimeoutException as exc:
            raise CameraTimeout(f"{self.port}: write timed out ({exc})") from exc
        except (serial.SerialException, OSError) as exc:
            raise self._lost(exc) from exc

    def _read(self, n: int, timeout_s: float) -> bytes:
        import serial

        ser = self._require_open()
        try:
            ser.timeout = max(timeout_s, 0.0)
            data = ser.read(n)
        except (serial.SerialException, OSError) as exc:
            raise self._lost(exc) from exc
        self.stats.bytes_received += len(data)
        return data

    def _wire_s(self, n_bytes: int) -> float:
        return n_bytes * _BITS_PER_BYTE / max(self.baud, 1)

    # ------------------------------------------------------------------ transactions

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) % ANY_SEQ  # ANY_SEQ is reserved for framing NAKs
        return self._seq

    def _await(self, seq: int, command: int, wait_s: float) -> tuple[str, Any]:
        deadline = time.monotonic() + wait_s
        decoder = self._decoder
        heard = False  # garbage arrived since the request went out
        while True:
            while self._events:
                event = self._events.popleft()
                if event.seq == seq and event.command == command and event.kind != Kind.REQUEST:
                    if isinstance(event, BadPacket):
                        if event.reason == "crc":
                            self.stats.corrupt_answers += 1
                            return "corrupt answer", None
                        self.stats.truncated_answers += 1
                        return "truncated answer", None
                    if event.kind == Kind.ACK:
                        return "ack", event.payload
                    self.stats.naks += 1
                    code = event.payload[0] if event.payload else 0
                    return "nak", (code, event.payload[1:].decode("utf-8", "replace"))
                if event.kind == Kind.REQUEST and event.seq == seq and event.command == command:
                    return "echo", None  # our own request came back: a loopback line
                if isinstance(event, Packet) and event.kind == Kind.NAK and event.seq == ANY_SEQ:
                    self.stats.naks += 1
                    return "framing NAK", None
                self.stats.stale_packets += 1
            if decoder.pending:
                want = decoder.wanted()
                # A read returns what came within the gap; only one that gets
                # nothing (silence at any baud rate) ends the packet.
                data = self._read(want, self.gap_s)
                if not data:
                    self._events.extend(decoder.expire())
                    self.stats.garbage_bytes = decoder.garbage_bytes
                    if not self._events:
                        self.stats.truncated_answers += 1
                        return "truncated answer", None
                    heard = True  # damaged bytes came: do not wait for the timeout
                    continue
            elif heard:
                # Garbage came but no packet: give the rest one gap, then resend.
                data = self._read(HEADER_BYTES, self.gap_s)
                if not data:
                    self.stats.truncated_answers += 1
                    return "garbled answer", None
            else:
                left = deadline - time.monotonic()
                if left <= 0:
                    self.stats.timeouts += 1
                    return "timeout", None
                data = self._read(HEADER_BYTES, left)
                if not data:
                    continue
            garbage_before = decoder.garbage_bytes
            self._events.extend(decoder.feed(data))
            # Garbage means a damaged answer may be in it; late duplicates do not.
            heard = heard or decoder.garbage_bytes > garbage_before
            self.stats.garbage_bytes = decoder.garbage_bytes

    def _transact(
        self,
        command: Command,
        payload: bytes = b"",
        *,
        attempts: int | None = None,
        wait_s: float | None = None,
        answer_bytes: int = 64,
    ) -> bytes:
        """Send one request and return the ACK payload, resending on faults."""
        attempts = self.retries + 1 if attempts is None else attempts
        seq = self._next_seq()
        packet = encode_packet(Kind.REQUEST, command, seq, payload)
        wait = (self.timeout_s if wait_s is None else wait_s) + self._wire_s(
            answer_bytes + len(packet)
        )
        self.stats.requests += 1
        last = "timeout"
        for attempt in range(attempts):
            if attempt:
                self.stats.retries += 1
            self._write(packet)
            outcome, value = self._await(seq, command, wait)
            if outcome == "ack":
                return value
            if outcome == "nak":
                code, message = value
                try:
                    name = NakCode(code).name
                except ValueError:
                    name = f"0x{code:02x}"
                if code not in RETRYABLE_NAKS:
                    raise ProtocolError(
                        f"{self.port}: camera refused {command.name}: {name} ({message})"
                    )
                last = f"NAK {name}"
            else:
                last = outcome
        if last == "echo":
            raise ProtocolError(
                f"{self.port}: the line echoes requests back and no camera answers "
                "(a loopback such as loop://, or a port with echo on)"
            )
        if last == "timeout":
            raise CameraTimeout(
                f"{self.port}: no answer to {command.name} within {wait:.3g} s "
                f"({attempts} attempt{'s' if attempts != 1 else ''})"
            )
        raise _LinkFault(
            f"{self.port}: {command.name} failed after {attempts} attempt"
            f"{'s' if attempts != 1 else ''} (last: {last})"
        )

    # ------------------------------------------------------------------ commands

    def ping(self, payload: bytes = b"startrack") -> float:
        """Round-trip time (s) of a PING; the echo is checked."""
        t0 = time.perf_counter()
        echo = self._transact(Command.PING, payload, answer_bytes=len(payload))
        if echo != payload:
            raise ProtocolError(f"{self.port}: PING echo differs from what was sent")
        return time.perf_counter() - t0

    def get_info(self) -> CameraInfo:
        """Sensor size, bit depth, formats and firmware (cached until reconnect)."""
        if self._info is None:
            info = CameraInfo.from_bytes(self._transact(Command.GET_INFO, answer_bytes=600))
            if info.protocol_version != PROTOCOL_VERSION:
                raise ProtocolError(
                    f"{self.port}: camera speaks protocol version {info.protocol_version}, "
                    f"this host speaks {PROTOCOL_VERSION}"
                )
            self._info = info
        return self._info

    def set_exposure(self, exposure_s: float) -> float:
        """Set the exposure; returns the value the camera applied (s)."""
        us = round(float(exposure_s) * 1e6)
        if not 1 <= us <= 0xFFFFFFFF:
            raise ConfigError(f"exposure_s must be in [1e-6, 4294] s, got {exposure_s}")
        (applied,) = U32_STRUCT.unpack(self._transact(Command.SET_EXPOSURE, U32_STRUCT.pack(us)))
        return applied / 1e6

    def set_gain(self, gain: float) -> float:
        """Set the analog gain (dimensionless factor); returns the applied value."""
        milli = round(float(gain) * 1000)
        if not 1 <= milli <= 0xFFFFFFFF:
            raise ConfigError(f"gain must be in [0.001, 4.29e6], got {gain}")
        (applied,) = U32_STRUCT.unpack(self._transact(Command.SET_GAIN, U32_STRUCT.pack(milli)))
        return applied / 1000.0

    def set_roi(
        self, x_px: int = 0, y_px: int = 0, width_px: int = 0, height_px: int = 0
    ) -> tuple[int, int, int, int]:
        """Set the region of interest (all zeros: the full sensor); returns it."""
        values = tuple(int(v) for v in (x_px, y_px, width_px, height_px))
        if any(not 0 <= v <= 0xFFFF for v in values):
            raise ConfigError(f"ROI values must be in 0..65535, got {values}")
        answer = self._transact(Command.SET_ROI, ROI_STRUCT.pack(*values))
        return ROI_STRUCT.unpack(answer)

    def set_pixel_format(self, bits: int) -> int:
        """Choose 8, 12 (packed) or 16-bit pixels on the wire."""
        if bits not in (8, 12, 16):
            raise ConfigError(f"pixel format must be 8, 12 or 16 bits, got {bits}")
        return self._transact(Command.SET_PIXEL_FORMAT, bytes([bits]))[0]

    def capture(self, *, exposure_s: float = 0.0) -> FrameHeader:
        """Expose a frame into the camera's buffer; returns its header.

        ``exposure_s`` only lengthens the wait for the answer.
        """
        answer = self._transact(Command.CAPTURE, wait_s=self.timeout_s + float(exposure_s))
        return FrameHeader.from_bytes(answer)

    def read_image(self, header: FrameHeader) -> np.ndarray:
        """Read the captured image in chunks and unpack it to a (H, W) array.

        Raises
        ------
        ProtocolError
            A chunk failed ``retries + 1`` times, or the assembled image's
            CRC-32 differs from the camera's (after one full re-read).
        CameraTimeout, CameraDisconnected
        """
        info = self.get_info()
        largest = max(_MIN_CHUNK_BYTES, info.max_payload_bytes - 4)
        if self.chunk_limit is not None:
            largest = min(largest, self.chunk_limit)
        for _ in range(2):
            data = self._read_bytes(header.n_bytes, largest)
            if zlib.crc32(data) == header.image_crc32:
                return unpack_pixels(data, header.bits, header.width_px, header.height_px)
        raise ProtocolError(f"{self.port}: frame {header.frame_id} failed its CRC-32 check twice")

    def _read_bytes(self, n_bytes: int, largest: int) -> bytes:
        out = bytearray(n_bytes)
        offset = 0
        chunk = min(self._chunk or largest, largest)
        failures = 0
        while offset < n_bytes:
            length = min(chunk, n_bytes - offset)
            try:
                answer = self._transact(
                    Command.READ,
                    READ_STRUCT.pack(offset, length),
                    attempts=1,
                    answer_bytes=length + OVERHEAD_BYTES + 4,
                )
            except (CameraTimeout, _LinkFault) as exc:
                failures += 1
                if failures > self.retries:
                    raise type(exc)(
                        f"{self.port}: READ at byte {offset} of {n_bytes} failed "
                        f"{failures} times (last: {exc})"
                    ) from exc
                self.stats.retries += 1
                chunk = max(_MIN_CHUNK_BYTES, chunk // 2)
                continue
            (got_offset,) = U32_STRUCT.unpack_from(answer, 0)
            data = answer[4:]
            if got_offset != offset or not data or len(data) > n_bytes - offset:
                raise ProtocolError(
                    f"{self.port}: READ answer for offset {got_offset} ({len(data)} bytes), "
                    f"asked for offset {offset}"
                )
            out[offset : offset + len(data)] = data
            offset += len(data)
            failures = 0
            chunk = min(largest, chunk * 2)
        self._chunk = chunk
        return bytes(out)

    def get_centroids(self, *, max_count: int = 0):
        """Centroids the camera computed on board for the last capture.

        Returns an astropy Table with ``x_px, y_px`` (full-sensor pixels),
        ``flux`` and ``peak_adu``, brightest first; ``meta["frame_id"]``.
        """
        from astropy.table import Table

        answer = self._transact(
            Command.GET_CENTROIDS, U16_STRUCT.pack(max_count), answer_bytes=4096
        )
        frame_id, n = CENTROIDS_HEAD_STRUCT.unpack_from(answer, 0)
        body = answer[CENTROIDS_HEAD_STRUCT.size :]
        if len(body) != n * CENTROID_STRUCT.size:
            raise ProtocolError(f"{self.port}: GET_CENTROIDS answer length does not match {n}")
        rows = np.frombuffer(body, dtype="<f4").reshape(n, 4).astype(np.float64)
        table = Table(
            [rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3]],
            names=("x_px", "y_px", "flux", "peak_adu"),
        )
        table.meta["frame_id"] = frame_id
        return table

    def grab(self, *, exposure_s: float = 0.0) -> Any:
        """CAPTURE + READ: one :class:`startrack.frames.Frame`."""
        retries_before = self.stats.retries
        try:
            header = self.capture(exposure_s=exposure_s)
            image = self.read_image(header)
        except ProtocolError:
            self.stats.failed_frames += 1
            raise
        self.stats.frames += 1
        info = self.get_info()
        # The wire carries the start of exposure; Frame.timestamp is mid-exposure.
        unix_s = header.timestamp_us / 1e6 + header.exposure_us / 2e6
        full = (header.x_px, header.y_px, header.width_px, header.height_px) == (
            0,
            0,
            info.sensor_width_px,
            info.sensor_height_px,
        )
        cam = self.camera
        if cam is not None and (not full or cam.shape != image.shape):
            cam = None
        return make_frame(
            image=image,
            units="adu",
            exposure_s=header.exposure_us / 1e6 if header.exposure_us else None,
            timestamp=iso_utc(unix_s) if header.timestamp_us else None,
            epoch_jyear=jyear_from_unix(unix_s) if header.timestamp_us else None,
            camera=cam,
            meta={
                "source": "serial",
                "port": self.port,
                "frame_id": header.frame_id,
                "roi_px": [header.x_px, header.y_px, header.width_px, header.height_px],
                "bits": header.bits,
                "sensor_bits": info.bit_depth,
                "analog_gain": header.gain_milli / 1000.0,
                "firmware": info.firmware,
                "model": info.model,
                "retries": self.stats.retries - retries_before,
            },
        )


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
    **link
        ``baud, timeout_s, gap_s, retries, chunk_bytes, camera, rng`` of
        :class:`SerialCamera`.

    Spec options (``serial:DEVICE?key=value&...``): ``baud, timeout_s, gap_s,
    retries, chunk_bytes, count, bits, roi=x,y,w,h, exposure_s, gain,
    reconnects, reconnect_wait_s, skip_failed=0|1``.
    """

    name = "serial"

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
        **link: Any,
    ) -> None:
        super().__init__(count=count)
        if on_error not in ("raise", "skip"):
            raise ConfigError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        self.name = f"serial:{port}"
        self.bits = bits
        self.roi = roi
        self.exposure_s = exposure_s
        self.gain = gain
        self.reconnects = int(reconnects)
        self.reconnect_wait_s = float(reconnect_wait_s)
        self.on_error = on_error
        self.failures: list[str] = []
        self.camera = SerialCamera(port, **link)
        try:
            self._configure()
        except BaseException:
            self.camera.close()
            raise

    @classmethod
    def from_options(
        cls, target: str, options: Mapping[str, Any], *, camera: Any = None, rng: Any = None
    ) -> SerialCameraSource:
        """Build from a spec's device and ``key=value`` options."""
        opts = take_options(
            f"serial:{target}",
            options,
            {
                "baud": opt_int,
                "timeout_s": opt_float,
                "gap_s": opt_float,
                "retries": opt_int,
                "chunk_bytes": opt_int,
                "count": opt_int,
                "bits": opt_int,
                "roi": opt_ints(4),
                "exposure_s": opt_float,
                "gain": opt_float,
                "reconnects": opt_int,
                "reconnect_wait_s": opt_float,
                "skip_failed": opt_bool,
            },
        )
        if opts.pop("skip_failed", False):
            opts["on_error"] = "skip"
        return cls(target, camera=camera, rng=rng, **opts)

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

    @property
    def stats(self) -> LinkStats:
        return self.camera.stats

    def reconnect(self) -> None:
        """Reopen the port and send the settings again."""
        self.camera.reconnect(wait_s=self.reconnect_wait_s)
        self._configure()

    def _frames(self) -> Iterator[Any]:
        reconnects_left = self.reconnects
        attempts = 0
        # A skipped (failed) frame counts toward ``count``, so the loop ends.
        while self.count is None or attempts < self.count:
            attempts += 1
            try:
                if not self.camera.is_open:
                    self.reconnect()
                yield self.camera.grab(exposure_s=self.exposure_s or 0.0)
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
        self.camera.close()
        super().close()
