"""``startrack hardware emulate | info | capture``: outputs, errors, nothing half-written."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from startrack.cli.main import main
from startrack.frames import Frame, read_frame, write_frame
from startrack.hardware.serial import EmulatorConfig, FaultConfig, SerialCamera


def _one_line_error(capsys, needle):
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("startrack: error: "), err
    assert needle in lines[0], err
    return lines[0]


def test_info_and_capture_on_an_absent_device(capsys, tmp_path):
    assert main(["hardware", "info", "--port", "/dev/ttyNOPE7"]) == 2
    _one_line_error(capsys, "cannot open serial port '/dev/ttyNOPE7'")
    out = tmp_path / "never"
    assert (
        main(["hardware", "capture", "--port", "/dev/ttyNOPE7", "--count", "1", "--out", str(out)])
        == 2
    )
    _one_line_error(capsys, "/dev/ttyNOPE7")
    assert not out.exists()


def test_info_json(capsys, make_images, emulator):
    emu = emulator(make_images(12, n=1), config=EmulatorConfig(sensor_bits=12))
    assert main(["hardware", "info", "--port", emu.port, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["sensor_width_px"] == 64 and info["sensor_height_px"] == 48
    assert info["bit_depth"] == 12 and info["pixel_formats"] == [8, 12, 16]
    assert info["ping_ms"] > 0


def test_capture_writes_fits_with_metadata(capsys, make_images, emulator, tmp_path):
    images = make_images(12, n=2)
    emu = emulator(images, config=EmulatorConfig(sensor_bits=12))
    out = tmp_path / "caps"
    args = ["hardware", "capture", "--port", emu.port, "--count", "2", "--out", str(out)]
    assert main([*args, "--bits", "12", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["files"] == ["frame_000000.fits", "frame_000001.fits"]
    for name, image in zip(summary["files"], images, strict=True):
        frame = read_frame(out / name)
        assert frame.image.tobytes() == image.tobytes()
        assert frame.timestamp is not None and frame.meta["port"] == emu.port
        assert frame.meta["bits"] == 12 and frame.meta["frame_id"] >= 1
    from astropy.io import fits

    header = fits.getheader(out / "frame_000000.fits")
    assert "DATE-OBS" in header
    assert json.loads((out / "capture.json").read_text())["count"] == 2


def test_capture_reports_link_statistics_per_frame_and_in_total(
    capsys, make_images, emulator, tmp_path
):
    images = make_images(16, n=2, shape=(40, 50))
    emu = emulator(images, faults=FaultConfig(corrupt_rate=0.3), rng=4)
    out = tmp_path / "caps"
    args = ["hardware", "capture", "--port", emu.port, "--count", "2", "--out", str(out)]
    assert main([*args, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == json.loads((out / "capture.json").read_text())
    link = summary["link"]
    # The keys docs/hardware.md promises (outside scripts read them).
    promised = {
        "requests", "retries", "bytes_resent", "bytes_received", "bytes_sent", "image_bytes",
        "transfer_s", "effective_bytes_per_s", "fraction_of_baud", "timeouts", "lost_answers",
        "corrupt_answers", "truncated_answers", "naks", "garbage_bytes", "failed_frames",
        "stale_packets", "frames", "reconnects",
    }  # fmt: skip
    assert promised <= set(link)
    assert link["image_bytes"] == 2 * 40 * 50 * 2
    assert [f["frame_id"] for f in summary["frames"]] == [1, 2]
    per_frame = [f["link"] for f in summary["frames"]]
    assert sum(f["image_bytes"] for f in per_frame) == link["image_bytes"]
    assert sum(f["retries"] for f in per_frame) <= link["retries"]
    assert link["effective_bytes_per_s"] == pytest.approx(link["image_bytes"] / link["transfer_s"])


def _emulate(tmp_path, *extra):
    image = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64)
    write_frame(Frame(image=image, exposure_s=0.1), tmp_path / "a.npz")
    cmd = [sys.executable, "-m", "startrack", "hardware", "emulate", "--pty"]
    cmd += ["--source", f"dir:{tmp_path}", "--bits", "16", *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, proc.stdout.readline().strip(), image


def test_emulate_baud_paces_the_pty_like_a_real_line(tmp_path, capsys):
    baud = 57600  # 5760 bytes/s: the 6144-byte image alone needs 1.07 s
    proc, port, image = _emulate(tmp_path, "--baud", str(baud))
    try:
        out = tmp_path / "caps"
        args = ["hardware", "capture", "--port", port, "--count", "1", "--out", str(out)]
        assert main([*args, "--baud", str(baud), "--json"]) == 0
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
    summary = json.loads(capsys.readouterr().out)
    link = summary["frames"][0]["link"]
    # Never faster than the line (load can only make it slower).
    assert link["elapsed_s"] >= image.nbytes * 10 / baud
    assert summary["link"]["fraction_of_baud"] <= 1.0
    assert read_frame(out / summary["files"][0]).image.tobytes() == image.tobytes()


def test_emulate_protocol_version_1_and_info_shows_the_version_2_fields(tmp_path, capsys):
    for version, in_flight, capabilities in ((1, 1, ["centroids"]), (2, 128, None)):
        proc, port, _ = _emulate(tmp_path, "--protocol-version", str(version))
        try:
            assert main(["hardware", "info", "--port", port, "--json"]) == 0
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=10)
        info = json.loads(capsys.readouterr().out)
        assert info["protocol_version"] == version
        assert info["max_requests_in_flight"] == in_flight
        assert info["capabilities"] == (capabilities or ["trigger", "windows", "centroids"])


def test_capture_disconnect_leaves_only_complete_frames(capsys, make_images, emulator, tmp_path):
    images = make_images(16, n=3)
    emu = emulator(images, faults=FaultConfig(disconnect_after=1))
    out = tmp_path / "caps"
    port = emu.port  # the emulator offers a new pty after hanging up
    code = main(["hardware", "capture", "--port", port, "--count", "3", "--out", str(out)])
    assert code == 2
    line = _one_line_error(capsys, f"{port}: camera disconnected")
    assert "after 1 of 3 frames" in line
    names = sorted(p.name for p in out.iterdir())
    assert names == ["frame_000000.fits", "frame_000000.json"]  # no tmp, no partial file
    assert read_frame(out / "frame_000000.fits").image.tobytes() == images[0].tobytes()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["hardware", "emulate", "--pty", "--drop-rate", "2"], "probability"),
        (["hardware", "emulate", "--pty", "--baud", "0"], "must be >= 1"),
        (["hardware", "emulate", "--pty", "--protocol-version", "3"], "invalid choice"),
        (
            ["hardware", "capture", "--port", "x", "--count", "1", "--out", "o", "--window", "0"],
            ">= 1",
        ),
    ],
)
def test_bad_flags_are_exit_2(capsys, argv, needle):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert needle in capsys.readouterr().err


def test_emulate_subprocess_prints_its_pty(tmp_path):
    image = np.arange(30 * 40, dtype=np.uint16).reshape(30, 40) % 4096
    write_frame(Frame(image=image, exposure_s=0.2), tmp_path / "a.tiff")
    cmd = [
        sys.executable,
        "-m",
        "startrack",
        "hardware",
        "emulate",
        "--pty",
        "--source",
        f"dir:{tmp_path}",
        "--bits",
        "12",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = proc.stdout.readline().strip()
        assert Path(port).exists(), proc.stderr.read()
        with SerialCamera(port) as cam:
            assert cam.get_info().bit_depth == 12
            frame = cam.grab()
        assert np.array_equal(frame.image, image)
        assert frame.exposure_s == pytest.approx(0.2)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    assert "served 1 frames" in proc.stderr.read()


@pytest.mark.slow
def test_capture_of_two_16bit_frames_through_faults_is_byte_identical(tmp_path):
    # Issue 17: 5 % of answers corrupted and 2 % of bytes dropped, an unpaced
    # pty, `capture --count 2` of 16-bit 1024 x 1024 frames (several minutes).
    rng = np.random.default_rng(7)
    served = [rng.integers(0, 65536, (1024, 1024)).astype(np.uint16) for _ in range(2)]
    (tmp_path / "src").mkdir()
    for i, image in enumerate(served):
        write_frame(Frame(image=image, exposure_s=0.1), tmp_path / "src" / f"f{i}.npz")
    emulate = [sys.executable, "-m", "startrack", "hardware", "emulate", "--pty"]
    emulate += ["--source", f"dir:{tmp_path / 'src'}", "--bits", "16", "--seed", "1"]
    emulate += ["--corrupt-rate", "0.05", "--drop-rate", "0.02"]
    proc = subprocess.Popen(emulate, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        port = proc.stdout.readline().strip()
        capture = [sys.executable, "-m", "startrack", "hardware", "capture", "--port", port]
        capture += ["--count", "2", "--out", str(tmp_path / "caps"), "--json"]
        run = subprocess.run(capture, capture_output=True, text=True, timeout=3600, check=False)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    for name, image in zip(summary["files"], served, strict=True):
        assert read_frame(tmp_path / "caps" / name).image.tobytes() == image.tobytes()
    assert summary["link"]["retries"] > 0 and summary["link"]["bytes_resent"] > 0
