"""The compiled per-star combinations against numpy written out in the test.

* :func:`~startrack.centroid.uncertainty_kernels.combine_terms` (the honest
  uncertainty's terms applied: PRNU factor, Cramer-Rao floor, the residual
  test, the companion test with the reference stars' spread) against the
  formulas of :mod:`startrack.centroid.uncertainty`'s docstring as
  whole-array numpy, and against the bound of an unresolved equal pair:
  the companion term must cover the light centroid's offset ``d / 2``;
* :func:`~startrack.centroid.deblend_kernels.neighbour_pairs` (which
  neighbours are subtracted in the deblending) against the selection
  rule written with numpy over the directed pair list;
* :func:`~startrack.centroid.uncertainty.star_terms` (the per-star PRNU,
  residual, Cramer-Rao and second-moment terms, one compiled pass over each
  stamp) against the same docstring's formulas in numpy.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.centroid.deblend_kernels import neighbour_pairs
from startrack.centroid.uncertainty import COMPANION_CHI2, RESIDUAL_Z
from startrack.centroid.uncertainty_kernels import TERM_ROWS, combine_terms, reference_stars

_USE_ALL = (True, True, True, True)


def _numpy_sigma(t, sx, sy, saturated, local, ref, use):
    """The terms applied with numpy (the docstring's formulas, row by row)."""
    r = dict(zip(TERM_ROWS, t, strict=True))
    vx, vy = sx**2, sy**2
    sat = saturated.reshape(len(sx), -1).any(axis=1)
    if use[0]:
        vx = vx * np.where(np.isfinite(r["prnu_x"]), r["prnu_x"], 1.0)
        vy = vy * np.where(np.isfinite(r["prnu_y"]), r["prnu_y"], 1.0)
    if use[3]:
        vx, vy = np.fmax(vx, r["crb_var_x"]), np.fmax(vy, r["crb_var_y"])
    with np.errstate(invalid="ignore", divide="ignore"):
        for rho, dof, axis in (("rho_x", "dof_x", 0), ("rho_y", "dof_y", 1)):
            c = 2.0 / (9.0 * r[dof])
            excess = (r[rho] > (1.0 - c + RESIDUAL_Z * np.sqrt(c)) ** 3) & ~sat
            if use[1] and axis == 0:
                vx = np.where(excess, vx * r[rho], vx)
            if use[1] and axis == 1:
                vy = np.where(excess, vy * r[rho], vy)
        values = np.vstack([r["trace"], r["e1"], r["e2"]])
        noise = np.vstack([r["trace_sigma"], r["e1_sigma"], r["e2_sigma"]])
        tr, e1, e2 = dev = values - local
        spread = np.zeros(3)
        if ref.sum() >= 5:
            mad = 1.4826 * np.median(np.abs(dev[:, ref]), axis=1)
            spread = np.sqrt(np.maximum(mad**2 - np.median(noise[:, ref] ** 2, axis=1), 0.0))
        chi2 = (dev**2 / (noise**2 + spread[:, None] ** 2)).sum(axis=0)
        found = (chi2 > COMPANION_CHI2) & (tr > 0) & ~sat
        # Intrinsic excess: S = t^2 M (t^2 I - M)^-1 by an explicit 2 x 2 eigen-decomposition.
        m0 = r["model_moment"]
        t2 = 2.0 * m0
        dxx, dyy = np.zeros(len(sx)), np.zeros(len(sx))
        for k in np.flatnonzero(found):
            mat = np.array([[m0[k] + 0.5 * (tr[k] + e1[k]), 0.5 * e2[k]], [0.5 * e2[k], 0.0]])
            mat[1, 1] = m0[k] + 0.5 * (tr[k] - e1[k])
            lam, vec = np.linalg.eigh(mat)
            lam = np.minimum(lam, 0.95 * t2[k])
            excess = vec @ np.diag(lam * t2[k] / (t2[k] - lam) - t2[k]) @ vec.T
            dxx[k], dyy[k] = excess[0, 0], excess[1, 1]
    if use[2]:
        vx = np.where(found, vx + np.maximum(dxx, 0.0), vx)
        vy = np.where(found, vy + np.maximum(dyy, 0.0), vy)
    return np.sqrt(vx), np.sqrt(vy), np.sqrt(0.5 * (vx + vy))


def _random_terms(rng, n):
    t = np.empty((len(TERM_ROWS), n))
    r = dict(zip(TERM_ROWS, t, strict=True))
    r["prnu_x"][:], r["prnu_y"][:] = rng.uniform(1.0, 1.3, (2, n))
    r["rho_x"][:], r["rho_y"][:] = rng.chisquare(8, (2, n)) / 8 * rng.choice([1, 3], (2, n))
    r["dof_x"][:], r["dof_y"][:] = rng.uniform(4, 40, (2, n))
    r["crb_var_x"][:], r["crb_var_y"][:] = rng.uniform(1e-4, 4e-3, (2, n))
    r["model_moment"][:] = rng.uniform(0.4, 0.6, n)
    # Different noise per quantity and excesses near the test's threshold:
    # a quantity divided by another's noise changes the verdicts.
    for name, lo in (("trace", 0.02), ("e1", 0.01), ("e2", 0.04)):
        r[f"{name}_sigma"][:] = rng.uniform(lo, 1.5 * lo, n)
        r[name][:] = rng.normal(0.0, r[f"{name}_sigma"]) + rng.choice([0.0, 0.08], n, p=[0.7, 0.3])
    t[:, 3] = np.nan  # a star without terms: NaN in, method sigma (and NaN moments) out
    r["prnu_x"][5] = np.nan
    return t


@pytest.mark.parametrize("use", [_USE_ALL, (False, True, True, False), (True, False, False, True)])
@pytest.mark.parametrize("seed", [0, 1])
def test_combine_terms_matches_numpy(use, seed):
    rng = np.random.default_rng(seed)
    n = 300
    t = _random_terms(rng, n)
    sx, sy = rng.uniform(0.01, 0.1, (2, n))
    saturated = np.zeros((n, 5, 5), dtype=bool)
    saturated[rng.choice(n, 20, replace=False), 2, 2] = True
    ref = np.zeros(n, dtype=bool)
    reference_stars(t, np.ones(n, dtype=bool), ref)
    local = rng.normal(0.0, 0.01, (3, n))
    got = np.empty((3, n))
    combine_terms(t, sx, sy, saturated, local, ref, use, RESIDUAL_Z, COMPANION_CHI2, got)
    want = _numpy_sigma(t, sx, sy, saturated, local, ref, use)
    np.testing.assert_allclose(got, np.array(want), rtol=1e-12, atol=0)
    # Every term took part: residual and companion both raised some sigmas.
    if use == _USE_ALL:
        assert (got[0] > np.sqrt(np.fmax(sx**2 * t[0], t[6])) * 1.01).sum() > 20


def test_reference_stars_bright_finite_or_all():
    rng = np.random.default_rng(3)
    t = _random_terms(rng, 50)
    t[6] = 1e-2  # CRB 0.1 px: SNR ~ 10, not bright
    t[6, :8] = 1e-5  # eight bright stars, one (3) without terms
    ref = np.zeros(50, dtype=bool)
    reference_stars(t, np.ones(50, dtype=bool), ref)
    np.testing.assert_array_equal(np.flatnonzero(ref), [0, 1, 2, 4, 5, 6, 7])
    allowed = np.ones(50, dtype=bool)
    allowed[:3] = False  # four bright ones left: too few, every finite star
    reference_stars(t, allowed, ref)
    np.testing.assert_array_equal(ref, np.isfinite(t[8]) & np.isfinite(t[13]))


def test_companion_term_covers_an_unresolved_equal_pair():
    """Two equal stars d apart seen as one: the light centroid is d / 2 from
    either star, and the intrinsic excess moment along the axis is d^2 / 4."""
    d, s2 = 0.6, 0.7**2 + 1.0 / 12.0
    # Weighted moments of the pair (covariance S = s2 I + diag(d^2/4, 0))
    # under the model's weight T = s2 I: M = S T (S + T)^-1.
    sxx = s2 + d**2 / 4.0
    mxx, myy = sxx * s2 / (sxx + s2), s2 / 2.0
    t = np.zeros((len(TERM_ROWS), 1))
    r = dict(zip(TERM_ROWS, t, strict=True))
    r["prnu_x"][:] = r["prnu_y"][:] = 1.0
    r["dof_x"][:] = r["dof_y"][:] = 20.0
    r["model_moment"][:] = s2 / 2.0
    r["trace"][:], r["e1"][:] = (mxx + myy) - s2, (mxx - myy)
    r["trace_sigma"][:] = r["e1_sigma"][:] = r["e2_sigma"][:] = 0.005
    r["crb_var_x"][:] = r["crb_var_y"][:] = 1e-6
    got = np.empty((3, 1))
    sigma = np.full(1, 0.001)
    combine_terms(
        t, sigma, sigma, np.zeros((1, 3, 3), bool), np.zeros((3, 1)), np.zeros(1, bool),
        _USE_ALL, RESIDUAL_Z, COMPANION_CHI2, got,
    )  # fmt: skip
    assert got[0, 0] == pytest.approx(math.hypot(0.001, d / 2.0), rel=1e-9)
    assert got[1, 0] == pytest.approx(0.001, rel=1e-9)


def _numpy_pairs(pairs, x_img, y_img, dx, dy, flux, noise, half, se, is_new, second):
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    x, y = x_img + dx, y_img + dy
    fb = np.where(np.isfinite(flux[b]), np.maximum(flux[b], 0.0), 0.0)
    xb = np.where(np.isfinite(x[b]), x[b], x_img[b]) - x_img[a]
    yb = np.where(np.isfinite(y[b]), y[b], y_img[b]) - y_img[a]
    gap2 = np.maximum(np.abs(xb) - half, 0.0) ** 2 + np.maximum(np.abs(yb) - half, 0.0) ** 2
    peak = fb / (2 * np.pi * se**2) * np.exp(-0.5 * gap2 / se**2)
    new = is_new[a] | is_new[b]
    keep = (peak > 0.5 * noise[a]) | new
    if second:
        keep &= new
    return a[keep], b[keep]


@pytest.mark.parametrize("second", [False, True])
def test_neighbour_pairs_match_numpy(second):
    rng = np.random.default_rng(5)
    n = 400
    x_img = rng.integers(0, 300, n)
    y_img = rng.integers(0, 300, n)
    d2 = (x_img[:, None] - x_img) ** 2 + (y_img[:, None] - y_img) ** 2
    i, j = np.nonzero(np.triu(d2 <= 10**2, k=1))
    pairs = np.column_stack([i, j]).astype(np.int64)
    dx, dy = rng.normal(0, 0.5, (2, n))
    dx[::17] = np.nan  # failed stars: modelled at their stamp centres
    flux = rng.lognormal(6.0, 1.5, n)
    flux[::23] = -5.0
    flux[::29] = np.nan
    noise = rng.uniform(3.0, 8.0, n)
    is_new = rng.uniform(size=n) < 0.05
    args = (pairs, x_img, y_img, dx, dy, flux, noise, 4.0, math.sqrt(0.8**2 + 1 / 12), is_new)
    a = np.empty(2 * len(pairs), np.int64)
    b = np.empty(2 * len(pairs), np.int64)
    m = neighbour_pairs(*args, second, a, b)
    wa, wb = _numpy_pairs(*args, second)
    assert 0 < m < 2 * len(pairs)
    np.testing.assert_array_equal(a[:m], wa)
    np.testing.assert_array_equal(b[:m], wb)


def test_faint_companion_found_in_the_residual_and_deblended(star_image):
    """A star 40x fainter 3.4 px from a bright one (SNR ~30, no saddle of its
    own): found by the residual search, and both positions within their
    reported uncertainty (radial error / sigma is Rayleigh under honest
    sigmas: beyond 4 with probability 3e-4 per star)."""
    from startrack.centroid import FLAG_BLENDED, find_stars

    xs, ys = np.array([40.2, 43.6]), np.array([40.7, 40.9])
    found = 0
    for seed in range(12):
        img = star_image((80, 80), xs, ys, [60000.0, 1500.0], 1.0, rng=seed)
        t = find_stars(img)
        d = np.hypot(t["x_px"][:, None] - xs, t["y_px"][:, None] - ys)
        j = d.argmin(axis=0)
        if len(t) == 2 and d[j[1], 1] < 1.0:
            found += 1
            assert t.meta["n_residual_stars"] == 1
            assert t["flags"][j[1]] & FLAG_BLENDED
            assert np.all(d[j, [0, 1]] < 4.0 * t["sigma_px"][j])
    assert found >= 8


def test_remeasure_iwcog_on_clean_stamps_merges_into_result(star_image):
    """The deblending's re-measurement: stamps contaminated by a neighbour are
    measured (biased); their clean versions re-measured into the result give
    the true positions (noiseless IWCoG with the phase correction: exact to
    ~1e-3 px), the other stars stay as they were, and a stamp on which the
    measurement fails keeps the star's old values."""
    from startrack.centroid.iwcog import measure_iwcog, remeasure_iwcog
    from startrack.centroid.stamps import extract_stamps

    xs, ys = np.array([20.3, 50.7, 80.1]), np.array([30.6, 29.8, 31.4])
    clean = star_image((60, 110), xs, ys, [9000.0, 7000.0, 8000.0], 1.0, noise=False)
    dirty = clean + star_image((60, 110), xs + 2.5, ys, [4000.0] * 3, 1.0, noise=False)
    dirty -= 20.0  # one background only
    cut = {
        name: extract_stamps(
            img,
            np.rint(xs),
            np.rint(ys),
            4,
            background_adu=np.full(3, 20.0),
            noise_adu=np.full(3, 5.0),
        )
        for name, img in (("clean", clean), ("dirty", dirty))
    }
    res = measure_iwcog(cut["dirty"], psf_sigma_px=1.0)
    assert np.all(np.abs(res.dx_px - (xs - np.rint(xs))) > 0.05)  # pulled by the neighbour
    data = cut["clean"].data[[0, 2]].copy()
    data[1] = 0.0  # star 2: nothing left to measure, the measurement fails
    out = remeasure_iwcog(res, cut["dirty"], np.array([0, 2]), data, 1.0, 1.0)
    assert out.dx_px[0] == pytest.approx(xs[0] - 20.0, abs=2e-3)
    assert out.dy_px[0] == pytest.approx(ys[0] - 31.0, abs=2e-3)
    for name in ("dx_px", "dy_px", "flux_adu", "sigma_px", "flags", "n_iter"):
        np.testing.assert_array_equal(getattr(out, name)[1:], getattr(res, name)[1:])
    assert out.flux_adu[0] == pytest.approx(9000.0, rel=1e-3)


def _numpy_star_terms(d, valid, sat, x, y, flux, psf, n2, gain, q2):
    """PRNU factors, reduced residual chi-square, degrees of freedom, Cramer-Rao
    variances and the excess second moments of one star, written out with numpy
    from :mod:`startrack.centroid.uncertainty`'s docstring (profiles from the
    exact normal integrals, not the kernels' table)."""
    from startrack.pixel_gaussian import pixel_fractions_and_derivatives

    h = d.shape[0] // 2
    u = np.arange(-h, h + 1.0)
    ex, dex, _ = pixel_fractions_and_derivatives(u, x, psf)
    ey, dey, _ = pixel_fractions_and_derivatives(u, y, psf)
    use = valid & ~sat
    p = np.outer(ey, ex) * use
    m = flux * p
    v0 = n2 + m / gain
    vq = v0 + q2 * m * m
    # Fisher information per pixel (x, y, flux) and the leverage of the fit.
    info = [(flux * np.outer(ey, dex) * use) ** 2 / vq, (flux * np.outer(dey, ex) * use) ** 2 / vq]
    info.append(p * p / vq)
    lev = sum(i / i.sum() for i in info)
    ux, uy = np.meshgrid(u - x, u - y)
    out = {}
    r2 = (d - m) ** 2
    for axis, off in (("x", ux), ("y", uy)):
        a2 = (p / v0 * off) ** 2
        out[f"prnu_{axis}"] = (a2 * vq).sum() / (a2 * v0).sum()
        out[f"rho_{axis}"] = (a2 * r2 * (1 + lev)).sum() / (a2 * vq).sum()  # 1/(1-h) ~ 1+h
        out[f"dof_{axis}"] = (a2 * vq).sum() ** 2 / ((a2 * vq) ** 2).sum()
    out["crb_var_x"], out["crb_var_y"] = 1 / info[0].sum(), 1 / info[1].sum()
    quad = (ux * ux, uy * uy, ux * uy)
    (mxx, myy, mxy), (bxx, byy, bxy) = [
        [(wt * q).sum() / wt.sum() for q in quad] for wt in (p * d, p * m)
    ]
    out["e1"], out["e2"] = (mxx - myy) - (bxx - byy), 2 * (mxy - bxy)
    out["trace"], out["model_moment"] = (mxx + myy) - (bxx + byy), 0.5 * (bxx + byy)
    return out


def test_star_terms_match_numpy(star_image):
    """The per-star terms of a star with a faint companion 1.6 px away (excess
    moments, a residual), masked pixels and PRNU against the formulas in numpy
    (the kernels' tabulated profiles are good to ~1e-9)."""
    from startrack.centroid.methods import MethodConfig
    from startrack.centroid.stamps import MethodResult, extract_stamps
    from startrack.centroid.uncertainty import SigmaModel, star_terms

    xs, ys, fluxes = np.array([20.3, 21.7]), np.array([14.6, 15.4]), [20000.0, 3000.0]
    img = star_image((30, 40), xs, ys, fluxes, 1.1, noise=False) - 20.0
    invalid = np.zeros(img.shape, dtype=bool)
    invalid[12, 17:19] = invalid[17, 23] = True  # off-axis: x and y differ
    cut = extract_stamps(
        img, [20, 21], [15, 14], 5, background_adu=np.zeros(2), noise_adu=np.full(2, 4.0),
        invalid=invalid,
    )  # fmt: skip
    dx, dy = np.array([0.36, -0.52]), np.array([-0.31, 0.77])  # as measured (the blend)
    nan = np.full(2, np.nan)
    res = MethodResult(
        dx_px=dx, dy_px=dy, flux_adu=np.array([21000.0, 2500.0]), width_px=nan, sigma_px=nan,
        sigma_x_px=nan, sigma_y_px=nan, background_adu=np.zeros(2),
        flags=np.zeros(2, np.int64), n_iter=np.zeros(2, np.int64),
    )  # fmt: skip
    config = MethodConfig(psf_sigma_px=1.1, gain_e_per_adu=2.0)
    terms = star_terms(cut, res, config, SigmaModel(prnu_rms=0.03))
    for k in range(2):
        want = _numpy_star_terms(
            cut.data[k], cut.valid[k], cut.saturated[k], dx[k], dy[k], res.flux_adu[k],
            1.1, 16.0, 2.0, 0.03**2,
        )  # fmt: skip
        assert want["prnu_x"] != pytest.approx(want["prnu_y"], rel=1e-5)  # x and y differ
        for name, value in want.items():
            assert getattr(terms, name)[k] == pytest.approx(value, rel=1e-6, abs=1e-9), name
