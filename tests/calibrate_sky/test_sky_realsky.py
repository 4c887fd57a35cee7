"""``calibrate sky`` on the 8 ESA frames (../shared/realsky): the issue's must-show numbers.

References measured, not computed here:

* tetra3rs 0.14.0 ``SolverDatabase.calibrate_camera`` on this project's
  ``find_stars`` centroids of the same frames (``benchmarks/calibrate_sky.py``,
  results in ``benchmarks/results/calibrate_sky.md``): f = 35.293 mm with
  ``model="radial"`` (457 inliers, 0.117 px, database ``max_fov_deg=15``) and
  35.315 mm with ``model="polynomial"``; the issue quotes 449 stars at 0.120 px.
* The frames were taken at 40 and 60 deg altitude (their names), so the
  absorbed compressions of refraction, ``A tan^2 z``, should be about
  ``tan^2 50 / tan^2 30 = 4.3`` times larger in the 40 deg frames and share
  one image direction (an alt-azimuth mount keeps the vertical fixed in the image).
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from startrack.cli.main import main

pytestmark = [pytest.mark.realsky, pytest.mark.xdist_group("calibrate_sky_realsky")]

#: tetra3rs calibrate_camera focal lengths on the same centroids (see the module docstring), mm.
TETRA3RS_F_MM = {"radial": 35.293, "polynomial": 35.315}
NOMINAL = """model = "pinhole-radial"
width_px = 1024
height_px = 768
pitch_mm = 0.0069
f_mm = 35.0
"""


@pytest.fixture(scope="module")
def esa(realsky_dir, tmp_path_factory):
    """One CLI run on the 8 TIFFs: its JSON, output directory and frame paths."""
    out = tmp_path_factory.mktemp("sky")
    (out / "nominal.toml").write_text(NOMINAL)
    frames = sorted(str(p) for p in realsky_dir.glob("*.tiff"))
    assert len(frames) == 8
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(
            [
                "calibrate", "sky", *frames,
                "--camera", str(out / "nominal.toml"),
                "--out", str(out / "calibrated.toml"),
                "--wcs-out", str(out / "wcs"),
                "--plot", str(out / "plots"),
                "--stars-out", str(out / "stars.ecsv"),
                "--json", "--no-progress",
            ]
        )  # fmt: skip
    assert code == 0
    return json.loads(buf.getvalue()), out, frames


def test_beats_tetra3rs(esa):
    """Residual below tetra3rs's 0.120 px with at least its 449 stars; f within 0.05 mm."""
    d, _, _ = esa
    assert d["n_stars"] >= 449
    assert d["residual_rms_px"] < 0.120
    for f_ref in TETRA3RS_F_MM.values():
        assert abs(d["camera"]["f_mm"] - f_ref) < 0.05
    # The fit's own uncertainty is far smaller than that tolerance.
    assert d["parameter_sigma"]["f_mm"] < 0.005


def test_json_contract(esa):
    d, out, _ = esa
    assert d["refraction"] == "absorbed"  # no site, no time in the ESA frames
    assert d["n_frames"] == 8
    assert set(d["parameter_sigma"]) == {"f_mm", "x0_mm", "y0_mm", "k1_per_mm2", "k2_per_mm4"}
    assert d["camera"]["model"] == "pinhole-radial"
    assert d["residual_rms_arcsec"] == pytest.approx(
        d["residual_rms_px"] * 3600 * math.degrees(math.atan(0.0069 / d["camera"]["f_mm"])),
        rel=1e-6,
    )
    rad = math.hypot(d["residual_rms_x_px"], d["residual_rms_y_px"])
    assert d["residual_rms_px"] == pytest.approx(rad, rel=1e-9)
    assert len(d["frames"]) == 8
    for f in d["frames"]:
        assert f["status"] == "calibrated"
        assert f["n_stars"] >= 20
        assert 0.0 < f["rms_px"] < 0.2
    assert sum(f["n_stars"] for f in d["frames"]) == d["n_stars"]
    from startrack.camera import load_camera

    cam = load_camera(str(out / "calibrated.toml"))
    assert cam.f_mm == pytest.approx(d["camera"]["f_mm"])
    for name in ("residual_quiver", "residual_frames", "residual_radius", "residual_magnitude"):
        assert (out / "plots" / f"{name}.png").stat().st_size > 10_000


@pytest.fixture(scope="module")
def esa_frames(realsky_dir):
    """The 8 frames identified with the nominal camera (library API)."""
    from startrack.calibrate.sky import load_sky_frames
    from startrack.camera import Camera

    cam = Camera(width_px=1024, height_px=768, pitch_mm=0.0069, f_mm=35.0)
    return cam, load_sky_frames(sorted(realsky_dir.glob("*.tiff")), cam)


def test_refraction_absorbed_as_physics_predicts(esa_frames):
    """The 40 deg frames' compression axes agree (one image vertical) and their
    compression is tan^2 50 / tan^2 30 = 4.3 times the 60 deg frames'.

    Run with the frames' date (the README's 2019-07-29T20:47:26; annual aberration
    turns by 1 deg a day, so the hour hardly matters): without it the differential
    aberration, an isotropic scale of up to 1e-4 that differs from frame to frame,
    leaks into the small compressions of the 60 deg frames.
    """
    import dataclasses

    from startrack.calibrate.sky import FrameSky, calibrate_sky

    cam, frames = esa_frames
    timed = [
        dataclasses.replace(f, sky=FrameSky(time="2019-07-29T20:47:26", time_source="test"))
        for f in frames
    ]
    cal = calibrate_sky(timed, cam)
    assert cal.refraction == "absorbed" and cal.aberration() == "modelled"
    low = [f for f in cal.frames if "Alt40" in f.name]
    high = [f for f in cal.frames if "Alt60" in f.name]
    angles = np.radians([f.refraction_angle_deg for f in low])
    mean_axis = np.angle(np.mean(np.exp(2j * angles))) / 2
    spread = np.degrees(np.abs(np.angle(np.exp(2j * (angles - mean_axis))) / 2))
    assert np.all(spread < 15.0)

    def weighted(fs):
        e = np.array([f.refraction_scale for f in fs])
        w = 1.0 / np.array([f.refraction_scale_sigma for f in fs]) ** 2
        mean = float(np.sum(w * e) / w.sum())
        chi2 = float(np.sum(w * (e - mean) ** 2))
        return mean, 1.0 / math.sqrt(w.sum()), chi2

    mean_lo, sig_lo, chi2_lo = weighted(low)
    mean_hi, sig_hi, chi2_hi = weighted(high)
    assert mean_lo > 5 * sig_lo and mean_hi > 0
    # One compression per altitude fits each group (chi-square, 3 dof, P = 1e-3: 16.3).
    assert chi2_lo < 16.3 and chi2_hi < 16.3
    ratio = mean_lo / mean_hi
    sig_log = math.hypot(sig_lo / mean_lo, sig_hi / mean_hi)
    expect = math.tan(math.radians(50)) ** 2 / math.tan(math.radians(30)) ** 2
    assert abs(math.log(ratio / expect)) < 3 * sig_log


def test_no_vertical_compression_left(esa_frames):
    """Per frame, the residuals' vertical-minus-horizontal scale (the pattern the issue saw)
    is significant with refraction off and gone (< 3 sigma) when it is absorbed."""
    from startrack.calibrate.sky import SkyCalibrationConfig, calibrate_sky

    cam, frames = esa_frames

    def compression_z(cal) -> np.ndarray:
        s, b = cal.stars, cal.bundle
        out = []
        for k in range(cal.n_frames):
            sel = (s.frame == k) & cal.inlier
            u = s.x_px[sel] - 511.5
            v = s.y_px[sel] - 383.5
            # dx = a u + c, dy = g v + h: the vertical compression is a - g.
            sig = b.sigma_px(s.sigma_px[sel])
            ax = np.column_stack([u, np.ones_like(u)]) / sig[:, None]
            ay = np.column_stack([v, np.ones_like(v)]) / sig[:, None]
            cx, *_ = np.linalg.lstsq(ax, b.dx_px[sel] / sig, rcond=None)
            cy, *_ = np.linalg.lstsq(ay, b.dy_px[sel] / sig, rcond=None)
            var = np.linalg.inv(ax.T @ ax)[0, 0] + np.linalg.inv(ay.T @ ay)[0, 0]
            out.append((cx[0] - cy[0]) / math.sqrt(var))
        return np.array(out)

    off = calibrate_sky(frames, cam, config=SkyCalibrationConfig(refraction="off"))
    absorbed = calibrate_sky(frames, cam, config=SkyCalibrationConfig(refraction="absorb"))
    z_off, z_abs = compression_z(off), compression_z(absorbed)
    low = ["Alt40" in off.frames[p].name for p in off.fitted]
    assert np.max(np.abs(z_off[low])) > 4.0  # the pattern, where refraction is strongest
    assert np.all(np.abs(z_abs) < 3.0)
    assert absorbed.residual_rms_px()["radial"] < off.residual_rms_px()["radial"]


def test_wcs_headers_reproduce_the_model(esa):
    """astropy's TAN-SIP WCS of each frame puts the catalog stars where the calibrated
    model does, to a few millipixels."""
    from astropy.io import fits
    from astropy.table import Table
    from astropy.wcs import WCS, FITSFixedWarning

    _, out, frames = esa
    stars = Table.read(out / "stars.ecsv")
    worst = 0.0
    for path in frames:
        name = path.rsplit("/", 1)[-1]
        header = fits.getheader(out / "wcs" / name.replace(".tiff", ".wcs.fits"))
        with warnings.catch_warnings():
            # A header-only WCS file has NAXIS = 0 (as astrometry.net's): astropy notes it.
            warnings.simplefilter("ignore", FITSFixedWarning)
            w = WCS(header)
        assert w.sip is not None
        sel = (stars["frame"] == name) & stars["inlier"]
        x, y = w.all_world2pix(stars["ra_deg"][sel], stars["dec_deg"][sel], 0)
        # The model's position: measured, less the pixel-phase bias, less the residual.
        xm = stars["x_px"][sel] - stars["phase_x_px"][sel] - stars["dx_px"][sel]
        ym = stars["y_px"][sel] - stars["phase_y_px"][sel] - stars["dy_px"][sel]
        worst = max(worst, float(np.max(np.hypot(x - xm, y - ym))))
    assert worst < 0.005
