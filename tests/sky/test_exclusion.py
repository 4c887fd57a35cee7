"""Exclusion geometry and stray light against independent computations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.camera import Camera
from startrack.errors import ConfigError
from startrack.sky.bodies import EARTH_RADIUS_KM, SUN_V_MAG_AT_1AU, earth_limb
from startrack.sky.exclusion import ExclusionAngles, exclusion, off_axis_angle_rad
from startrack.sky.stray_light import (
    EARTH_ALBEDO,
    PointSourceTransmittance,
    earth_stray_light_e_per_px_s,
    photon_irradiance,
    stray_light_e_per_px_s,
    stray_light_gradient,
)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rotate_toward(a, b, angle_rad):
    """Unit vector at ``angle_rad`` from ``a`` in the plane of a and b."""
    a, b = _unit(a), _unit(b)
    perp = _unit(b - np.sum(a * b, -1, keepdims=True) * a)
    return np.cos(angle_rad)[..., None] * a + np.sin(angle_rad)[..., None] * perp


def test_off_axis_angles_match_astropy_separation():
    import astropy.units as u
    from astropy.coordinates import SkyCoord

    rng = np.random.default_rng(1)
    a, b = _unit(rng.normal(size=(200, 3))), _unit(rng.normal(size=(200, 3)))
    ca = SkyCoord(x=a[:, 0], y=a[:, 1], z=a[:, 2], representation_type="cartesian")
    cb = SkyCoord(x=b[:, 0], y=b[:, 1], z=b[:, 2], representation_type="cartesian")
    ref = ca.separation(cb).to_value(u.rad)
    assert np.allclose(off_axis_angle_rad(a, b), ref, atol=1e-12)
    # Tiny angles keep full precision (arccos of a dot product would not).
    tiny = _rotate_toward(a, b, np.full(200, 1e-9))
    assert np.allclose(off_axis_angle_rad(a, tiny), 1e-9, rtol=1e-6)


def test_sun_and_moon_exclusion_flags_at_the_half_angles():
    rng = np.random.default_rng(2)
    sun, moon = _unit(rng.normal(size=(6, 3))), _unit(rng.normal(size=(6, 3)))
    sun_off = np.radians([44.9, 45.1, 90.0, 10.0, 120.0, 60.0])
    bore = _rotate_toward(sun, moon, sun_off)
    res = exclusion(bore, sun_direction=sun, moon_direction=moon)
    assert np.allclose(res.sun_angle_rad, sun_off, atol=1e-12)
    moon_deg = np.degrees(res.moon_angle_rad)
    for i in range(6):
        expected = tuple(
            name
            for name, excl in (("sun", sun_off[i] < np.radians(45)), ("moon", moon_deg[i] < 15))
            if excl
        )
        assert res.excluded[i] == expected
    assert np.all(np.isnan(res.earth_limb_angle_rad))  # no spacecraft position given
    narrow = exclusion(bore, sun_direction=sun, angles=ExclusionAngles(sun_deg=5.0))
    assert all("sun" not in e for e in narrow.excluded[:3])


def test_earth_limb_angle_matches_a_brute_force_limb_circle():
    """Independent: the limb is the circle of tangent points; take the nearest of 20,000."""
    rng = np.random.default_rng(3)
    r = _unit(rng.normal(size=3)) * (EARTH_RADIUS_KM + 550.0)
    d = np.linalg.norm(r)
    nadir = -r / d
    # Tangent points: at angle rho from nadir, all azimuths.
    rho = math.asin(EARTH_RADIUS_KM / d)
    x = _unit(np.cross(nadir, [0.0, 0.0, 1.0]))
    y = np.cross(nadir, x)
    phi = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    circle = math.cos(rho) * nadir + math.sin(rho) * (
        np.cos(phi)[:, None] * x + np.sin(phi)[:, None] * y
    )
    bores = _unit(rng.normal(size=(40, 3)))
    rho_ours, limb_dir, limb_angle = earth_limb(np.tile(r, (40, 1)), bores)
    assert np.allclose(rho_ours, rho)
    brute = np.array([off_axis_angle_rad(b, circle).min() for b in bores])
    inside = off_axis_angle_rad(bores, nadir) < rho
    assert np.allclose(np.abs(limb_angle), brute, atol=2e-4)  # grid step 3e-4 rad
    assert np.all((limb_angle < 0) == inside)
    # The returned limb point is on the circle.
    assert np.allclose(off_axis_angle_rad(limb_dir, nadir), rho, atol=1e-12)
    # From 400 km the Earth is 140 deg across.
    rho400 = earth_limb([0, 0, EARTH_RADIUS_KM + 400.0], [1.0, 0, 0])[0]
    assert np.degrees(rho400) == pytest.approx(70.2, abs=0.1)


def test_earth_exclusion_uses_the_limb_plus_atmosphere():
    r = np.array([EARTH_RADIUS_KM + 500.0, 0.0, 0.0])
    rho_atm = math.asin((EARTH_RADIUS_KM + 100.0) / np.linalg.norm(r))
    from_nadir = rho_atm + np.radians([24.9, 25.1])  # limb angles 24.9 and 25.1 deg
    bore = np.stack([-np.cos(from_nadir), np.sin(from_nadir), np.zeros(2)], -1)  # nadir is -x
    res = exclusion(bore, observer_gcrs_position_km=r)
    assert np.degrees(res.earth_limb_angle_rad) == pytest.approx([24.9, 25.1])
    assert res.excluded == (("earth",), ())


def test_pst_table_interpolates_in_log_and_holds_beyond_the_ends():
    pst = PointSourceTransmittance(off_axis_deg=(10.0, 20.0, 40.0), pst=(1e-3, 1e-7, 1e-9))
    assert pst(np.radians(15.0)) == pytest.approx(1e-5, rel=1e-12)  # geometric mean
    assert pst(np.radians(30.0)) == pytest.approx(1e-8, rel=1e-12)
    assert pst(np.radians([0.0, 5.0, 90.0])) == pytest.approx([1e-3, 1e-3, 1e-9])
    assert pst.log_slope_per_rad(np.radians(15.0)) == pytest.approx(
        math.log(1e-4) / math.radians(10.0)
    )
    default = PointSourceTransmittance()
    assert default(np.radians(35.0)) == pytest.approx(1e-8)
    assert np.all(np.diff(default(np.radians(np.arange(10, 90)))) <= 0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"off_axis_deg": (10.0,), "pst": (1e-3,)}, "length"),
        ({"off_axis_deg": (20.0, 10.0), "pst": (1e-3, 1e-4)}, "increase"),
        ({"off_axis_deg": (10.0, 20.0), "pst": (1e-3, 0.0)}, "> 0"),
    ],
)
def test_bad_pst_tables_are_refused(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        PointSourceTransmittance(**kwargs)


def test_sun_stray_light_by_hand():
    """Sun 40 deg off-axis, default PST 3e-9: photons x pixel area x QE."""
    photons_per_m2_s = 1.9e10 * 10 ** (0.4 * 26.74)  # V = -26.74 at 1 au
    expected = 3e-9 * photons_per_m2_s * (15e-6) ** 2 * 0.6
    ours = stray_light_e_per_px_s(np.radians(40.0), SUN_V_MAG_AT_1AU, pixel_pitch_mm=0.015)
    assert ours == pytest.approx(expected, rel=1e-9)
    assert 50 < ours < 5000  # a few hundred e-/px/s: 10x the zodiacal sky
    assert photon_irradiance(0.0) == pytest.approx(1.9e10)


def test_earth_stray_light_matches_far_field_lambert_sphere():
    """Far away and fully lit, a Lambert sphere gives E = (2/3) A E_sun (R/d)^2."""
    d = 1.0e8  # km: corrections of order R/d = 6e-5
    r = np.array([d, 0.0, 0.0])
    flat = PointSourceTransmittance(off_axis_deg=(0.0, 180.0), pst=(1e-6, 1e-6))
    ours = earth_stray_light_e_per_px_s(
        [-1.0, 0.0, 0.0],
        r,
        [1.0, 0.0, 0.0],
        pixel_pitch_mm=0.015,
        quantum_efficiency=1.0,
        pst=flat,
    )
    e_sun = photon_irradiance(SUN_V_MAG_AT_1AU)
    expected = 1e-6 * (2 / 3) * EARTH_ALBEDO * e_sun * (EARTH_RADIUS_KM / d) ** 2 * (15e-6) ** 2
    assert ours[0] == pytest.approx(expected, rel=2e-3)
    # Night side: no light.
    dark = earth_stray_light_e_per_px_s(
        [-1.0, 0, 0], r, [-1.0, 0, 0], pixel_pitch_mm=0.015, quantum_efficiency=1.0, pst=flat
    )
    assert dark[0] < 1e-3 * ours[0]


def test_earth_stray_light_matches_scipy_quadrature_in_low_orbit():
    """Near field, PST varying across the disk: against scipy's dblquad of the same integral."""
    from scipy.integrate import dblquad

    pst = PointSourceTransmittance()
    r = np.array([0.0, 0.0, EARTH_RADIUS_KM + 600.0])
    bore = _unit([1.0, 0.0, 0.3])  # ~17 deg above the horizon
    sun = _unit([0.3, 0.2, 1.0])
    ours = earth_stray_light_e_per_px_s(bore, r, sun, pixel_pitch_mm=0.015, quantum_efficiency=1.0)
    d = np.linalg.norm(r)
    nadir = -r / d
    rho = math.asin(EARTH_RADIUS_KM / d)
    x = _unit(np.cross(nadir, [1.0, 0.0, 0.0]))
    y = np.cross(nadir, x)
    e_sun = photon_irradiance(SUN_V_MAG_AT_1AU)

    log_pst = np.log10(pst.pst)
    r_, n_, x_, y_, s_, b_ = (tuple(map(float, v)) for v in (r, nadir, x, y, sun, bore))

    def dot(a, b):
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    def integrand(t, phi):
        ct, st, cp, sp = math.cos(t), math.sin(t), math.cos(phi), math.sin(phi)
        v = tuple(ct * n_[i] + st * (cp * x_[i] + sp * y_[i]) for i in range(3))
        b = dot(r_, v)
        along = -b - math.sqrt(max(b * b - (d * d - EARTH_RADIUS_KM**2), 0.0))
        normal = tuple((r_[i] + along * v[i]) / EARTH_RADIUS_KM for i in range(3))
        lit = max(dot(normal, s_), 0.0)
        theta = math.degrees(math.acos(max(-1.0, min(1.0, dot(v, b_)))))
        p = 10.0 ** float(np.interp(theta, pst.off_axis_deg, log_pst))
        return p * EARTH_ALBEDO / math.pi * e_sun * lit * st

    ref, _ = dblquad(integrand, 0.0, 2 * np.pi, 0.0, rho, epsabs=0, epsrel=1e-3)
    assert ours[0] == pytest.approx(ref * (15e-6) ** 2, rel=0.03)


def test_gradient_follows_the_pst_across_a_small_field():
    """1-deg camera: the gradient equals the PST change between the frame's edges."""
    cam = Camera.from_fov(fov_deg=1.0, width_px=512, height_px=512, pitch_mm=0.015)
    pst = PointSourceTransmittance()
    theta = np.radians(30.0)
    # Toward camera +x: pixels at small x_px look that way (x = x0 - f sx/sz).
    body = np.array([np.sin(theta), 0.0, np.cos(theta)])
    gx, gy = stray_light_gradient(body, camera=cam, pst=pst)
    left = cam.pixel_to_vector(-0.5, 255.5)
    right = cam.pixel_to_vector(511.5, 255.5)
    expected = (pst(off_axis_angle_rad(right, body)) - pst(off_axis_angle_rad(left, body))) / pst(
        theta
    )
    assert gx < 0  # brighter toward the body
    assert gx == pytest.approx(expected, rel=0.05)
    assert abs(gy) < 1e-6 * abs(gx)
