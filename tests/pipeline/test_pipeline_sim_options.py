"""Every documented ``sim`` option works through ``startrack run`` and ``startrack dataset``.

``docs/hardware.md`` documents the options of ``sim?...`` specs; the run takes
them in ``--source`` and a dataset in ``--set NAME=VALUE`` (``count`` and
``seed`` are ``--frames`` and ``--seed`` there).  Each option is checked by
its effect: the boresight the frames are *identified* at (an independent
measurement of what was rendered), the time stamps, the pixels.

Identification accuracy on the seed sensor (measured over 12 random frames):
0.42 arcsec RMS cross-boresight, 2.8 arcsec RMS roll.  The tolerances below
are 4-5 sigma of those (differences of two frames: sqrt(2) times more).
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from startrack.attitude import boresight_icrs, from_radec_roll
from startrack.camera import Camera
from startrack.catalog import vectors_to_radec
from startrack.cli.main import main
from startrack.pipeline import RunConfig, run_pipeline, simulated_source

CROSS_TOL_ARCSEC = 2.0  # ~5 sigma of one frame's cross-boresight error
ROLL_TOL_ARCSEC = 12.0  # ~4 sigma of one frame's roll error
STEP_TOL_ARCSEC = 16.0  # ~4 sigma of the roll difference of two frames


def _run(spec: str, n: int = 2, **kw):
    return run_pipeline(RunConfig(source=spec, n_frames=n, **kw), progress=False)


def _identified(frame) -> object:
    assert frame.identified, frame.message
    return from_radec_roll(frame.ra_deg, frame.dec_deg, frame.roll_deg)


def _angle_arcsec(a, b) -> float:
    return float(np.degrees((a * b.inv()).magnitude()) * 3600.0)


def _step_check(attitudes, rate_deg_per_s, interval_s):
    """Consecutive attitudes differ by Rot(-w dt) (docs/hardware.md, the renderer's convention)."""
    w = np.radians(np.asarray(rate_deg_per_s, float))
    from scipy.spatial.transform import Rotation

    expected = Rotation.from_rotvec(-w * interval_s)
    for a, b in itertools.pairwise(attitudes):
        assert _angle_arcsec(b * a.inv(), expected) < STEP_TOL_ARCSEC


# ---------------------------------------------------------------------- run
def test_run_slew_from_the_command_line(tmp_path, capsys):
    # The command of issue 12, as written.
    out = tmp_path / "run"
    argv = ["run", "--source", "sim?profile=slew&rate_deg_per_s=0,0,0.5", "--frames", "5"]
    assert main([*argv, "--out", str(out), "--no-progress", "--json"]) == 0
    capsys.readouterr()
    frames = json.loads((out / "report.json").read_text())["frames"]
    assert len(frames) == 5 and all(f["status"] == "identified" for f in frames)
    atts = [from_radec_roll(f["ra_deg"], f["dec_deg"], f["roll_deg"]) for f in frames]
    # 0.5 deg/s about the boresight, 1 s apart: roll advances 0.5 deg a frame.
    _step_check(atts, (0.0, 0.0, 0.5), 1.0)
    # The slew starts at the documented default attitude (Orion's belt).
    ra, dec = vectors_to_radec(boresight_icrs(atts[0]))
    start = from_radec_roll(83.8, -1.2, 0.0)
    assert _angle_arcsec(atts[0], start) < ROLL_TOL_ARCSEC
    assert (np.degrees(ra), np.degrees(dec)) == pytest.approx((83.8, -1.2), abs=1e-3)


def test_run_slew_rate_axis_and_interval():
    rate = (0.1, -0.2, 0.3)
    run = _run(f"sim?rate_deg_per_s={','.join(map(str, rate))}&interval_s=2", n=3)
    _step_check([_identified(f) for f in run.frames], rate, 2.0)


def test_run_fixed_attitude_options():
    run = _run("sim?ra_deg=10&dec_deg=-30&roll_deg=15", n=1)
    got = _identified(run.frames[0])
    ra, dec = vectors_to_radec(boresight_icrs(got))
    cross = np.arccos(
        np.clip(boresight_icrs(got) @ boresight_icrs(from_radec_roll(10, -30, 0)), -1, 1)
    )
    assert np.degrees(cross) * 3600 < CROSS_TOL_ARCSEC
    assert (np.degrees(ra), np.degrees(dec)) == pytest.approx((10.0, -30.0), abs=1e-3)
    assert _angle_arcsec(got, from_radec_roll(10.0, -30.0, 15.0)) < ROLL_TOL_ARCSEC
    # ra_deg alone: the documented defaults for the rest (dec -1.2, roll 0).
    alone = _identified(_run("sim?ra_deg=10", n=1).frames[0])
    assert _angle_arcsec(alone, from_radec_roll(10.0, -1.2, 0.0)) < ROLL_TOL_ARCSEC


def test_run_attitude_file(tmp_path):
    rows = [(201.3, -11.2, 40.0), (10.7, 41.3, -70.0)]
    path = tmp_path / "att.csv"
    path.write_text("ra_deg,dec_deg,roll_deg\n" + "".join(f"{a},{b},{c}\n" for a, b, c in rows))
    run = _run(f"sim?attitudes={path}", n=2)
    for frame, row in zip(run.frames, rows, strict=True):
        assert _angle_arcsec(_identified(frame), from_radec_roll(*row)) < ROLL_TOL_ARCSEC


def test_run_random_profile_seed_and_count():
    a = _run("sim?profile=random&seed=7&count=2", n=5)
    # count caps the frames; profile=random gives a new attitude per frame.
    assert len(a.frames) == 2
    atts = [_identified(f) for f in a.frames]
    assert _angle_arcsec(atts[0], atts[1]) > 3600.0
    # seed= in the spec is the run's seed; another seed is another sky.
    b = _run("sim", n=2, seed=7)
    for fa, fb in zip(a.frames, b.frames, strict=True):
        assert (fa.ra_deg, fa.dec_deg, fa.n_stars) == (fb.ra_deg, fb.dec_deg, fb.n_stars)
    c = _run("sim?seed=8", n=1, seed=7)
    assert _angle_arcsec(_identified(c.frames[0]), atts[0]) > 3600.0


def test_run_exposure_epoch_and_timestamps():
    spec = "sim?ra_deg=56.75&dec_deg=24.1&exposure_s=0.4&epoch_jyear=2024.5&interval_s=0.25"
    source = simulated_source(RunConfig(source=spec))
    frames = [source.frame(i) for i in range(2)]
    assert [f.exposure_s for f in frames] == [0.4, 0.4]
    # Epoch of frame i: 2024.5 + i * 0.25 s (TT); J2024.5 TT is 2024-07-02T03:00:00,
    # i.e. 69.184 s earlier in UTC; the time stamps are 0.25 s apart.
    assert frames[0].epoch_jyear == 2024.5
    assert frames[1].epoch_jyear - frames[0].epoch_jyear == pytest.approx(0.25 / 31557600.0)
    assert frames[0].timestamp.startswith("2024-07-02T02:58:50.81")
    from startrack.hardware._frame import unix_from_iso

    dt = unix_from_iso(frames[1].timestamp) - unix_from_iso(frames[0].timestamp)
    assert dt == pytest.approx(0.25, abs=1e-6)
    # Through the run: the kept frame's background.  Sky 40 + dark 20 e-/px/s
    # at 5 e-/ADU (the detector defaults) is 12 ADU/s, so 0.4 s instead of
    # 0.05 s raises the median pixel by 4.2 ADU (Poisson and rounding: +-0.5).
    long = _run(spec, n=1).frames[0]
    short = _run(spec.replace("exposure_s=0.4", "exposure_s=0.05"), n=1).frames[0]
    assert long.identified and short.identified
    rise_adu = float(np.median(long.image)) - float(np.median(short.image))
    assert rise_adu == pytest.approx(12.0 * 0.35, abs=0.5)


def test_run_noiseless_and_a_render_setting():
    # noiseless: two frames of the same attitude have identical pixels, so the
    # centroids agree exactly; with noise they do not.
    spec = "sim?ra_deg=83.8&dec_deg=-5.4&interval_s=0"
    quiet = _run(spec + "&noiseless=1", n=2).frames
    noisy = _run(spec, n=2).frames
    assert np.array_equal(quiet[0].stars["x_px"], quiet[1].stars["x_px"])
    assert not np.array_equal(noisy[0].stars["x_px"], noisy[1].stars["x_px"])
    # Any render setting is an option too: mag_limit_mag=5 renders Hp <= 5 only.
    bright = _run(spec + "&mag_limit_mag=5", n=1).frames[0]
    assert bright.centroid_mag.size > 0 and bright.centroid_mag.max() <= 5.0


def test_run_rejects_unknown_and_misplaced_options(tmp_path, capsys):
    for spec, message in (
        ("sim?ra=10", "unknown option(s) ra; allowed: attitudes, count, dec_deg"),
        ("sim?profile=random&ra_deg=10", "profile=random takes no ra_deg"),
        ("sim?profile=slew&rate_deg_per_s=1,2", "expected 3 comma-separated numbers"),
    ):
        argv = ["run", "--source", spec, "--frames", "1", "--out", str(tmp_path / "x")]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------------- dataset
@pytest.fixture(scope="module")
def small_camera_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cam") / "small.toml"
    Camera.from_fov(fov_deg=12.0, width_px=256, height_px=256, pitch_mm=0.015).to_toml(path)
    return path


def _dataset(tmp_path, camera_file, *sets, frames=2, seed=0):
    out = tmp_path / f"ds{seed}_{len(list(tmp_path.iterdir()))}"
    argv = ["dataset", "--frames", str(frames), "--out", str(out), "--camera", str(camera_file)]
    argv += ["--seed", str(seed), "--no-progress", "--json"]
    for item in sets:
        argv += ["--set", item]
    assert main(argv) == 0
    return out, [json.loads((out / f"frame_{i:06d}.json").read_text()) for i in range(frames)]


def _sidecar_attitude(side):
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(side["attitude"]["q_cam_from_icrs_xyzw"])


def test_dataset_slew_interval_exposure_epoch(tmp_path, small_camera_file, capsys):
    _, sides = _dataset(
        tmp_path,
        small_camera_file,
        "profile=slew",
        "rate_deg_per_s=0.2,0,0.4",
        "ra_deg=120",
        "dec_deg=30",
        "roll_deg=5",
        "interval_s=0.5",
        "exposure_s=0.3",
        "epoch_jyear=2024.25",
        frames=3,
    )
    capsys.readouterr()
    atts = [_sidecar_attitude(s) for s in sides]
    assert _angle_arcsec(atts[0], from_radec_roll(120.0, 30.0, 5.0)) < 1e-6
    _step_check(atts, (0.2, 0.0, 0.4), 0.5)
    assert [s["exposure_s"] for s in sides] == [0.3] * 3
    assert sides[0]["epoch_jyear"] == 2024.25
    assert sides[2]["epoch_jyear"] - sides[0]["epoch_jyear"] == pytest.approx(1.0 / 31557600.0)
    assert [s["meta"]["t_s"] for s in sides] == [0.0, 0.5, 1.0]
    # A slewing frame is smeared along its path: a star's camera-frame
    # direction turns by Rot(-w t), so over the 0.3 s exposure it runs from
    # Rot(+w T/2) s to Rot(-w T/2) s (s: its mid-exposure direction).
    from scipy.spatial.transform import Rotation

    cam = Camera.from_toml(small_camera_file)
    half = Rotation.from_rotvec(np.radians([0.2, 0.0, 0.4]) * 0.15)
    stars = [r for r in sides[1]["stars"] if r["in_frame"]]
    mid = cam.pixel_to_vector([r["x_px"] for r in stars], [r["y_px"] for r in stars])
    for rot, key in ((half, "start"), (half.inv(), "end")):
        x, y, _ = cam.vector_to_pixel(rot.apply(mid))
        np.testing.assert_allclose(x, [r[f"x_{key}_px"] for r in stars], atol=1e-4)
        np.testing.assert_allclose(y, [r[f"y_{key}_px"] for r in stars], atol=1e-4)
    # ... which is a streak: 0.447 deg/s * 0.3 s = 0.134 deg, up to 2.9 of the
    # 0.047 deg pixels (less for stars near the rotation axis).
    length = np.hypot(
        [r["x_end_px"] - r["x_start_px"] for r in stars],
        [r["y_end_px"] - r["y_start_px"] for r in stars],
    )
    assert 1.0 < np.median(length) < 2.9


def test_dataset_fixed_noiseless_and_random_default(tmp_path, small_camera_file, capsys):
    # noiseless (no noise, no fixed pattern): another seed gives the same pixels.
    sets = ("ra_deg=83.8", "dec_deg=-5.4", "noiseless=true")
    a, _ = _dataset(tmp_path, small_camera_file, *sets, frames=1, seed=1)
    b, _ = _dataset(tmp_path, small_camera_file, *sets, frames=1, seed=2)
    from startrack.frames import read_frame

    assert np.array_equal(
        read_frame(a / "frame_000000.fits").image, read_frame(b / "frame_000000.fits").image
    )
    # Without options: random attitudes, as in 'run --source sim' with the same seed.
    _, sides = _dataset(tmp_path, small_camera_file, frames=2, seed=4)
    capsys.readouterr()
    atts = [_sidecar_attitude(s) for s in sides]
    assert _angle_arcsec(atts[0], atts[1]) > 3600.0
    cam = Camera.from_toml(small_camera_file)
    run_source = simulated_source(RunConfig(source="sim", seed=4, sim_camera=cam))
    assert _angle_arcsec(run_source.plan(1).attitude, atts[1]) < 1e-6
    # --set takes the sim options only (count and seed are --frames and --seed).
    argv = ["dataset", "--frames", "1", "--out", str(tmp_path / "bad"), "--set", "seed=3"]
    assert main(argv) == 2
    assert "unknown option(s) seed" in capsys.readouterr().err


def test_documented_options_are_the_accepted_ones():
    # docs/hardware.md's table of sim options names exactly the options the
    # source takes besides the render settings (which it names as a group).
    import re
    from pathlib import Path

    from startrack.hardware.sim_options import render_setting_names, sim_option_names

    doc = (Path(__file__).resolve().parents[2] / "docs" / "hardware.md").read_text()
    section = doc.split("### sim options", 1)[1].split("###", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    documented = {m for row in rows for m in re.findall(r"`(\w+)", row.split("|")[1])}
    own = set(sim_option_names()) - set(render_setting_names())
    # exposure_s, epoch_jyear and noiseless are render settings documented by name.
    assert documented - {"exposure_s", "epoch_jyear", "noiseless"} == own


def test_emulator_serves_the_same_options():
    # The third command that takes a source: the camera emulator serves
    # 'sim?...' frames over a real pseudo-terminal; the run reads them back
    # through the serial source and identifies them where the spec pointed.
    from startrack.hardware import open_source
    from startrack.hardware.serial import PtyEmulator

    cam = Camera.seed_default()
    with PtyEmulator(open_source("sim?ra_deg=201.3&dec_deg=-11.2&roll_deg=40", rng=3)) as emu:
        run = run_pipeline(
            RunConfig(source=f"serial:{emu.port}", n_frames=1, camera=cam), progress=False
        )
    got = _identified(run.frames[0])
    assert _angle_arcsec(got, from_radec_roll(201.3, -11.2, 40.0)) < ROLL_TOL_ARCSEC
