"""Field observation (3.1): Earth rotation, clock error and refraction, against astropy."""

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


def test_refraction_model_matches_astropy_near_zenith(bright):
    import astropy.units as u
    from astropy.coordinates import SkyCoord
    from astropy.time import Time

    site = FieldSite()
    c = SkyCoord(ra=bright.ra_rad * u.rad, dec=bright.dec_rad * u.rad)
    t0 = Time("2026-03-20T14:00:00")
    vac = _altaz_enu(c, t0, site, refraction=False)
    near = vac[:, 2] > math.cos(math.radians(20))
    obs = _altaz_enu(c[near], t0, site, refraction=True)
    model = apply_refraction(vac[near], site)
    err_arcsec = np.degrees(np.arccos(np.clip(np.sum(model * obs, 1), -1, 1))) * 3600
    assert err_arcsec.max() < 0.05  # vs ~20 arcsec of refraction at z = 20 deg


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
