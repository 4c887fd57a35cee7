"""Attitude conventions, Wahba solvers and attitude errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from startrack.attitude import (
    attitude_error,
    boresight_icrs,
    from_radec_roll,
    quest,
    random_attitudes,
    to_radec_roll,
    wahba_svd,
)
from startrack.catalog import radec_to_vectors
from startrack.errors import AttitudeError


def test_radec_roll_round_trip():
    rng = np.random.default_rng(0)
    ra = rng.uniform(0, 360, 500)
    dec = np.degrees(np.arcsin(rng.uniform(-1, 1, 500)))
    roll = rng.uniform(-180, 180, 500)
    r2, d2, l2 = to_radec_roll(from_radec_roll(ra, dec, roll))
    np.testing.assert_allclose(np.abs(((r2 - ra) + 180) % 360 - 180), 0, atol=1e-9)
    np.testing.assert_allclose(d2, dec, atol=1e-9)
    np.testing.assert_allclose(np.abs(((l2 - roll) + 180) % 360 - 180), 0, atol=1e-9)


def test_matrix_is_the_conventions_product():
    ra, dec, roll = 30.0, 40.0, 50.0

    def rz(a):
        c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
        return np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])

    def rx(b):
        c, s = math.cos(math.radians(b)), math.sin(math.radians(b))
        return np.array([[1, 0, 0], [0, c, s], [0, -s, c]])

    expected = rz(roll) @ rx(90 - dec) @ rz(90 + ra)
    np.testing.assert_allclose(from_radec_roll(ra, dec, roll).as_matrix(), expected, atol=1e-15)


@pytest.mark.parametrize(("ra", "dec"), [(0, 0), (83.8, -5.4), (250, 70), (10, -89)])
def test_boresight_east_north(ra, dec):
    rot = from_radec_roll(ra, dec, 0.0)
    a, d = math.radians(ra), math.radians(dec)
    boresight = radec_to_vectors(a, d)
    east = np.array([-math.sin(a), math.cos(a), 0])
    north = np.array([-math.sin(d) * math.cos(a), -math.sin(d) * math.sin(a), math.cos(d)])
    np.testing.assert_allclose(rot.apply(boresight), [0, 0, 1], atol=1e-14)
    np.testing.assert_allclose(rot.apply(east), [1, 0, 0], atol=1e-14)
    np.testing.assert_allclose(rot.apply(north), [0, 1, 0], atol=1e-14)
    np.testing.assert_allclose(boresight_icrs(rot), boresight, atol=1e-14)
    # A star a little north of the boresight has +y in the camera frame.
    above = radec_to_vectors(a, d + 1e-3) if dec < 89 else None
    if above is not None:
        assert rot.apply(above)[1] > 0


def test_roll_rotates_about_boresight():
    r0 = from_radec_roll(120, 30, 0)
    r1 = from_radec_roll(120, 30, 10)
    delta = r1 * r0.inv()
    np.testing.assert_allclose(delta.as_rotvec(), [0, 0, -math.radians(10)], atol=1e-14)


def test_poles():
    for dec in (90.0, -90.0):
        ra, d, roll = to_radec_roll(from_radec_roll(45.0, dec, 5.0))
        assert d == pytest.approx(dec, abs=1e-12)
        assert ra == 0.0
        back = from_radec_roll(ra, d, roll)
        assert (back * from_radec_roll(45.0, dec, 5.0).inv()).magnitude() < 1e-12


def test_bad_declination():
    with pytest.raises(AttitudeError, match=r"dec_deg must be within \[-90, 90\], got 95"):
        from_radec_roll(0, 95, 0)
    with pytest.raises(AttitudeError, match="finite"):
        from_radec_roll(np.nan, 0, 0)


def _noisy_pairs(true, n, sigma_rad, rng):
    icrs = rng.normal(size=(n, 3))
    icrs /= np.linalg.norm(icrs, axis=1, keepdims=True)
    cam = true.apply(icrs) + rng.normal(scale=sigma_rad, size=(n, 3))
    return cam / np.linalg.norm(cam, axis=1, keepdims=True), icrs


def test_wahba_error_matches_theory():
    # For N isotropic vectors with per-axis noise sigma, the attitude error
    # covariance is sigma^2 (sum (I - r r^T))^-1 ~ sigma^2 * 3/(2N) I, so the
    # RMS angle over 3 axes is sigma * sqrt(9/(2N)) (Shuster 1989).
    rng = np.random.default_rng(42)
    sigma, n = 1e-4, 20
    errs = []
    for true in random_attitudes(300, rng=rng):
        cam, icrs = _noisy_pairs(true, n, sigma, rng)
        errs.append((wahba_svd(cam, icrs) * true.inv()).magnitude())
    rms = np.sqrt(np.mean(np.square(errs)))
    # The projection of 3-D noise onto the sphere keeps 2 of 3 components.
    expected = sigma * math.sqrt(9 / (2 * n))
    assert rms == pytest.approx(expected, rel=0.15)


def test_quest_equals_svd_noiseless_and_noisy():
    rng = np.random.default_rng(5)
    for true in [*random_attitudes(50, rng=rng), Rotation.from_rotvec([math.pi, 0, 0])]:
        icrs = rng.normal(size=(20, 3))
        icrs /= np.linalg.norm(icrs, axis=1, keepdims=True)
        cam = true.apply(icrs)
        w = rng.uniform(0.5, 2, 20)
        q = quest(cam, icrs, weights=w)
        s = wahba_svd(cam, icrs, weights=w)
        assert (q * s.inv()).magnitude() <= 1e-9
        assert (q * true.inv()).magnitude() <= 1e-9
        cam_noisy, icrs_noisy = _noisy_pairs(true, 20, 1e-4, rng)
        assert (
            quest(cam_noisy, icrs_noisy) * wahba_svd(cam_noisy, icrs_noisy).inv()
        ).magnitude() < 1e-9


def test_wahba_validates():
    with pytest.raises(AttitudeError, match="at least 2"):
        wahba_svd([[0, 0, 1]], [[0, 0, 1]])
    with pytest.raises(AttitudeError, match="shape"):
        wahba_svd(np.zeros((3, 3)), np.zeros((4, 3)))


def test_attitude_error_components():
    true = from_radec_roll(50, 20, 30)
    # Pure roll: rotate about the camera boresight by 10 arcsec.
    roll_only = Rotation.from_rotvec([0, 0, math.radians(10 / 3600)]) * true
    cross, roll = attitude_error(true, roll_only)
    assert cross == pytest.approx(0, abs=1e-6)
    assert roll == pytest.approx(10, rel=1e-9)
    # Pure cross-boresight: tilt about camera x by 5 arcsec.
    tilt = Rotation.from_rotvec([math.radians(5 / 3600), 0, 0]) * true
    cross, roll = attitude_error(true, tilt)
    assert cross == pytest.approx(5, rel=1e-9)
    assert roll == pytest.approx(0, abs=1e-6)
    # Sign of roll follows the right-hand rule about +z.
    assert attitude_error(true, Rotation.from_rotvec([0, 0, -1e-5]) * true)[1] < 0
