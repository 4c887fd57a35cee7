"""The demo on a few frames: real stages, the uncalibrated camera, convergence to the truth."""

from __future__ import annotations

import json

import pytest

from startrack.camera import Camera
from startrack.pipeline.demo import DemoConfig, format_demo, run_demo


@pytest.mark.xdist_group("dask")
def test_demo_converges_from_the_initial_camera(tmp_path):
    out = tmp_path / "demo"
    result = run_demo(DemoConfig(frames=24, workers=1, seed=7, out_dir=str(out)))
    s = result.run.summary()
    # Every frame identified lost-in-space with the seed's initial camera.
    assert result.n_bootstrap == 0
    assert s["identified"] == 24 and s["wrong_stars"] == 0
    truth = Camera.seed_default()
    for method in ("ekf", "batch"):
        cam = result.run.calibration[method].camera
        # Issue 6 (image level): f within 0.005 mm, principal point within 0.5 px;
        # from f 41 mm and a 2.8 px principal-point error.
        assert abs(cam.f_mm - truth.f_mm) < 0.005
        assert abs(cam.x0_mm - truth.x0_mm) / truth.pitch_mm < 0.5
        assert abs(cam.y0_mm - truth.y0_mm) / truth.pitch_mm < 0.5
    _assert_within_reported_sigma(result, n_sigma=4.0)
    text = format_demo(result)
    assert "24/24 frames" in text
    report = json.loads((out / "report.json").read_text())
    assert report["extra"]["demo"]["frames"] == 24
    assert len(list(out.glob("*.png"))) >= 4


def _assert_within_reported_sigma(result, *, n_sigma):
    # The principal point must not be pulled toward the identifying camera:
    # the error stays within the calibrator's own reported uncertainty.
    for method in ("ekf", "batch"):
        c = result.run.calibration_summary(method)
        pitch = Camera.seed_default().pitch_mm
        assert abs(c["x0_err_px"]) < n_sigma * c["sigma"]["x0_mm"] / pitch, method
        assert abs(c["y0_err_px"]) < n_sigma * c["sigma"]["y0_mm"] / pitch, method
        assert abs(c["f_err_mm"]) < n_sigma * c["sigma"]["f_mm"], method


@pytest.mark.slow
@pytest.mark.xdist_group("dask")
def test_demo_default_size_is_unbiased(tmp_path):
    # 300 frames: sigma(x0) ~ 0.013 px, so the 0.06 px pull that one
    # re-identification at a 2.5-sigma gate leaves would fail this by 4 sigma.
    result = run_demo(DemoConfig(frames=300, workers=2, out_dir=str(tmp_path / "demo")))
    assert result.run.summary()["identified"] == 300
    _assert_within_reported_sigma(result, n_sigma=3.0)
