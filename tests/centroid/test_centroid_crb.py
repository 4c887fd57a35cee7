"""The Cramer-Rao bound against closed forms, and the estimators against the bound.

Closed forms (well-sampled Gaussian, sigma >> 1 px, with fixed flux/background):
photon-limited ``sigma_x = s_a / sqrt(N)`` (``s_a^2 = s^2 + 1/12``) and
background-limited ``sigma_x = sqrt(8 pi) s_a^2 b / N`` (``b`` the noise per
pixel); Mortensen et al. (2010) give the least-squares excess.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.centroid import crb_position, thompson_sigma_px
from startrack.centroid.methods import extract_stamps, measure_gauss, measure_iwcog, measure_wcog


def test_crb_photon_limited_closed_form():
    s, n = 3.0, 1e6
    sx, sy = crb_position(n, s, 0.0, 1e-6, fit_width=False)
    expect = math.sqrt(s**2 + 1 / 12) / math.sqrt(n)
    assert sx[0] == pytest.approx(expect, rel=0.01)
    assert sy[0] == pytest.approx(expect, rel=0.01)


def test_crb_background_limited_closed_form():
    s, n, b = 3.0, 100.0, 1e4  # background variance 1e4 e^2 >> star
    sx, _ = crb_position(n, s, 0.0, math.sqrt(b), fit_width=False)
    sa2 = s**2 + 1 / 12
    expect = math.sqrt(8 * math.pi * sa2**2 * b) / n
    assert sx[0] == pytest.approx(expect, rel=0.02)


def test_crb_below_mortensen_least_squares():
    flux = np.array([300.0, 3000.0, 30000.0])
    crb, _ = crb_position(flux, 1.5, 20.0, 5.0)
    lsq = thompson_sigma_px(flux, 1.5, math.sqrt(20.0 + 25.0))
    assert np.all(crb < lsq)
    # ... by the least-squares excess, at most sqrt(16/9) when photons dominate.
    assert np.all(lsq / crb < 1.5)


def test_crb_rejects_bad_input():
    with pytest.raises(ValueError, match="sigma"):
        crb_position(100.0, -1.0, 1.0, 1.0)


def _monte_carlo_stamps(star_image, sigma, flux, n, rng):
    gen = np.random.default_rng(rng)
    data, xt, yt = [], [], []
    for k in range(n):
        x, y = 12 + gen.uniform(-0.5, 0.5), 12 + gen.uniform(-0.5, 0.5)
        img = star_image((25, 25), x, y, flux, sigma, background_e=20.0, read_noise_e=5.0, rng=k)
        data.append(img)
        xt.append(x)
        yt.append(y)
    imgs = np.array(data)
    stacked = imgs.reshape(n * 25, 25)  # stack vertically: stamp k centred at row 12 + 25k
    st = extract_stamps(
        stacked,
        np.full(n, 12),
        12 + 25 * np.arange(n),
        4,
        background_adu=np.full(n, 20.0),
        noise_adu=np.full(n, math.sqrt(45.0)),
    )
    return st, np.array(xt) - 12, np.array(yt) - 12


@pytest.mark.parametrize(
    ("sigma", "flux"), [(0.7, 400.0), (1.0, 2000.0), (1.0, 30000.0), (1.6, 3000.0)]
)
def test_iwcog_and_gauss_reach_crb_on_analytic_stars(star_image, sigma, flux):
    n = 200
    st, dx_true, dy_true = _monte_carlo_stamps(star_image, sigma, flux, n, rng=1)
    crb, _ = crb_position(np.full(n, flux), sigma, 20.0, 5.0, x_px=dx_true, y_px=dy_true)
    for res in (
        measure_iwcog(st, psf_sigma_px=sigma),
        measure_gauss(st, psf_sigma_px=sigma),
    ):
        ex = res.dx_px - dx_true
        assert np.isfinite(ex).all()
        # RMS / CRB within 1.15 (statistical 1-sigma of the ratio: 5 %).
        assert math.sqrt(np.mean((ex / crb) ** 2)) <= 1.15
        # Honest uncertainties: pull standard deviation ~1.
        assert 0.85 <= np.std(ex / res.sigma_x_px) <= 1.15
        assert abs(np.mean(ex)) <= 3 * np.mean(crb) / math.sqrt(n) + 1e-3


def test_wcog_within_reach_of_crb(star_image):
    n = 300
    st, dx_true, _ = _monte_carlo_stamps(star_image, 1.0, 2000.0, n, rng=2)
    crb, _ = crb_position(np.full(n, 2000.0), 1.0, 20.0, 5.0, x_px=dx_true)
    ex = measure_wcog(st, psf_sigma_px=1.0).dx_px - dx_true
    assert math.sqrt(np.mean((ex / crb) ** 2)) <= 1.6
