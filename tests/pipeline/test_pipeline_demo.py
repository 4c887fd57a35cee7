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
    text = format_demo(result)
    assert "24/24 frames" in text
    report = json.loads((out / "report.json").read_text())
    assert report["extra"]["demo"]["frames"] == 24
    assert len(list(out.glob("*.png"))) >= 4
