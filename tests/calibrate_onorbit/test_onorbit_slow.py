"""Full-size claims of the issue (``make test-slow``)."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.calibrate.onorbit import batch, ekf, reproduce_paper
from startrack.calibrate.onorbit.image_level import simulate_image_matches
from startrack.calibrate.onorbit.studies import study_distortion, study_misidentification
from startrack.camera import Camera

pytestmark = pytest.mark.slow


def test_paper_reproduction_point_level_5000_frames():
    out = reproduce_paper(
        frames=5000, runs=50, seed=0, methods=("paper-ekf", "ekf", "batch"), progress=False
    )
    crb = out["crb"]
    for name in ("ekf", "batch"):
        m = out["methods"][name]
        assert m["x0_err_px"] < 1.2 * crb["x0_px"]
        assert m["y0_err_px"] < 1.2 * crb["y0_px"]
        assert m["f_err_mm"] < 1.2 * crb["f_mm"]
        assert m["f_err_mm"] <= 0.001
    for name in ("paper-ekf", "ekf"):
        assert out["methods"][name]["frames_to_paper_f_accuracy"] <= 50


def test_misidentification_gated_within_twice_clean():
    out = study_misidentification(frames=5000, runs=20, fraction=0.01, seed=1)
    for key in ("x0_px", "y0_px", "f_mm"):
        assert out["ekf_gated"][key] <= 2 * out["ekf_clean"][key]
        assert out["batch_gated"][key] <= 2 * out["batch_clean"][key]
    assert out["ekf_ungated"]["f_mm"] > 5 * out["ekf_clean"]["f_mm"]


def test_distortion_k1_k2_within_1p5_crb():
    out = study_distortion(frames=5000, runs=20, seed=2)
    for ratios in (out["ekf_rms_over_crb"], out["batch_rms_over_crb"]):
        assert ratios[3] <= 1.5 and ratios[4] <= 1.5
    assert abs(out["no_distortion_bias_f_mm"]) > 10 * out["crb"][2]


def test_image_level_1000_frames():
    truth, init = Camera.seed_default(), Camera.seed_initial_guess()
    matches, stats = simulate_image_matches(1000, rng=7, progress=False)
    assert stats["identified"] > 800
    for fn in (ekf, batch):
        res = fn(matches, init)
        err = res.errors(truth)
        assert abs(err["f_err_mm"]) < 0.005
        assert np.hypot(err["x0_err_px"], err["y0_err_px"]) < 0.5


def test_ekf_sigma_matches_monte_carlo_scatter_to_20_percent(ekf_monte_carlo):
    # 250 independent 30-frame runs: mean(chi2) / 3 = (scatter / sigma)^2 has a
    # standard error of sqrt(2 / 750) = 0.052, so the 4-sigma band 1 +- 0.21
    # excludes a sigma 20 % too small (1.44, 8.5 standard errors away) and
    # one 20 % too large (0.69, 5.9 standard errors: rejected 97 % of the time).
    runs = 250
    chi2, z = ekf_monte_carlo(Camera.seed_initial_guess(), runs=runs, frames=30, seed=62)
    assert abs(chi2.mean() / 3 - 1) < 4 * np.sqrt(2 / (3 * runs)), chi2.mean() / 3
    assert np.all(np.abs(np.mean(z**2, axis=0) - 1) < 4 * np.sqrt(2 / runs))
    assert np.all(np.abs(z.mean(axis=0)) < 4 / np.sqrt(runs))
