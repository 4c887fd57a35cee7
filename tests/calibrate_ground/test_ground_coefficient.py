"""Coefficient method (eq. 2): residual against radius, order and field of view."""

from __future__ import annotations

import math

import pytest

from startrack.calibrate.ground.coefficient import coefficient_grid, fit_coefficients
from startrack.calibrate.ground.equipment import (
    LabSetup,
    Mounting,
    PointMeasure,
    Turntable,
    seed_truth_camera,
)
from startrack.camera import Camera

SIGMA_PX = 0.1
K = 10


def _camera(fov_deg: float, *, distorted: bool = True) -> Camera:
    cam = Camera.from_fov(
        fov_deg=fov_deg, width_px=1024, height_px=1024, pitch_mm=0.015, x0_mm=0.075, y0_mm=0.045
    )
    return cam.replace(k1_per_mm2=seed_truth_camera().k1_per_mm2) if distorted else cam


def _setup(cam: Camera, seed: int = 1) -> LabSetup:
    return LabSetup(
        measure=PointMeasure(camera=cam, sigma_px=SIGMA_PX),
        turntable=Turntable(angle_error_arcsec=1.0, wobble_arcsec=0.5),
        mounting=Mounting.random(rng=seed),
    )


def _noise_floor_px(cam: Camera, n_points: int, n_coef: int) -> float:
    """Expected 2-D RMS fit residual from centroid noise and turntable errors alone."""
    scale = cam.f_mm / cam.pitch_mm / 206264.806
    per_point = 2 * SIGMA_PX**2 / K + (scale * 1.0) ** 2 + 2 * (scale * 0.5) ** 2
    return math.sqrt(per_point * (1 - n_coef / (2 * n_points)))


def test_grid_lands_where_commanded():
    cam = seed_truth_camera().replace(k1_per_mm2=0.0)
    setup = LabSetup(
        measure=PointMeasure(camera=cam, sigma_px=0.0),
        turntable=Turntable(angle_error_arcsec=0.0, wobble_arcsec=0.0),
    )
    az, roll = coefficient_grid(cam, n_grid=5, margin_px=10.0)
    obs = setup.observe(az, roll, n_frames=1, rng=0)
    assert obs.x_px.min() == pytest.approx(10.0, abs=1e-6)
    assert obs.y_px.max() == pytest.approx(1013.0, abs=1e-6)


def test_second_order_fails_toward_the_edge_and_fourth_order_fixes_it():
    cam = _camera(20.0)
    setup = _setup(cam)
    r2 = fit_coefficients(setup, order=2, rng=3)
    r4 = fit_coefficients(setup, order=4, observation=r2.observation)
    r5 = fit_coefficients(setup, order=5, observation=r2.observation)
    # The paper's point: residual grows toward the edge of the field.
    assert r2.edge_rms_px > 1.3 * r2.central_rms_px
    assert r2.validation_profile[-1]["rms_px"] > r2.validation_profile[0]["rms_px"]
    # A 4th-order surface removes most (> 95 %) of the edge residual.
    assert r4.edge_rms_px < 0.05 * r2.edge_rms_px
    # Order 5 leaves only noise: the RMS matches the noise floor.
    floor = _noise_floor_px(cam, r5.x_px.size, 42)
    assert r5.rms_px == pytest.approx(floor, rel=0.2)
    assert r5.validation_rms_px < 0.03


def test_second_order_residual_scales_with_field_as_tan_squared():
    # The 2nd-order surface lacks the cubic term of s = -x / sqrt(r^2 + f^2),
    # ~ x r^2 / 2 f^3: for a fixed detector its size in px goes as tan^2(FOV/2).
    edge = {}
    for fov in (10.0, 20.0, 40.0):
        cam = _camera(fov, distorted=False)
        edge[fov] = fit_coefficients(_setup(cam), order=2, rng=4).edge_rms_px
    for lo, hi in ((10.0, 20.0), (20.0, 40.0)):
        expected = (math.tan(math.radians(hi / 2)) / math.tan(math.radians(lo / 2))) ** 2
        assert edge[hi] / edge[lo] == pytest.approx(expected, rel=0.15)


def test_tangent_surface_second_order_is_exact_for_a_pinhole():
    # On the tangent plane a pinhole (+ principal point, rotation) is linear:
    # 2nd order reaches the 0.05 px level in the central half (and everywhere).
    cam = _camera(20.0, distorted=False)
    r = fit_coefficients(_setup(cam), order=2, surface="tangent", rng=5)
    assert r.validation_profile[0]["rms_px"] < 0.05
    assert r.validation_profile[1]["rms_px"] < 0.05
    assert r.central_rms_px == pytest.approx(_noise_floor_px(cam, r.x_px.size, 12), rel=0.2)


def test_wide_field_needs_fifth_order():
    cam = _camera(40.0, distorted=False)
    setup = _setup(cam)
    r3 = fit_coefficients(setup, order=3, rng=6)
    r5 = fit_coefficients(setup, order=5, observation=r3.observation)
    assert r3.edge_rms_px > 5 * r5.edge_rms_px
