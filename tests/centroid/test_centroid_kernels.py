"""The shared kernels: pixel-integrated Gaussian, binomial filter, degenerate CoG.

References are independent of the code under test: numerical quadrature of
the Gaussian density (and finite differences of it), ``scipy.ndimage``
correlation with the written-out 3 x 3 kernel.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, ndimage

from startrack.centroid.binomial import binomial_filter, binomial_sum
from startrack.centroid.flags import FLAG_FAILED
from startrack.centroid.methods import measure_cog
from startrack.centroid.stamps import Stamps, extract_stamps
from startrack.pixel_gaussian import (
    pixel_fractions,
    pixel_fractions_and_derivatives,
    pixel_integrated_gaussian_1d,
)


def _quad_fraction(lo, hi, centre, sigma):
    """Integral of the Gaussian density over [lo, hi], by adaptive quadrature."""

    def pdf(t):
        return math.exp(-0.5 * ((t - centre) / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))

    val, _ = integrate.quad(pdf, lo, hi, epsabs=0, epsrel=1e-13, limit=200)
    return val


@pytest.mark.parametrize(("centre", "sigma"), [(0.0, 0.7), (0.31, 1.3), (-2.4, 0.45)])
def test_pixel_fractions_match_quadrature(centre, sigma):
    u = np.arange(-6.0, 7.0)
    e = pixel_fractions(u, np.array([centre]), np.array([sigma]))[0]
    ref = np.array([_quad_fraction(v - 0.5, v + 0.5, centre, sigma) for v in u])
    # Relative precision also in the tails (down to ~1e-30 here).
    np.testing.assert_allclose(e, ref, rtol=1e-9, atol=1e-300)


def test_interval_integral_straddling_and_tails():
    lo = np.array([-0.5, 3.0, -9.0, -1.0])
    hi = np.array([0.5, 4.0, -8.0, 2.5])
    got = pixel_integrated_gaussian_1d(lo, hi, 0.9)
    ref = [_quad_fraction(a, b, 0.0, 0.9) for a, b in zip(lo, hi, strict=True)]
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-300)


def test_derivatives_match_finite_differences_of_quadrature():
    u = np.arange(-4.0, 5.0)
    c, s, h = 0.23, 0.8, 1e-5
    _, de_dc, de_ds = pixel_fractions_and_derivatives(u, np.array([c]), np.array([s]))

    def quad_row(cc, ss):
        return np.array([_quad_fraction(v - 0.5, v + 0.5, cc, ss) for v in u])

    ref_dc = (quad_row(c + h, s) - quad_row(c - h, s)) / (2 * h)
    ref_ds = (quad_row(c, s + h) - quad_row(c, s - h)) / (2 * h)
    # Central differences: truncation ~h^2 E''' (1e-10) plus rounding 1e-13 / h (1e-8).
    np.testing.assert_allclose(de_dc[0], ref_dc, atol=1e-7)
    np.testing.assert_allclose(de_ds[0], ref_ds, atol=1e-7)


def _binomial_reference(a):
    k = np.outer([1.0, 2.0, 1.0], [1.0, 2.0, 1.0])
    return ndimage.correlate(np.asarray(a, float), k, mode="constant")[1:-1, 1:-1]


def test_binomial_sum_matches_ndimage_dense_subgrid_and_stacks():
    rng = np.random.default_rng(3)
    img = rng.integers(0, 4096, size=(37, 29)).astype(np.uint16)
    ref = _binomial_reference(img)
    # Integers: no overflow in uint16 (sums up to 16 * 4095), exact in float32.
    np.testing.assert_array_equal(binomial_sum(img), ref)
    np.testing.assert_array_equal(binomial_sum(img, step=3), ref[::3, ::3])
    stack = rng.normal(size=(4, 9, 9))
    got = binomial_sum(stack)
    assert got.dtype == np.float64 and got.shape == (4, 7, 7)
    for k in range(4):
        np.testing.assert_allclose(got[k], _binomial_reference(stack[k]), rtol=0, atol=1e-13)
    filt = binomial_filter(img)
    assert np.isnan(filt[0]).all() and np.isnan(filt[:, -1]).all()
    np.testing.assert_allclose(filt[1:-1, 1:-1], ref / 16.0, rtol=1e-6)


def test_cog_with_one_column_above_threshold_fails_whatever_the_rounding():
    # Values in one column whose sums round differently in the column and the
    # whole-stamp reductions (0.1 + 0.2 + 0.3 in different orders): the
    # propagated x variance is then a rounding residue instead of 0.
    h = 3
    data = np.zeros((1, 7, 7))
    data[0, 2:5, h - 1] = [0.1, 0.2, 0.3]
    stamps = Stamps(
        data=data,
        valid=np.ones(data.shape, bool),
        saturated=np.zeros(data.shape, bool),
        x_px=np.array([50]),
        y_px=np.array([50]),
        background_adu=np.zeros(1),
        noise_adu=np.array([0.01]),
        half_px=h,
        _image_shape=(100, 100),
    )
    res = measure_cog(stamps, threshold_sigma=3.0)
    assert res.flags[0] & FLAG_FAILED
    assert np.isnan(res.dx_px[0]) and np.isnan(res.sigma_px[0])


@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
@pytest.mark.parametrize("masked", [False, True])
def test_extract_stamps_match_padded_numpy_cutouts(dtype, masked):
    """Stamps (interior ones on the fast path, edge ones on the general) against
    cut-outs of the image padded with invalid pixels, written out in numpy."""
    rng = np.random.default_rng(3)
    img = rng.integers(0, 4096, size=(40, 50)).astype(dtype)
    invalid = np.zeros(img.shape, bool)
    if dtype == np.float32:
        img[7, 9] = np.nan  # inside the stamp of the star at (10, 8)
        invalid[7, 9] = True
    if masked:
        invalid[20, 30] = True
    x = np.array([10, 0, 49, 25, 30, 3])
    y = np.array([8, 0, 39, 20, 20, 38])
    bkg = rng.uniform(90, 110, x.size)
    h, sat = 4, 4000.0
    st = extract_stamps(
        img, x, y, h, background_adu=bkg, noise_adu=np.ones(x.size),
        invalid=invalid if masked else None, saturation_adu=sat,
    )  # fmt: skip
    pad = np.full((img.shape[0] + 2 * h, img.shape[1] + 2 * h), np.nan)
    pad[h:-h, h:-h] = np.where(invalid, np.nan, img.astype(np.float64))
    for k in range(x.size):
        cut = pad[y[k] : y[k] + 2 * h + 1, x[k] : x[k] + 2 * h + 1]
        ok = np.isfinite(cut)
        np.testing.assert_array_equal(st.valid[k], ok)
        np.testing.assert_array_equal(st.data[k], np.where(ok, cut - bkg[k], 0.0))
        np.testing.assert_array_equal(st.saturated[k], ok & (np.nan_to_num(cut) >= sat))
