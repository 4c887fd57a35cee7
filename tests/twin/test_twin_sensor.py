"""The twin's sensor and photometry estimators against frames of known parameters.

References are the parameters the frames are made with (the detector model's
documented statistics: Poisson sky through the gain, Gaussian read noise),
not the estimators' own outputs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.centroid import estimate_background
from startrack.errors import ConfigError
from startrack.render.fixed_pattern import relative_illumination
from startrack.twin import (
    fit_background_shape,
    fit_zero_point,
    noise_model,
    photon_transfer,
    photon_transfer_of_images,
)
from startrack.twin.sensor import difference_noise_adu

SHAPE = (480, 640)


def _flat(make, *, gain: float, bias: float, read_e: float, sky_e: float, seed: int, **kw):
    """A starless frame (``make``: conftest's ``known_detector``), ADU."""
    det = make(gain=gain, bias=bias, read_e=read_e, sky_e_per_s=sky_e, **kw)
    out = det.read_out(
        np.zeros(SHAPE, np.float32), exposure_s=1.0, rng=np.random.default_rng(seed)
    )
    return out.image


def test_photon_transfer_recovers_the_gain(known_detector):
    """Frames at five sky levels: var = (read/g)^2 + (level - bias)/g gives g back.

    Each frame's variance from ~3e5 differences is good to ~0.3 % (1-sigma),
    so the slope over levels 1.2-6x apart is good to well under 1 %.
    """
    gain, bias, read = 2.5, 200.0, 6.0
    images = [
        _flat(known_detector, gain=gain, bias=bias, read_e=read, sky_e=s, seed=k)
        for k, s in enumerate((500.0, 1000.0, 1500.0, 2200.0, 3000.0))
    ]
    ptc = photon_transfer_of_images(images)
    assert ptc.gain_e_per_adu == pytest.approx(gain, rel=0.02)
    assert abs(ptc.gain_e_per_adu - gain) < 4 * ptc.gain_sigma_e_per_adu + 0.005 * gain
    # Intercept (read/g)^2 - bias/g.
    assert ptc.intercept_adu2 == pytest.approx((read / gain) ** 2 - bias / gain, abs=8.0)


def test_photon_transfer_refuses_what_it_cannot_fit():
    with pytest.raises(ConfigError, match="at least 3"):
        photon_transfer([100.0, 200.0], [10.0, 20.0])
    with pytest.raises(ConfigError, match="different levels"):
        photon_transfer([100.0, 105.0, 110.0], [10.0, 11.0, 12.0])


def test_difference_noise_ignores_gradients():
    """A strong ramp inflates the mesh noise; neighbour differences see only the pixel noise."""
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[: SHAPE[0], : SHAPE[1]]
    image = 1000.0 + 3.0 * xx + 2.0 * yy + rng.normal(0.0, 10.0, SHAPE)
    # 3e5 differences: the standard deviation is good to 0.13 % (1-sigma).
    assert difference_noise_adu(image) == pytest.approx(10.0, rel=0.006)
    assert estimate_background(image).noise_adu > 10.0 * 1.2


def test_noise_model_splits_the_variance():
    """With the bias given, the read noise follows; without, the smallest consistent bias."""
    gain, bias, read, sky = 2.0, 150.0, 8.0, 400.0
    level = bias + sky / gain
    noise = math.sqrt(sky / gain**2 + (read / gain) ** 2)
    m = noise_model(level, noise, gain_e_per_adu=gain, bias_adu=bias)
    assert m.read_noise_e == pytest.approx(read, rel=1e-9)
    assert m.bias_source == "given"
    free = noise_model(level, noise, gain_e_per_adu=gain)
    assert free.read_noise_e == pytest.approx(0.0, abs=1e-6)
    # Shot noise of (level - b) / g accounts for all of the variance.
    assert (level - free.bias_adu) / gain == pytest.approx(noise**2, rel=1e-9)


def test_background_shape_recovers_vignetting_and_gradient(known_detector):
    gain, bias = 1.0, 100.0
    image = _flat(
        known_detector,
        gain=gain,
        bias=bias,
        read_e=3.0,
        sky_e=2000.0,
        seed=5,
        sky_gradient=(0.1, -0.05),
        vignetting=(-0.35, 0.08),
    )
    shape = fit_background_shape(image, bias_adu=bias)
    assert shape.sky_adu == pytest.approx(2000.0, rel=0.01)
    assert shape.gradient == pytest.approx((0.1, -0.05), abs=0.01)
    # The illumination over the field (what dims the stars); each box level is good
    # to ~0.2 % (1-sigma), the corners are extrapolated half a box.
    truth = relative_illumination(SHAPE, (-0.35, 0.08))
    fitted = relative_illumination(SHAPE, shape.vignetting)
    assert np.max(np.abs(fitted / truth - 1.0)) < 0.01
    assert shape.vignetting == pytest.approx((-0.35, 0.08), abs=0.02)


def test_zero_point_and_colour_term_recovered():
    """Magnitudes from ZP 16.5 and c = -0.3 with 0.05 mag scatter and 5 % outliers."""
    rng = np.random.default_rng(11)
    n = 400
    hp = rng.uniform(4.0, 9.0, n)
    bv = rng.uniform(-0.2, 1.6, n)
    inst = hp - 16.5 - 0.3 * bv + rng.normal(0.0, 0.05, n)
    inst[:20] += rng.uniform(0.5, 2.0, 20)  # blends, variables
    zp = fit_zero_point(10 ** (-0.4 * inst), hp, bv)
    assert abs(zp.zero_point_mag - 16.5) < 4 * zp.zero_point_sigma_mag
    assert abs(zp.colour_term + 0.3) < 4 * zp.colour_term_sigma
    assert zp.rms_mag == pytest.approx(0.05, rel=0.15)
    assert zp.n_rejected >= 18
