"""Dataset generation: determinism across workers and order, resumption, verify, bad input."""

from __future__ import annotations

import errno
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from startrack.camera import Camera
from startrack.cli.main import main
from startrack.errors import ConfigError, DatasetError, FrameIOError, SchedulerError
from startrack.fileio import sha256_file
from startrack.frames import read_frame
from startrack.pipeline.dataset import (
    DatasetConfig,
    frame_plan,
    generate_dataset,
    load_attitudes,
    parse_vary,
    verify_dataset,
)
from startrack.pipeline.dataset import files as ds_files


@pytest.fixture(scope="module")
def small_camera() -> Camera:
    """256 x 256 pixels of 15 um, 12 deg field: fast frames with ~20-60 stars."""
    return Camera.from_fov(fov_deg=12.0, width_px=256, height_px=256, pitch_mm=0.015)


def _files(d: Path) -> dict[str, str]:
    return {p.name: sha256_file(p) for p in sorted(d.iterdir()) if p.name.startswith("frame_")}


def test_each_frame_has_its_own_noise_stream(tmp_path, small_camera):
    # Four frames of one scene (same attitude, same sensor) differ only by
    # their noise.  Frame 2 made alone equals frame 2 made with the others;
    # and the noise of different frames is independent.
    csv = tmp_path / "att.csv"
    csv.write_text("ra_deg,dec_deg,roll_deg\n" + "83.8,-5.4,10\n" * 4)
    table = load_attitudes(csv)
    cfg = DatasetConfig(
        n_frames=4, seed=21, camera=small_camera, attitudes=str(csv), attitude_table=table
    )
    full = generate_dataset(cfg, tmp_path / "full", progress=False).out_dir
    alone = generate_dataset(cfg, tmp_path / "alone", order=[2], progress=False).out_dir
    assert _files(alone)["frame_000002.fits"] == _files(full)["frame_000002.fits"]
    img = [read_frame(full / cfg.image_name(i)).image.astype(np.float64) for i in range(4)]
    # In d01 = I0 - I1 and d23 = I2 - I3 the scene and the fixed pattern cancel.
    a, b = (img[0] - img[1]).ravel(), (img[2] - img[3]).ravel()
    a, b = a - a.mean(), b - b.mean()
    aa, bb = a * a, b * b
    assert aa.mean() > 1.0 and bb.mean() > 1.0  # > 0.7 ADU of noise per frame
    # Independent noise: corr(d01, d23) = 0, with a standard error that allows
    # for the pixel-to-pixel spread of the variance (star pixels are noisier
    # in both differences): sqrt(sum a^2 b^2 / (sum a^2 sum b^2)).
    corr = np.sum(a * b) / math.sqrt(aa.sum() * bb.sum())
    corr_se = math.sqrt(np.sum(aa * bb) / (aa.sum() * bb.sum()))
    assert abs(corr) < 4 * corr_se, corr / corr_se
    # Equally noisy pairs: var(d01) / var(d23) = 1 within the standard error
    # of two variance estimates (from the fourth moments).
    ratio_se = math.sqrt((np.var(aa) / aa.mean() ** 2 + np.var(bb) / bb.mean() ** 2) / a.size)
    assert abs(aa.mean() / bb.mean() - 1) < 4 * ratio_se


def test_plan_is_pure_and_varies_within_bounds(small_camera):
    cfg = DatasetConfig(
        n_frames=50,
        seed=4,
        camera=small_camera,
        vary=(("f_mm", 21.0, 22.0), ("exposure_s", 0.05, 0.2)),
    )
    a, b = frame_plan(cfg, 17), frame_plan(cfg, 17)
    assert np.allclose(a.attitude.as_quat(), b.attitude.as_quat())
    f = np.array([frame_plan(cfg, i).camera.f_mm for i in range(50)])
    t = np.array([frame_plan(cfg, i).settings["exposure_s"] for i in range(50)])
    assert np.all((f >= 21.0) & (f <= 22.0)) and np.all((t >= 0.05) & (t <= 0.2))
    # 50 uniform draws: the spread is far from a constant (std of U(0,1) is 0.289).
    assert 0.2 < np.std(f) < 0.4
    # Adding --vary does not move the attitudes (independent child streams).
    plain = DatasetConfig(n_frames=50, seed=4, camera=small_camera)
    assert np.allclose(frame_plan(plain, 17).attitude.as_quat(), a.attitude.as_quat())


def test_identical_files_for_1_and_2_workers_and_any_order(tmp_path, small_camera):
    cfg = DatasetConfig(n_frames=4, seed=11, camera=small_camera, format="fits")
    r1 = generate_dataset(cfg, tmp_path / "w1", workers=1, progress=False)
    # A real LocalCluster of two worker processes.
    r2 = generate_dataset(cfg, tmp_path / "w2", workers=2, progress=False)
    generate_dataset(cfg, tmp_path / "rev", workers=1, order=[3, 1], progress=False)
    r3 = generate_dataset(cfg, tmp_path / "rev", workers=1, order=[2, 0, 1, 3], progress=False)
    assert (r1.n_rendered, r2.n_rendered, r2.workers) == (4, 4, 2)
    assert (r3.n_rendered, r3.n_skipped) == (2, 2)
    h1, h2, h3 = _files(tmp_path / "w1"), _files(tmp_path / "w2"), _files(tmp_path / "rev")
    assert len(h1) == 8
    assert h1 == h2 == h3
    for d in ("w1", "w2", "rev"):
        assert verify_dataset(tmp_path / d).ok
    m = json.loads((tmp_path / "w1" / "dataset.json").read_text())
    assert m["status"] == "complete" and m["seed"] == 11 and m["n_frames"] == 4
    assert {"numpy", "python", "startrack"} <= set(m["versions"])
    assert m["config"]["camera"]["width_px"] == 256
    # The truth sidecar round-trips through the frame reader.
    frame = read_frame(tmp_path / "w1" / "frame_000002.fits")
    assert frame.meta["dataset"]["index"] == 2
    assert np.allclose(
        frame.attitude.as_quat(), frame_plan(cfg, 2).attitude.as_quat()
    ) or np.allclose(frame.attitude.as_quat(), -frame_plan(cfg, 2).attitude.as_quat())


def test_another_seed_gives_other_pixels(tmp_path, small_camera):
    a = generate_dataset(DatasetConfig(n_frames=1, seed=1, camera=small_camera), tmp_path / "a")
    b = generate_dataset(DatasetConfig(n_frames=1, seed=2, camera=small_camera), tmp_path / "b")
    assert _files(a.out_dir)["frame_000000.fits"] != _files(b.out_dir)["frame_000000.fits"]


@pytest.mark.parametrize("fmt", ["png", "tiff", "exr"])
def test_other_formats_verify_and_read_back(tmp_path, small_camera, fmt):
    cfg = DatasetConfig(n_frames=1, seed=5, camera=small_camera, format=fmt)
    generate_dataset(cfg, tmp_path, progress=False)
    assert verify_dataset(tmp_path).ok
    frame = read_frame(tmp_path / cfg.image_name(0))
    assert frame.image.shape == (256, 256) and frame.stars is not None


def test_resume_after_kill(tmp_path, small_camera):
    cam_file = tmp_path / "cam.toml"
    small_camera.to_toml(cam_file)
    out = tmp_path / "ds"
    cmd = [
        sys.executable,
        "-m",
        "startrack",
        "dataset",
        "--frames",
        "24",
        "--out",
        str(out),
        "--camera",
        str(cam_file),
        "--seed",
        "3",
        "--format",
        "png",
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    progress = out / ".progress"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if progress.is_dir() and len(list(progress.glob("frame_*.json"))) >= 3:
            break
        if proc.poll() is not None:
            pytest.fail(f"generation ended before it could be killed: {proc.stderr.read()!r}")
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = sorted(p.stem for p in progress.glob("frame_*.json"))
    assert 3 <= len(done_before) < 24
    manifest = json.loads((out / "dataset.json").read_text())
    assert manifest["status"] == "in_progress"
    # Every file under a final name is complete: readable, with its truth.
    for image in out.glob("frame_*.png"):
        assert read_frame(image).image.shape == (256, 256)
    for side in out.glob("frame_*.json"):
        json.loads(side.read_text())
    # An interrupted dataset does not verify.
    assert not verify_dataset(out).ok
    mtimes = {n: (out / f"{n}.png").stat().st_mtime_ns for n in done_before}
    res = subprocess.run([*cmd, "--json"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["skipped"] >= len(done_before)
    assert info["rendered"] + info["skipped"] == 24
    # Finished frames were not redone.
    assert all((out / f"{n}.png").stat().st_mtime_ns == t for n, t in mtimes.items())
    assert verify_dataset(out).ok
    assert not any(p.name.endswith(".tmp") for p in out.rglob("*"))
    assert not (out / ".staging").exists() and not progress.exists()
    # The resumed dataset equals one made in a single run.
    fresh = generate_dataset(
        DatasetConfig(n_frames=24, seed=3, camera=Camera.from_toml(cam_file), format="png"),
        tmp_path / "fresh",
        order=range(0, 24, 7),
    )
    full, part = _files(out), _files(fresh.out_dir)
    assert all(full[k] == v for k, v in part.items())


def test_verify_names_the_first_bad_file(tmp_path, small_camera, capsys):
    generate_dataset(DatasetConfig(n_frames=3, seed=9, camera=small_camera), tmp_path)
    assert main(["dataset", "verify", str(tmp_path)]) == 0
    target = tmp_path / "frame_000001.fits"
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one flipped byte
    target.write_bytes(bytes(data))
    capsys.readouterr()
    assert main(["dataset", "verify", str(tmp_path)]) != 0
    err = capsys.readouterr().err
    assert "frame_000001.fits" in err and "SHA-256" in err
    (tmp_path / "frame_000002.json").unlink()
    res = verify_dataset(tmp_path)
    assert [b[0] for b in res.bad] == ["frame_000001.fits", "frame_000002.json"]
    assert res.bad[1][1] == "missing"


def test_existing_dataset_with_other_configuration(tmp_path, small_camera):
    generate_dataset(DatasetConfig(n_frames=2, seed=1, camera=small_camera), tmp_path)
    before = _files(tmp_path)
    manifest = (tmp_path / "dataset.json").read_bytes()
    with pytest.raises(DatasetError, match=r"another configuration.*seed"):
        generate_dataset(DatasetConfig(n_frames=2, seed=2, camera=small_camera), tmp_path)
    assert _files(tmp_path) == before and (tmp_path / "dataset.json").read_bytes() == manifest
    # Rerunning the same configuration is a no-op.
    again = generate_dataset(DatasetConfig(n_frames=2, seed=1, camera=small_camera), tmp_path)
    assert (again.n_rendered, again.n_skipped) == (0, 2)


def test_unreachable_scheduler_writes_nothing(tmp_path, small_camera):
    out = tmp_path / "ds"
    t0 = time.perf_counter()
    with pytest.raises(SchedulerError, match=r"tcp://127\.0\.0\.1:9"):
        generate_dataset(
            DatasetConfig(n_frames=2, camera=small_camera), out, scheduler="tcp://127.0.0.1:9"
        )
    assert time.perf_counter() - t0 < 30
    assert not any(out.iterdir())


def test_output_path_not_a_directory(tmp_path, small_camera):
    blocker = tmp_path / "file"
    blocker.write_text("keep me")
    with pytest.raises(FrameIOError, match="not a directory"):
        generate_dataset(DatasetConfig(n_frames=1, camera=small_camera), blocker)
    assert blocker.read_text() == "keep me"
    with pytest.raises(FrameIOError, match="cannot create"):
        generate_dataset(DatasetConfig(n_frames=1, camera=small_camera), blocker / "sub")


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EROFS])
def test_full_or_read_only_disk_loses_nothing(tmp_path, small_camera, monkeypatch, err):
    cfg = DatasetConfig(n_frames=3, seed=2, camera=small_camera)
    generate_dataset(cfg, tmp_path, order=[0])
    before = _files(tmp_path)
    real_replace = os.replace

    def failing_replace(src, dst):
        if "frame_000001" in str(dst) and str(dst).endswith(".json"):
            raise OSError(err, os.strerror(err))
        return real_replace(src, dst)

    monkeypatch.setattr(ds_files.os, "replace", failing_replace)
    with pytest.raises(FrameIOError, match=os.strerror(err)):
        generate_dataset(cfg, tmp_path)
    monkeypatch.undo()
    after = _files(tmp_path)
    assert all(after[k] == v for k, v in before.items())
    assert not (tmp_path / ".staging").exists() or not any((tmp_path / ".staging").iterdir())
    # Disk space back: the run completes and verifies.
    generate_dataset(cfg, tmp_path)
    assert verify_dataset(tmp_path).ok


def test_bad_vary_and_attitude_files(tmp_path, small_camera):
    with pytest.raises(ConfigError, match="NAME=LO:HI"):
        parse_vary(["f_mm"])
    with pytest.raises(ConfigError, match=r"unknown parameter.*allowed"):
        parse_vary(["focal=1:2"])
    with pytest.raises(ConfigError, match="LO <= HI"):
        DatasetConfig(n_frames=1, vary=(("f_mm", 2.0, 1.0),))
    csv = tmp_path / "att.csv"
    csv.write_text("ra_deg,dec_deg,roll_deg\n10,20,30\n200,-45,0\n")
    table = load_attitudes(csv)
    assert table == ((10.0, 20.0, 30.0), (200.0, -45.0, 0.0))
    with pytest.raises(ConfigError, match="fewer than the 3 frames"):
        DatasetConfig(n_frames=3, attitudes=str(csv), attitude_table=table)
    bad = tmp_path / "bad.csv"
    bad.write_text("ra_deg,dec_deg\n10,95\n")
    with pytest.raises(ValueError, match="dec"):
        load_attitudes(bad)
    cfg = DatasetConfig(n_frames=2, camera=small_camera, attitudes=str(csv), attitude_table=table)
    from startrack.attitude import to_radec_roll

    ra, dec, roll = to_radec_roll(frame_plan(cfg, 1).attitude)
    assert (ra, dec, roll) == pytest.approx((200.0, -45.0, 0.0), abs=1e-9)


def test_cli_dataset_with_vary_and_attitudes(tmp_path, small_camera, capsys):
    cam = tmp_path / "cam.toml"
    small_camera.to_toml(cam)
    att = tmp_path / "att.json"
    att.write_text(json.dumps([{"ra_deg": 83.8, "dec_deg": -5.4}, {"ra_deg": 10, "dec_deg": 40}]))
    out = tmp_path / "ds"
    code = main(
        [
            "dataset",
            "--frames",
            "2",
            "--out",
            str(out),
            "--format",
            "png",
            "--camera",
            str(cam),
            "--attitudes",
            str(att),
            "--vary",
            "f_mm=21:22",
            "--seed",
            "7",
            "--no-progress",
            "--json",
        ]
    )
    assert code == 0
    info = json.loads(capsys.readouterr().out)
    assert info["rendered"] == 2
    side = json.loads((out / "frame_000001.json").read_text())
    assert 21.0 <= side["camera"]["f_mm"] <= 22.0
    assert side["meta"]["dataset"]["vary"]["f_mm"] == side["camera"]["f_mm"]
    assert side["attitude"]["dec_deg"] == pytest.approx(40.0)
    assert main(["dataset", "--frames", "2", "--out", str(out / "x"), "--vary", "nope=1:2"]) == 2
