"""The emulated camera's link: byte transports, line pacing, the serve loop, the pty.

:func:`serve` runs a :class:`~startrack.hardware.serial.emulator.CameraEmulator`
on a byte transport: it decodes requests (re-synchronising after garbage),
NAKs the damaged ones, answers the rest in order and injects the configured
faults into what it sends.  :class:`PacedWriter` gives a pseudo-terminal the
speed of a real line: bytes leave at ``baud / 10`` bytes/s (8N1 framing) and,
optionally, reach the host ``latency_ms`` later.  :class:`PtyEmulator` runs
all of it in a thread behind a real pseudo-terminal (or an existing serial
port), so host code talks to it through pyserial exactly as to a USB-CDC or
UART camera.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import os
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from startrack.checks import check_finite
from startrack.errors import ConfigError, HardwareError
from startrack.hardware.serial.emulator import (
    CameraEmulator,
    EmulatorStats,
    Hangup,
)
from startrack.hardware.serial.protocol import (
    ANY_SEQ,
    MAX_PAYLOAD_BYTES,
    BadPacket,
    Decoder,
    Kind,
    NakCode,
    Packet,
    encode_packet,
)

__all__ = ["BITS_PER_BYTE", "PacedWriter", "PtyEmulator", "serve"]

# Bits on the wire per byte with 8N1 framing (start, 8 data, stop).
BITS_PER_BYTE = 10
# The emulator gives up on a partial packet after this much silence (s); a
# pty delivers a packet's bytes back to back, so a few ms is plenty.
_GAP_S = 0.005
_IDLE_POLL_S = 0.05
_WRITE_TIMEOUT_S = 2.0
# Answers to requests that arrived together are sent in groups of this many.
_ANSWER_BATCH = 64
# Paced output leaves in slices of about this much line time.
_SLICE_S = 0.001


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
            raise ConnectionError(str(exc)) from exc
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

    def close(self) -> None:
        pass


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

    def close(self) -> None:
        pass


class PacedWriter:
    """Writes bytes at a line's rate, ``latency_s`` late, from a thread.

    The bytes of each write leave at ``rate_bytes_per_s`` (``None``: at once)
    from the moment the line is free, in slices of about a millisecond of line
    time, each delivered when its last byte would have arrived over the real
    line plus ``latency_s``.  The schedule is absolute, so a late slice is
    followed by a catch-up burst and the long-run rate is exact.  ``write``
    returns at once unless more than ``queue_bytes`` wait (a full transmit
    FIFO), and raises what the line raised for an earlier write.

    Parameters
    ----------
    sink : callable
        Writes bytes to the line (e.g. a transport's ``write``).
    rate_bytes_per_s : float or None
    latency_s : float
    queue_bytes : int
    """

    def __init__(
        self,
        sink: Callable[[bytes], None],
        *,
        rate_bytes_per_s: float | None,
        latency_s: float = 0.0,
        queue_bytes: int = 2 * MAX_PAYLOAD_BYTES,
    ) -> None:
        if rate_bytes_per_s is not None and not rate_bytes_per_s > 0:
            raise ConfigError(f"rate_bytes_per_s must be > 0, got {rate_bytes_per_s}")
        self.sink = sink
        self.rate = rate_bytes_per_s
        self.latency_s = check_finite("latency_s", latency_s, low=0.0)
        self.queue_bytes = int(queue_bytes)
        self._items: collections.deque[tuple[float, bytes]] = collections.deque()
        self._queued = 0
        self._cond = threading.Condition()
        self._error: BaseException | None = None
        self._closed = False
        self._t_free = 0.0
        self._thread = threading.Thread(target=self._run, name="paced-writer", daemon=True)
        self._thread.start()

    def write(self, data: bytes) -> None:
        with self._cond:
            while self._queued > self.queue_bytes and self._error is None and not self._closed:
                self._cond.wait(0.1)
            if self._error is not None:
                raise self._error
            self._items.append((time.monotonic(), bytes(data)))
            self._queued += len(data)
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._items and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                t_enqueued, data = self._items.popleft()
            try:
                self._deliver(t_enqueued, data)
            except (ConnectionError, TimeoutError, OSError) as exc:
                with self._cond:
                    self._error = exc
                    self._items.clear()
                    self._queued = 0
                    self._cond.notify_all()
                return
            with self._cond:
                self._queued -= len(data)
                self._cond.notify_all()

    def _deliver(self, t_enqueued: float, data: bytes) -> None:
        n = len(data)
        if self.rate is None:
            delay = t_enqueued + self.latency_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self.sink(data)
            return
        start = max(t_enqueued, self._t_free)
        self._t_free = start + n / self.rate
        step = max(16, int(self.rate * _SLICE_S))
        pos = 0
        while pos < n and not self._closed:
            end = min(n, pos + step)
            delay = start + end / self.rate + self.latency_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self.sink(data[pos:end])
            pos = end

    def close(self) -> None:
        """Stop the thread (bytes not yet delivered are dropped, as on a hang-up)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout=5.0)


class _PacedTransport:
    """A transport whose writes go through a :class:`PacedWriter`."""

    def __init__(self, inner: Any, writer: PacedWriter) -> None:
        self.inner = inner
        self.writer = writer

    def read(self, max_bytes: int, timeout_s: float) -> bytes:
        return self.inner.read(max_bytes, timeout_s)

    def write(self, data: bytes) -> None:
        self.writer.write(data)

    def close(self) -> None:
        self.writer.close()


def _answer(emulator: CameraEmulator, event: Packet | BadPacket) -> bytes | None:
    if event.kind != Kind.REQUEST:
        return None  # hosts send only requests; ignore anything else
    if isinstance(event, BadPacket):
        emulator.stats.bad_requests += 1
        code = NakCode.BAD_CRC if event.reason == "crc" else NakCode.TRUNCATED
        return encode_packet(Kind.NAK, event.command, event.seq, bytes([code]) + b"resend")
    return emulator.respond(event)


def _transmit(emulator: CameraEmulator, transport: Any, answers: list[bytes]) -> None:
    faults = emulator.faults
    if faults.delay_ms:
        time.sleep(faults.delay_ms * len(answers) / 1000.0)
    out = emulator.injector.outgoing(answers)
    transport.write(out)
    stats = emulator.stats
    stats.answers += len(answers)
    stats.bytes_sent += len(out)
    stats.corrupted = emulator.injector.corrupted
    stats.dropped_bytes = emulator.injector.dropped_bytes


def serve(emulator: CameraEmulator, transport: Any, *, stop: threading.Event) -> str:
    """Answer requests on ``transport`` until ``stop`` is set or the line drops.

    Requests that arrive together are answered in order and sent in one write.

    Parameters
    ----------
    emulator : CameraEmulator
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
    emulator.new_connection()
    injector = emulator.injector
    dirty = False  # bytes arrived that did not (yet) make a packet
    while not stop.is_set():
        try:
            data = transport.read(65536, _GAP_S if dirty else _IDLE_POLL_S)
        except ConnectionError:
            return "lost"
        if data:
            events = decoder.feed(injector.incoming(data))
            dirty = bool(decoder.pending) or not events
        elif dirty:
            dirty = False
            events = decoder.expire()
            if not events:
                # Unframed bytes then silence: tell a waiting host to resend.
                nak = encode_packet(Kind.NAK, 0, ANY_SEQ, bytes([NakCode.FRAMING]) + b"garbage")
                with contextlib.suppress(ConnectionError, TimeoutError):
                    _transmit(emulator, transport, [nak])
                continue
        else:
            continue
        answers: list[bytes] = []
        hung_up = False
        try:
            for event in events:
                try:
                    answer = _answer(emulator, event)
                except Hangup:
                    hung_up = True
                    break
                if answer is not None:
                    answers.append(answer)
                if len(answers) >= _ANSWER_BATCH:
                    # Send as we go: the host refills its window meanwhile.
                    _transmit(emulator, transport, answers)
                    answers = []
            if answers:
                _transmit(emulator, transport, answers)
        except ConnectionError:
            return "lost"
        except TimeoutError:
            # A host busy elsewhere (compiling, centroiding) stopped reading: as a
            # real camera, drop what did not fit and keep the line; the host
            # frames the cut packet as a loss and asks again.
            continue
        if hung_up:
            emulator.stats.hangups += 1
            return "hangup"
    return "stopped"


# --------------------------------------------------------------------------- the pty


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
    link : path, optional
        Also make this symlink point at the pty (re-pointed after each
        hang-up, like a USB camera that re-enumerates under the same name).
    port : str, optional
        Serve on this existing serial device or pyserial URL instead of a pty.
    baud : int, optional
        With ``port``: its baud rate (default 921600; the hardware paces the
        bytes).  With a pty: the line rate the emulator paces its output at,
        ``baud / 10`` bytes/s (8N1); ``None``: unpaced, as fast as the pty goes.
    latency_ms : float
        Extra delay of every byte from the camera to the host, ms (a USB
        frame or a long line).
    on_port : callable, optional
        Called with the port's path each time a new line is offered.
    **emulator
        ``config, faults, rng`` of the :class:`CameraEmulator` it runs.

    Examples
    --------
    >>> with PtyEmulator(ArraySource([img]), baud=921600) as emu:   # doctest: +SKIP
    ...     with SerialCamera(emu.port) as cam:
    ...         frame = cam.grab()
    """

    def __init__(
        self,
        source: Any,
        *,
        link: str | os.PathLike[str] | None = None,
        port: str | None = None,
        baud: int | None = None,
        latency_ms: float = 0.0,
        on_port: Callable[[str], None] | None = None,
        **emulator: Any,
    ) -> None:
        if baud is not None and baud <= 0:
            raise ConfigError(f"baud must be > 0, got {baud}")
        check_finite("latency_ms", latency_ms, low=0.0)
        self.emulator = CameraEmulator(source, **emulator)
        self.link = None if link is None else os.fspath(link)
        self.device = port
        self.baud = baud
        self.latency_s = float(latency_ms) / 1000.0
        self.on_port = on_port
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pty: _Pty | None = None
        self._serial: Any = None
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
    def paced_bytes_per_s(self) -> float | None:
        """The rate the emulator sends at on its pty (None: unpaced or a real port)."""
        if self.device is not None or self.baud is None:
            return None
        return self.baud / BITS_PER_BYTE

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
                self.device,
                baudrate=self.baud or 921600,
                timeout=_IDLE_POLL_S,
                write_timeout=_WRITE_TIMEOUT_S,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise HardwareError(f"cannot open serial port {self.device!r}: {exc}") from exc
        self.connections += 1
        if self.on_port is not None:
            self.on_port(self.device)

    def _transport(self) -> Any:
        if self.device is not None:
            inner: Any = _SerialTransport(self._serial)
            rate = None  # the UART paces a real port
        else:
            assert self._pty is not None
            inner = _FdTransport(self._pty.master)
            rate = self.paced_bytes_per_s
        if rate is None and not self.latency_s:
            return inner
        writer = PacedWriter(inner.write, rate_bytes_per_s=rate, latency_s=self.latency_s)
        return _PacedTransport(inner, writer)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                transport = self._transport()
                try:
                    outcome = serve(self.emulator, transport, stop=self._stop)
                finally:
                    transport.close()
                if outcome == "stopped":
                    break
                if self.device is None:
                    self._close_pty()
                    self._new_pty()
                else:
                    self._serial.close()
                    self._stop.wait(0.5)
                    self._open_device()
        except BaseException as exc:  # surfaced by run_forever() and the CLI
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
        self.emulator.sensor.close()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)

    def __enter__(self) -> PtyEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
