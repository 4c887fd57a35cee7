"""The serial camera over a real pty with real pyserial: fidelity, faults, errors."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
import serial

from startrack.errors import CameraDisconnected, CameraTimeout, ProtocolError
from startrack.hardware import open_source
from startrack.hardware.serial import (
    CameraEmulator,
    EmulatorConfig,
    FaultConfig,
    SerialCamera,
    SerialCameraSource,
)
from startrack.hardware.serial.protocol import Command, Decoder, Kind, Packet, encode_packet


@pytest.mark.parametrize("bits", [8, 12, 16])
def test_frames_are_byte_identical(bits, make_images, emulator):
    images = make_images(bits)
    emu = emulator(images, config=EmulatorConfig(sensor_bits=bits))
    # Small chunks so every frame takes many READs.
    with SerialCamera(emu.port, chunk_bytes=500) as cam:
        assert cam.get_info().bit_depth == bits
        assert cam.set_pixel_format(bits) == bits
        for image in images:
            frame = cam.grab()
            assert frame.image.dtype == image.dtype
            assert frame.image.tobytes() == image.tobytes()
            assert frame.meta["bits"] == bits
        assert cam.stats.retries == 0


@pytest.mark.parametrize("bits", [8, 12, 16])
def test_roi_is_byte_identical(bits, make_images, emulator):
    images = make_images(bits)
    emu = emulator(images, config=EmulatorConfig(sensor_bits=bits))
    x, y, w, h = 3, 5, 17, 11  # 187 pixels: odd, so 12-bit packing pads
    with SerialCamera(emu.port, chunk_bytes=64) as cam:
        cam.set_pixel_format(bits)
        assert cam.set_roi(x, y, w, h) == (x, y, w, h)
        frame = cam.grab()
    assert frame.image.tobytes() == images[0][y : y + h, x : x + w].tobytes()
    assert frame.meta["roi_px"] == [x, y, w, h]


def test_narrower_wire_format_keeps_the_most_significant_bits(make_images, emulator):
    images = make_images(12, n=1)
    emu = emulator(images, config=EmulatorConfig(sensor_bits=12))
    with SerialCamera(emu.port) as cam:
        cam.set_pixel_format(8)
        frame = cam.grab()
    assert np.array_equal(frame.image, (images[0] // 16).astype(np.uint8))


def test_full_size_16bit_frame(emulator):
    rng = np.random.default_rng(3)
    image = rng.integers(0, 65536, (1024, 1024)).astype(np.uint16)
    emu = emulator([image])
    with SerialCamera(emu.port) as cam:
        frame = cam.grab()
    assert frame.image.tobytes() == image.tobytes()


def _run_faulty(emulator, images, faults, *, retries, n_frames, seed):
    emu = emulator(images, config=EmulatorConfig(sensor_bits=12), faults=faults, rng=seed)
    source = SerialCameraSource(
        emu.port, count=n_frames, on_error="skip", retries=40, gap_s=0.002, rng=seed
    )
    source.camera.damaged_retries = retries  # set up patiently, then capture with this limit
    with source:
        frames = list(source)
    served = emu.emulator.served
    corrupted = sum(f.image.tobytes() != served[f.meta["frame_id"] - 1].tobytes() for f in frames)
    return frames, source.failures, corrupted, source.stats


def test_faults_recovered_through_retries_never_silently_corrupt(make_images, emulator):
    # 5% of answer packets (chunks) corrupted, 2% of transmitted bytes dropped,
    # 0.5% of received bytes dropped, and garbage before 10% of the answers.
    images = make_images(12, n=3, shape=(16, 24), seed=1)
    faults = FaultConfig(drop_rate=0.02, corrupt_rate=0.05, rx_drop_rate=0.005, garbage_rate=0.1)
    frames, failures, corrupted, stats = _run_faulty(
        emulator, images, faults, retries=40, n_frames=3, seed=2
    )
    assert corrupted == 0
    assert len(frames) + len(failures) >= 3
    assert len(frames) == 3  # with 40 retries every frame makes it
    assert stats.retries > 20 and stats.corrupt_answers + stats.truncated_answers > 10
    # Damage is noticed by CRC or a short silence, never by waiting out the timeout.
    assert stats.timeouts == 0


def test_retry_limit_reports_failures_instead_of_bad_frames(make_images, emulator):
    images = make_images(12, n=3, shape=(16, 24), seed=4)
    faults = FaultConfig(drop_rate=0.02, corrupt_rate=0.05)
    _frames, failures, corrupted, _ = _run_faulty(
        emulator, images, faults, retries=1, n_frames=4, seed=5
    )
    assert corrupted == 0
    assert failures, "with one retry per chunk some frames must fail"
    assert all("attempt" in msg or "failed" in msg for msg in failures)


def test_garbage_on_both_directions_does_not_desynchronise(make_images, emulator):
    images = make_images(16, n=2, shape=(20, 20))
    emu = emulator(images, faults=FaultConfig(garbage_rate=1.0), rng=1)
    rng = np.random.default_rng(2)
    with SerialCamera(emu.port, gap_s=0.005) as cam:
        for i in range(4):
            # Noise from the host side between packets too.
            cam._serial.write(rng.integers(0, 256, 30, dtype=np.uint8).tobytes())
            frame = cam.grab()
            assert frame.image.tobytes() == images[i % 2].tobytes()
        assert cam.stats.garbage_bytes > 0


def test_timeout_names_the_port():
    master, slave = os.openpty()  # a line where nobody answers
    try:
        name = os.ttyname(slave)
        with SerialCamera(name, timeout_s=0.05, retries=1) as cam:
            t0 = time.monotonic()
            with pytest.raises(CameraTimeout, match=f"{name}: no answer to GET_INFO"):
                cam.get_info()
            assert time.monotonic() - t0 < 1.0
    finally:
        os.close(master)
        os.close(slave)


def test_a_line_of_endless_garbage_fails_in_bounded_time():
    # A wrong baud rate: bytes keep coming, none of them a packet.
    master, slave = os.openpty()
    stop = threading.Event()

    def noise():
        rng = np.random.default_rng(0)
        while not stop.is_set():
            os.write(master, rng.integers(0, 256, 64, dtype=np.uint8).tobytes())
            time.sleep(0.001)

    thread = threading.Thread(target=noise, daemon=True)
    thread.start()
    try:
        with SerialCamera(os.ttyname(slave), timeout_s=0.1, damaged_retries=3) as cam:
            t0 = time.monotonic()
            with pytest.raises(ProtocolError, match="4 damaged answers"):
                cam.get_info()
            # (damaged_retries + 1) attempts of at most timeout_s + wire time each.
            assert time.monotonic() - t0 < 4 * (0.1 + 0.05) + 1.0
    finally:
        stop.set()
        thread.join()
        os.close(master)
        os.close(slave)


def test_slow_camera_times_out_then_answers_with_more_patience(make_images, emulator):
    emu = emulator(make_images(8, n=1), faults=FaultConfig(delay_ms=150))
    with (
        SerialCamera(emu.port, timeout_s=0.03, retries=0) as cam,
        pytest.raises(CameraTimeout, match="PING"),
    ):
        cam.ping()
    with SerialCamera(emu.port, timeout_s=1.0) as cam:
        assert cam.ping() >= 0.15


def test_absent_device_is_a_clean_disconnect_error():
    with pytest.raises(CameraDisconnected, match="cannot open serial port '/dev/ttyNOPE9'"):
        SerialCamera("/dev/ttyNOPE9")
    with pytest.raises(CameraDisconnected, match="ttyNOPE9"):
        open_source("serial:/dev/ttyNOPE9?baud=115200")


def test_disconnect_raises_then_the_source_reconnects_and_goes_on(make_images, emulator, tmp_path):
    images = make_images(16, n=5, shape=(8, 8))
    link = tmp_path / "ttyCAM0"
    emu = emulator(images, faults=FaultConfig(disconnect_after=2), link=link)
    source = SerialCameraSource(str(link), reconnects=0, reconnect_wait_s=2.0)
    with source:
        it = iter(source)
        got = [next(it), next(it)]
        with pytest.raises(CameraDisconnected, match=f"{link}: camera disconnected"):
            next(it)
        source.reconnect()
        got += source.take(2)
    assert [f.meta["frame_id"] for f in got] == [1, 2, 3, 4]
    for f, image in zip(got, images, strict=False):
        assert f.image.tobytes() == image.tobytes()
    assert emu.stats.hangups == 1


def test_source_reconnects_by_itself(make_images, emulator, tmp_path):
    images = make_images(16, n=3, shape=(8, 8))
    link = tmp_path / "ttyCAM1"
    emulator(images, faults=FaultConfig(disconnect_after=1), link=link)
    with open_source(f"serial:{link}?count=4&reconnects=5&reconnect_wait_s=2") as source:
        frames = list(source)
        assert source.stats.reconnects == 3
    assert [f.meta["frame_id"] for f in frames] == [1, 2, 3, 4]


def test_source_spec_options_reach_the_camera(make_images, emulator):
    images = make_images(12, n=2)
    emu = emulator(images, config=EmulatorConfig(sensor_bits=12))
    spec = f"serial:{emu.port}?baud=921600&bits=12&roi=2,3,10,4&count=2&exposure_s=0.05"
    with open_source(spec) as source:
        frames = list(source)
    assert len(frames) == 2
    assert frames[1].image.tobytes() == images[1][3:7, 2:12].tobytes()
    assert frames[0].meta["port"] == emu.port


def test_camera_refusals_are_protocol_errors(make_images, emulator):
    emu = emulator(make_images(8, n=1))
    with SerialCamera(emu.port) as cam:
        with pytest.raises(ProtocolError, match="SET_ROI: BAD_ARGUMENT"):
            cam.set_roi(60, 0, 10, 10)
        with pytest.raises(ProtocolError, match="NO_FRAME"):
            cam.get_centroids()


def test_repeated_request_is_answered_from_cache_not_executed_twice(make_images):
    from startrack.hardware import ArraySource

    emu = CameraEmulator(ArraySource(make_images(8, n=3)))
    capture = Packet(int(Kind.REQUEST), int(Command.CAPTURE), 10, b"")
    first = emu.respond(capture)
    assert emu.respond(capture) == first  # a retry: same seq, same bytes
    assert emu.frame_id == 1
    emu.respond(Packet(int(Kind.REQUEST), int(Command.CAPTURE), 11, b""))
    assert emu.frame_id == 2


def test_on_board_centroids(emulator):
    yy, xx = np.mgrid[0:40, 0:50]
    truth = [(12.3, 20.6, 3000.0), (35.8, 9.1, 1500.0)]
    image = np.full((40, 50), 100.0)
    for x0, y0, amp in truth:
        image += amp * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * 1.2**2))
    emu = emulator([np.rint(image).astype(np.uint16)])
    # Patient: the first call may import the centroid stage inside the emulator.
    with SerialCamera(emu.port, timeout_s=20.0) as cam:
        cam.grab()
        table = cam.get_centroids()
    assert len(table) == 2, table
    for (x0, y0, _), row in zip(truth, table, strict=True):  # brightest first
        # Rounding to integer ADU limits the centroid to ~0.01 px here.
        assert abs(row["x_px"] - x0) < 0.05 and abs(row["y_px"] - y0) < 0.05


def test_loop_url_carries_packets_through_pyserial():
    # pyserial's loop:// hands back what is written: the link layer end to end.
    port = serial.serial_for_url("loop://", timeout=0.05)
    rng = np.random.default_rng(8)
    sent = []
    for i in range(20):
        payload = rng.integers(0, 256, 100 + i, dtype=np.uint8).tobytes()
        sent.append(Packet(int(Kind.ACK), int(Command.READ), i, payload))
        port.write(rng.integers(0, 256, 5, dtype=np.uint8).tobytes())  # line noise
        port.write(encode_packet(Kind.ACK, Command.READ, i, payload))
    decoder = Decoder()
    got = []
    while data := port.read(4096):
        got += decoder.feed(data)
    port.close()
    assert got == sent


def test_loop_url_without_a_camera_says_so():
    with (
        SerialCamera("loop://", timeout_s=0.05, retries=0) as cam,
        pytest.raises(ProtocolError, match="echoes requests back"),
    ):
        cam.get_info()


def test_emulator_thread_stops_cleanly(make_images):
    from startrack.hardware import ArraySource
    from startrack.hardware.serial import PtyEmulator

    before = threading.active_count()
    with PtyEmulator(ArraySource(make_images(8, n=1))) as emu, SerialCamera(emu.port) as cam:
        cam.ping()
    assert threading.active_count() == before


@pytest.mark.slow
@pytest.mark.parametrize("bits", [8, 12, 16])
def test_fault_study_many_frames(bits, make_images, emulator):
    """30 frames per format through 5 % corrupted chunks and 2 % dropped bytes."""
    images = make_images(bits, n=30, shape=(24, 32), seed=bits)
    faults = FaultConfig(drop_rate=0.02, corrupt_rate=0.05, rx_drop_rate=0.005, garbage_rate=0.05)
    emu = emulator(images, config=EmulatorConfig(sensor_bits=bits), faults=faults, rng=bits)
    source = SerialCameraSource(
        emu.port, count=30, on_error="skip", retries=40, gap_s=0.002, rng=bits
    )
    source.camera.set_pixel_format(bits)
    with source:
        frames = list(source)
    served = emu.emulator.served
    assert all(f.image.tobytes() == served[f.meta["frame_id"] - 1].tobytes() for f in frames)
    assert len(frames) + len(source.failures) == 30
    assert len(frames) >= 28
