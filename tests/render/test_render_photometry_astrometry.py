"""Photometry and astrometry of rendered stars against analytic truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.render import Detector, GaussianPSF, MoffatPSF, Photometry, render_frame


def _conventions_electrons(mag, *, zero_point, f_mm, f_number, exposure_s, qe, transmission):
    """docs/conventions.md: F0 10^(-0.4 m) x aperture area x exposure x QE x transmission."""
    aperture_m2 = math.pi * (f_mm * 1e-3 / f_number / 2.0) ** 2
    return zero_point * 10 ** (-0.4 * mag) * aperture_m2 * exposure_s * qe * transmission


@pytest.mark.parametrize(
    ("phot", "mag", "f_mm", "exposure_s"),
    [
        (Photometry(), 5.0, 43.3, 0.1),  # the defaults: 1.9e10, f/2, QE 0.6, T 0.8
        (
            Photometry(
                zero_point_photons_per_s_m2=8.8e9,
                f_number=1.4,
                quantum_efficiency=0.9,
                transmission=0.65,
            ),
            -1.0,
            25.0,
            0.03,
        ),
    ],
)
def test_photometry_electrons_follow_the_conventions(phot, mag, f_mm, exposure_s):
    expected = _conventions_electrons(
        mag,
        zero_point=phot.zero_point_photons_per_s_m2,
        f_mm=f_mm,
        f_number=phot.f_number,
        exposure_s=exposure_s,
        qe=phot.quantum_efficiency,
        transmission=phot.transmission,
    )
    got = phot.electrons(mag, f_mm=f_mm, exposure_s=exposure_s)
    assert got == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("psf", [GaussianPSF(sigma_px=1.0), MoffatPSF(fwhm_px=2.2)])
def test_noiseless_star_sums_to_model_electrons(seed_camera, attitude, psf, place_stars):
    # Not the defaults, so that the renderer must pass its photometry and
    # exposure through: zero point of the V band alone, f/2.8, 50 ms.
    phot = Photometry(
        zero_point_photons_per_s_m2=8.8e9, f_number=2.8, quantum_efficiency=0.7, transmission=0.9
    )
    cat = place_stars(seed_camera, attitude, [(400.3, 611.7)], [4.0])
    f = render_frame(
        seed_camera,
        attitude,
        catalog=cat,
        exposure_s=0.05,
        detector=Detector.ideal(),
        photometry=phot,
        psf=psf,
        epoch_jyear=2026.0,
    )
    (star,) = f.stars
    model = _conventions_electrons(
        4.0,
        zero_point=8.8e9,
        f_mm=seed_camera.f_mm,
        f_number=2.8,
        exposure_s=0.05,
        qe=0.7,
        transmission=0.9,
    )
    assert star["electrons"] == pytest.approx(model, rel=1e-12)
    # The Moffat stamp is cut at 99.9% encircled flux, the Gaussian at 5 sigma.
    assert f.image.sum(dtype=np.float64) == pytest.approx(model, rel=1e-3)
    assert not star["saturated"] and star["in_frame"]


@pytest.mark.parametrize("sigma", [0.6, 0.8, 1.0, 2.0])
def test_noiseless_centroid_equals_truth(
    seed_camera, attitude, sigma, ideal_star, intensity_centroid
):
    rng = np.random.default_rng(int(sigma * 10))
    xy = rng.uniform(100, 900, (1, 2)) + rng.uniform(0, 1, (1, 2))
    f = ideal_star(seed_camera, attitude, xy, sigma_px=sigma)
    (star,) = f.stars
    np.testing.assert_allclose([star["x_px"], star["y_px"]], xy[0], atol=1e-9)
    cx, cy = intensity_centroid(f.image)
    assert abs(cx - star["x_px"]) < 1e-3 and abs(cy - star["y_px"]) < 1e-3


def test_sigma_half_pixel_centroid_bias_is_the_sampling_alias(
    seed_camera, attitude, ideal_star, intensity_centroid
):
    """At sigma = 0.5 px, pixel sampling itself biases the centroid by up to 2.3e-3 px.

    The bias of a pixel-integrated Gaussian sampled at integers is, by Poisson
    summation, sum_k (-1)^k exp(-2 pi^2 sigma^2 k^2) sin(2 pi k d) / (pi k) for a
    sub-pixel offset d -- the renderer must reproduce it (independent formula).
    """
    sigma = 0.5
    for frac in (0.1, 0.25, 0.4):
        xy = np.array([[500.0 + frac, 300.0]])
        f = ideal_star(seed_camera, attitude, xy, sigma_px=sigma)
        cx, _ = intensity_centroid(f.image)
        k = np.arange(1, 6)
        d = f.stars["x_px"][0] - 500.0
        bias = np.sum(
            (-1.0) ** k
            * np.exp(-2 * np.pi**2 * sigma**2 * k**2)
            * np.sin(2 * np.pi * k * d)
            / (np.pi * k)
        )
        assert cx - f.stars["x_px"][0] == pytest.approx(bias, abs=2e-5)


@pytest.mark.parametrize("rate", [(0.3, -0.2, 0.0), (0.0, 0.0, 2.0), (-1.0, 0.5, 0.3)])
def test_smeared_centroid_is_mid_exposure_truth(
    seed_camera, attitude, rate, place_stars, intensity_centroid
):
    xy = np.array([[300.4, 700.2]])
    cat = place_stars(seed_camera, attitude, xy, [3.0])
    f = render_frame(
        seed_camera,
        attitude,
        catalog=cat,
        detector=Detector.ideal(),
        rate_deg_per_s=rate,
        epoch_jyear=2026.0,
    )
    (star,) = f.stars
    np.testing.assert_allclose([star["x_px"], star["y_px"]], xy[0], atol=1e-9)
    length = math.hypot(
        star["x_end_px"] - star["x_start_px"], star["y_end_px"] - star["y_start_px"]
    )
    assert length > 0.5  # a real streak (0.2-0.1 deg turned in 0.1 s)
    cx, cy = intensity_centroid(f.image)
    assert abs(cx - star["x_px"]) < 5e-3 and abs(cy - star["y_px"]) < 5e-3
    assert f.image.sum(dtype=np.float64) == pytest.approx(star["electrons"], rel=1e-3)


def test_streak_direction_and_length_from_rate(seed_camera, attitude, place_stars):
    # A rate wy about camera +y turns the boresight toward +x; a star on the axis
    # then has s_x = -sin(wy t), i.e. x_px = x0 + f tan(wy t) / pitch: it moves
    # toward +x by f tan(wy T/2) / pitch in each half of the exposure.
    cx, cy = seed_camera.principal_point_px
    cat = place_stars(seed_camera, attitude, [(cx, cy)], [3.0])
    f = render_frame(
        seed_camera,
        attitude,
        catalog=cat,
        detector=Detector.ideal(),
        rate_deg_per_s=(0.0, 1.0, 0.0),
        epoch_jyear=2026.0,
    )
    (s,) = f.stars
    expected = seed_camera.f_mm * math.tan(math.radians(0.05)) / seed_camera.pitch_mm
    assert s["x_end_px"] - s["x_px"] == pytest.approx(expected, rel=1e-6)
    assert s["x_px"] - s["x_start_px"] == pytest.approx(expected, rel=1e-6)
    assert s["y_end_px"] == pytest.approx(s["y_px"], abs=1e-9)


def test_truth_includes_stars_just_outside(seed_camera, attitude, place_stars):
    # Centres 1.5 px outside the left edge and 40 px outside: the first spills light in.
    xy = [(-2.0, 500.0), (-40.0, 500.0), (100.0, 100.0)]
    cat = place_stars(seed_camera, attitude, xy, [3.0, 3.0, 3.0])
    f = render_frame(
        seed_camera, attitude, catalog=cat, detector=Detector.ideal(), epoch_jyear=2026.0
    )
    hips = list(f.stars["hip"])
    assert hips.count(1) == 1 and 2 not in hips and 3 in hips
    outside = f.stars[f.stars["hip"] == 1][0]
    assert not outside["in_frame"]
    assert f.image[:, 0].sum() > 0.01 * outside["electrons"]


def test_saturation_flag(seed_camera, attitude, place_stars):
    cat = place_stars(seed_camera, attitude, [(200.0, 200.0), (700.0, 700.0)], [-1.0, 6.0])
    f = render_frame(seed_camera, attitude, catalog=cat, noiseless=True, epoch_jyear=2026.0)
    bright, faint = f.stars
    assert bright["saturated"] and not faint["saturated"]
    assert f.image[200, 200] == 4095 or f.image[200, 200] == pytest.approx(20000 / 5 + 100, abs=1)
