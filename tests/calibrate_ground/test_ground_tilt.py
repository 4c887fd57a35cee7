"""Detector tilt (seed paper 3.2.3): methods i and ii against the Camera's tilt model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.calibrate.ground.equipment import (
    LabSetup,
    Mounting,
    PointMeasure,
    seed_truth_camera,
)
from startrack.calibrate.ground.principal_point import (
    principal_point_circle,
    principal_point_shrinking,
)
from startrack.calibrate.ground.tilt import tilt_from_circle, tilt_from_shift, tilt_from_star_pair

TILT = math.radians(0.5)


def _angle_diff_deg(a_rad, b_rad):
    return abs((math.degrees(a_rad - b_rad) + 180.0) % 360.0 - 180.0)


def test_tilt_from_shift_inverts_the_law_of_sines():
    # Independent: the two image distances f sin(t)/cos(t -+ a) of a tilted plane.
    f, th, a = 43.3, math.radians(8), math.radians(0.7)
    near = f * math.sin(th) / math.cos(th + a)
    far = f * math.sin(th) / math.cos(th - a)
    alpha, _ = tilt_from_shift((0.5 * (near - far), 0.0), cone_angle_rad=th, f_mm=f)
    assert alpha == pytest.approx(a, rel=1e-9)


@pytest.mark.parametrize("azimuth_deg", [30.0, 200.0])
def test_tilt_method_i_magnitude_and_direction(azimuth_deg):
    truth = seed_truth_camera().replace(tilt_rad=TILT, tilt_azimuth_rad=math.radians(azimuth_deg))
    setup = LabSetup(
        measure=PointMeasure(camera=truth, sigma_px=0.1), mounting=Mounting.random(rng=11)
    )
    pp = principal_point_shrinking(setup, rng=1)
    big = principal_point_circle(setup, cone_angles_deg=8.0, rng=2)
    est = tilt_from_circle(
        big.observations[0].x_px,
        big.observations[0].y_px,
        principal_point_px=(pp.x_px, pp.y_px),
        camera=truth.replace(tilt_rad=0.0),
    )
    # Noise: centre ~0.015 px vs a 0.5 px shift -> ~3% on the tilt (tolerance 20%).
    assert est.tilt_rad == pytest.approx(TILT, rel=0.2)
    assert _angle_diff_deg(est.tilt_azimuth_rad, math.radians(azimuth_deg)) < 10.0
    assert est.tilt_sigma_rad < 0.1 * TILT


@pytest.mark.parametrize("azimuth_deg", [30.0, 290.0])
def test_tilt_method_ii_magnitude_and_direction(azimuth_deg):
    truth = seed_truth_camera().replace(tilt_rad=TILT, tilt_azimuth_rad=math.radians(azimuth_deg))
    est = tilt_from_star_pair(
        PointMeasure(camera=truth), camera=truth.replace(tilt_rad=0.0), rng=5
    )
    assert est.tilt_rad == pytest.approx(TILT, rel=0.2)
    assert _angle_diff_deg(est.tilt_azimuth_rad, math.radians(azimuth_deg)) < 10.0


def test_no_tilt_gives_small_estimate():
    truth = seed_truth_camera()
    est = tilt_from_star_pair(PointMeasure(camera=truth), camera=truth, rng=2)
    # Pure noise: a few sigma of the ~0.01 deg uncertainty, far below 0.5 deg.
    assert est.tilt_rad < 4 * est.tilt_sigma_rad + 1e-6
    assert est.tilt_rad < 0.1 * TILT


def test_image_rotation_moves_the_measured_azimuth():
    rot = math.radians(20)
    truth = seed_truth_camera().replace(
        tilt_rad=TILT, tilt_azimuth_rad=math.radians(60), rotation_rad=rot
    )
    est = tilt_from_star_pair(
        PointMeasure(camera=truth), camera=truth.replace(tilt_rad=0.0), rng=3
    )
    assert _angle_diff_deg(est.tilt_azimuth_rad, math.radians(60) - rot) < 10.0
    assert np.isfinite(est.tilt_rad)
