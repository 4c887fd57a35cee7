"""The bundle adjustment on synthetic stars: efficiency against the Cramer-Rao bound.

Stars are drawn uniformly over the detector of a known camera, their world
directions are the exact inverse of the model (attitude, per-frame
compression), and Gaussian noise of known per-star sigma is added.  An
efficient, unbiased estimator's errors divided by the CRB are standard
normal: their mean square over trials and parameters is a chi-square per
degree of freedom.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from startrack.calibrate.sky import SkyStars, bundle_adjust, bundle_crb, predict_pixels
from startrack.calibrate.sky.model import pixel_phase_bias, uncompress_tangent
from startrack.camera import Camera

TRUTH = Camera(
    width_px=1024,
    height_px=768,
    pitch_mm=0.0069,
    f_mm=35.3,
    x0_mm=0.04,
    y0_mm=-0.025,
    k1_per_mm2=-8.0e-5,
    k2_per_mm4=2.0e-7,
)
NAMES = ("f_mm", "x0_mm", "y0_mm", "k1_per_mm2", "k2_per_mm4")


def _synthetic(rng, *, n_frames=8, n_stars=90, compression=True, phase=(0.0, 0.0)):
    """Stars, true positions, true sigmas, true attitudes and refraction terms."""
    atts = Rotation.random(n_frames, rng=rng)
    refr = (
        np.column_stack([rng.uniform(0.5e-4, 4e-4, n_frames), rng.uniform(0, math.pi, n_frames)])
        if compression
        else np.zeros((n_frames, 2))
    )
    frame, x, y, world = [], [], [], []
    for k in range(n_frames):
        px = rng.uniform(5, TRUTH.width_px - 6, n_stars)
        py = rng.uniform(5, TRUTH.height_px - 6, n_stars)
        s = TRUTH.pixel_to_vector(px, py)
        if compression:
            s = uncompress_tangent(s, *refr[k])
            s /= np.linalg.norm(s, axis=1, keepdims=True)
        world.append(atts[k].inv().apply(s))
        frame.append(np.full(n_stars, k))
        x.append(px)
        y.append(py)
    x, y = np.concatenate(x), np.concatenate(y)
    sigma = rng.uniform(0.02, 0.15, x.size)
    bx, by = pixel_phase_bias(x, y, phase)
    stars = SkyStars(
        frame=np.concatenate(frame),
        x_px=x + bx + sigma * rng.standard_normal(x.size),
        y_px=y + by + sigma * rng.standard_normal(x.size),
        sigma_px=sigma,
        world=np.concatenate(world),
        mag=np.full(x.size, 6.0),
        hip=np.arange(x.size),
    )
    return stars, (x, y), sigma, atts, refr


def _start(atts, rng):
    """A start 1 % off in f, 6 px off in the principal point, no distortion, 1 arcmin off."""
    cam = TRUTH.replace(f_mm=35.0, x0_mm=0.0, y0_mm=0.0, k1_per_mm2=0.0, k2_per_mm4=0.0)
    kick = Rotation.from_rotvec(rng.normal(0, math.radians(1 / 60), (len(atts), 3)))
    return cam, kick * atts


def test_model_round_trip():
    """The generator and the model agree: the true parameters project onto the true pixels."""
    rng = np.random.default_rng(1)
    stars, (x, y), _, atts, refr = _synthetic(rng)
    px, py = predict_pixels(stars, TRUTH, atts, refraction=refr)
    assert np.max(np.hypot(px - x, py - y)) < 1e-6


def _efficiency(seeds) -> tuple[np.ndarray, np.ndarray]:
    """Errors / CRB (z) and reported sigma / CRB of every camera parameter over trials."""
    z, ratios = [], []
    for seed in seeds:
        rng = np.random.default_rng(100 + seed)
        stars, _, sigma, atts, refr = _synthetic(rng)
        cam0, att0 = _start(atts, rng)
        res = bundle_adjust(stars, cam0, att0, pixel_phase=False)
        _, crb = bundle_crb(stars, TRUTH, atts, sigma_px=sigma, refraction=refr)
        sig = np.sqrt(np.diag(crb))
        err = np.array([getattr(res.camera, n) - getattr(TRUTH, n) for n in NAMES])
        z.extend(err / sig)
        ratios.extend(np.sqrt(np.diag(res.camera_covariance)) / sig)
        assert np.all(res.inlier)  # Gaussian noise: nothing beyond the 1e-4 gate here
    return np.array(z), np.array(ratios)


def test_bundle_is_efficient_with_absorbed_compression():
    """One trial: the reported 1-sigma matches the CRB within 15 %, and the errors / CRB
    are within 4 sigma each (the chi-square over many trials is the slow test below)."""
    z, ratios = _efficiency([0])
    assert np.all(np.abs(z) < 4.0)
    assert np.all(np.abs(ratios - 1.0) < 0.15)


@pytest.mark.slow
def test_bundle_is_efficient_over_trials():
    """Errors / CRB over 6 trials: chi-square per dof within its 0.1 %-99.9 % range."""
    z, ratios = _efficiency(range(6))
    dof = z.size
    assert chi2.ppf(0.001, dof) / dof < np.mean(z**2) < chi2.ppf(0.999, dof) / dof
    assert np.all(np.abs(ratios - 1.0) < 0.15)


def test_compression_recovered():
    """Each frame's compression and its axis come back within 4 sigma (axis: when e >> sigma)."""
    rng = np.random.default_rng(7)
    stars, _, _, atts, refr = _synthetic(rng, n_stars=150)
    cam0, att0 = _start(atts, rng)
    res = bundle_adjust(stars, cam0, att0, pixel_phase=False)
    z = (res.refraction_scale - refr[:, 0]) / res.refraction_scale_sigma
    assert np.all(np.abs(z) < 4)
    strong = refr[:, 0] > 5 * res.refraction_scale_sigma
    d_phi = np.angle(np.exp(2j * (res.refraction_angle_rad - refr[:, 1]))) / 2
    # sigma(phi) ~ sigma(e) / e (the axis of a compression of known size).
    assert np.all(np.abs(d_phi[strong]) < 4 * res.refraction_scale_sigma[strong] / refr[strong, 0])


def test_pixel_phase_recovered_and_needed():
    """An injected S-curve bias is recovered within 4 sigma; ignoring it leaves a residual
    floor of about its amplitude / sqrt(2)."""
    rng = np.random.default_rng(11)
    phase = (-0.06, -0.035)
    stars, _, _, atts, _ = _synthetic(rng, compression=False, phase=phase)
    cam0, att0 = _start(atts, rng)
    res = bundle_adjust(stars, cam0, att0, absorb_refraction=False, pixel_phase=True)
    z = (res.pixel_phase_px - np.array(phase)) / res.pixel_phase_sigma_px
    assert np.all(np.abs(z) < 4)
    assert res.sigma_scale == pytest.approx(1.0, abs=0.1)
    off = bundle_adjust(stars, cam0, att0, absorb_refraction=False, pixel_phase=False)
    # The unmodelled bias shows up as extra per-axis scatter: its RMS is a / sqrt(2).
    assert off.model_sigma_px > 0.5 * abs(phase[0]) / math.sqrt(2)


def test_outliers_rejected():
    """Misidentified stars (2 px off) are rejected by the gate and do not bias the camera."""
    rng = np.random.default_rng(3)
    stars, _, sigma, atts, refr = _synthetic(rng)
    bad = rng.choice(len(stars), 25, replace=False)
    x = stars.x_px.copy()
    x[bad] += rng.choice([-2.0, 2.0], bad.size)
    corrupted = SkyStars(
        frame=stars.frame,
        x_px=x,
        y_px=stars.y_px,
        sigma_px=stars.sigma_px,
        world=stars.world,
        mag=stars.mag,
        hip=stars.hip,
    )
    cam0, att0 = _start(atts, rng)
    res = bundle_adjust(corrupted, cam0, att0, pixel_phase=False)
    assert not np.any(res.inlier[bad])
    assert np.count_nonzero(~res.inlier) <= bad.size + 3
    _, crb = bundle_crb(stars, TRUTH, atts, sigma_px=sigma, refraction=refr)
    err = np.array([getattr(res.camera, n) - getattr(TRUTH, n) for n in NAMES])
    assert np.all(np.abs(err) < 4 * np.sqrt(np.diag(crb)))
