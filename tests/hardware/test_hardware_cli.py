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


def test_bad_flags_are_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["hardware", "emulate", "--pty", "--drop-rate", "2"])
    assert exc.value.code == 2
    assert "probability" in capsys.readouterr().err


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
