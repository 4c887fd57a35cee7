"""Field observation (3.1): Earth rotation and clock error against astropy; refraction
against a published ray trace and Bennett's formula."""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.calibrate.ground.equipment import PointMeasure, seed_truth_camera
from startrack.calibrate.ground.field import (
    FieldSite,
    _altaz_enu,
    apply_refraction,
    field_calibration,
    observe_field,
    reduce_to_start_epoch,
)
from startrack.catalog import Catalog


@pytest.fixture(scope="module")
def bright():
    return Catalog.load(mag_limit=6.0)


def test_reduction_to_start_epoch_matches_astropy(bright):
    import astropy.units as u
    from astropy.coordinates import SkyCoord
    from astropy.time import Time

    site = FieldSite()
    sel = np.abs(np.degrees(bright.dec_rad) - 40) < 20
    c = SkyCoord(ra=bright.ra_rad[sel][:200] * u.rad, dec=bright.dec_rad[sel][:200] * u.rad)
    t0 = Time("2026-03-20T14:00:00")
    e0 = _altaz_enu(c, t0, site, refraction=False)
    e1 = _altaz_enu(c, t0 + 1800 * u.s, site, refraction=False)
    red = reduce_to_start_epoch(e0, np.full(len(e0), 1800.0), latitude_deg=site.latitude_deg)
    err_arcsec = np.degrees(np.arccos(np.clip(np.sum(red * e1, 1), -1, 1))) * 3600
    # Sidereal rotation alone reproduces astropy's 30-min motion to < 0.3 arcsec
    # (0.004 px; the residual is the change of aberration/nutation).
    assert err_arcsec.max() < 0.3


def _refracted_altitude_deg(altitude_vac_deg, site: FieldSite) -> np.ndarray:
    """Observed altitude of stars at vacuum altitudes ``altitude_vac_deg`` (due north)."""
    z = np.radians(90.0 - np.asarray(altitude_vac_deg, dtype=float))
    enu = np.stack([np.zeros_like(z), np.sin(z), np.cos(z)], -1)
    return np.degrees(np.arcsin(apply_refraction(enu, site)[:, 2]))


# Ray-traced refraction through a model atmosphere (Hohenkerk & Sinclair 1985,
# NAO Technical Note 63; tabulated in the notes of SOFA/ERFA ``refco``) for
# 1005 hPa, 280.15 K, 80 % relative humidity, 574 nm, latitude 50 deg, sea
# level, lapse rate 6.5 K/km: observed zenith distance (deg), refraction
# (arcsec) and the published deviation of the ``A tan z + B tan^3 z`` law from
# the ray trace at that zenith distance (arcsec), the accuracy this model can reach.
RAYTRACE_ZD_DEG = (10, 20, 30, 40, 45, 50, 55, 60, 65, 70, 72, 74, 76, 78, 80)
RAYTRACE_R_ARCSEC = (10.27, 21.19, 33.61, 48.82, 58.16, 69.28, 82.97, 100.51, 124.23, 158.63,
                     177.32, 200.35, 229.45, 267.44, 319.13)  # fmt: skip
LAW_MINUS_RAYTRACE_ARCSEC = (0.0, 0.01, 0.0, 0.01, 0.02, 0.02, 0.02, 0.03, 0.03, 0.05,
                             0.05, 0.03, -0.02, -0.15, -0.58)  # fmt: skip


def test_refraction_matches_published_ray_trace():
    site = FieldSite(
        pressure_hpa=1005.0, temperature_c=7.0, relative_humidity=0.8, wavelength_um=0.574
    )
    zd_obs = np.array(RAYTRACE_ZD_DEG, dtype=float)
    r_arcsec = np.array(RAYTRACE_R_ARCSEC)
    # A star at vacuum zenith distance zd + R must be seen at zd.
    alt_obs = _refracted_altitude_deg(90.0 - (zd_obs + r_arcsec / 3600.0), site)
    err_arcsec = ((90.0 - zd_obs) - alt_obs) * 3600.0  # > 0: too little refraction
    # Tolerance: the law's own tabulated deviation plus 0.03" (the table's
    # 0.005" rounding twice, and ~0.02" for latitude and lapse rate, which
    # the law omits).  Refraction itself is 10-320".
    tol_arcsec = np.abs(LAW_MINUS_RAYTRACE_ARCSEC) + 0.03
    assert np.all(np.abs(err_arcsec) < tol_arcsec), err_arcsec


@pytest.mark.parametrize(("pressure_hpa", "temperature_c"), [(1010.0, 10.0), (850.0, -10.0)])
def test_refraction_matches_bennett_formula(pressure_hpa, temperature_c):
    # Bennett (1982, J. Navigation 35, 255; Meeus, Astronomical Algorithms,
    # eq. 16.4): R = cot(h + 7.31 / (h + 4.4)) arcmin at apparent altitude h
    # (deg), for 1010 hPa and 10 C, visual light (here 574 nm, dry air); other
    # weather scales it by (P / 1010) (283 / (273 + T)) (Meeus).  Bennett fits
    # Garfinkel's (1967) refraction to 0.07'; the ray trace above, scaled the
    # same way, lies 0.10' below Bennett at h = 10 deg (317.3" vs 323.5"), so
    # the tolerance is 0.12' over 10-80 deg (and scales with the weather).
    site = FieldSite(
        pressure_hpa=pressure_hpa,
        temperature_c=temperature_c,
        relative_humidity=0.0,
        wavelength_um=0.574,
    )
    alt_vac = np.arange(10.0, 80.1, 5.0)
    alt_obs = _refracted_altitude_deg(alt_vac, site)
    r_arcmin = (alt_obs - alt_vac) * 60.0
    scale = pressure_hpa / 1010.0 * 283.0 / (273.0 + temperature_c)
    bennett_arcmin = scale / np.tan(np.radians(alt_obs + 7.31 / (alt_obs + 4.4)))
    assert np.all(np.abs(r_arcmin - bennett_arcmin) < 0.12 * scale), r_arcmin - bennett_arcmin


def test_refraction_bias_when_ignored_and_none_when_modelled(bright):
    truth = seed_truth_camera()
    meas = PointMeasure(camera=truth)
    obs = observe_field(meas, bright, rng=3)
    ignored = field_calibration(obs, truth=truth, model_refraction=False)
    modelled = field_calibration(obs, truth=truth, model_refraction=True)
    vacuum = field_calibration(
        observe_field(meas, bright, site=FieldSite(pressure_hpa=0.0), rng=3),
        truth=truth,
        model_refraction=False,
    )
    # Independent expectation: near the zenith refraction is a radial scale
    # A tan z, so the ignored fit errs by A * r_px; RMS over the detector is
    # A * sqrt(2 * 1024^2 / 12) px, in quadrature with the noise-only error.
    a, _ = FieldSite().refraction_coefficients()
    expected = math.hypot(a * math.sqrt(2 * 1024**2 / 12), vacuum.error_rms_px)
    assert ignored.error_rms_px == pytest.approx(expected, rel=0.15)
    assert ignored.error_rms_px > 2.5 * modelled.error_rms_px
    # Modelled: no bias beyond the noise-only (vacuum) result.
    assert modelled.error_rms_px == pytest.approx(vacuum.error_rms_px, rel=0.15)


def test_clock_jitter_degrades_fit(bright):
    truth = seed_truth_camera()
    meas = PointMeasure(camera=truth)
    rms = {}
    for jitter in (0.0, 2.0):
        obs = observe_field(meas, bright, clock_jitter_s=jitter, duration_s=900, rng=5)
        rms[jitter] = field_calibration(obs, truth=truth).fit_rms_px
    # 2 s of jitter moves stars by ~15 arcsec/s * cos(40 deg) * 2 s ~ 0.3 px.
    scale = 15.04 * math.cos(math.radians(39.9)) * 2.0 / truth.plate_scale_arcsec_per_px
    assert rms[2.0] ** 2 - rms[0.0] ** 2 == pytest.approx(scale**2, rel=0.35)


def test_site_range_names_the_field():
    """Each weather/site field out of range fails naming it and its allowed range."""
    from startrack.errors import ConfigError

    bad = {
        "latitude_deg": (91.0, r"\[-90, 90\], got 91"),
        "height_m": (2e4, r"\[-500, 10000\] m, got 20000"),
        "relative_humidity": (1.5, r"\[0, 1\], got 1.5"),
        "wavelength_um": (0.2, r"\[0.3, 2.5\], got 0.2"),
    }
    for name, (value, allowed) in bad.items():
        with pytest.raises(ConfigError, match=rf"^{name} must be within {allowed}$"):
            FieldSite(**{name: value})
    assert FieldSite(pressure_hpa=0.0).refraction_coefficients() == (0.0, 0.0)
