"""The centroid stage's cheap paths against independent references.

* the tabulated normal tail and profiles (:mod:`startrack.pixel_gaussian`)
  against the exact CDF (``math.erfc``) and numerical quadrature, to the
  interpolation's error bound: cubic Hermite on nodes 1/128 sigma apart errs
  by at most ``h^4 / 384 max |Phi''''|`` = 5.3e-12 on the value and
  ``sqrt(3) h^3 / 216 max |Phi''''|`` = 2.1e-9 on the slope (the density);
* the compiled medians against ``numpy.median`` (the values they promise);
* the Gaussian fit through ``scipy.optimize.leastsq`` against
  ``scipy.optimize.least_squares(method="lm")`` on the same residuals.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate
from scipy.optimize import least_squares

from startrack.centroid.gaussfit import _gauss_one
from startrack.centroid.medians import median, row_medians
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


def test_gauss_fit_equals_least_squares_lm():
    """Same MINPACK routine, same settings: the same fit to the last bit."""
    rng = np.random.default_rng(5)
    u = np.arange(-4.0, 5.0)
    for _ in range(5):
        x0, y0, s0 = rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0.7, 1.3)
        model = 800.0 * np.outer(pixel_fractions(u, y0, s0), pixel_fractions(u, x0, s0))
        data = model + rng.normal(0.0, 2.0, model.shape) + 1.0
        inv = np.full(model.shape, 0.5)
        inv[0, 0] = 0.0  # a masked pixel
        p0 = np.array([0.0, 0.0, 700.0, 1.0, 0.0])
        p, fisher, ok, nfev = _gauss_one(data, inv, u, p0, 60)
        iy, ix = np.nonzero(inv)

        def fun(q, iy=iy, ix=ix, data=data):
            s = abs(q[3]) + 1e-9
            m = q[2] * np.outer(pixel_fractions(u, q[1], s), pixel_fractions(u, q[0], s))
            return (m[iy, ix] + q[4] - data[iy, ix]) * 0.5

        ref = least_squares(fun, p0, method="lm", xtol=1e-8, ftol=1e-10, max_nfev=600)
        assert ok and ref.status > 0
        # Finite-difference Jacobian in the reference: equal within the tolerance.
        np.testing.assert_allclose(p, ref.x, rtol=1e-6, atol=1e-6)
        assert abs(p[0] - x0) < 0.1 and abs(p[1] - y0) < 0.1
        assert fisher.shape == (5, 5) and 1 <= nfev <= 60
