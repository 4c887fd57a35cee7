"""End-to-end runs: sim and dir sources, truth comparison, calibration, report files."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
from PIL import Image

from startrack.camera import Camera
from startrack.cli.main import main
from startrack.errors import ConfigError
from startrack.pipeline.dataset import DatasetConfig, generate_dataset
from startrack.pipeline.report import magnitude_bins, write_report
from startrack.pipeline.run import RunConfig, run_pipeline

PLOTS = (
    "frame_identified.png",
    "attitude_error_hist.png",
    "calibration_convergence.png",
    "centroid_error_vs_mag.png",
)


@pytest.fixture(scope="module")
def calibrated_run():
    """Four seed-sensor frames identified with a camera whose f is 0.2 % long, then batch."""
    truth = Camera.seed_default()
    start = truth.replace(f_mm=truth.f_mm * 1.002, x0_mm=0.06, y0_mm=0.06)
    cfg = RunConfig(n_frames=4, camera=start, sim_camera=truth, calibrate="batch", seed=7)
    return run_pipeline(cfg, progress=False)


def test_run_identifies_and_compares_with_truth(calibrated_run):
    r = calibrated_run
    s = r.summary()
    assert s["frames"] == 4 and s["identified"] == 4 and s["wrong_stars"] == 0
    for f in r.frames:
        assert f.n_wrong == 0
        # The start camera's principal point is (15, 15) um off: a boresight
        # shift of ~ 21 um / 43 mm = 100"; identification is still right.
        assert f.cross_err_arcsec < 300.0
        assert set(f.timings_ms) == {"source", "centroid", "identify"}
        assert all(v > 0 for v in f.timings_ms.values())
    # Centroid errors are measured against the renderer's truth: a few tenths
    # of a pixel at most for the faint stars, and they grow with magnitude.
    bins = magnitude_bins(
        np.concatenate([f.centroid_mag for f in r.frames]),
        np.concatenate([f.centroid_dx_px for f in r.frames]),
        np.concatenate([f.centroid_dy_px for f in r.frames]),
        np.concatenate([f.centroid_sigma_px for f in r.frames]),
    )
    bright = [b for b in bins if b["mag_hi"] <= 5 and b["n"] >= 5]
    faint = [b for b in bins if b["mag_lo"] >= 7 and b["n"] >= 20]
    assert bright and faint
    assert max(b["rms_x_px"] for b in bright) < min(b["rms_x_px"] for b in faint) < 0.5


def test_calibration_moves_toward_truth(calibrated_run):
    c = calibrated_run.calibration_summary("batch")
    # Start: f 0.087 mm long, principal point (1, 1) px off.  ~100 stars in
    # 4 frames give sigma(f) ~ 3e-4 mm and sigma(x0, y0) ~ 0.2 px (CRB scale).
    assert abs(c["f_err_mm"]) < 0.01
    assert abs(c["x0_err_px"]) < 1.0 and abs(c["y0_err_px"]) < 1.0
    assert c["sigma"]["f_mm"] < 0.005
    # Re-identified with the calibrated camera, the boresight error drops.
    after = c["cross_err_arcsec_median_after"]
    before = calibrated_run.summary()["cross_err_arcsec_median"]
    assert after < before


def test_report_files(tmp_path, calibrated_run):
    report = write_report(calibrated_run, tmp_path)
    names = {p.name for p in report.files}
    assert {"report.md", "report.json", *PLOTS} <= names
    for name in PLOTS:
        with Image.open(tmp_path / name) as im:
            assert im.format == "PNG" and im.size[0] > 300
    data = json.loads((tmp_path / "report.json").read_text())
    assert data["summary"]["identified"] == 4
    assert len(data["frames"]) == 4
    assert data["calibration"]["batch"]["frames_used"] == 4
    md = (tmp_path / "report.md").read_text()
    assert "![calibration convergence](calibration_convergence.png)" in md


def test_dir_source_sees_the_dataset_frames(tmp_path):
    # `run --source sim --seed S` and `dataset --seed S` make the same frames,
    # so reading the dataset back gives the same identifications.
    truth = Camera.seed_default()
    generate_dataset(DatasetConfig(n_frames=2, seed=5, camera=truth), tmp_path / "ds")
    sim = run_pipeline(RunConfig(n_frames=2, seed=5), progress=False)
    rec = run_pipeline(RunConfig(source=f"dir:{tmp_path / 'ds'}", n_frames=2), progress=False)
    assert len(rec.frames) == 2
    for a, b in zip(sim.frames, rec.frames, strict=True):
        assert b.status == a.status == "identified"
        assert b.n_stars == a.n_stars and b.n_wrong == 0
        assert (b.ra_deg, b.dec_deg, b.roll_deg) == pytest.approx(
            (a.ra_deg, a.dec_deg, a.roll_deg), abs=1e-9
        )


def test_bad_source_specs(tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"unknown source spec.*allowed"):
        run_pipeline(RunConfig(source="camera:/dev/x", n_frames=1))
    with pytest.raises(ConfigError, match="unknown calibration method"):
        RunConfig(calibrate="magic")
    assert main(["run", "--source", "ftp://x", "--frames", "1", "--out", str(tmp_path)]) == 2
    assert "unknown source spec" in capsys.readouterr().err
    assert (
        main(["run", "--frames", "1", "--out", str(tmp_path), "--scheduler", "tcp://127.0.0.1:9"])
        == 2
    )
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err


def test_cli_run_writes_report(tmp_path, capsys):
    code = main(
        ["run", "--frames", "2", "--seed", "3", "--out", str(tmp_path), "--no-progress", "--json"]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["summary"]["frames"] == 2 and out["summary"]["identified"] == 2
    assert (tmp_path / "report.md").is_file() and (tmp_path / "frame_identified.png").is_file()


def test_serial_source_through_the_emulator():
    # Frames served by the camera emulator over a real pseudo-terminal give
    # the same identifications as the same pixels processed in memory.
    from startrack.attitude import from_radec_roll
    from startrack.frames import Frame
    from startrack.hardware.serial.emulator import PtyEmulator
    from startrack.hardware.source import ArraySource
    from startrack.pipeline import stage_calls
    from startrack.pipeline.run import process_frame

    cam = Camera.seed_default()
    frames = [
        stage_calls.render_frame(cam, from_radec_roll(ra, dec, 0.0), rng=np.random.default_rng(k))
        for k, (ra, dec) in enumerate(((83.8, -5.4), (201.3, -11.2)))
    ]
    with PtyEmulator(ArraySource([f.image for f in frames])) as emu:
        run = run_pipeline(
            RunConfig(source=f"serial:{emu.port}", n_frames=2, camera=cam), progress=False
        )
    assert len(run.frames) == 2
    for got, frame in zip(run.frames, frames, strict=True):
        # The camera sends pixels only (no gain, no truth): compare like with like.
        ref = process_frame(Frame(image=frame.image), cam, index=0, name="mem")
        assert got.status == ref.status == "identified"
        assert got.n_stars == ref.n_stars
        assert (got.ra_deg, got.dec_deg, got.roll_deg) == pytest.approx(
            (ref.ra_deg, ref.dec_deg, ref.roll_deg), abs=1e-9
        )


def test_report_leaves_the_callers_matplotlib_backend_alone(tmp_path):
    # A library must not switch the user's backend (matplotlib.use) or open
    # pyplot figures: the plots are drawn by the Agg canvas of bare Figures.
    import subprocess
    import sys

    code = (
        "import matplotlib, sys; matplotlib.use('svg')\n"
        "from startrack.pipeline import RunConfig, run_pipeline\n"
        "from startrack.pipeline.report import write_report\n"
        "r = run_pipeline(RunConfig(n_frames=1, seed=2), progress=False)\n"
        f"rep = write_report(r, {str(tmp_path)!r})\n"
        "assert matplotlib.get_backend() == 'svg', matplotlib.get_backend()\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
        "print(len([p for p in rep.files if p.suffix == '.png']))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert int(res.stdout.split()[-1]) >= 3
    with Image.open(tmp_path / "frame_identified.png") as im:
        assert im.format == "PNG"


def test_magnitude_bins_pull_is_one_for_honest_sigmas():
    # Errors drawn with the sigma they report: the pull's RMS over 2n values
    # has a standard error of about 1 / sqrt(4 n), and per-axis RMS is sigma.
    rng = np.random.default_rng(7)
    n = 4000
    mag = rng.uniform(3.0, 7.0, n)
    sigma = 0.01 * 10 ** (0.2 * (mag - 3.0))
    dx, dy = rng.normal(0.0, sigma), rng.normal(0.0, sigma)
    sigma_with_failure = sigma.copy()
    sigma_with_failure[0] = np.nan
    bins = magnitude_bins(mag, dx, dy, sigma_with_failure)
    assert [b["mag_lo"] for b in bins] == [3.0, 4.0, 5.0, 6.0]
    assert sum(b["n"] for b in bins) == n - 1
    for b in bins:
        assert abs(b["pull_std"] - 1.0) < 4.0 / np.sqrt(4 * b["n"])
        sel = (mag >= b["mag_lo"]) & (mag < b["mag_hi"])
        expected = np.sqrt(np.mean(sigma[sel] ** 2))
        assert abs(b["rms_x_px"] / expected - 1.0) < 4.0 / np.sqrt(2 * b["n"])
    # A sigma three times too small shows as a pull of three.
    assert abs(magnitude_bins(mag, dx, dy, sigma / 3)[0]["pull_std"] - 3.0) < 0.2


def test_a_batch_task_gives_each_frames_own_result():
    """A worker task of several simulated frames (``process_simulated_frames``) gives,
    frame by frame, the result of rendering and processing that frame alone: the
    same stars, matches and attitude errors (frames are independent by their
    seeds), the kept frame's pixels only for ``keep_frame``; batches stay small
    enough to balance the workers, in few tasks."""
    from startrack.pipeline.run.driver import simulated_source
    from startrack.pipeline.run.frame import process_simulated_frame
    from startrack.pipeline.run.workers import (
        MAX_BATCH_FRAMES,
        batch_bounds,
        process_simulated_frames,
    )

    cfg = RunConfig(n_frames=6, seed=41, sim_camera=Camera.seed_default())
    source = simulated_source(cfg)
    batch = process_simulated_frames(source, range(3, 6), None, keep_frame=4)
    assert [r.index for r in batch] == [3, 4, 5]
    for res in batch:
        alone = process_simulated_frame(source, res.index, None, keep_image=res.index == 4)
        assert (res.status, res.n_stars, res.n_matches, res.n_wrong) == (
            alone.status,
            alone.n_stars,
            alone.n_matches,
            alone.n_wrong,
        )
        assert res.cross_err_arcsec == alone.cross_err_arcsec
        np.testing.assert_array_equal(res.centroid_dx_px, alone.centroid_dx_px)
        assert (res.image is not None) == (res.index == 4)
    np.testing.assert_array_equal(batch[1].image, source.frame(4).image)
    for first, n, workers in ((0, 120, 2), (5, 20, 2), (0, 3, 2), (7, 1000, 3)):
        bounds = batch_bounds(first, n, workers)
        sizes = [hi - lo for lo, hi in bounds]
        # Contiguous, every frame once, at most MAX_BATCH_FRAMES a task, never growing,
        # the last task of each worker a single frame (nobody idles through a batch).
        assert bounds[0][0] == first and bounds[-1][1] == first + n
        assert all(a[1] == b[0] for a, b in itertools.pairwise(bounds))
        assert max(sizes) <= MAX_BATCH_FRAMES and sizes == sorted(sizes, reverse=True)
        assert sizes[-workers:] == [1] * min(workers, len(sizes))
        # Few tasks (each costs ~10 ms of CPU on the cores the workers share):
        # full batches, then batches halving round by round, one per worker a
        # round (factoring), from the last 2 x workers x MAX_BATCH_FRAMES frames.
        tail = min(n, 2 * workers * MAX_BATCH_FRAMES)
        rounds = math.ceil(math.log2(max(1.0, tail / workers))) + 1
        assert len(bounds) <= -(-(n - tail) // MAX_BATCH_FRAMES) + workers * rounds
