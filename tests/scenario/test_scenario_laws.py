"""Attitude laws: nadir (LVLH), inertial, slew, spin, sun-pointing, file; jitter statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from startrack.attitude import from_radec_roll
from startrack.errors import ConfigError
from startrack.scenario import Scenario, build_timeline


def _angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1)))


def test_nadir_zenith_sensor_follows_the_local_vertical(make):
    # An eccentric orbit with J2 drift, so the vertical turns unevenly; a
    # sensor mounted on body -z (x-rotation by 180 deg) looks at the zenith.
    sc = make(
        time={"duration_s": 6000, "rate_hz": 0.1},
        orbit={"eccentricity": 0.02, "arg_perigee_deg": 70.0},
        sensor={"mount_euler_deg": [180.0, 0.0, 0.0]},
    )
    tl = build_timeline(sc)
    zenith = tl.position_km  # the local (geocentric) vertical
    assert np.max(_angle_deg(tl.boresight, zenith)) < 1e-6
    # Body +x lies along the velocity for a circular orbit; here in the orbit
    # plane, perpendicular to the vertical.
    mount = Rotation.from_euler("XYZ", [180.0, 0.0, 0.0], degrees=True)  # R_body_from_sensor
    # Body x in ICRS: R_body^T e_x with R_body = mount R_cam.
    body_x = tl.attitude_nominal.inv().apply(mount.inv().apply([1.0, 0.0, 0.0]))
    h = np.cross(tl.position_km, tl.velocity_km_s)
    along = np.cross(h, tl.position_km)
    assert np.max(_angle_deg(body_x, along)) < 1e-6


def test_nadir_body_rate_is_the_orbit_rate_about_minus_y(make):
    # Two-body: the LVLH frame turns about the orbit normal only (with J2 the
    # node's precession adds ~2e-7 rad/s about the pole).
    sc = make(
        time={"duration_s": 600, "rate_hz": 0.1},
        orbit={"j2": False, "eccentricity": 0.01},
        sensor={"mount_euler_deg": [0.0, 0.0, 0.0]},
    )
    tl = build_timeline(sc)
    r, v = tl.position_km, tl.velocity_km_s
    omega = np.linalg.norm(np.cross(r, v), axis=1) / np.sum(r * r, axis=1)  # h / r^2
    # Sensor = body here; the frame turns about +h = body -y at omega.
    np.testing.assert_allclose(tl.rate_commanded_rad_s[:, 1], -omega, rtol=1e-6)
    np.testing.assert_allclose(tl.rate_commanded_rad_s[:, [0, 2]], 0.0, atol=1e-11)


def test_mount_puts_the_boresight_30_deg_from_zenith(make):
    tl = build_timeline(make(time={"duration_s": 100, "rate_hz": 0.1}))
    np.testing.assert_allclose(_angle_deg(tl.boresight, tl.position_km), 30.0, atol=1e-9)


def test_inertial_slew_and_spin(make):
    law = {"law": "inertial", "ra_deg": 40.0, "dec_deg": -20.0, "roll_deg": 15.0}
    tl = build_timeline(make(time={"duration_s": 10}, attitude=law))
    truth = from_radec_roll(40.0, -20.0, 15.0)
    assert np.max(np.abs((tl.attitude_nominal * truth.inv()).magnitude())) < 1e-12
    # A slew of 30 deg at 0.5 deg/s takes 60 s, then holds.
    slew = {
        "law": "slew",
        "ra_deg": 40.0,
        "dec_deg": -20.0,
        "roll_deg": 15.0,
        "to_ra_deg": 70.0,
        "to_dec_deg": -20.0,
        "to_roll_deg": 15.0,
        "rate_deg_per_s": 0.5,
        "start_s": 10.0,
    }
    tl = build_timeline(make(time={"duration_s": 100, "rate_hz": 2.0}, attitude=slew))
    end = from_radec_roll(70.0, -20.0, 15.0)
    angle = math.degrees((end * truth.inv()).magnitude())
    rate = np.degrees(np.linalg.norm(tl.rate_commanded_rad_s, axis=1))
    moving = (tl.t_s >= 10.0) & (tl.t_s < 10.0 + angle / 0.5)
    np.testing.assert_allclose(rate[moving], 0.5, rtol=1e-9)
    assert np.all(rate[~moving] == 0.0)
    done = tl.t_s >= 10.0 + angle / 0.5
    assert np.max((tl.attitude_nominal[done] * end.inv()).magnitude()) < 1e-9
    # Between two frames the attitude turns by rate * dt (the renderer's convention).
    d = tl.attitude_nominal[moving][1:] * tl.attitude_nominal[moving][:-1].inv()
    np.testing.assert_allclose(np.degrees(d.magnitude()), 0.25, rtol=1e-9)
    spin = {
        "law": "spin",
        "ra_deg": 0.0,
        "dec_deg": 60.0,
        "axis": [0, 0, 1],
        "rate_deg_per_s": 3.0,
    }
    tl = build_timeline(make(time={"duration_s": 20}, attitude=spin))
    # Spinning about the boresight keeps the boresight still and turns the roll.
    assert np.max(_angle_deg(tl.boresight, tl.boresight[0])) < 1e-9
    dq = tl.attitude_nominal[1:] * tl.attitude_nominal[:-1].inv()
    np.testing.assert_allclose(np.degrees(dq.magnitude()), 3.0, rtol=1e-9)


def test_sun_pointing_axis_is_on_the_sun(make):
    """Body +z on the Sun, checked against astropy's own Sun (geocentric, 20 arcsec)."""
    from astropy.coordinates import GCRS, get_body
    from astropy.time import Time

    law = {"law": "sun-pointing", "sun_axis_body": [0, 0, 1], "secondary_axis_body": [1, 0, 0]}
    sc = make(
        time={"duration_s": 3000, "rate_hz": 0.01},
        attitude=law,
        sensor={"mount_euler_deg": [0.0, 0.0, 0.0]},
    )
    tl = build_timeline(sc)
    t = Time(tl.jd_tt1, tl.jd_tt2, format="jd", scale="tt")
    sun = get_body("sun", t).transform_to(GCRS(obstime=t)).cartesian.xyz.value.T
    # Geocentric vs spacecraft: the Sun's parallax from LEO is < 0.01 arcsec.
    assert np.max(_angle_deg(tl.boresight, sun)) * 3600 < 20.0


def test_file_law_interpolates(tmp_path, as_dict):
    q0 = from_radec_roll(10.0, 5.0, 0.0)
    q1 = from_radec_roll(12.0, 5.0, 0.0)
    path = tmp_path / "att.csv"
    path.write_text(
        "t_s,qx,qy,qz,qw\n"
        + "\n".join(f"{t},{','.join(map(str, q.as_quat()))}" for t, q in ((0.0, q0), (20.0, q1)))
        + "\n"
    )
    data = as_dict(
        time={"duration_s": 20, "rate_hz": 1.0}, attitude={"law": "file", "file": "att.csv"}
    )
    tl = build_timeline(Scenario.from_dict(data, base_dir=tmp_path))
    mid = tl.attitude_nominal[10]
    ra_half = from_radec_roll(11.0, 5.0, 0.0)
    assert math.degrees((mid * ra_half.inv()).magnitude()) < 1e-3
    # The rate is the table's: a 2 deg turn about the celestial pole in 20 s.
    rate = np.degrees(np.linalg.norm(tl.rate_commanded_rad_s[5]))
    assert rate == pytest.approx(0.1, rel=1e-6)
    data["time"]["duration_s"] = 40
    with pytest.raises(ConfigError, match="do not cover"):
        Scenario.from_dict(data, base_dir=tmp_path)


def test_jitter_has_the_stationary_variance_and_white_rate():
    """OU jitter: angle variance S tau / 4 and, above 1/(2 pi tau), rate PSD S."""
    from startrack.scenario.jitter import exposure_jitter

    psd, tau = 1e-10, 5.0  # (rad/s)^2/Hz, s
    t = np.arange(200_000) * 0.5
    theta, rate = exposure_jitter(
        t,
        exposure_s=0.05,
        psd_rad2_per_s2_per_hz=psd,
        correlation_s=tau,
        rng=np.random.default_rng(3),
    )
    sigma = math.sqrt(psd * tau / 4.0)
    # 200000 samples with correlation time 5 s (10 samples): ~20000 independent ones.
    assert np.std(theta) == pytest.approx(sigma, rel=4 * math.sqrt(2 / 20000))
    # The mean rate over a 0.05 s exposure, far above the corner: variance ~ (S/2)/T.
    assert np.var(rate) == pytest.approx(0.5 * psd / 0.05, rel=0.05)
