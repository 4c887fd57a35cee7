"""Host side of the serial link: the port, packets in and out, one request at a time.

:class:`SerialLink` owns one pyserial port (a device such as ``/dev/ttyACM0``
or any ``serial_for_url`` URL: ``loop://``, ``socket://HOST:PORT``,
``rfc2217://...``), the sequence numbers and the packet decoder.
:meth:`SerialLink.transact` sends one request and waits for the answer with
its sequence number; a corrupt, truncated or missing answer, or a retryable
NAK, makes it resend the identical packet (the camera answers a repeat from
its cache, so nothing runs twice), up to ``retries`` times.  Image transfers,
which keep several requests in flight, are :mod:`startrack.hardware.serial.transfer`.
"""

from __future__ import annotations

import contextlib
import os
import select
import time
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from startrack.errors import CameraDisconnected, CameraTimeout, ConfigError, ProtocolError
from startrack.hardware.serial.protocol import (
    ANY_SEQ,
    RETRYABLE_NAKS,
    BadPacket,
    Command,
    Decoder,
    Kind,
    NakCode,
    Packet,
    encode_packet,
)

__all__ = ["BITS_PER_BYTE", "DEFAULT_BAUD", "LinkFault", "LinkStats", "SerialLink", "nak_name"]

DEFAULT_BAUD = 921600
# Bits on the wire per byte (8N1 UART framing); used to stretch timeouts.
BITS_PER_BYTE = 10


def _reason(exc: BaseException) -> str:
    """A short reason: the OS error text when there is one, else the first line."""
    errno_ = getattr(exc, "errno", None)
    if isinstance(errno_, int) and errno_ > 0:
        return os.strerror(errno_)
    text = str(exc).splitlines()[0] if str(exc) else ""
    return text or type(exc).__name__


def nak_name(code: int) -> str:
    """``NakCode`` name of a NAK code, or its hex value."""
    try:
        return NakCode(code).name
    except ValueError:
        return f"0x{code:02x}"


class LinkFault(ProtocolError):
    """Retries exhausted on a corrupt or truncated line (not a silent one)."""


@dataclass
class LinkStats:
    """Counters of one :class:`SerialLink` (since it was created).

    ``retries`` counts resent requests (a READ chunk asked again counts once);
    ``bytes_resent`` the image bytes asked for again; ``image_bytes`` and
    ``transfer_s`` the images delivered and the time their transfers took.
    """

    requests: int = 0
    retries: int = 0
    timeouts: int = 0
    corrupt_answers: int = 0
    truncated_answers: int = 0
    lost_answers: int = 0
    naks: int = 0
    stale_packets: int = 0
    garbage_bytes: int = 0
    bytes_received: int = 0
    bytes_sent: int = 0
    bytes_resent: int = 0
    image_bytes: int = 0
    transfer_s: float = 0.0
    frames: int = 0
    failed_frames: int = 0
    reconnects: int = 0

    @property
    def effective_bytes_per_s(self) -> float:
        """Image bytes delivered per second of transfer (NaN before any)."""
        return self.image_bytes / self.transfer_s if self.transfer_s > 0 else float("nan")

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["effective_bytes_per_s"] = self.effective_bytes_per_s
        return out


class SerialLink:
    """The packet link to one camera (see the module docstring).

    Parameters
    ----------
    port : str
        Device path or pyserial URL.
    baud : int
        Line rate (ignored by ptys and ``loop://``; used to stretch timeouts
        by the time an answer takes on the wire).
    timeout_s : float
        How long to wait for the first byte of an answer.
    gap_s : float
        Silence after which a partly received answer counts as lost.
    retries : int
        Resends of one request when nothing (or only an echo) comes back.
    damaged_retries : int
        Resends when answers come back damaged (bad CRC, cut short, a NAK
        asking for a resend): the camera is there and the line carries bytes,
        so the budget is that of the smallest READ chunk (default 40; see
        :mod:`startrack.hardware.serial.transfer`).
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
        damaged_retries: int = 40,
        rng: np.random.Generator | int | None = None,
        open: bool = True,
    ) -> None:
        if not (timeout_s > 0 and gap_s > 0):
            raise ConfigError(f"timeout_s and gap_s must be > 0, got {timeout_s}, {gap_s}")
        if retries < 0 or damaged_retries < 0:
            raise ConfigError(
                f"retries and damaged_retries must be >= 0, got {retries}, {damaged_retries}"
            )
        if baud <= 0:
            raise ConfigError(f"baud must be > 0, got {baud}")
        self.port = str(port)
        self.baud = int(baud)
        self.timeout_s = float(timeout_s)
        self.gap_s = float(gap_s)
        self.retries = int(retries)
        self.damaged_retries = int(damaged_retries)
        # Silence that means "lost" while requests are in flight: starts at
        # the gap and doubles (up to the timeout) each time an answer given
        # up for silence turns up late (a camera, or an emulator on a busy
        # machine, that pauses longer than the gap).
        self.quiet_s = self.gap_s
        self.stats = LinkStats()
        self._rng = np.random.default_rng(rng)
        self._seq = int(self._rng.integers(0, ANY_SEQ))
        self.decoder = Decoder()
        self._events: deque[Packet | BadPacket] = deque()
        self._serial: Any = None
        self._fd: int | None = None
        self._timeout: float | None = None
        if open:
            self.open()

    # ------------------------------------------------------------------ port

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    def open(self) -> SerialLink:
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
        self._timeout = self.timeout_s
        try:
            self._fd = ser.fileno()
        except (AttributeError, NotImplementedError, OSError, ValueError, serial.SerialException):
            self._fd = None  # URL ports (loop://, socket://): pyserial's own timeouts
        self.decoder.reset()
        self._events.clear()
        return self

    def close(self) -> None:
        """Close the port; idempotent."""
        ser, self._serial = self._serial, None
        self._fd = None
        if ser is not None:
            # Closing a dead port may fail; it is closed either way.
            with contextlib.suppress(Exception):
                ser.close()

    def __enter__(self) -> SerialLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "open" if self.is_open else "closed"
        return f"<{type(self).__name__} {self.port} {self.baud} baud, {state}>"

    def _lost(self, exc: BaseException) -> CameraDisconnected:
        self.close()
        return CameraDisconnected(f"{self.port}: camera disconnected ({_reason(exc)})")

    def _require_open(self) -> Any:
        if self._serial is None:
            raise CameraDisconnected(f"{self.port}: port is closed (call reconnect())")
        return self._serial

    def write(self, data: bytes) -> None:
        """Send raw bytes."""
        import serial

        ser = self._require_open()
        try:
            ser.write(data)
        except serial.SerialTimeoutException as exc:
            raise CameraTimeout(f"{self.port}: write timed out ({exc})") from exc
        except (serial.SerialException, OSError) as exc:
            raise self._lost(exc) from exc
        self.stats.bytes_sent += len(data)

    def read_available(self, wait_s: float) -> bytes:
        """Whatever has arrived, waiting up to ``wait_s`` for the first byte (b"": silence)."""
        import serial

        ser = self._require_open()
        wait_s = max(float(wait_s), 0.0)
        try:
            if self._fd is not None:
                # select() ourselves: setting pyserial's timeout reconfigures the tty.
                ready, _, _ = select.select([self._fd], [], [], wait_s)
                if not ready:
                    return b""
                data = ser.read(max(1, ser.in_waiting))
            else:
                if self._timeout != wait_s:
                    ser.timeout = self._timeout = wait_s
                data = ser.read(1)
                if data:
                    waiting = ser.in_waiting
                    if waiting:
                        data += ser.read(waiting)
        except (serial.SerialException, OSError) as exc:
            raise self._lost(exc) from exc
        self.stats.bytes_received += len(data)
        return data

    def feed(self, data: bytes) -> list[Packet | BadPacket]:
        """Decode received bytes (counting garbage)."""
        events = self.decoder.feed(data)
        self.stats.garbage_bytes = self.decoder.garbage_bytes
        return events

    def expire(self) -> list[Packet | BadPacket]:
        """The line went quiet: what the decoder's incomplete tail amounts to."""
        events = self.decoder.expire()
        self.stats.garbage_bytes = self.decoder.garbage_bytes
        return events

    def wire_s(self, n_bytes: int) -> float:
        """Time ``n_bytes`` take on the line at the baud rate (8N1)."""
        return n_bytes * BITS_PER_BYTE / max(self.baud, 1)

    # ------------------------------------------------------------------ transactions

    def next_seq(self) -> int:
        """A new sequence number (``ANY_SEQ`` is reserved for framing NAKs)."""
        self._seq = (self._seq + 1) % ANY_SEQ
        return self._seq

    def _await(self, seq: int, command: int, wait_s: float) -> tuple[str, Any]:
        deadline = time.monotonic() + wait_s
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
            if self.decoder.pending:
                # Only a read that gets nothing (silence at any baud rate) ends the packet.
                data = self.read_available(self.gap_s)
                if not data or time.monotonic() > deadline:
                    self._events.extend(self.expire())
                    if not self._events:
                        self.stats.truncated_answers += 1
                        return "truncated answer", None
                    heard = True  # damaged bytes came: do not wait for the timeout
                    continue
            elif heard:
                # Garbage came but no packet: give the rest one gap, then resend
                # (and at the deadline however much garbage keeps coming: a
                # line at the wrong baud rate never falls silent).
                data = self.read_available(self.gap_s)
                if not data or time.monotonic() > deadline:
                    self.stats.truncated_answers += 1
                    return "garbled answer", None
            else:
                left = deadline - time.monotonic()
                if left <= 0:
                    self.stats.timeouts += 1
                    return "timeout", None
                data = self.read_available(left)
                if not data:
                    continue
            garbage_before = self.decoder.garbage_bytes
            self._events.extend(self.feed(data))
            # Garbage means a damaged answer may be in it; late duplicates do not.
            heard = heard or self.decoder.garbage_bytes > garbage_before

    def transact(
        self,
        command: Command,
        payload: bytes = b"",
        *,
        retries: int | None = None,
        wait_s: float | None = None,
        answer_bytes: int = 64,
    ) -> bytes:
        """Send one request and return the ACK payload, resending on faults.

        ``retries`` overrides :attr:`retries` (silent attempts); damaged answers
        are resent up to :attr:`damaged_retries` times.

        Raises
        ------
        ProtocolError
            The camera refused (a NAK that is not retryable), the line echoes
            requests, or (:class:`LinkFault`) every attempt came back damaged.
        CameraTimeout
            No answer at all.
        CameraDisconnected
        """
        silent_limit = self.retries if retries is None else int(retries)
        seq = self.next_seq()
        packet = encode_packet(Kind.REQUEST, command, seq, payload)
        wait = (self.timeout_s if wait_s is None else wait_s) + self.wire_s(
            answer_bytes + len(packet)
        )
        self.stats.requests += 1
        last = "timeout"
        silent = damaged = 0
        while silent <= silent_limit and damaged <= self.damaged_retries:
            if silent or damaged:
                self.stats.retries += 1
            self.write(packet)
            outcome, value = self._await(seq, command, wait)
            if outcome == "ack":
                return value
            if outcome == "nak":
                code, message = value
                if code not in RETRYABLE_NAKS:
                    raise ProtocolError(
                        f"{self.port}: camera refused {command.name}: {nak_name(code)} ({message})"
                    )
                last = f"NAK {nak_name(code)}"
            else:
                last = outcome
            if last in ("timeout", "echo"):
                silent += 1
            else:
                damaged += 1
        attempts = silent + damaged
        plural = "s" if attempts != 1 else ""
        if last == "echo":
            raise ProtocolError(
                f"{self.port}: the line echoes requests back and no camera answers "
                "(a loopback such as loop://, or a port with echo on)"
            )
        if last == "timeout" and not damaged:
            raise CameraTimeout(
                f"{self.port}: no answer to {command.name} within {wait:.3g} s "
                f"({attempts} attempt{plural})"
            )
        raise LinkFault(
            f"{self.port}: {command.name} failed after {attempts} attempt{plural} "
            f"({damaged} damaged answers; last: {last})"
        )
