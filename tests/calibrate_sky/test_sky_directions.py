"""World directions of a frame: refraction inverse, first-order compression, round trips, WCS."""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.calibrate.ground.field import (
    FieldSite,
    apply_refraction,
    enu_directions,
    icrs_from_enu,
    remove_refraction,
)
from startrack.calibrate.sky.directions import FrameSky, icrs_directions, world_directions
from startrack.catalog import radec_to_vectors

SITE = FieldSite(
    latitude_deg=52.2, longitude_deg=4.4, height_m=0.0, pressure_hpa=1013.0, temperature_c=12.0
)
TIME = "2024-03-10T22:00:00"


def _angle_rad(a, b):
    """Angles between unit vectors (arctan2: exact at small angles, unlike arccos)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def _enu(z_deg, az_deg):
    z, a = np.radians(z_deg), np.radians(az_deg)
    return np.stack([np.sin(z) * np.sin(a), np.sin(z) * np.cos(a), np.cos(z)], -1)


def test_remove_refraction_inverts_apply():
    z = np.linspace(0.0, 85.0, 50)
    vac = _enu(z, np.linspace(0, 300, 50))
    back = remove_refraction(apply_refraction(vac, SITE), SITE)
    assert np.max(_angle_rad(back, vac)) < 1e-11


def test_refraction_matches_astropy():
    """Vacuum AltAz + apply_refraction = astropy's refracted AltAz (its own ERFA path)."""
    rng = np.random.default_rng(0)
    u = radec_to_vectors(rng.uniform(0, 2 * np.pi, 400), np.arcsin(rng.uniform(-1, 1, 400)))
    vac = enu_directions(u, TIME, SITE, refraction=False)
    up = vac[:, 2] > math.sin(math.radians(15.0))  # z < 75 deg
    ours = apply_refraction(vac[up], SITE)
    theirs = enu_directions(u[up], TIME, SITE, refraction=True)
    arcsec = np.degrees(_angle_rad(ours, theirs)) * 3600
    # Both are ERFA's refco law, solved differently (astropy's atioq iterates
    # it twice): a few mas, 1e-4 px for the ESA frames.
    assert np.max(arcsec) < 5e-3


@pytest.mark.parametrize("z_deg", [20.0, 30.0, 50.0, 65.0])
def test_first_order_compression(z_deg):
    """Refraction R = A tan z + B tan^3 z shrinks a small field by 1 - A - B tan^2 z
    horizontally and by dR/dz more vertically: the absorbed model's compression is
    e = A tan^2 z + B tan^2 z (3 sec^2 z - 1), to first order in A; the second-order
    terms are A^2 sec^2 z (sec^2 z + 2 tan^2 z): 1e-6 at z = 50 deg, 4e-4 px at the
    ESA frames' edge."""
    a, b = SITE.refraction_coefficients()
    z = math.radians(z_deg)
    t2, s2 = math.tan(z) ** 2, 1.0 / math.cos(z) ** 2
    pts_v = _enu(np.array([z_deg - 0.5, z_deg + 0.5]), np.array([0.0, 0.0]))
    # Horizontal pair: same zenith distance, azimuths 1 deg of arc apart.
    daz = math.degrees(math.radians(0.5) / math.sin(z))
    pts_h = _enu(np.array([z_deg, z_deg]), np.array([-daz, daz]))

    def sep(p):
        return float(_angle_rad(p[0], p[1]))

    ratio_v = sep(apply_refraction(pts_v, SITE)) / sep(pts_v)
    ratio_h = sep(apply_refraction(pts_h, SITE)) / sep(pts_h)
    second = a**2 * s2 * (s2 + 2 * t2)
    assert 1 - ratio_h == pytest.approx(a + b * t2, abs=2 * a**2 * s2)
    e = ratio_h - ratio_v
    assert e == pytest.approx(a * t2 + b * t2 * (3 * s2 - 1), abs=second)


def test_enu_icrs_round_trip():
    rng = np.random.default_rng(1)
    u = radec_to_vectors(rng.uniform(0, 2 * np.pi, 50), np.arcsin(rng.uniform(-1, 1, 50)))
    back = icrs_from_enu(enu_directions(u, TIME, SITE, refraction=False), TIME, SITE)
    mas = np.degrees(_angle_rad(back, u)) * 3.6e6
    assert np.max(mas) < 1.0


@pytest.mark.parametrize("axes", ["icrs", "apparent", "observed"])
def test_world_round_trip(axes):
    sky = FrameSky(time=TIME, time_source="test", site=SITE)
    rng = np.random.default_rng(2)
    vac = enu_directions(
        radec_to_vectors(rng.uniform(0, 2 * np.pi, 200), np.arcsin(rng.uniform(-1, 1, 200))),
        TIME,
        SITE,
        refraction=False,
    )
    keep = vac[:, 2] > 0.3  # above the horizon
    u = icrs_from_enu(vac[keep], TIME, SITE)
    w = world_directions(u, sky, axes)
    back = icrs_directions(w, sky, axes)
    mas = np.degrees(_angle_rad(back, u)) * 3.6e6
    assert np.max(mas) < 1.0
    if axes == "apparent":
        # Annual aberration: up to 20.5 arcsec.
        moved = np.degrees(_angle_rad(w, u)) * 3600
        assert 5.0 < np.max(moved) < 21.0


def test_frame_sky_axes():
    assert FrameSky().axes(model_refraction=True) == "icrs"
    assert FrameSky(time=TIME).axes(model_refraction=True) == "apparent"
    assert FrameSky(time=TIME, site=SITE).axes(model_refraction=True) == "observed"
    assert FrameSky(time=TIME, site=SITE).axes(model_refraction=False) == "apparent"


@pytest.mark.parametrize("convert", [world_directions, icrs_directions])
def test_unknown_world_axes_named_first(convert):
    """An unknown axes name is reported as such, also for a frame without time or site."""
    from startrack.errors import ConfigError

    u = radec_to_vectors(np.array([10.0]), np.array([20.0]))
    with pytest.raises(
        ConfigError, match=r"unknown world axes 'galactic'; allowed: icrs, apparent, observed"
    ):
        convert(u, FrameSky(), "galactic")
