"""Availability: Earth-limb and Sun exclusion at the orbit phases a separate geometry predicts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.attitude import from_radec_roll
from startrack.scenario import build_timeline, run_scenario
from startrack.scenario.timeline import EXCLUSION_BITS

R_EARTH_KM = 6378.137
MU = 398600.4418


def _circular_orbit(t_s, *, altitude_km, inclination_deg, raan_deg):
    """Two-body circular orbit from the ascending node at t = 0 (independent of the package)."""
    a = R_EARTH_KM + altitude_km
    u = math.sqrt(MU / a**3) * np.asarray(t_s)
    i, o = math.radians(inclination_deg), math.radians(raan_deg)
    p = np.array([math.cos(o), math.sin(o), 0.0])
    q = np.array([-math.cos(i) * math.sin(o), math.cos(i) * math.cos(o), math.sin(i)])
    return a * (np.cos(u)[:, None] * p + np.sin(u)[:, None] * q), np.degrees(u) % 360


def _angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1)))


ORBIT = {"altitude_km": 550.0, "inclination_deg": 97.6, "raan_deg": 30.0, "j2": False}


def test_inertial_boresight_sees_the_earth_limb_where_geometry_says(make):
    ra, dec = 200.0, 10.0  # near the orbit plane: the Earth passes through the field
    sc = make(
        time={"duration_s": 5800, "rate_hz": 0.1},
        orbit=ORBIT,
        attitude={"law": "inertial", "ra_deg": ra, "dec_deg": dec},
        sensor={"sun_exclusion_deg": 0.0, "moon_exclusion_deg": 0.0},
    )
    tl = build_timeline(sc)
    pos, phase = _circular_orbit(tl.t_s, altitude_km=550.0, inclination_deg=97.6, raan_deg=30.0)
    b = from_radec_roll(ra, dec, 0.0).as_matrix()[2]
    # Nearest point of the limb (100 km of atmosphere): angle to the Earth's
    # centre minus the Earth's angular radius.
    r = np.linalg.norm(pos, axis=1)
    limb = _angle_deg(np.broadcast_to(b, pos.shape), -pos) - np.degrees(
        np.arcsin((R_EARTH_KM + 100.0) / r)
    )
    flagged = (tl.excluded_bits & EXCLUSION_BITS["earth"]) != 0
    clear = np.abs(limb - 20.0) > 0.01
    assert flagged.any() and (~flagged).any()
    np.testing.assert_array_equal(flagged[clear], (limb < 20.0)[clear])
    np.testing.assert_allclose(tl.earth_limb_angle_deg, limb, atol=1e-6)
    # The excluded frames are one arc of the orbit, around the phase where
    # the boresight is most nearly anti-zenith.
    worst = phase[np.argmin(limb)]
    assert np.all(np.abs((phase[flagged] - worst + 180) % 360 - 180) < 90)


def test_nadir_orbit_sees_the_sun_where_geometry_says(make):
    """A noon-midnight orbit (node at the Sun's RA) with a zenith sensor passes the Sun."""
    import astropy.units as u
    from astropy.coordinates import GCRS, get_body
    from astropy.time import Time

    start = "2027-06-01T00:00:00"
    sun0 = get_body("sun", Time(start, scale="utc"))
    raan = float(sun0.ra.deg)
    orbit = dict(ORBIT, raan_deg=raan)
    sc = make(
        time={"duration_s": 5800, "rate_hz": 0.1},
        orbit=orbit,
        sensor={"mount_euler_deg": [180.0, 0.0, 0.0], "moon_exclusion_deg": 0.0},
    )
    tl = build_timeline(sc)
    pos, phase = _circular_orbit(tl.t_s, altitude_km=550.0, inclination_deg=97.6, raan_deg=raan)
    t = Time(start, scale="utc") + tl.t_s * u.s
    sun = get_body("sun", t).transform_to(GCRS(obstime=t)).cartesian.xyz.value.T
    angle = _angle_deg(pos, sun)  # zenith boresight
    flagged = (tl.excluded_bits & EXCLUSION_BITS["sun"]) != 0
    clear = np.abs(angle - 35.0) > 0.01  # aberration and parallax differ by < 6 arcsec
    assert flagged.any() and (~flagged).any()
    np.testing.assert_array_equal(flagged[clear], (angle < 35.0)[clear])
    np.testing.assert_allclose(tl.sun_angle_deg, angle, atol=0.01)
    # The zenith comes closest to the Sun where the orbit plane does: at the
    # phase of the Sun's projection on the plane (here ~22 deg: its declination).
    a = R_EARTH_KM + 550.0
    p_vec, q_vec = pos[0] / a, (pos[1] - pos[0] * np.cos(np.radians(phase[1]))) / a
    q_vec /= np.linalg.norm(q_vec)
    s0 = sun[len(sun) // 2]
    u_star = math.degrees(math.atan2(s0 @ q_vec, s0 @ p_vec)) % 360
    assert abs((phase[np.argmin(angle)] - u_star + 180) % 360 - 180) < 1.0


def test_excluded_frames_are_reported_by_cause(make):
    """The run reports excluded frames as excluded, not as failed identifications."""
    ra, dec = 200.0, 10.0
    sc = make(
        time={"duration_s": 5800, "rate_hz": 0.02},
        orbit=ORBIT,
        attitude={"law": "inertial", "ra_deg": ra, "dec_deg": dec},
        sensor={"sun_exclusion_deg": 0.0, "moon_exclusion_deg": 0.0},
    )
    res = run_scenario(sc, progress=False)
    s = res.summary()
    flagged = (res.timeline.excluded_bits != 0).sum()
    assert s["unavailable_frames"]["excluded"] == flagged > 0
    assert s["availability"] == pytest.approx(1.0 - flagged / len(res.timeline))
    assert s["unavailable"]["failed"] == 0.0
