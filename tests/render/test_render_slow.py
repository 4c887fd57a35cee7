"""Long versions of the render must-show claims (``make test-slow``)."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.render import Detector, RenderConfig, Renderer, render_frame

pytestmark = pytest.mark.slow


def test_centroid_truth_over_many_positions_and_widths(
    seed_camera, attitude, ideal_star, intensity_centroid
):
    rng = np.random.default_rng(123)
    worst = 0.0
    for sigma in (0.6, 0.75, 1.0, 1.5, 2.5):
        for _ in range(40):
            xy = rng.uniform(20, 1000, (1, 2))
            f = ideal_star(seed_camera, attitude, xy, sigma_px=sigma)
            cx, cy = intensity_centroid(f.image)
            worst = max(worst, abs(cx - f.stars["x_px"][0]), abs(cy - f.stars["y_px"][0]))
    assert worst < 1e-3


def test_smear_centroid_over_many_rates(seed_camera, attitude, place_stars, intensity_centroid):
    rng = np.random.default_rng(7)
    for _ in range(60):
        xy = rng.uniform(60, 960, (1, 2))
        rate = rng.normal(0, 1.0, 3)
        cat = place_stars(seed_camera, attitude, xy, [3.0])
        f = render_frame(
            seed_camera,
            attitude,
            catalog=cat,
            detector=Detector.ideal(),
            rate_deg_per_s=rate,
            epoch_jyear=2026.0,
        )
        cx, cy = intensity_centroid(f.image)
        assert abs(cx - f.stars["x_px"][0]) < 5e-3 and abs(cy - f.stars["y_px"][0]) < 5e-3


def test_default_noise_mean_and_variance_over_frames(seed_camera, empty_catalog):
    det = Detector(prnu_rms=0.0, dsnu_rms=0.0, hot_pixel_fraction=0.0, adc_bits=None)
    r = Renderer(seed_camera, RenderConfig(detector=det), catalog=empty_catalog)
    frames = np.stack([r.render((0.0, 0.0, 0.0), rng=i).image for i in range(10)])
    assert frames.mean() == pytest.approx(6.0, rel=2e-3)
    assert frames.var() == pytest.approx(31.0, rel=2e-3)
    # Pixels are independent across frames: the frame-to-frame correlation vanishes.
    c = np.corrcoef(frames[0].ravel(), frames[1].ravel())[0, 1]
    assert abs(c) < 5e-3
