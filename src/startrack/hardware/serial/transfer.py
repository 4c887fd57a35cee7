"""Fault-tolerant image transfer: adaptive READ chunks, a window of requests in flight.

:func:`read_image_bytes` reads ``n_bytes`` of a camera's frame buffer with
READ requests and never returns bytes that differ from the camera's (every
answer has two CRC-32s; the caller checks the whole image's CRC-32).

* **Window.** Up to ``window`` READs are in flight (protocol version 2; a
  version-1 camera gets one at a time), so a clean link runs at its byte rate
  rather than its round-trip rate.  A lost READ is asked again under a new
  sequence number (READ is idempotent).
* **Loss from framing.** The camera answers in order, so an answer (good,
  damaged or a NAK) to a later request shows at once that every earlier
  request still waiting was lost.  After the last READ the host sends two
  *fences* (empty PINGs), so the last READ's answer is framed by later
  packets too.  Only when the line is quiet for the gap while requests are in
  flight does the host act on silence: it sends a probe (one more fence)
  whose answer frames the losses, and doubles the gap for this link when the
  camera turns out to have been merely slow.
* **Adaptive chunks.** :class:`~startrack.hardware.serial.chunks.ChunkSizer` fits the loss model
  ``P(answer survives) = (1 - q) exp(-lambda B)`` (``B`` bytes on the wire, ``q``
  a per-packet loss, ``lambda`` a per-byte loss) to the recent outcomes and reads
  in chunks of the size that maximises the image bytes per byte on the wire.
* **Retry budget at the smallest chunk.** A failure counts against the budget
  only when the chunk was already of the smallest size (16 bytes by default):
  failures of larger chunks only make the chunks smaller.  The frame fails
  when one offset fails ``damaged_retries + 1`` times in a row at the smallest
  size (the link cannot carry it), after ``retries + 1`` silent timeouts in a
  row (no camera), or at ``deadline_s``.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from startrack.errors import CameraTimeout, ProtocolError
from startrack.hardware.serial.chunks import ChunkSizer
from startrack.hardware.serial.link import LinkFault, SerialLink, nak_name
from startrack.hardware.serial.payloads import READ_STRUCT, U32_STRUCT
from startrack.hardware.serial.protocol import (
    READ_OVERHEAD_BYTES,
    RETRYABLE_NAKS,
    BadPacket,
    Command,
    Kind,
    Packet,
    encode_packet,
)

__all__ = ["TransferStats", "read_image_bytes"]

_REQUEST_BYTES = READ_OVERHEAD_BYTES + 4  # an encoded READ request: 18 + 8
# Image bytes asked for but not yet answered, at most (bounds the camera's
# transmit queue and what a hang-up wastes).
_MAX_INFLIGHT_BYTES = 1 << 20
# Empty PINGs after the last READ of a window, so that its answer is followed
# by a packet even when one fence answer is damaged too.
_FENCES = 2


@dataclass(frozen=True)
class TransferStats:
    """What one image transfer cost.

    Attributes
    ----------
    image_bytes : int
        Length of the image.
    requests, retries : int
        READs sent, and how many of them asked for bytes again.
    bytes_resent : int
        Image bytes asked for more than once.
    lost, corrupt, truncated, naks, stale : int
        Answers lost (found by the framing of later packets or by silence),
        with a bad body CRC, cut short, NAKed, and late duplicates.
    gap_waits, timeouts : int
        Times the host waited out the inter-byte gap (a loss that no later
        packet framed), and the full answer timeout (nothing came back).
    elapsed_s : float
    effective_bytes_per_s : float
        ``image_bytes / elapsed_s``.
    window : int
        READs allowed in flight.
    max_in_flight : int
        Most READs that were in flight at once.
    chunk_bytes : int
        Chunk length at the end.
    loss_per_byte, loss_per_packet : float
        The fitted loss model at the end.
    """

    image_bytes: int
    requests: int
    retries: int
    bytes_resent: int
    lost: int
    corrupt: int
    truncated: int
    naks: int
    stale: int
    gap_waits: int
    timeouts: int
    elapsed_s: float
    effective_bytes_per_s: float
    window: int
    max_in_flight: int
    chunk_bytes: int
    loss_per_byte: float
    loss_per_packet: float

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class _Request:
    seq: int
    offset: int
    length: int  # 0 for the fence
    sent_s: float


class _Transfer:
    def __init__(
        self,
        link: SerialLink,
        n_bytes: int,
        *,
        sizer: ChunkSizer,
        window: int,
        damaged_retries: int,
        deadline_s: float | None,
        on_progress: Callable[[int, int], None] | None,
    ) -> None:
        self.link = link
        self.n = int(n_bytes)
        self.sizer = sizer
        self.window = max(1, int(window))
        self.fence = self.window > 1
        self.damaged_retries = int(damaged_retries)
        self.deadline_s = deadline_s
        self.on_progress = on_progress
        self.out = bytearray(self.n)
        self.have = np.zeros(self.n, dtype=bool)
        self.done = 0
        # Ranges still to ask for: (offset, length, asked before).
        self.todo: deque[tuple[int, int, bool]] = deque([(0, self.n, False)])
        self.inflight: OrderedDict[int, _Request] = OrderedDict()
        self.inflight_bytes = 0
        self.max_in_flight = 0
        self.slow_seen = True  # a late answer already widened the quiet time
        self.probe: int | None = None  # seq of the probe sent after a silence
        self.silent_probes = 0  # probes sent since the last byte came
        self.last_progress_s = time.monotonic()  # a new image byte was stored
        self.garbage_at_progress = link.decoder.garbage_bytes
        self.sent: dict[int, _Request] = {}  # this transfer's READs by seq (late answers)
        self.min_failures: dict[int, int] = {}
        self.silent_rounds = 0
        # Named as the TransferStats fields they fill.
        self.counts = dict.fromkeys(
            (
                "requests",
                "retries",
                "bytes_resent",
                "lost",
                "corrupt",
                "truncated",
                "naks",
                "stale",
                "gap_waits",
                "timeouts",
            ),
            0,
        )
        self.last_byte_s = 0.0

    # -------------------------------------------------------------- requests
    def _next_range(self) -> tuple[int, int, bool] | None:
        while self.todo:
            offset, length, again = self.todo.popleft()
            seg = self.have[offset : offset + length]
            if seg[0]:  # a late answer filled the start meanwhile: skip it
                k = int(np.argmin(seg))
                if seg[k]:
                    continue
                offset, length = offset + k, length - k
            size = self.sizer.size()
            if length > size:
                self.todo.appendleft((offset + size, length - size, again))
                length = size
            return offset, length, again
        return None

    def _fill(self, now: float) -> None:
        # Refill when half the window is free: fewer, larger writes (each
        # write costs a context switch on a busy machine).
        if len(self.inflight) > self.window // 2 or self.inflight_bytes > _MAX_INFLIGHT_BYTES // 2:
            return
        packets = []
        while len(self.inflight) < self.window and self.inflight_bytes < _MAX_INFLIGHT_BYTES:
            rng = self._next_range()
            if rng is None:
                break
            offset, length, again = rng
            seq = self.link.next_seq()
            packets.append(
                encode_packet(Kind.REQUEST, Command.READ, seq, READ_STRUCT.pack(offset, length))
            )
            req = _Request(seq, offset, length, now)
            self.inflight[seq] = req
            self.inflight_bytes += length
            self.sent[seq] = req
            self.counts["requests"] += 1
            if again:
                self.counts["retries"] += 1
                self.counts["bytes_resent"] += length
        if self.fence and self.inflight and not self.todo:
            last = next(reversed(self.inflight.values()))
            if last.length:  # the newest request is a READ: frame it with fences
                packets += [self._fence(now) for _ in range(_FENCES)]
        reads = sum(1 for r in self.inflight.values() if r.length)
        self.max_in_flight = max(self.max_in_flight, reads)
        if packets:
            self.link.write(b"".join(packets))
            self.link.stats.requests += len(packets)

    def _fence(self, now: float) -> bytes:
        """A PING whose answer frames the answers before it (a fence or a probe)."""
        # An answer that lost k bytes swallows the next k bytes before its CRC
        # can fail: echo enough to cover the expected loss.
        longest = max((r.length for r in self.inflight.values()), default=0)
        n_echo = int(3.0 * self.sizer.loss_per_byte * (longest + READ_OVERHEAD_BYTES))
        seq = self.link.next_seq()
        self.inflight[seq] = _Request(seq, 0, 0, now)
        return encode_packet(Kind.REQUEST, Command.PING, seq, b"\0" * min(256, n_echo))

    # -------------------------------------------------------------- outcomes
    def _pop(self, seq: int) -> _Request:
        req = self.inflight.pop(seq)
        self.inflight_bytes -= req.length
        return req

    def _failed(self, req: _Request, why: str, *, silent: bool = False) -> None:
        self.counts[why] += 1
        if not req.length:
            return  # a fence: nothing to read again
        self.todo.appendleft((req.offset, req.length, True))
        if silent:
            return  # nothing came back at all: says nothing about the chunk size
        self.sizer.record(req.length, False)
        if req.length <= self.sizer.smallest:
            k = self.min_failures.get(req.offset, 0) + 1
            self.min_failures[req.offset] = k
            if k > self.damaged_retries:
                raise LinkFault(
                    f"{self.link.port}: READ at byte {req.offset} of {self.n} failed {k} times "
                    f"in a row at the smallest chunk ({req.length} bytes): the link cannot "
                    f"carry the frame (last: {why})"
                )

    def _earlier_lost(self, seq: int) -> None:
        """The camera answered ``seq``: every request sent before it and unanswered was lost."""
        while self.inflight:
            first = next(iter(self.inflight))
            if first == seq:
                return
            self._failed(self._pop(first), "lost")

    def _stall_s(self) -> float:
        """How long the transfer may go without a new image byte before a silent round."""
        pending = sum(r.length + READ_OVERHEAD_BYTES for r in self.inflight.values())
        return self.link.timeout_s + self.link.wire_s(pending + _REQUEST_BYTES)

    def _store(self, req: _Request, payload: bytes) -> None:
        if len(payload) < 4:
            raise ProtocolError(f"{self.link.port}: READ answer of {len(payload)} bytes")
        (got_offset,) = U32_STRUCT.unpack_from(payload, 0)
        data = payload[4:]
        if got_offset != req.offset or not data or len(data) > req.length:
            raise ProtocolError(
                f"{self.link.port}: READ answer for offset {got_offset} ({len(data)} bytes), "
                f"asked for offset {req.offset} ({req.length} bytes)"
            )
        end = req.offset + len(data)
        fresh = end - req.offset - int(np.count_nonzero(self.have[req.offset : end]))
        if fresh:
            self.last_progress_s = time.monotonic()
            self.silent_rounds = 0
            self.garbage_at_progress = self.link.decoder.garbage_bytes
        self.out[req.offset : end] = data
        self.have[req.offset : end] = True
        self.done += fresh
        self.sizer.record(req.length, True)
        self.min_failures.pop(req.offset, None)
        if len(data) < req.length:  # the camera shortened it (its payload limit)
            self.todo.appendleft((end, req.length - len(data), False))

    def _handle(self, event: Packet | BadPacket) -> None:
        if event.kind == Kind.REQUEST:
            self.counts["stale"] += 1  # an echo: ignored here
            return
        req = self.inflight.get(event.seq)
        expected = req is not None and event.command == (
            Command.READ if req.length else Command.PING
        )
        if not expected:
            late = self.sent.get(event.seq)
            if (
                late is not None
                and isinstance(event, Packet)
                and event.kind == Kind.ACK
                and event.command == Command.READ
            ):
                # A request given up for silence was only slow: use its bytes,
                # and wait longer before giving up next time (on this link),
                # once per silence however many answers turn up late.
                self._store(late, event.payload)
                if not self.slow_seen:
                    self.slow_seen = True
                    self.link.quiet_s = min(2.0 * self.link.quiet_s, self.link.timeout_s)
            self.counts["stale"] += 1
            self.link.stats.stale_packets += 1
            return
        if self.probe is not None:
            if event.seq == self.probe:
                self.probe = None
            elif req.length:
                # An answer due before the probe's came after the silence: the
                # camera was only slow; wait longer before probing next time.
                self.probe = None
                self.link.quiet_s = min(2.0 * self.link.quiet_s, self.link.timeout_s)
        self._earlier_lost(event.seq)
        self._pop(event.seq)
        if isinstance(event, BadPacket):
            self._failed(req, "corrupt" if event.reason == "crc" else "truncated")
        elif event.kind == Kind.NAK:
            code = event.payload[0] if event.payload else 0
            if code not in RETRYABLE_NAKS:
                message = event.payload[1:].decode("utf-8", "replace")
                raise ProtocolError(
                    f"{self.link.port}: camera refused READ: {nak_name(code)} ({message})"
                )
            self._failed(req, "naks")
        elif req.length:
            self.sent.pop(event.seq, None)
            self._store(req, event.payload)

    def _wait_s(self, now: float) -> tuple[float, bool]:
        """How long to wait for bytes, and whether silence then means loss by gap."""
        oldest = next(iter(self.inflight.values()))
        if self.link.decoder.pending or self.last_byte_s >= oldest.sent_s:
            return self.link.quiet_s, True
        pending_bytes = sum(r.length + READ_OVERHEAD_BYTES for r in self.inflight.values())
        wait = self.link.timeout_s + self.link.wire_s(pending_bytes + _REQUEST_BYTES)
        return max(0.0, oldest.sent_s + wait - now), False

    def _silence(self, by_gap: bool) -> None:
        self.counts["gap_waits" if by_gap else "timeouts"] += 1
        for event in self.link.expire():
            self._handle(event)
        if not self.inflight:
            return
        if by_gap and self.fence and self.silent_probes * self.link.quiet_s < self.link.timeout_s:
            # Probe rather than guess: the camera answers in order, so the
            # probe's answer shows which requests were lost (by the framing
            # rule), and a camera that was only slow costs nothing resent.
            packet = self._fence(time.monotonic())
            self.probe = next(reversed(self.inflight))
            self.silent_probes += 1
            self.link.write(packet)
            self.link.stats.requests += 1
            return
        if by_gap and self.fence:
            by_gap = False  # probes for a whole timeout got nothing back: a silent round
        if not by_gap:
            self.silent_rounds += 1
            self.link.stats.timeouts += 1
            if self.silent_rounds > self.link.retries:
                garbage = self.link.decoder.garbage_bytes - self.garbage_at_progress
                if garbage:
                    raise LinkFault(
                        f"{self.link.port}: no usable answer to READ within "
                        f"{self.link.timeout_s:g} s ({self.silent_rounds} attempts; "
                        f"{garbage} bytes of garbage: a wrong baud rate?)"
                    )
                raise CameraTimeout(
                    f"{self.link.port}: no answer to READ within {self.link.timeout_s:g} s "
                    f"({self.silent_rounds} attempts)"
                )
        # Oldest first back to the front of the queue: newest pushed first.
        # Requests that got no byte at all say nothing about the chunk size
        # (a slow or silent camera): they are asked again without counting.
        self.slow_seen = not by_gap
        for req in reversed(list(self.inflight.values())):
            self._failed(req, "lost", silent=True)
        self.inflight.clear()
        self.inflight_bytes = 0

    # -------------------------------------------------------------- loop
    def run(self) -> tuple[bytes, TransferStats]:
        t0 = time.monotonic()
        last_report = t0
        while self.done < self.n:
            now = time.monotonic()
            if self.deadline_s is not None and now - t0 > self.deadline_s:
                raise LinkFault(
                    f"{self.link.port}: frame not complete after {self.deadline_s:g} s "
                    f"({self.done} of {self.n} bytes)"
                )
            self._fill(now)
            if not self.inflight:
                # Everything asked is answered but late answers left holes: ask again.
                missing = np.flatnonzero(~self.have)
                if missing.size == 0:
                    break
                self.todo.append((int(missing[0]), self.n - int(missing[0]), True))
                continue
            if now - self.last_progress_s > self._stall_s():
                # No image byte for a whole answer timeout although bytes may
                # flow (garbage, or answers that frame nothing): a silent round.
                self._silence(by_gap=False)
                self.last_progress_s = time.monotonic()
                continue
            wait, by_gap = self._wait_s(now)
            data = self.link.read_available(wait)
            if not data:
                self._silence(by_gap)
                continue
            self.last_byte_s = time.monotonic()
            self.silent_probes = 0
            for event in self.link.feed(data):
                self._handle(event)
            if self.on_progress is not None and self.last_byte_s - last_report > 0.1:
                last_report = self.last_byte_s
                self.on_progress(self.done, self.n)
        elapsed = time.monotonic() - t0
        c = self.counts
        link_stats = self.link.stats
        link_stats.retries += c["retries"]
        link_stats.bytes_resent += c["bytes_resent"]
        link_stats.lost_answers += c["lost"]
        link_stats.corrupt_answers += c["corrupt"]
        link_stats.truncated_answers += c["truncated"]
        link_stats.naks += c["naks"]
        link_stats.image_bytes += self.n
        link_stats.transfer_s += elapsed
        if self.on_progress is not None:
            self.on_progress(self.n, self.n)
        stats = TransferStats(
            image_bytes=self.n,
            **c,  # the counters are named as the fields they fill
            elapsed_s=elapsed,
            effective_bytes_per_s=self.n / elapsed if elapsed > 0 else math.inf,
            window=self.window,
            max_in_flight=self.max_in_flight,
            chunk_bytes=self.sizer.best,
            loss_per_byte=self.sizer.loss_per_byte,
            loss_per_packet=self.sizer.loss_per_packet,
        )
        return bytes(self.out), stats


def read_image_bytes(
    link: SerialLink,
    n_bytes: int,
    *,
    sizer: ChunkSizer,
    window: int = 1,
    damaged_retries: int = 40,
    deadline_s: float | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> tuple[bytes, TransferStats]:
    """Read ``n_bytes`` of the frame buffer (see the module docstring).

    Parameters
    ----------
    link : SerialLink
    n_bytes : int
        Length of the image (from the FRAME header).
    sizer : ChunkSizer
        Chooses chunk lengths; keep one per camera so it remembers the line.
    window : int
        READs in flight (1 for a version-1 camera).
    damaged_retries : int
        Failures in a row of one offset at the smallest chunk before the frame fails.
    deadline_s : float, optional
        Fail the frame when it is not complete after this long.
    on_progress : callable, optional
        ``on_progress(bytes_done, n_bytes)``, about every 0.1 s.

    Returns
    -------
    data : bytes
    stats : TransferStats

    Raises
    ------
    LinkFault
        The budget or the deadline ran out (a :class:`ProtocolError`).
    ProtocolError
        The camera refused a READ or answered for other bytes.
    CameraTimeout
        No answer at all ``link.retries + 1`` times in a row.
    CameraDisconnected
    """
    if n_bytes <= 0:
        raise ProtocolError(f"{link.port}: nothing to read ({n_bytes} bytes)")
    return _Transfer(
        link,
        n_bytes,
        sizer=sizer,
        window=window,
        damaged_retries=damaged_retries,
        deadline_s=deadline_s,
        on_progress=on_progress,
    ).run()
