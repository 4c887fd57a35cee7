"""On-orbit calibration along a scenario: the EKF with process noise follows a thermal f drift.

The truth is computed here from the drift profile the issue states (0.01 mm
per orbit, linear) and the two-body period of the 550 km orbit, not read
back from the scenario's timeline.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.scenario import run_scenario

MU_KM3_S2 = 398600.4418
A_KM = 6378.137 + 550.0
DRIFT_MM_PER_ORBIT = 0.01
THERMAL = {"profile": "linear", "f_mm_per_orbit": DRIFT_MM_PER_ORBIT}


def _track_fraction(result, f0_mm: float) -> tuple[float, np.ndarray]:
    """Fraction of calibrated frames whose f estimate is within 3 sigma of the truth."""
    cal = result.calibration
    assert cal is not None, result.calibration_error
    hist = cal["history"]
    period_s = 2 * math.pi * math.sqrt(A_KM**3 / MU_KM3_S2)
    truth = f0_mm + DRIFT_MM_PER_ORBIT * np.asarray(hist["t_s"]) / period_s
    est, sigma = hist["f_mm"]["estimate"], hist["f_mm"]["sigma"]
    assert np.all(np.isfinite(est)) and np.all(sigma > 0)
    return float(np.mean(np.abs(est - truth) <= 3 * sigma)), truth


def _check(result, make_scenario_camera_f_mm: float, *, min_frames: int):
    frac, truth = _track_fraction(result, make_scenario_camera_f_mm)
    cal = result.calibration
    assert cal["frames"] >= min_frames
    # The drift over the run is many final sigmas: a filter that froze (no
    # process noise) would sit at the mean and leave the band.
    drift = truth[-1] - truth[0]
    assert drift > 5 * cal["sigma"]["f_mm"], (drift, cal["sigma"])
    assert frac >= 0.99, frac
    # The report's own count agrees with the independent one.
    assert cal["within_3sigma"]["f_mm"] == pytest.approx(frac, abs=1e-9)
    assert abs(cal["f_err_mm"]) < 3 * cal["sigma"]["f_mm"]


def test_ekf_tracks_a_thermal_f_drift_point_level(make):
    sc = make(time={"duration_s": 1200}, thermal=THERMAL)
    res = run_scenario(sc, calibrate="ekf", progress=False)
    _check(res, sc.sensor.camera.f_mm, min_frames=1150)


@pytest.mark.slow
def test_ekf_tracks_a_thermal_f_drift_over_an_orbit_point_level(make):
    sc = make(time={"duration_s": 5700}, thermal=THERMAL)
    res = run_scenario(sc, calibrate="ekf", progress=False)
    _check(res, sc.sensor.camera.f_mm, min_frames=5500)


@pytest.mark.slow
def test_ekf_tracks_a_thermal_f_drift_image_level(make):
    # Rendered frames every 10 s over 1500 s (a quarter orbit): 0.0026 mm of drift.
    sc = make(time={"duration_s": 1500, "rate_hz": 0.1}, thermal=THERMAL)
    res = run_scenario(sc, level="image", calibrate="ekf", progress=False)
    _check(res, sc.sensor.camera.f_mm, min_frames=140)
