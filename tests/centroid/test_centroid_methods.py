"""Centroid methods on noiseless analytic stars, the CoG S-curve, background, detection."""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.centroid import (
    FLAG_BLENDED,
    FLAG_EDGE,
    FLAG_SATURATED,
    apply_dark_flat,
    estimate_background,
    find_stars,
    measure_stars,
)

PHASES = np.linspace(-0.5, 0.5, 11)


def _noiseless_grid(star_image, sigma, flux=5000.0):
    xs = 20.5 + 40 * np.arange(11) + PHASES
    ys = np.full(11, 30.3)
    img = star_image((60, 470), xs, ys, np.full(11, flux), sigma, background_e=10.0, noise=False)
    return img, xs, ys


@pytest.mark.parametrize("method", ["iwcog", "gauss"])
@pytest.mark.parametrize("sigma", [0.6, 1.0, 2.0])
def test_noiseless_star_exact(star_image, method, sigma):
    img, xs, ys = _noiseless_grid(star_image, sigma)
    t = measure_stars(img, xs, ys, method=method, psf_sigma_px=sigma)
    assert np.max(np.abs(t["x_px"] - xs)) < 2e-3
    assert np.max(np.abs(t["y_px"] - ys)) < 2e-3
    assert np.allclose(t["flux"], 5000.0, rtol=0.01)
    if method == "gauss":
        assert np.allclose(t["width_px"], sigma, rtol=0.01)


def test_cog_s_curve_measured(star_image):
    """Thresholded CoG: an S-curve versus sub-pixel phase for a sharp PSF, odd in phase.

    Noiseless stars, measured with the background noise of a realistic frame
    (so the 3-sigma pixel threshold of CoG is what it is on real data).
    """
    xs = 20.0 + 40 * np.arange(11) + np.linspace(0.0, 1.0, 11)  # phases 0 .. 1 px
    ys = np.full(11, 30.0)
    flux = np.full(11, 2000.0)
    img = star_image((60, 470), xs, ys, flux, 0.5, background_e=20.0, noise=False)
    noisy = star_image((60, 470), xs, ys, flux, 0.5, background_e=20.0, rng=1)
    bkg = estimate_background(noisy)
    err = {}
    for method in ("cog", "iwcog"):
        t = measure_stars(img, xs, ys, method=method, psf_sigma_px=0.5, background=bkg)
        err[method] = np.asarray(t["x_px"] - xs)
    s = err["cog"]
    # Zero at phases 0, 0.5 and 1 by symmetry, odd about 0.5, with a real amplitude.
    assert np.max(np.abs(s[[0, 5, 10]])) < 1e-3
    assert np.allclose(s, -s[::-1], atol=2e-3)
    assert 0.005 < np.max(np.abs(s)) < 0.2
    # IWCoG's phase correction against the model removes it.
    assert np.max(np.abs(err["iwcog"])) < 0.2 * np.max(np.abs(s))


def test_background_level_and_noise(star_image):
    img = star_image(
        (512, 512), [100.0], [100.0], [1e4], 1.0, background_e=50.0, read_noise_e=4.0, rng=3
    )
    b = estimate_background(img)
    assert b.level_adu == pytest.approx(50.0, abs=0.1)
    assert b.noise_adu == pytest.approx(math.sqrt(50.0 + 16.0), rel=0.03)
    lvl, _ = b.at([0.0, 511.0], [0.0, 511.0])
    assert np.allclose(lvl, 50.0, atol=0.5)


def test_background_follows_gradient():
    rng = np.random.default_rng(0)
    _, xx = np.mgrid[0:512, 0:512]
    img = 100.0 + 0.05 * xx + rng.normal(0, 2.0, (512, 512))
    b = estimate_background(img)
    lvl, _ = b.at([32.0, 256.0, 480.0], [256.0, 256.0, 256.0])
    assert np.allclose(lvl, 100.0 + 0.05 * np.array([32.0, 256.0, 480.0]), atol=0.3)
    assert b.level_map().shape == (512, 512)


def test_dark_and_flat_correction(star_image):
    rng = np.random.default_rng(4)
    clean = star_image((128, 128), [64.2], [60.7], [20000.0], 1.2, background_e=30.0, rng=5)
    flat = rng.uniform(0.8, 1.2, clean.shape)
    dark = rng.uniform(50, 150, clean.shape)
    raw = clean * flat + dark
    corrected = apply_dark_flat(raw, dark=dark, flat=flat)
    ratio = np.median(flat)
    assert np.allclose(corrected, clean * ratio, rtol=1e-4)
    t = find_stars(raw, dark=dark, flat=flat)
    assert len(t) == 1
    assert abs(t["x_px"][0] - 64.2) < 0.05 and abs(t["y_px"][0] - 60.7) < 0.05
    with pytest.raises(ValueError, match="dark frame shape"):
        find_stars(raw, dark=dark[:10])


def test_blended_pair_split_and_flags(star_image):
    img = star_image(
        (100, 100), [40.0, 43.5, 97.5], [50.0, 50.5, 20.0], [8000.0, 4000.0, 6000.0], 1.0, rng=6
    )
    t = find_stars(img)
    assert len(t) == 3
    pair = t[np.abs(t["x_px"] - 98) > 5]
    assert np.all(pair["flags"] & FLAG_BLENDED)
    assert np.allclose(np.sort(pair["x_px"]), [40.0, 43.5], atol=0.15)
    edge = t[np.abs(t["x_px"] - 97.5) < 1]
    assert edge["flags"][0] & FLAG_EDGE


def test_saturated_star_flagged_and_centred(star_image):
    img = star_image((80, 80), [40.3], [39.6], [3e5], 1.2, rng=7)
    img16 = np.clip(img, 0, 4095).astype(np.uint16)
    for method in ("iwcog", "gauss"):
        t = find_stars(img16, method=method, saturation_adu=4095)
        assert len(t) == 1
        assert t["flags"][0] & FLAG_SATURATED
        # The fit leaves saturated pixels out: still centred.
        tol = 0.05 if method == "gauss" else 0.2
        assert abs(t["x_px"][0] - 40.3) < tol and abs(t["y_px"][0] - 39.6) < tol


def test_hot_pixel_on_star_keeps_star(star_image):
    img = star_image((64, 64), [30.2], [31.7], [3000.0], 1.0, rng=8)
    img[32, 30] += 800.0  # hot pixel on the star's peak
    img[10, 50] += 800.0  # lone hot pixel
    t = find_stars(img)
    assert len(t) == 1
    assert abs(t["x_px"][0] - 30.2) < 0.15 and abs(t["y_px"][0] - 31.7) < 0.15


@pytest.mark.parametrize("method", ["cog", "wcog", "iwcog", "gauss"])
def test_table_contract(star_image, method):
    img = star_image((128, 128), [30.0, 90.0], [40.0, 80.0], [5000.0, 10000.0], 1.0, rng=9)
    t = find_stars(img, method=method)
    for name in (
        "x_px",
        "y_px",
        "flux",
        "background",
        "width_px",
        "snr",
        "sigma_px",
        "flags",
        "peak_adu",
        "area_px",
    ):
        assert name in t.colnames
    assert len(t) == 2
    assert t["flux"][0] >= t["flux"][1]  # brightest first
    assert t["x_px"][0] == pytest.approx(90.0, abs=0.1)
