"""The fault-tolerant image transfer: chunk sizing, the window, loss detection, budget, pacing."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from startrack.errors import ProtocolError
from startrack.hardware.serial import EmulatorConfig, FaultConfig, SerialCamera
from startrack.hardware.serial.chunks import MIN_CHUNK_BYTES, ChunkSizer
from startrack.hardware.serial.protocol import READ_OVERHEAD_BYTES
from startrack.hardware.serial.transport import PacedWriter

LARGEST = 65532


def _goodput(n, q, lam):
    """Image bytes per wire byte of chunks of n bytes under the loss model."""
    o = READ_OVERHEAD_BYTES
    return n / (n + o) * (1.0 - q) * np.exp(-lam * (n + o))


@pytest.mark.parametrize(
    ("q", "lam"),
    [(0.0, 0.0), (0.05, 0.0), (0.0, 1e-4), (0.05, 0.0202), (0.0, 0.005)],
    ids=["clean", "5%-packets", "0.01%-bytes", "5%-packets+2%-bytes", "0.5%-bytes"],
)
def test_chunk_sizer_reaches_the_best_goodput_of_the_link(q, lam):
    # Outcomes drawn from the loss model itself; the reference optimum is a
    # brute-force search over every chunk length, computed here.
    rng = np.random.default_rng(12)
    sizer = ChunkSizer(largest=LARGEST)
    chosen = []
    for i in range(4000):
        n = sizer.size()
        ok = rng.random() < (1.0 - q) * math.exp(-lam * (n + READ_OVERHEAD_BYTES))
        sizer.record(n, ok)
        if i >= 3000:
            chosen.append(n)
    lengths = np.arange(MIN_CHUNK_BYTES, LARGEST + 1)
    best = _goodput(lengths, q, lam).max()
    achieved = np.mean([_goodput(n, q, lam) for n in chosen])
    # Every 8th chunk probes twice the best length, which costs a little.
    assert achieved >= 0.9 * best, (sizer.best, achieved, best)


def test_chunk_sizer_grows_back_when_the_link_clears():
    rng = np.random.default_rng(3)
    sizer = ChunkSizer(largest=LARGEST)
    for _ in range(600):
        n = sizer.size()
        sizer.record(n, rng.random() < math.exp(-0.02 * (n + READ_OVERHEAD_BYTES)))
    assert sizer.best < 100
    for _ in range(3000):
        sizer.record(sizer.size(), True)
    assert sizer.best == LARGEST


def _camera_and_images(emulator, make_images, *, shape, faults=None, seed=0, **config):
    images = make_images(16, n=2, shape=shape, seed=seed)
    emu = emulator(
        images, config=EmulatorConfig(sensor_bits=16, **config), faults=faults, rng=seed
    )
    return emu, images


def test_a_version_1_camera_gets_one_request_at_a_time(make_images, emulator):
    emu, images = _camera_and_images(
        emulator, make_images, shape=(64, 64), protocol_version=1, max_payload_bytes=1024
    )
    with SerialCamera(emu.port) as cam:
        assert cam.get_info().protocol_version == 1 and cam.window == 1
        frame = cam.grab()
        assert frame.image.tobytes() == images[0].tobytes()
        assert cam.last_transfer.window == 1 and cam.last_transfer.max_in_flight == 1
        assert cam.last_transfer.requests == math.ceil(64 * 64 * 2 / 1020)
        with pytest.raises(ProtocolError, match="no windowed read-out"):
            cam.set_windows([[10, 10]])
        with pytest.raises(ProtocolError, match="no TRIGGER"):
            cam.trigger()


def test_losses_are_found_from_the_framing_of_later_packets(make_images, emulator):
    # A long gap time: every loss that had to wait for silence would cost 0.5 s.
    faults = FaultConfig(drop_rate=0.01, corrupt_rate=0.05)
    emu, images = _camera_and_images(emulator, make_images, shape=(64, 96), faults=faults, seed=5)
    with SerialCamera(emu.port, gap_s=0.5, timeout_s=2.0) as cam:
        cam.get_info()
        t0 = time.monotonic()
        frame = cam.grab()
        elapsed = time.monotonic() - t0
    stats = cam.last_transfer
    assert frame.image.tobytes() == images[0].tobytes()
    assert stats.lost + stats.corrupt > 50
    # Damage shows in the next packet: only the last answers of a window can
    # need the gap, and the fence frames even those most of the time.
    assert stats.gap_waits <= 3 and stats.timeouts == 0
    assert elapsed < 0.5 * (stats.gap_waits + 4)


def test_the_window_keeps_several_reads_in_flight(make_images, emulator):
    emu, images = _camera_and_images(emulator, make_images, shape=(64, 64), max_payload_bytes=256)
    with SerialCamera(emu.port) as cam:
        frame = cam.grab()
        assert cam.window == 128  # what the emulator announces
    assert frame.image.tobytes() == images[0].tobytes()
    assert cam.last_transfer.requests == math.ceil(64 * 64 * 2 / 252)
    assert cam.last_transfer.retries == 0 and cam.last_transfer.chunk_bytes == 252
    assert cam.last_transfer.max_in_flight > 1


def test_at_2_percent_byte_loss_a_frame_completes_byte_identical(make_images, emulator):
    faults = FaultConfig(drop_rate=0.02, corrupt_rate=0.05, garbage_rate=0.05)
    emu, images = _camera_and_images(emulator, make_images, shape=(48, 64), faults=faults, seed=8)
    with SerialCamera(emu.port, gap_s=0.005) as cam:
        frames = [cam.grab() for _ in range(2)]
    for frame, image in zip(frames, images, strict=True):
        assert frame.image.tobytes() == image.tobytes()
    # The chunks shrank to what gets through (about 24 bytes at 2 % byte loss).
    assert MIN_CHUNK_BYTES <= cam.last_transfer.chunk_bytes <= 100
    assert cam.last_transfer.bytes_resent > 0


def test_the_budget_counts_only_failures_of_the_smallest_chunk(make_images, emulator):
    # 0.5 % byte loss: a 6 KiB chunk never survives (e^-31), a 16-byte chunk
    # fails 17 % of the time.  With a budget of 2 failures in a row, counting the
    # large chunks' failures would fail the frame at its first offset; counting
    # only the smallest chunk's, 3 failures in a row of a 16-byte chunk (0.5 %)
    # are needed, and the chunk sits near 56 bytes anyway.
    faults = FaultConfig(drop_rate=0.005)
    emu, images = _camera_and_images(emulator, make_images, shape=(48, 64), faults=faults, seed=6)
    with SerialCamera(emu.port, gap_s=0.005) as cam:
        cam.get_info()
        header = cam.capture()  # commands with the default budget
        cam.damaged_retries = 2
        data = cam.read_bytes(header)
    assert data == images[0].tobytes()
    assert cam.last_transfer.retries >= 3  # large chunks failed at offset 0 and were not counted


def test_at_10_percent_byte_loss_failure_is_reported_in_time_never_a_wrong_frame(
    make_images, emulator
):
    # docs/serial-protocol.md, "Retry budget": a 16-byte chunk survives 10 %
    # byte loss 1.8 % of the time, so an offset fails 41 times in a row within
    # about 60 attempts and the frame is reported failed within seconds.
    faults = FaultConfig(drop_rate=0.10, corrupt_rate=0.05)
    emu, _ = _camera_and_images(emulator, make_images, shape=(64, 64), faults=faults, seed=9)
    outcomes = []
    with SerialCamera(emu.port, gap_s=0.005, timeout_s=2.0) as cam:
        for _ in range(3):
            t0 = time.monotonic()
            try:
                frame = cam.grab()
            except ProtocolError as exc:
                outcomes.append(("failed", str(exc), time.monotonic() - t0))
            else:
                served = emu.emulator.served[frame.meta["frame_id"] - 1]
                outcomes.append(("ok", frame.image.tobytes() == served.tobytes(), 0.0))
    assert all(ok for kind, ok, _ in outcomes if kind == "ok"), outcomes
    failures = [o for o in outcomes if o[0] == "failed"]
    assert failures, outcomes
    for _, message, elapsed in failures:
        assert "cannot carry the frame" in message or "failed after" in message
        assert elapsed < 30.0


def test_frame_timeout_bounds_a_slow_frame(make_images, emulator):
    faults = FaultConfig(drop_rate=0.02, corrupt_rate=0.05)
    emu, _ = _camera_and_images(emulator, make_images, shape=(256, 256), faults=faults, seed=2)
    with SerialCamera(emu.port, gap_s=0.005, frame_timeout_s=0.3) as cam:
        cam.get_info()
        t0 = time.monotonic()
        with pytest.raises(ProtocolError, match=r"not complete after 0\.3 s"):
            cam.grab()
        assert time.monotonic() - t0 < 0.3 + 2 * cam.timeout_s


def test_paced_writer_is_never_faster_than_the_line_and_adds_its_latency():
    got: list[tuple[float, int]] = []
    lock = threading.Lock()

    def sink(data: bytes) -> None:
        with lock:
            got.append((time.monotonic(), len(data)))

    rate = 20_000.0  # bytes/s
    writer = PacedWriter(sink, rate_bytes_per_s=rate, latency_s=0.05)
    t0 = time.monotonic()
    for _ in range(5):
        writer.write(b"x" * 1000)
    while sum(n for _, n in got) < 5000:
        time.sleep(0.01)
    writer.close()
    first_t, first_n = got[0]
    # The first slice cannot arrive before its bytes crossed the line plus the latency.
    assert first_t - t0 >= first_n / rate + 0.05 - 1e-3
    sent = 0
    for t, n in got:
        sent += n
        # A load spike can only make it later, never earlier.
        assert t - t0 >= sent / rate + 0.05 - 1e-3
