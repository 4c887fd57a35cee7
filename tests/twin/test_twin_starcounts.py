"""The faint-star model's ingredients against independent references.

* the count slope against Hipparcos's own complete counts in every band of
  galactic latitude (the Hipparcos-2 catalogue, not the model's table);
* ``V - Hp`` against Johnson V of bright stars (Bright Star Catalogue,
  Hoffleit & Warren 1991) with Hipparcos-2's Hp and B-V;
* the survey limits at the values the Hipparcos Input Catalogue states;
* :func:`add_faint_stars` restoring a population from which the survey's
  incompleteness was removed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import ndtr

from startrack.catalog import Catalog
from startrack.twin.faint import (
    FIRST_FAINT_ID,
    INPUT_CATALOGUE_SIGMA_MAG,
    add_faint_stars,
    galactic_lb_deg,
)
from startrack.twin.starcounts import (
    G5_BV_MAG,
    all_sky_counts_per_deg2,
    survey_limit_v_mag,
    v_minus_hp_mag,
)


@pytest.fixture(scope="module")
def hipparcos_v_and_b(catalog):
    from astropy import units as u
    from astropy.coordinates import SkyCoord

    bv = catalog.bv_mag.copy()
    bv[~np.isfinite(bv)] = np.nanmedian(bv)
    v = catalog.mag + v_minus_hp_mag(bv)
    gal = SkyCoord(ra=catalog.ra_rad * u.rad, dec=catalog.dec_rad * u.rad).galactic
    return v, np.abs(gal.b.deg)


_LATITUDE_BANDS_DEG = [(0, 10), (10, 20), (20, 30), (30, 45), (45, 60), (60, 90)]


@pytest.mark.parametrize("b_range_deg", _LATITUDE_BANDS_DEG)
def test_count_slope_matches_hipparcos_at_every_latitude(hipparcos_v_and_b, b_range_deg):
    """d log N / dV at V = 5.5-6.75 (complete everywhere) in each |b| band, against the model's.

    The twin scales the all-sky counts' shape to each field: that holds if
    the slope does not depend on latitude where the counts are known.
    Hipparcos is complete there for every spectral type (the late types'
    survey limit less 2 x 0.25 mag is V = 6.8 at b = 0); the slope's
    1-sigma is the binomial scatter of N(< 5.5) within N(< 6.75).
    """
    v, b = hipparcos_v_and_b
    lo_mag, hi_mag = 5.5, 6.75
    assert hi_mag <= float(survey_limit_v_mag(0.0, 1.0)) - 2 * INPUT_CATALOGUE_SIGMA_MAG
    band = (b >= b_range_deg[0]) & (b < b_range_deg[1])
    n_lo = np.count_nonzero(band & (v < lo_mag))
    n_hi = np.count_nonzero(band & (v < hi_mag))
    slope = math.log10(n_hi / n_lo) / (hi_mag - lo_mag)
    sigma = math.sqrt(1.0 / n_lo - 1.0 / n_hi) / math.log(10.0) / (hi_mag - lo_mag)
    model = math.log10(
        float(all_sky_counts_per_deg2(hi_mag) / all_sky_counts_per_deg2(lo_mag))
    ) / (hi_mag - lo_mag)
    assert abs(slope - model) < 3.0 * sigma, (b_range_deg, slope, model, sigma)


def test_v_minus_hp_against_johnson_v_of_bright_stars(catalog):
    """Bessell (2000)'s V - Hp with Hipparcos-2's Hp and B-V gives the stars' Johnson V.

    V from the Bright Star Catalogue (5th ed., Hoffleit & Warren 1991); the
    tolerance is its 0.01-0.02 mag plus the table's scatter about one colour
    relation (about 0.02 mag), 3 sigma.
    """
    bsc_v_mag = {91262: 0.03, 69673: -0.04, 37826: 1.14, 3179: 2.23, 746: 2.27}
    rows = catalog.index_of(list(bsc_v_mag))
    v = catalog.mag[rows] + v_minus_hp_mag(catalog.bv_mag[rows])
    np.testing.assert_allclose(v, list(bsc_v_mag.values()), atol=0.08)
    # The sign: a K giant is fainter in Hp than in V (Arcturus: 0.11 against -0.04).
    assert catalog.mag[rows[1]] > bsc_v_mag[69673] + 0.1


def test_survey_limits_are_the_input_catalogues():
    """V < 7.9 + 1.1 sin|b| earlier than G5, 7.3 + 1.1 sin|b| for G5 and later (ESA 1997)."""
    assert float(survey_limit_v_mag(0.0, 0.3)) == pytest.approx(7.9)
    assert float(survey_limit_v_mag(0.0, 1.2)) == pytest.approx(7.3)
    assert float(survey_limit_v_mag(-90.0, 0.3)) == pytest.approx(9.0)
    assert float(survey_limit_v_mag(30.0, 1.2)) == pytest.approx(7.85)
    assert float(survey_limit_v_mag(10.0, G5_BV_MAG)) == pytest.approx(7.3 + 1.1 * 0.17365, 1e-4)


def _axis_at_galactic(l_deg: float, b_deg: float) -> np.ndarray:
    from astropy import units as u
    from astropy.coordinates import SkyCoord

    c = SkyCoord(l=l_deg * u.deg, b=b_deg * u.deg, frame="galactic").icrs
    ra, dec = c.ra.rad, c.dec.rad
    return np.array([math.cos(dec) * math.cos(ra), math.cos(dec) * math.sin(ra), math.sin(dec)])


def test_faint_stars_restore_a_population_the_survey_thinned():
    """A field's stars drawn from the counts, thinned as the survey is, are topped up to them.

    The population: 60 % late types (B-V 1.2), 40 % early (B-V 0.3), V to 10,
    at 1.5x the all-sky density, at b = 8 deg; the catalog keeps each star
    with the survey's soft completeness ``Phi((limit - V) / 0.25)``.  The
    catalog plus the added stars must hold the population's count in each
    0.5 mag bin of V from 7 to 9.5 within 3 sigma of its Poisson scatter, and
    the stars added where the early types are complete must be late types.
    """
    rng = np.random.default_rng(5)
    axis = _axis_at_galactic(70.0, 8.0)
    l_deg, b_deg = galactic_lb_deg(axis)
    assert (l_deg, b_deg) == pytest.approx((70.0, 8.0), abs=1e-6)
    radius = math.radians(8.0)
    omega_deg2 = 2 * math.pi * (1 - math.cos(radius)) * (180 / math.pi) ** 2
    grid = np.linspace(4.0, 10.0, 601)
    cum = 1.5 * omega_deg2 * all_sky_counts_per_deg2(grid)
    n_total = rng.poisson(cum[-1] - cum[0])
    v = np.interp(rng.uniform(cum[0], cum[-1], n_total), cum, grid)
    bv = np.where(rng.uniform(size=n_total) < 0.6, 1.2, 0.3)
    kept = rng.uniform(size=n_total) < ndtr(
        (survey_limit_v_mag(b_deg, bv) - v) / INPUT_CATALOGUE_SIGMA_MAG
    )
    hp = v - v_minus_hp_mag(bv)
    ra = np.full(n_total, 0.0)
    catalog = Catalog.from_arrays(
        hip=np.arange(n_total)[kept] + 1,
        ra_rad=ra[kept],
        dec_rad=ra[kept],
        mag=hp[kept],
        bv_mag=bv[kept],
    )
    merged, faint = add_faint_stars(
        catalog, axis_icrs=axis, radius_rad=radius, faint_limit_mag=10.0, rng=1
    )
    assert faint.n_added == len(merged) - len(catalog) > 0
    assert faint.survey_limit_v_mag[1] == pytest.approx(7.3 + 1.1 * math.sin(math.radians(8)))
    merged_v = merged.mag + v_minus_hp_mag(merged.bv_mag)
    edges = np.arange(7.0, 9.51, 0.5)
    truth = np.histogram(v, edges)[0]
    got = np.histogram(merged_v, edges)[0]
    thinned = np.histogram(v[kept], edges)[0]
    assert np.all(thinned[1:] < 0.5 * truth[1:])  # the survey did thin the bins beyond 7.5
    # The catalog is complete below 7.1 (late) and 7.7 (early): the normalisation's
    # Poisson scatter (~900 stars, 3 %) adds to each bin's own.
    sigma = np.sqrt(truth + (0.033 * truth) ** 2)
    assert np.all(np.abs(got - truth) < 3.0 * sigma), (got, truth)
    added = merged.hip >= FIRST_FAINT_ID
    early_complete_v = faint.complete_v_mag[0]
    between = added & (merged_v < early_complete_v - 0.25)
    assert np.count_nonzero(between) > 0
    assert np.all(merged.bv_mag[between] >= G5_BV_MAG)
    # Positions: uniform over the cone.
    vec = merged.vectors[added]
    assert np.min(vec @ axis) >= math.cos(radius) - 1e-12
