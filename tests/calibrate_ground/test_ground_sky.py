"""Night-sky procedures: focal length (3.2.2, eq. 6) and distortion (3.2.4, eq. 7)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.calibrate.ground.distortion import (
    corner_distortion_px,
    fit_distortion,
    fit_distortion_eq7,
)
from startrack.calibrate.ground.equipment import ImageMeasure, PointMeasure, seed_truth_camera
from startrack.calibrate.ground.focal_length import fit_focal_length
from startrack.calibrate.ground.sky import observe_night_sky
from startrack.catalog import Catalog
from startrack.errors import CalibrationError


@pytest.fixture(scope="module")
def bright():
    return Catalog.load(mag_limit=6.5)


def _k2_camera():
    """k1 giving 2 px and k2 a further 1.5 px at the far corner (3.6 px in all)."""
    cam = seed_truth_camera()
    r_mm = 10.86
    return cam.replace(k2_per_mm4=1.5 * cam.pitch_mm / r_mm**5)


def test_matches_table_columns(bright):
    cam = seed_truth_camera()
    obs = observe_night_sky(PointMeasure(camera=cam), bright, n_pointings=3, rng=0)
    t = obs.to_table()
    assert t.colnames == [
        "frame",
        "hip",
        "x_px",
        "y_px",
        "sigma_px",
        "ux_icrs",
        "uy_icrs",
        "uz_icrs",
    ]
    assert np.allclose(t["sigma_px"], 0.1 / math.sqrt(10))
    # Noise-free check of the projection: measured angle == catalog angle.
    clean = observe_night_sky(PointMeasure(camera=cam, sigma_px=0.0), bright, n_pointings=2, rng=0)
    f = clean.frame == clean.frame[0]
    v = cam.pixel_to_vector(clean.x_px[f], clean.y_px[f])
    assert np.allclose(v @ v.T, clean.vectors_icrs[f] @ clean.vectors_icrs[f].T, atol=1e-12)


def test_focal_length_within_0p005_mm(bright):
    truth = seed_truth_camera()
    start = truth.replace(f_mm=41.0, k1_per_mm2=0.0)
    obs = observe_night_sky(PointMeasure(camera=truth), bright, n_pointings=100, rng=7)
    res = fit_focal_length(obs, camera=start, max_radius_px=100.0)
    # Noise: ~0.0012 mm (pairs ~1.5 mm long, 0.03 px per star); the uncorrected
    # distortion within 100 px biases f by ~ -f k1 <r^2> ~ -0.002 mm.
    assert res.f_mm == pytest.approx(truth.f_mm, abs=0.005)
    assert res.sigma["f_mm"] < 0.002
    # Undistorted truth: no bias, error within 4 sigma.
    clean = truth.replace(k1_per_mm2=0.0)
    obs = observe_night_sky(PointMeasure(camera=clean), bright, n_pointings=100, rng=8)
    res = fit_focal_length(obs, camera=start, max_radius_px=100.0)
    assert abs(res.f_mm - clean.f_mm) < 4 * res.sigma["f_mm"]


def test_focal_length_and_principal_point_jointly(bright):
    truth = seed_truth_camera().replace(k1_per_mm2=0.0)
    start = truth.replace(f_mm=41.0, x0_mm=0.045, y0_mm=0.015)
    obs = observe_night_sky(PointMeasure(camera=truth), bright, n_pointings=100, rng=9)
    res = fit_focal_length(obs, camera=start, max_radius_px=250.0, fit_principal_point=True)
    assert res.f_mm == pytest.approx(truth.f_mm, abs=0.005)
    for key in ("x0_mm", "y0_mm"):
        # The principal point is weakly determined by angles (tens of um sigma).
        assert abs(getattr(res, key) - getattr(truth, key)) < 4 * res.sigma[key]


def test_focal_length_needs_pairs(bright):
    cam = seed_truth_camera()
    obs = observe_night_sky(PointMeasure(camera=cam), bright, n_pointings=1, rng=0)
    with pytest.raises(CalibrationError, match="star pairs"):
        fit_focal_length(obs, camera=cam, max_radius_px=5.0)


@pytest.mark.parametrize("refine_f", [False, True])
def test_distortion_k1_k2_within_5_percent(bright, refine_f):
    truth = _k2_camera()
    assert corner_distortion_px(truth) >= 2.0
    obs = observe_night_sky(PointMeasure(camera=truth), bright, n_pointings=100, rng=21)
    start = truth.replace(
        k1_per_mm2=0.0, k2_per_mm4=0.0, f_mm=truth.f_mm + (0.002 if refine_f else 0.0)
    )
    res = fit_distortion(obs, camera=start, fit_focal_length=refine_f)
    # Monte Carlo scatter (8 seeds): k1 0.5 %, k2 1 % with f known; ~1.5 % each
    # when f is refined jointly.  5 % is >= 3 sigma.
    assert res.k1_per_mm2 == pytest.approx(truth.k1_per_mm2, rel=0.05)
    assert res.k2_per_mm4 == pytest.approx(truth.k2_per_mm4, rel=0.05)
    assert res.corner_distortion_px == pytest.approx(corner_distortion_px(truth), abs=0.1)
    if refine_f:
        assert res.camera.f_mm == pytest.approx(truth.f_mm, abs=0.002)


@pytest.mark.parametrize("seed", [21, 22])
def test_eq7_linear_fit_agrees_with_nonlinear_fit_and_truth(bright, seed):
    # The paper's procedure (3.2.4): pairs of a central and an edge star, the
    # linear least-squares solution of eq. (7), on 100 simulated pointings.
    truth = _k2_camera()
    obs = observe_night_sky(PointMeasure(camera=truth), bright, n_pointings=100, rng=seed)
    start = truth.replace(k1_per_mm2=0.0, k2_per_mm4=0.0)
    lin = fit_distortion_eq7(obs, camera=start)
    nonlin = fit_distortion(obs, camera=start)
    for key in ("k1_per_mm2", "k2_per_mm4"):
        sigma = lin.sigma[key]
        # Its (cluster-robust) sigma is the scatter: 30 seeds of 60 pointings
        # gave a pull RMS of 1.01.  About 0.35 % (k1) and 0.7 % (k2) here.
        assert abs(getattr(lin, key) - getattr(truth, key)) < 4 * sigma
        assert sigma < 0.01 * abs(getattr(truth, key))
        # Both fits see the same noise; they differ only by their weighting:
        # over 12 seeds the difference had an RMS of 0.05 sigma (max 0.09).
        assert abs(getattr(lin, key) - getattr(nonlin, key)) < 0.2 * sigma
    assert lin.n_pairs == nonlin.n_pairs > 10_000


def test_image_level_night_sky_focal_length(bright):
    # Few pointings and frames: rendered windows + centroiding end to end.
    truth = seed_truth_camera()
    obs = observe_night_sky(
        ImageMeasure(camera=truth, magnitude_mag=5.0),
        bright,
        n_pointings=5,
        n_frames=2,
        mag_limit=5.5,
        rng=4,
    )
    assert np.all(np.isfinite(obs.x_px))
    res = fit_focal_length(obs, camera=truth.replace(f_mm=41.0), max_radius_px=250.0)
    # Few pairs and the uncorrected k1 within 250 px: a loose 0.05 mm check.
    assert res.f_mm == pytest.approx(truth.f_mm, abs=0.05)
