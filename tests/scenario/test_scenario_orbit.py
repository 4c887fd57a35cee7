"""Orbits: two-body period and energy, J2 sun-synchronous drift, sgp4 test vectors, TEME->GCRS."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from startrack.scenario.orbit import (
    EARTH_RADIUS_KM,
    J2,
    KeplerianOrbit,
    TleOrbit,
    teme_to_gcrs_matrix,
)

#: Earth's GM (IERS 2010 / EGM96), km^3/s^2: the analytic references' own value.
EARTH_MU_KM3_S2 = 398600.4418
# 360 deg per tropical year: the mean Sun's motion a sun-synchronous node must follow.
SUN_RATE_DEG_PER_DAY = 360.0 / 365.2422


def test_two_body_period_and_energy():
    orbit = KeplerianOrbit(
        semi_major_axis_km=7200.0,
        eccentricity=0.05,
        inclination_deg=51.6,
        raan_deg=120.0,
        arg_perigee_deg=40.0,
        true_anomaly_deg=10.0,
        j2=False,
    )
    a = orbit.semi_major_axis_km
    period = 2.0 * math.pi * math.sqrt(a**3 / EARTH_MU_KM3_S2)  # Kepler's third law
    t = np.linspace(0.0, period, 97)
    s = orbit.state(t)
    # Back where it started after one period (to 1 mm), and not before.
    assert np.linalg.norm(s.position_km[-1] - s.position_km[0]) < 1e-6
    assert np.min(np.linalg.norm(s.position_km[1:-1] - s.position_km[0], axis=1)) > 10.0
    # Vis-viva: the specific energy is -mu / 2a at every point.
    r = np.linalg.norm(s.position_km, axis=1)
    v = np.linalg.norm(s.velocity_km_s, axis=1)
    energy = 0.5 * v**2 - EARTH_MU_KM3_S2 / r
    np.testing.assert_allclose(energy, -EARTH_MU_KM3_S2 / (2 * a), rtol=1e-12)
    # The angular momentum is sqrt(mu p) and constant.
    h = np.linalg.norm(np.cross(s.position_km, s.velocity_km_s), axis=1)
    np.testing.assert_allclose(h, math.sqrt(EARTH_MU_KM3_S2 * a * (1 - 0.05**2)), rtol=1e-12)
    assert orbit.period_s == pytest.approx(period, rel=1e-12)


def test_velocity_is_the_derivative_of_the_position_with_j2():
    orbit = KeplerianOrbit(
        semi_major_axis_km=6900.0, eccentricity=0.01, inclination_deg=97.5, true_anomaly_deg=30.0
    )
    t = np.array([0.0, 1234.5, 86400.0])
    h = 0.01
    numeric = (orbit.state(t + h).position_km - orbit.state(t - h).position_km) / (2 * h)
    np.testing.assert_allclose(orbit.state(t).velocity_km_s, numeric, atol=1e-8)


def _raan_deg(r, v):
    h = np.cross(r, v)
    return np.degrees(np.arctan2(h[..., 0], -h[..., 1]))


def test_sun_synchronous_raan_drift():
    # 550 km, the published sun-synchronous inclination (97.59 deg; e.g. Wertz,
    # Space Mission Engineering, table 9-13), rounded as in the scenario example.
    orbit = KeplerianOrbit(
        semi_major_axis_km=EARTH_RADIUS_KM + 550.0, inclination_deg=97.6, raan_deg=30.0
    )
    days = np.arange(0.0, 11.0)
    s = orbit.state(days * 86400.0)
    raan = np.unwrap(np.radians(_raan_deg(s.position_km, s.velocity_km_s)))
    rate = np.polyfit(days, np.degrees(raan), 1)[0]
    assert rate == pytest.approx(SUN_RATE_DEG_PER_DAY, rel=0.01)


def test_secular_drift_matches_a_numerical_integration_with_j2():
    """The secular model against an independent integration of the J2 equations of motion."""
    from scipy.integrate import solve_ivp

    a0, inc = EARTH_RADIUS_KM + 550.0, 97.6
    orbit = KeplerianOrbit(semi_major_axis_km=a0, inclination_deg=inc, raan_deg=30.0)
    s0 = orbit.state([0.0])

    def rhs(_, y):
        r = y[:3]
        rn = np.linalg.norm(r)
        z2 = (r[2] / rn) ** 2
        k = 1.5 * J2 * EARTH_MU_KM3_S2 * EARTH_RADIUS_KM**2 / rn**5
        acc = -EARTH_MU_KM3_S2 * r / rn**3 + k * r * np.array([5 * z2 - 1, 5 * z2 - 1, 5 * z2 - 3])
        return np.concatenate([y[3:], acc])

    days = 2.0
    t_eval = np.linspace(0.0, days * 86400.0, 2000)
    sol = solve_ivp(
        rhs,
        (0.0, t_eval[-1]),
        np.concatenate([s0.position_km[0], s0.velocity_km_s[0]]),
        t_eval=t_eval,
        rtol=1e-11,
        atol=1e-9,
        method="DOP853",
    )
    r, v = sol.y[:3].T, sol.y[3:].T
    raan = np.unwrap(np.radians(_raan_deg(r, v)))
    # The osculating node oscillates at twice the orbital rate; a fit over 31 orbits averages it.
    numeric = np.degrees(np.polyfit(t_eval / 86400.0, raan, 1)[0])
    # The integrated orbit's mean elements are the averages of its osculating ones
    # (starting from the mean elements as osculating ones shifts a by ~10 km).
    rn, vn = np.linalg.norm(r, axis=1), np.linalg.norm(v, axis=1)
    a_mean = np.mean(1.0 / (2.0 / rn - vn**2 / EARTH_MU_KM3_S2))
    h = np.cross(r, v)
    i_mean = np.degrees(np.mean(np.arccos(h[:, 2] / np.linalg.norm(h, axis=1))))
    mean = KeplerianOrbit(semi_major_axis_km=a_mean, inclination_deg=i_mean)
    model = math.degrees(mean.secular_rates_rad_s()[0]) * 86400.0
    assert model == pytest.approx(numeric, rel=0.01)


def _tcppver_cases():
    """Satellite number -> (TLE lines, [(tsince_min, r_km, v_km_s), ...]) from sgp4's files."""
    import sgp4

    root = Path(sgp4.__file__).parent
    tle = [ln for ln in (root / "SGP4-VER.TLE").read_text().splitlines() if ln[:2] in ("1 ", "2 ")]
    pairs = {int(tle[k][2:7]): (tle[k][:69], tle[k + 1][:69]) for k in range(0, len(tle), 2)}
    cases: dict[int, list] = {}
    sat = None
    for line in (root / "tcppver.out").read_text().splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1] == "xx":
            sat = int(parts[0])
            cases[sat] = []
        elif sat is not None and len(parts) >= 7:
            vals = [float(p) for p in parts[:7]]
            cases[sat].append((vals[0], np.array(vals[1:4]), np.array(vals[4:7])))
    return pairs, cases


@pytest.mark.parametrize("satnum", [5, 6251, 28057, 8195])
def test_tle_against_the_sgp4_test_vectors(satnum):
    """TEME states of the package's own verification output (tcppver.out, Vallado 2006)."""
    pairs, cases = _tcppver_cases()
    orbit = TleOrbit(*pairs[satnum])
    rows = cases[satnum]
    tsince = np.array([r[0] for r in rows])
    day, frac = orbit.epoch_jd_utc
    r, v = orbit.teme_state(np.full(tsince.size, day), frac + tsince / 1440.0)
    # sgp4's own test tolerance on these fields (tests.py): 2e-7 km, km/s.
    np.testing.assert_allclose(r, np.stack([row[1] for row in rows]), rtol=0, atol=2e-7)
    np.testing.assert_allclose(v, np.stack([row[2] for row in rows]), rtol=0, atol=2e-7)


def test_teme_to_gcrs_agrees_with_astropy():
    import astropy.units as u
    from astropy.coordinates import GCRS, TEME, CartesianRepresentation
    from astropy.time import Time

    from startrack.sky.timescale import offline_iers

    t = Time(["2024-01-01T00:00:00", "2027-06-01T12:00:00"], scale="utc")
    r_teme = np.array([[7000.0, -1200.0, 300.0], [-2500.0, 6000.0, 2800.0]])
    with offline_iers():
        teme = TEME(CartesianRepresentation(r_teme.T * u.km), obstime=t)
        ref = teme.transform_to(GCRS(obstime=t)).cartesian.xyz.to_value(u.km).T
    mats = teme_to_gcrs_matrix(t.utc.jd1, t.utc.jd2, t.tt.jd1, t.tt.jd2)
    ours = np.einsum("tij,tj->ti", mats, r_teme)
    # astropy goes TEME -> ITRS -> GCRS (with UT1 and polar motion, which cancel):
    # 1 cm is 1.4 mas at 7000 km.
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-5)


def test_bad_elements_are_refused():
    from startrack.errors import ConfigError

    with pytest.raises(ConfigError, match="perigee"):
        KeplerianOrbit(semi_major_axis_km=6500.0, eccentricity=0.1)
    with pytest.raises(ConfigError, match="eccentricity"):
        KeplerianOrbit(semi_major_axis_km=7000.0, eccentricity=1.2)
    with pytest.raises(ConfigError, match="two-line"):
        TleOrbit("1 garbage", "2 garbage")
