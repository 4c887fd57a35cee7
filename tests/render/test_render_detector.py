"""Detector noise: blank-frame moments per component, fixed pattern, ADC, approximation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from startrack.errors import ConfigError
from startrack.render import Detector, RenderConfig, Renderer

# A blank 1024 x 1024 frame has 1,048,576 pixels: a sample mean is good to
# sigma / 1024 and a sample variance to sqrt(2 / N) ~ 0.14% (Gaussian) -- the
# 1% tolerance below is > 5 standard errors for every component.
OFF = {
    "shot_noise": False,
    "dark_current_e_per_s": 0.0,
    "dark_shot_noise": False,
    "read_noise_e": 0.0,
    "prnu_rms": 0.0,
    "dsnu_rms": 0.0,
    "hot_pixel_fraction": 0.0,
    "sky_e_per_px_per_s": 0.0,
    "bias_adu": 0.0,
    "adc_bits": None,
}


def blank(seed_camera, empty_catalog, *, rng=0, exposure_s=0.1, **changes):
    det = Detector(**{**OFF, **changes})
    r = Renderer(
        seed_camera, RenderConfig(detector=det, exposure_s=exposure_s), catalog=empty_catalog
    )
    return r.render((120.0, -30.0, 10.0), rng=rng)


# (detector settings, model mean, model variance) in electrons for a 0.1 s frame.
COMPONENTS = {
    "read": ({"read_noise_e": 5.0}, 0.0, 25.0),
    "dark+shot": ({"dark_current_e_per_s": 20.0, "dark_shot_noise": True}, 2.0, 2.0),
    "dark no shot": ({"dark_current_e_per_s": 20.0}, 2.0, 0.0),
    "sky+shot": ({"sky_e_per_px_per_s": 40.0, "shot_noise": True}, 4.0, 4.0),
    "bright sky+shot": ({"sky_e_per_px_per_s": 4000.0, "shot_noise": True}, 400.0, 400.0),
    "all (gaussian)": (
        {
            "read_noise_e": 5.0,
            "dark_current_e_per_s": 20.0,
            "dark_shot_noise": True,
            "sky_e_per_px_per_s": 40.0,
            "shot_noise": True,
        },
        6.0,
        31.0,
    ),
}


@pytest.mark.parametrize("name", list(COMPONENTS))
def test_blank_frame_moments_per_component(seed_camera, empty_catalog, name):
    settings, mean, var = COMPONENTS[name]
    img = blank(seed_camera, empty_catalog, **settings).image.astype(np.float64)
    assert img.shape == (1024, 1024)
    assert img.mean() == pytest.approx(mean, rel=0.01, abs=0.01 * np.sqrt(max(var, 1e-12)))
    assert img.var() == pytest.approx(var, rel=0.01, abs=1e-9)


def test_poisson_components_are_exact_and_integer(seed_camera, empty_catalog):
    # Without read noise the Gaussian approximation is not allowed (skewness 1/sqrt(2)).
    f = blank(seed_camera, empty_catalog, dark_current_e_per_s=20.0, dark_shot_noise=True)
    assert f.meta["noise_mode"] == "exact"
    img = f.image.astype(np.float64)
    assert np.all(img == np.round(img))
    assert stats.skew(img.ravel()) == pytest.approx(1 / np.sqrt(2.0), rel=0.03)


def test_gaussian_approximation_first_moments(seed_camera, empty_catalog):
    """Poisson(6) + N(0, 25): the one-normal approximation has the same mean and variance.

    Its skewness (0) differs from the exact sum's, 6 / 31^1.5 = 0.035, which is the
    documented bound ``gaussian_max_skew``; the exact draw reproduces that skewness.
    """
    settings = COMPONENTS["all (gaussian)"][0]
    approx = blank(seed_camera, empty_catalog, **settings)
    exact = blank(seed_camera, empty_catalog, gaussian_max_skew=0.0, **settings)
    assert approx.meta["noise_mode"] == "gaussian" and exact.meta["noise_mode"] == "exact"
    a, e = approx.image.astype(float).ravel(), exact.image.astype(float).ravel()
    for x in (a, e):
        assert x.mean() == pytest.approx(6.0, rel=0.01)
        assert x.var() == pytest.approx(31.0, rel=0.01)
    assert stats.skew(e) == pytest.approx(6 / 31**1.5, abs=0.006)
    assert abs(stats.skew(a)) < 0.006
    assert abs(stats.skew(e) - stats.skew(a)) < 0.1  # the configured bound


def test_adc_bias_gain_and_quantisation(seed_camera, empty_catalog):
    f = blank(
        seed_camera,
        empty_catalog,
        read_noise_e=10.0,
        bias_adu=100.0,
        gain_e_per_adu=4.0,
        adc_bits=12,
    )
    assert f.image.dtype == np.uint16 and f.units == "adu"
    assert f.gain_e_per_adu == 4.0 and f.bias_adu == 100.0
    img = f.image.astype(float)
    # N(0, 10 e-)/4 -> 2.5 ADU rms; rounding adds 1/12 ADU^2 (Sheppard).
    assert img.mean() == pytest.approx(100.0, abs=0.01)
    assert img.var() == pytest.approx(2.5**2 + 1 / 12, rel=0.01)
    # 8-bit ADC clips at 255.
    f8 = blank(
        seed_camera,
        empty_catalog,
        sky_e_per_px_per_s=1e4,
        bias_adu=0.0,
        gain_e_per_adu=1.0,
        adc_bits=8,
    )
    assert f8.image.dtype == np.uint8 and f8.image.max() == 255


def test_prnu_dsnu_hot_pixels_statistics(seed_camera):
    det = Detector(prnu_rms=0.01, dsnu_rms=0.3, hot_pixel_fraction=1e-4, sensor_seed=3)
    fp = det.fixed_pattern(seed_camera.shape)
    assert fp.prnu.mean() == pytest.approx(1.0, abs=1e-4)
    assert fp.prnu.std() == pytest.approx(0.01, rel=0.01)
    normal = fp.dark_e_per_s[~fp.hot_pixels]
    assert normal.mean() == pytest.approx(20.0, rel=0.002)
    assert normal.std() == pytest.approx(0.3 * 20.0, rel=0.01)
    n_hot = int(fp.hot_pixels.sum())
    assert abs(n_hot - 104.9) < 5 * np.sqrt(104.9)
    assert np.all(fp.dark_e_per_s[fp.hot_pixels] == 2000.0)


def test_fixed_pattern_repeats_across_frames_and_depends_on_sensor(seed_camera, empty_catalog):
    base = {
        "prnu_rms": 0.05,
        "sky_e_per_px_per_s": 4000.0,
        "hot_pixel_fraction": 1e-3,
        "dark_current_e_per_s": 0.0,
        "dsnu_rms": 0.0,
    }
    noiseless = {**OFF, **base}
    f1 = blank(seed_camera, empty_catalog, rng=1, **base)
    f2 = blank(seed_camera, empty_catalog, rng=2, **base)
    np.testing.assert_array_equal(f1.image, f2.image)  # no random noise: only the pattern
    noisy = dict(base, shot_noise=True, read_noise_e=5.0, hot_pixel_dark_e_per_s=1e5)
    n1 = blank(seed_camera, empty_catalog, rng=1, **noisy).image
    n2 = blank(seed_camera, empty_catalog, rng=2, **noisy).image
    assert not np.array_equal(n1, n2)
    # Same pattern: the frame-to-frame correlation of the PRNU-modulated sky is high.
    assert np.corrcoef(n1.ravel(), n2.ravel())[0, 1] > 0.8
    hot = Detector(**noiseless).fixed_pattern(seed_camera.shape).hot_pixels
    assert np.all(n1[hot] > 8000) and np.all(n2[hot] > 8000)
    other = blank(seed_camera, empty_catalog, rng=1, sensor_seed=99, **base).image
    assert np.corrcoef(other.ravel(), f1.image.ravel())[0, 1] < 0.05


def test_sky_gradient(seed_camera, empty_catalog):
    f = blank(seed_camera, empty_catalog, sky_e_per_px_per_s=1000.0, sky_gradient=(0.2, -0.1))
    img = f.image
    # Across the width the sky rises by 20% of 100 e-; across the height it falls by 10%.
    assert img[:, -1].mean() - img[:, 0].mean() == pytest.approx(20.0 * 1023 / 1024, rel=1e-3)
    assert img[-1, :].mean() - img[0, :].mean() == pytest.approx(-10.0 * 1023 / 1024, rel=1e-3)


def test_cosmic_rays(seed_camera, empty_catalog):
    f = blank(
        seed_camera, empty_catalog, read_noise_e=5.0, cosmic_ray_rate_per_cm2_per_s=50.0, rng=4
    )
    hits = f.meta["cosmic_rays"]
    # 50 /cm^2/s * 2.36 cm^2 * 0.1 s = 11.8 expected hits.
    assert 1 <= len(hits) <= 30
    assert (f.image > 200).sum() >= len(hits)
    total = sum(h["electrons"] for h in hits)
    assert f.image[f.image > 50].sum() == pytest.approx(total, rel=0.05)


def test_detector_rejects_bad_settings():
    with pytest.raises(ConfigError, match="adc_bits"):
        Detector(adc_bits=20)
    with pytest.raises(ConfigError, match="read_noise_e"):
        Detector(read_noise_e=-1)
    with pytest.raises(ConfigError, match="gain_e_per_adu"):
        Detector(gain_e_per_adu=0)
    with pytest.raises(ConfigError, match="sky_gradient"):
        Detector(sky_gradient=(1.0,))


def test_sfc64_port_gives_numpys_stream():
    """The compiled SFC64 equals numpy's C implementation word for word."""
    from startrack.render.ziggurat import sfc64_next, sfc64_state

    for seed in (0, 5, 2**40 + 3):
        state = sfc64_state(np.random.SeedSequence(seed))
        words = np.array([sfc64_next(state) for _ in range(1000)], np.uint64)
        ref = np.random.SFC64(np.random.SeedSequence(seed)).random_raw(1000)
        np.testing.assert_array_equal(words, ref)


def test_ziggurat_normals_are_standard_normal():
    """Moments, KS, a binned chi-square over the layers and wedges, the exact
    tail beyond the base layer, and independence of the two draws of a word."""
    from startrack.render.ziggurat import sfc64_state, standard_normal_f32

    n = 1 << 22
    z = standard_normal_f32(sfc64_state(np.random.SeedSequence(11)), n).astype(np.float64)
    # Moments of N(0, 1) with their standard errors sqrt(k/n): 1, 2, 6, 24.
    assert abs(z.mean()) < 5 / np.sqrt(n)
    assert z.var() == pytest.approx(1.0, abs=5 * np.sqrt(2 / n))
    assert abs(stats.skew(z)) < 5 * np.sqrt(6 / n)
    assert abs(stats.kurtosis(z)) < 5 * np.sqrt(24 / n)
    assert stats.kstest(z[::4], "norm").pvalue > 1e-3
    # 200 bins over [-5, 5] (finer than the layers near the centre): chi-square.
    edges = np.linspace(-5.0, 5.0, 201)
    observed, _ = np.histogram(z, edges)
    expected = n * np.diff(stats.norm.cdf(edges))
    assert stats.chi2.sf(np.sum((observed - expected) ** 2 / expected), 199) > 1e-4
    # Tails, drawn by the exact tail algorithm beyond r = 3.654 (no cut).
    for k in (3.6541528853610088, 4.0, 4.5):
        p = 2 * stats.norm.sf(k)
        assert abs((np.abs(z) > k).mean() - p) < 5 * np.sqrt(p / n)
    assert np.abs(z).max() > 4.8  # P(max < 4.8 in 4M draws) = 1e-3: no tail cut
    # The low and high halves of a 64-bit word give consecutive variates.
    a, b = z[0::2], z[1::2]
    assert abs(np.corrcoef(a, b)[0, 1]) < 5 / np.sqrt(n / 2)
    assert abs(np.corrcoef(a**2, b**2)[0, 1]) < 5 / np.sqrt(n / 2)


def test_fast_and_numpy_normals_give_the_same_statistics(seed_camera, empty_catalog):
    settings = COMPONENTS["all (gaussian)"][0]
    slow = blank(seed_camera, empty_catalog, fast_normals=False, **settings).image
    assert slow.mean() == pytest.approx(6.0, rel=0.01)
    assert slow.var() == pytest.approx(31.0, rel=0.01)
