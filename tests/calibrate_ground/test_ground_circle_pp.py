"""Circle fits and the principal-point methods (seed paper 3.2.1) against known truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.calibrate.ground.campaign import expected_centre_sigma_px
from startrack.calibrate.ground.circle import fit_circle, fit_circle_algebraic
from startrack.calibrate.ground.equipment import (
    ImageMeasure,
    LabSetup,
    Mounting,
    PointMeasure,
    Turntable,
    seed_truth_camera,
)
from startrack.calibrate.ground.principal_point import (
    principal_point_circle,
    principal_point_shrinking,
)
from startrack.calibrate.ground.sequence import GroundConfig
from startrack.errors import CalibrationError, ConfigError


def _circle_points(n, *, xc=3.0, yc=-2.0, r=50.0, sigma=0.0, arc=2 * math.pi, rng=0):
    rng = np.random.default_rng(rng)
    phi = np.linspace(0, arc, n, endpoint=arc < 2 * math.pi)
    return (
        xc + r * np.cos(phi) + rng.normal(0, sigma, n),
        yc + r * np.sin(phi) + rng.normal(0, sigma, n),
    )


@pytest.mark.parametrize("method", ["kasa", "pratt", "geometric"])
def test_exact_circle_recovered(method):
    x, y = _circle_points(7)
    fit = fit_circle(x, y, method=method)
    assert fit.xc_px == pytest.approx(3.0, abs=1e-9)
    assert fit.yc_px == pytest.approx(-2.0, abs=1e-9)
    assert fit.radius_px == pytest.approx(50.0, abs=1e-9)


def test_geometric_centre_scatter_matches_sigma_sqrt_2_over_n():
    # Independent reference: for N points evenly round a circle with per-axis
    # noise sigma, the least-squares centre has sigma * sqrt(2 / N) per axis.
    n, sigma = 36, 0.1
    centres = np.array(
        [
            (f.xc_px, f.yc_px)
            for f in (fit_circle(*_circle_points(n, sigma=sigma, rng=s)) for s in range(300))
        ]
    )
    expected = sigma * math.sqrt(2 / n)
    # 300 trials: the sample std is within ~8% (2 sigma) of the truth.
    assert centres.std(axis=0) == pytest.approx([expected, expected], rel=0.12)
    assert np.abs(centres.mean(axis=0) - [3.0, -2.0]).max() < 4 * expected / math.sqrt(300)


def test_pratt_less_biased_than_kasa_on_short_arc():
    # Kasa's known bias toward small radii on short noisy arcs (Chernov 2010).
    radii = {"kasa": [], "pratt": []}
    for s in range(100):
        x, y = _circle_points(30, sigma=1.0, arc=math.radians(90), rng=s)
        for m in radii:
            radii[m].append(fit_circle_algebraic(x, y, method=m)[2])
    bias = {m: abs(np.mean(v) - 50.0) for m, v in radii.items()}
    assert bias["pratt"] < bias["kasa"]


def test_circle_fit_rejects_too_few_points():
    with pytest.raises(CalibrationError, match=">= 3 finite points"):
        fit_circle([1.0, np.nan, 2.0], [0.0, 1.0, np.nan])


def _setup(camera, *, seed, sigma_px=0.1, misalignment_arcsec=0.5):
    return LabSetup(
        measure=PointMeasure(camera=camera, sigma_px=sigma_px),
        turntable=Turntable(angle_error_arcsec=1.0, wobble_arcsec=0.5),
        mounting=Mounting.random(misalignment_arcsec=misalignment_arcsec, rng=seed + 1000),
    )


def test_circle_fit_principal_point_36_x_10_within_0p05_px():
    cam = seed_truth_camera()
    truth = np.array(cam.principal_point_px)
    sigma = expected_centre_sigma_px(GroundConfig(), n_positions=36, n_frames=10)
    errs = []
    for seed in range(8):
        r = principal_point_circle(_setup(cam, seed=seed), n_positions=36, n_frames=10, rng=seed)
        errs.append([r.x_px - truth[0], r.y_px - truth[1]])
        # The reported uncertainty reflects the noise (not the fixed misalignment).
        assert r.sigma_px[0] == pytest.approx(0.1 / math.sqrt(10) * math.sqrt(2 / 36), rel=0.5)
    errs = np.array(errs)
    # Must show: within 0.05 px (~4 sigma of the expected 0.012 px per axis).
    assert np.abs(errs).max() < 0.05
    rms = math.sqrt(np.mean(errs**2))
    assert 0.4 * sigma < rms < 1.8 * sigma
    assert r.x0_mm == pytest.approx(cam.x0_mm, abs=0.05 * cam.pitch_mm)


def test_shrinking_circle_within_0p2_px_and_stops(shrinking_sigma_px):
    cam = seed_truth_camera()
    truth = np.array(cam.principal_point_px)
    # 0.018 px per axis (0.016 of it centroid noise): 40 seeds gave 0.019 and 0.018.
    sigma = shrinking_sigma_px(
        cam, sigma_px=0.1, n_frames=10, n_positions=4, wobble_arcsec=0.5,
        angle_error_arcsec=1.0, misalignment_arcsec=0.5,
    )  # fmt: skip
    errs = []
    for seed in range(5):
        r = principal_point_shrinking(_setup(cam, seed=seed), n_frames=10, rng=seed)
        errs.append((r.x_px - truth[0], r.y_px - truth[1]))
        # The stopping rule ended the search before the iteration cap.
        assert len(r.steps) < 12
        radii = [s.radius_px for s in r.steps]
        assert radii[0] > 20 and min(radii) < 0.3
    # Each axis within 4 sigma (0.073 px): well inside the 0.2 px target.
    assert np.abs(errs).max() < 4 * sigma < 0.2


def test_zero_radius_extrapolation_removes_tilt_shift():
    tilt = math.radians(0.5)
    cam = seed_truth_camera().replace(tilt_rad=tilt, tilt_azimuth_rad=math.radians(30))
    truth = np.array(cam.principal_point_px)
    one = principal_point_circle(_setup(cam, seed=1), cone_angles_deg=8.0, rng=1)
    two = principal_point_circle(_setup(cam, seed=1), cone_angles_deg=(2.0, 8.0), rng=1)
    # Analytic shift of the 8 deg circle: f tan^2(theta) sin(tilt) (law of sines).
    shift_px = cam.f_mm * math.tan(math.radians(8)) ** 2 * math.sin(tilt) / cam.pitch_mm
    assert math.hypot(one.x_px - truth[0], one.y_px - truth[1]) == pytest.approx(shift_px, rel=0.1)
    assert math.hypot(two.x_px - truth[0], two.y_px - truth[1]) < 0.05


def test_image_level_circle_fit():
    # Fast image-level run: 12 positions x 2 rendered frames, mag-4 star.
    cam = seed_truth_camera()
    setup = LabSetup(measure=ImageMeasure(camera=cam), mounting=Mounting.random(rng=3))
    r = principal_point_circle(setup, n_positions=12, n_frames=2, rng=3)
    truth = cam.principal_point_px
    # Image-level centroids scatter ~0.02 px; centre ~0.01 px; 0.05 px is > 4 sigma.
    assert math.hypot(r.x_px - truth[0], r.y_px - truth[1]) < 0.05
    assert r.circles[0].rms_px < 0.06


def test_bad_inputs():
    setup = _setup(seed_truth_camera(), seed=0)
    with pytest.raises(ConfigError, match="n_positions"):
        principal_point_circle(setup, n_positions=2)
    with pytest.raises(ConfigError, match="cone angles"):
        principal_point_circle(setup, cone_angles_deg=60)
    with pytest.raises(CalibrationError, match="star images"):
        # 20 deg off axis is outside the 20 deg field: no image.
        principal_point_circle(setup, cone_angles_deg=20.0, n_positions=8, n_frames=1)


@pytest.mark.slow
def test_circle_fit_scatter_matches_prediction_slow():
    cfg = GroundConfig()
    cam = cfg.truth
    truth = np.array(cam.principal_point_px)
    errs = []
    for seed in range(200):
        r = principal_point_circle(_setup(cam, seed=seed), rng=seed)
        errs.append([r.x_px - truth[0], r.y_px - truth[1]])
    rms = math.sqrt(np.mean(np.square(errs)))
    assert rms == pytest.approx(
        expected_centre_sigma_px(cfg, n_positions=36, n_frames=10), rel=0.15
    )
