"""The compiled Gaussian fit (``gauss``) against independent references.

* noiseless stars from the test builder (erf differences, not the
  project's profile kernels) at known sub-pixel positions: recovered exactly;
* noisy stars over many seeds: the position scatter at the Cramer-Rao bound
  (:func:`~startrack.centroid.crb_position`, 5 parameters fitted) within
  4 sigma of the RMS ratio's sampling error, ``1 / sqrt(2 n)`` per axis;
* :func:`scipy.optimize.least_squares` (trust-region reflective, an
  independent optimiser) minimising the same weighted residuals built here;
* stamps a fit cannot handle (flat, NaN pixels, no budget) flagged, not crashing.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.special import erf

from startrack.centroid import crb_position, find_stars
from startrack.centroid.flags import (
    FLAG_FAILED,
    FLAG_MASKED_PIXELS,
    FLAG_NOT_CONVERGED,
    FLAG_SHARP,
)
from startrack.centroid.gaussfit_kernels import FIT_FAILED, fit_stamps
from startrack.centroid.methods import extract_stamps, measure_gauss
from startrack.pixel_gaussian import pixel_edges

_BKG_E, _READ_E, _SIDE = 20.0, 5.0, 25


def _stamps(images, half_px=4, noise_adu=None):
    """Stamps of square images stacked vertically (star k near row 12 + 25 k)."""
    n = len(images)
    stacked = np.concatenate(images, axis=0)
    c = _SIDE // 2
    noise = math.sqrt(_BKG_E + _READ_E**2) if noise_adu is None else noise_adu
    return extract_stamps(
        stacked,
        np.full(n, c),
        c + _SIDE * np.arange(n),
        half_px,
        background_adu=np.full(n, _BKG_E),
        noise_adu=np.full(n, noise),
    )


def _erf_profile(u, centre, sigma):
    s = math.sqrt(2.0) * sigma
    return 0.5 * (erf((u + 0.5 - centre) / s) - erf((u - 0.5 - centre) / s))


def test_noiseless_stars_recovered_exactly(star_image):
    rng = np.random.default_rng(11)
    n = 12
    xy = rng.uniform(-0.5, 0.5, (n, 2))
    sigma = rng.uniform(0.6, 1.6, n)
    flux = rng.uniform(500.0, 20000.0, n)
    imgs = [
        star_image((_SIDE, _SIDE), 12 + x, 12 + y, f, s, background_e=_BKG_E, noise=False)
        for (x, y), s, f in zip(xy, sigma, flux, strict=True)
    ]
    res = measure_gauss(_stamps(imgs), psf_sigma_px=1.0)  # a wrong width guess on purpose
    assert np.all(res.flags == 0)
    np.testing.assert_allclose(res.dx_px, xy[:, 0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(res.dy_px, xy[:, 1], rtol=0, atol=1e-6)
    np.testing.assert_allclose(res.flux_adu, flux, rtol=1e-6)
    np.testing.assert_allclose(res.width_px, sigma, rtol=1e-6)
    np.testing.assert_allclose(res.background_adu, _BKG_E, rtol=0, atol=1e-6)
    # A handful of steps from the IWCoG start, far inside the budget.
    assert np.all(res.n_iter < 30)


def test_far_start_converges_within_the_budget(star_image):
    """1.5 px off, the width doubled, a third of the flux: the damping must grow
    for the first steps, then relax to Gauss-Newton's quadratic convergence
    (zero residual): well inside the fit's 60 evaluations."""
    u = np.arange(-4.0, 5.0)
    gen = np.random.default_rng(4)
    for _ in range(8):
        x, y = gen.uniform(-0.5, 0.5, 2)
        sigma, flux = gen.uniform(0.7, 1.5), gen.uniform(1000.0, 10000.0)
        img = star_image((_SIDE, _SIDE), 12 + x, 12 + y, flux, sigma, noise=False)
        data = img[8:17, 8:17] - _BKG_E
        p0 = np.array([x + gen.choice([-1.5, 1.5]), y - 1.2, 0.3 * flux, 2.0, 5.0])
        p, _, status, nfev = fit_stamps(
            data[None], np.ones((1, 9, 9)), pixel_edges(u), p0[None], np.ones(1, bool), 60,
            1e-10, 1e-8, 1e-8,
        )  # fmt: skip
        assert status[0] == 1 and nfev[0] <= 40
        assert abs(p[0, 0] - x) < 1e-9 and abs(p[0, 1] - y) < 1e-9


@pytest.mark.parametrize(("sigma", "flux"), [(0.8, 1500.0), (1.3, 6000.0)])
def test_noisy_scatter_at_the_crb(star_image, sigma, flux):
    n = 400
    gen = np.random.default_rng(3)
    xy = gen.uniform(-0.5, 0.5, (n, 2))
    imgs = [
        star_image((_SIDE, _SIDE), 12 + x, 12 + y, flux, sigma, rng=100 + k)
        for k, (x, y) in enumerate(xy)
    ]
    res = measure_gauss(_stamps(imgs), psf_sigma_px=sigma)
    assert np.all(res.flags == 0)
    crb_x, crb_y = crb_position(
        np.full(n, flux), sigma, _BKG_E, _READ_E, x_px=xy[:, 0], y_px=xy[:, 1]
    )
    tol = 4.0 / math.sqrt(2 * n)  # 4 sigma of an RMS ratio over n samples
    for err, crb in ((res.dx_px - xy[:, 0], crb_x), (res.dy_px - xy[:, 1], crb_y)):
        ratio = math.sqrt(np.mean((err / crb) ** 2))
        # Maximum likelihood with the variance fixed at the start: efficient
        # to a few per cent at these signal levels.
        assert 1.0 - tol <= ratio <= 1.0 + tol + 0.03
        # The covariance-based sigmas describe the scatter (pull ~ 1).
        pull = np.std(err / res.sigma_x_px if crb is crb_x else err / res.sigma_y_px)
        assert abs(pull - 1.0) <= tol + 0.03


def test_agrees_with_least_squares_trf(star_image):
    """Same residuals, built independently here, minimised by scipy's TRF."""
    gen = np.random.default_rng(8)
    half = 4
    u = np.arange(-half, half + 1, dtype=float)
    for k in range(6):
        x, y = gen.uniform(-0.6, 0.6, 2)
        sigma, flux = gen.uniform(0.7, 1.5), gen.uniform(800.0, 8000.0)
        img = star_image((_SIDE, _SIDE), 12 + x, 12 + y, flux, sigma, rng=k)
        st = _stamps([img], half_px=half)
        data = st.data[0]
        # The weights of the fit (variance of the start model): taken from a
        # fit at the truth, which is what any start gives for these stars.
        model = flux * np.outer(_erf_profile(u, y, sigma), _erf_profile(u, x, sigma))
        inv = 1.0 / np.sqrt(st.noise_adu[0] ** 2 + model)
        p0 = np.array([x + 0.2, y - 0.2, 0.8 * flux, 1.0, 0.0])
        got, _, status, _ = fit_stamps(
            data[None], inv[None], pixel_edges(u), p0[None], np.ones(1, bool), 60,
            1e-10, 1e-8, 1e-8,
        )  # fmt: skip

        def resid(q, data=data, inv=inv):
            m = q[2] * np.outer(_erf_profile(u, q[1], q[3]), _erf_profile(u, q[0], q[3]))
            return ((m + q[4]) - data).ravel() * inv.ravel()

        ref = least_squares(
            resid, p0, method="trf", jac="3-point", x_scale="jac", ftol=1e-15, xtol=1e-15,
            gtol=1e-15, max_nfev=2000,
        )  # fmt: skip
        assert status[0] == 1 and ref.success
        np.testing.assert_allclose(got[0, :2], ref.x[:2], rtol=0, atol=1e-6)
        np.testing.assert_allclose(got[0, 2], ref.x[2], rtol=1e-6)
        assert abs(got[0, 3]) == pytest.approx(ref.x[3], rel=1e-6)


def test_unfittable_stamps_are_flagged(star_image):
    star = star_image((_SIDE, _SIDE), 12.3, 11.8, 3000.0, 1.0, rng=1)
    flat = np.full((_SIDE, _SIDE), _BKG_E)
    # A dark spot (over-subtracted background): the best "star" has negative flux.
    dip = 2 * _BKG_E - star_image((_SIDE, _SIDE), 12.0, 12.0, 300.0, 1.0, noise=False)
    holed = star.copy()
    holed[10:15, 9:12] = np.nan  # NaN pixels: left out, the star still fits
    empty = np.full((_SIDE, _SIDE), np.nan)
    res = measure_gauss(_stamps([star, flat, dip, holed, empty]), psf_sigma_px=1.0)
    assert res.flags[0] == 0 and res.flags[3] == FLAG_MASKED_PIXELS
    assert abs(res.dx_px[3] - 0.3) < 0.1 and abs(res.dy_px[3] + 0.2) < 0.1
    assert res.flags[2] & FLAG_FAILED and res.flags[4] & FLAG_FAILED
    assert np.isnan(res.dx_px[4]) and res.flux_adu[2] < 0
    # Flat: the minimum is zero flux (position undefined); the fit gets there
    # (a flux within rounding of 0 has either sign: flagged or not, no star).
    assert res.flags[1] & FLAG_FAILED or abs(res.flux_adu[1]) < 1e-9
    # No budget: flagged not converged, the last estimate kept.
    short = measure_gauss(_stamps([star]), psf_sigma_px=1.0, max_nfev=2)
    assert short.flags[0] & FLAG_NOT_CONVERGED and np.isfinite(short.dx_px[0])


def test_kernel_fails_cleanly_on_non_finite_pixels():
    u = np.arange(-3.0, 4.0)
    data = np.ones((2, 7, 7))
    data[0, 3, 3] = np.nan  # a NaN with a weight: no fit, no exception
    inv = np.ones((2, 7, 7))
    p0 = np.tile([0.0, 0.0, 10.0, 1.0, 0.0], (2, 1))
    p, fisher, status, _ = fit_stamps(
        data, inv, pixel_edges(u), p0, np.array([True, False]), 60, 1e-10, 1e-8, 1e-8
    )
    assert list(status) == [FIT_FAILED, FIT_FAILED]
    assert np.isnan(p).all() and np.isnan(fisher).all()


def test_hot_pixel_fits_are_flagged_sharp(star_image):
    """Single hot pixels (the truth: placed by hand) fitted as Gaussians come out
    far narrower than the PSF: each one measured is flagged FLAG_SHARP, no star is."""
    rng = np.random.default_rng(5)
    stars_x, stars_y = np.array([15.3, 40.6, 20.8]), np.array([20.2, 44.7, 50.1])
    img = star_image((64, 64), stars_x, stars_y, [6000.0, 3000.0, 1500.0], 1.0, rng=rng)
    hot = [(10, 50, 600.0), (50, 12, 900.0), (30, 30, 1500.0), (56, 40, 3000.0)]
    for y, x, amplitude in hot:
        img[y, x] += amplitude
    tab = find_stars(img, method="gauss", reject_sharp=False, psf_sigma_px=1.0)
    flags = np.asarray(tab["flags"])
    xy = np.column_stack([tab["x_px"], tab["y_px"]])

    def row_at(x, y):
        d = np.hypot(xy[:, 0] - x, xy[:, 1] - y)
        return int(np.nanargmin(d)) if np.nanmin(d) < 1.0 else None

    n_flagged = 0
    for y, x, _ in hot:
        k = row_at(x, y)
        if k is None or flags[k] & FLAG_FAILED:
            continue  # not detected or not fitted: nothing to flag
        assert flags[k] & FLAG_SHARP, (x, y, tab["width_px"][k])
        n_flagged += 1
    assert n_flagged >= 2
    for x, y in zip(stars_x, stars_y, strict=True):
        k = row_at(x, y)
        assert k is not None and not flags[k] & FLAG_SHARP
        assert abs(tab["width_px"][k] - 1.0) < 0.1
