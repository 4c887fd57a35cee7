"""The centroid stage's cheap paths against independent references.

* the tabulated normal tail and profiles (:mod:`startrack.pixel_gaussian`)
  against the exact CDF (``math.erfc``) and numerical quadrature, to the
  interpolation's error bound: cubic Hermite on nodes 1/128 sigma apart errs
  by at most ``h^4 / 384 max |Phi''''|`` = 5.3e-12 on the value and
  ``sqrt(3) h^3 / 216 max |Phi''''|`` = 2.1e-9 on the slope (the density);
* the compiled medians against ``numpy.median`` (the values they promise).

The Gaussian fit has its own tests (``test_centroid_gaussfit.py``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from startrack.medians import median, row_medians
from startrack.pixel_gaussian import (
    fill_fractions_and_derivatives_tabulated,
    fill_fractions_tabulated,
    pixel_edges,
    pixel_fractions,
    tabulated_tail,
)

# Interpolation bounds (max |Phi''''| = max |z^3 - 3z| phi(z) = 0.551 at z = 0.742).
_H = 1.0 / 128.0
_VALUE_BOUND = _H**4 / 384.0 * 0.552
_SLOPE_BOUND = math.sqrt(3.0) * _H**3 / 216.0 * 0.552


def test_tabulated_tail_within_its_interpolation_bound():
    z = np.linspace(-9.5, 9.5, 200_001)
    exact = np.array([0.5 * math.erfc(abs(v) / math.sqrt(2.0)) for v in z])
    got = np.array([tabulated_tail(v) for v in z])
    assert np.max(np.abs(got - exact)) <= _VALUE_BOUND
    assert math.isnan(tabulated_tail(math.nan))
    assert tabulated_tail(40.0) == 0.0


@pytest.mark.parametrize(("centre", "sigma"), [(0.0, 0.7), (0.31, 1.3), (-2.4, 0.45)])
def test_tabulated_profiles_and_derivatives_match_quadrature(centre, sigma):
    u = np.arange(-6.0, 7.0)
    edges = pixel_edges(u)
    e, dc, ds = (np.empty(u.size) for _ in range(3))
    fill_fractions_and_derivatives_tabulated(edges, centre, sigma, e, dc, ds)
    only = np.empty(u.size)
    fill_fractions_tabulated(edges, centre, sigma, only)
    np.testing.assert_array_equal(only, e)

    def pdf(t, c):
        return math.exp(-0.5 * ((t - c) / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))

    ref = np.array(
        [integrate.quad(pdf, v - 0.5, v + 0.5, args=(centre,), epsrel=1e-13)[0] for v in u]
    )
    # Two tails per pixel, each within the bound.
    assert np.max(np.abs(e - ref)) <= 2.0 * _VALUE_BOUND
    # dE/dc = -(phi(z_b) - phi(z_a)) / s: two densities, each within the slope bound.
    dens = np.array([pdf(v, centre) * sigma for v in edges])
    ref_dc = -(dens[1:] - dens[:-1]) / sigma
    assert np.max(np.abs(dc - ref_dc)) <= 2.0 * _SLOPE_BOUND / sigma
    # The exact kernel agrees with quadrature far tighter: the table is the only error.
    np.testing.assert_allclose(pixel_fractions(u, centre, sigma), ref, rtol=1e-9, atol=1e-300)


@pytest.mark.parametrize("n", [1, 2, 7, 256, 257])
def test_medians_equal_numpy(n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=(3, n))
    assert median(a[0]) == float(np.median(a[0]))
    np.testing.assert_array_equal(row_medians(a), np.median(a, axis=1))
    a[1, n // 2] = np.nan
    assert math.isnan(row_medians(a)[1])
    assert math.isnan(median(np.zeros(0)))
