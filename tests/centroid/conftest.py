"""Fixtures of the centroid tests: analytic star images and seeded rendered frames.

The analytic images are built here, independently of the renderer: a
pixel-integrated Gaussian (erf differences) plus Poisson shot noise and
Gaussian read noise.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import erf


def pixel_gaussian_image(
    shape,
    x_px,
    y_px,
    flux_e,
    sigma_px,
    *,
    background_e=20.0,
    read_noise_e=5.0,
    rng=None,
    noise=True,
):
    """An image of pixel-integrated Gaussian stars plus Poisson + read noise (float64)."""
    h, w = shape
    img = np.full(shape, float(background_e))
    half = math.ceil(6 * sigma_px) + 2
    s = math.sqrt(2.0) * sigma_px
    for x, y, f in zip(
        np.atleast_1d(x_px), np.atleast_1d(y_px), np.atleast_1d(flux_e), strict=True
    ):
        cols = np.arange(round(x) - half, round(x) + half + 1)
        rows = np.arange(round(y) - half, round(y) + half + 1)
        ex = 0.5 * (erf((cols + 0.5 - x) / s) - erf((cols - 0.5 - x) / s))
        ey = 0.5 * (erf((rows + 0.5 - y) / s) - erf((rows - 0.5 - y) / s))
        oc = (cols >= 0) & (cols < w)
        orr = (rows >= 0) & (rows < h)
        img[np.ix_(rows[orr], cols[oc])] += f * np.outer(ey[orr], ex[oc])
    if noise:
        gen = np.random.default_rng(rng)
        img = gen.poisson(img) + gen.normal(0.0, read_noise_e, shape)
    return img


@pytest.fixture(scope="session")
def star_image():
    """The analytic image builder (see :func:`pixel_gaussian_image`)."""
    return pixel_gaussian_image


def render_seed_frames(n, *, seed, **detector_changes):
    """``n`` seeded frames of the seed sensor at random attitudes (default noise)."""
    from startrack.attitude import random_attitudes
    from startrack.camera import Camera
    from startrack.render import Detector, render_frame

    cam = Camera.seed_default()
    det = Detector(**detector_changes)
    atts = random_attitudes(n, rng=seed)
    seqs = np.random.SeedSequence(seed).spawn(n)
    return [
        render_frame(cam, atts[i], detector=det, rng=np.random.default_rng(seqs[i]))
        for i in range(n)
    ]


@pytest.fixture(scope="session")
def render_frames():
    """The seeded frame builder (see :func:`render_seed_frames`)."""
    return render_seed_frames


@pytest.fixture(scope="session")
def seed_frames():
    """Six seeded default frames of the seed sensor (rendered once per session)."""
    return render_seed_frames(6, seed=20260)
