"""Must-show claims of the centroid issue on seeded rendered frames of the seed sensor.

References are independent of the centroid code: the renderer's exact truth
(positions, electrons), the Cramer-Rao bound from the Fisher information of
the pixel-integrated Gaussian (``crb_position``, checked against closed forms
in ``test_centroid_crb.py``) and the detector's noise settings.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from startrack.centroid import (
    FLAG_LOW_SNR,
    crb_position,
    find_stars,
    match_to_truth,
    truth_snr,
)

# Default noise of the seed sensor's frames (see conftest.py): sky 4 e + dark 2 e
# per pixel, read noise 5 e with the 5 e/ADU quantisation (g^2/12) added.
SEED_BACKGROUND_E = 6.0
SEED_READ_NOISE_E = math.sqrt(25.0 + 25.0 / 12.0)


def _snr(stars):
    return truth_snr(
        stars["electrons"],
        sigma_psf_px=stars["psf_width_px"],
        background_e=SEED_BACKGROUND_E,
        read_noise_e=SEED_READ_NOISE_E,
    )


def _isolated(stars, radius_px=6.0):
    xy = np.column_stack([stars["x_px"], stars["y_px"]])
    d, _ = cKDTree(xy).query(xy, k=2)
    return d[:, 1] > radius_px


def _accuracy(frames, method):
    """Normalised errors (by CRB and by sigma_px) and raw errors of good stars."""
    by_crb, by_sigma, raw = [], [], []
    for fr in frames:
        st = fr.stars
        tab = find_stars(fr, method=method)
        snr = _snr(st)
        mt = match_to_truth(tab, st, 1.5)
        p = mt.pairs
        ti = np.asarray(p["truth_index"])
        good = (
            _isolated(st)[ti]
            & ~np.asarray(st["saturated"], dtype=bool)[ti]
            & ((np.asarray(p["flags"]) & ~FLAG_LOW_SNR) == 0)
            & (snr[ti] >= 10)
        )
        ti = ti[good]
        cx, cy = crb_position(
            np.asarray(st["electrons"])[ti],
            np.asarray(st["psf_width_px"])[ti],
            SEED_BACKGROUND_E,
            SEED_READ_NOISE_E,
            x_px=np.asarray(st["x_px"])[ti],
            y_px=np.asarray(st["y_px"])[ti],
        )
        dx, dy = np.asarray(p["dx_px"])[good], np.asarray(p["dy_px"])[good]
        by_crb.append(np.r_[dx / cx, dy / cy])
        by_sigma.append(np.r_[dx / p["sigma_x_px"][good], dy / p["sigma_y_px"][good]])
        raw.append(np.c_[np.r_[dx, dy], np.r_[cx, cy]])
    return np.concatenate(by_crb), np.concatenate(by_sigma), np.concatenate(raw)


def _bias_px(raw):
    """Inverse-variance (1/CRB^2) weighted mean error and its 1-sigma statistical error.

    A plain mean over stars of SNR 10 to 1000 is dominated by the faint ones'
    noise (~0.1 px / sqrt(N)); the weighted mean measures a bias to ~1e-4 px.
    """
    err, crb = raw[:, 0], raw[:, 1]
    w = 1.0 / crb**2
    return float(np.sum(w * err) / np.sum(w)), float(1.0 / math.sqrt(np.sum(w)))


def test_completeness_and_false_detections(seed_frames):
    completeness, false = [], []
    for fr in seed_frames:
        snr = _snr(fr.stars)
        mt = match_to_truth(find_stars(fr), fr.stars, 1.5, count_mask=snr >= 10)
        completeness.append((mt.truth_matched & mt.counted).sum() / mt.counted.sum())
        false.append(mt.n_false)
        # Default noise includes ~100 hot pixels per frame (2000 e-/s): rejected.
        assert len(find_stars(fr)) < mt.counted.sum() * 1.6
    total = float(np.mean(completeness))
    assert total >= 0.99, completeness
    assert np.mean(false) <= 0.5, false


def test_hot_pixels_and_cosmic_rays_not_reported(render_frames):
    # 20 hot pixels and ~5 cosmic-ray tracks per frame (sensor 2.36 cm^2, 0.1 s).
    area_cm2 = (1024 * 0.0015) ** 2
    frames = render_frames(
        4,
        seed=7,
        hot_pixel_fraction=20 / 1024**2,
        cosmic_ray_rate_per_cm2_per_s=5.0 / (area_cm2 * 0.1),
        sensor_seed=11,
    )
    from startrack.render import Detector

    hot = (
        Detector(hot_pixel_fraction=20 / 1024**2, sensor_seed=11)
        .fixed_pattern((1024, 1024))
        .hot_pixels
    )
    hy, hx = np.nonzero(hot)
    n_artefacts = n_reported = 0
    for fr in frames:
        st = fr.stars
        truth = cKDTree(np.column_stack([st["x_px"], st["y_px"]]))
        tab = find_stars(fr)
        found = cKDTree(np.column_stack([tab["x_px"], tab["y_px"]]))
        points = [np.array([[x, y]], dtype=float) for x, y in zip(hx, hy, strict=True)]
        for cr in fr.meta["cosmic_rays"]:
            t = np.linspace(-0.5, 0.5, 9)
            a = math.radians(cr["angle_deg"])
            points.append(
                np.column_stack(
                    [
                        cr["x_px"] + t * cr["length_px"] * math.cos(a),
                        cr["y_px"] + t * cr["length_px"] * math.sin(a),
                    ]
                )
            )
        for pts in points:
            # An artefact on top of a star cannot be told apart: skip those.
            if np.any(truth.query(pts)[0] < 5.0):
                continue
            n_artefacts += 1
            n_reported += bool(np.any(found.query(pts)[0] < 2.0))
    assert n_artefacts >= 60
    assert n_reported <= 0.05 * n_artefacts, (n_reported, n_artefacts)


@pytest.mark.parametrize("method", ["iwcog", "gauss"])
def test_error_near_crb_and_calibrated_sigma(seed_frames, method):
    frames = seed_frames[:2] if method == "gauss" else seed_frames
    by_crb, by_sigma, raw = _accuracy(frames, method)
    assert by_crb.size >= 600
    ratio = math.sqrt(np.mean(by_crb**2))
    assert ratio <= 1.3, ratio
    assert 0.8 <= np.std(by_sigma) <= 1.25
    bias, _ = _bias_px(raw)
    assert abs(bias) <= 0.005


@pytest.mark.parametrize("method", ["cog", "wcog"])
def test_simple_methods_unbiased(seed_frames, method):
    _, _, raw = _accuracy(seed_frames[:3], method)
    bias, _ = _bias_px(raw)
    assert abs(bias) <= 0.005


@pytest.mark.slow
@pytest.mark.parametrize("method", ["cog", "wcog", "iwcog", "gauss"])
def test_accuracy_full_2000_stars(method, render_frames):
    frames = render_frames(12, seed=99)
    by_crb, by_sigma, raw = _accuracy(frames, method)
    assert by_crb.size >= 2 * 2000  # x and y of >= 2000 stars
    bias, _ = _bias_px(raw)
    assert abs(bias) <= 0.005
    if method in ("iwcog", "gauss"):
        assert math.sqrt(np.mean(by_crb**2)) <= 1.3
        assert 0.8 <= np.std(by_sigma) <= 1.25


def _smeared_frames(noiseless: bool):
    from startrack.attitude import random_attitudes
    from startrack.camera import Camera
    from startrack.render import render_frame

    cam = Camera.seed_default()
    # 0.5 deg/s about the camera x axis: streaks of ~2.5 px along y in 0.1 s.
    return [
        render_frame(cam, att, rate_deg_per_s=(0.5, 0.0, 0.0), rng=30 + k, noiseless=noiseless)
        for k, att in enumerate(random_attitudes(3, rng=5))
    ]


def _smear_errors(frames, snr_min):
    dx, dy = [], []
    for fr in frames:
        st = fr.stars
        length = np.hypot(st["x_end_px"] - st["x_start_px"], st["y_end_px"] - st["y_start_px"])
        assert np.median(length) > 2.0
        p = match_to_truth(find_stars(fr), st, 1.5).pairs
        ti = np.asarray(p["truth_index"])
        clean = (
            _isolated(st, 8.0)[ti]
            & ~np.asarray(st["saturated"])[ti]
            & ((np.asarray(p["flags"]) & ~FLAG_LOW_SNR) == 0)
            & (_snr(st)[ti] >= snr_min)
        )
        dx.append(np.asarray(p["dx_px"])[clean])
        dy.append(np.asarray(p["dy_px"])[clean])
    return np.concatenate(dx), np.concatenate(dy)


def test_smeared_star_centred_on_mid_exposure():
    # Without noise (ADC quantisation only): every smeared star with SNR >= 30
    # sits on its mid-exposure truth.
    dx, dy = _smear_errors(_smeared_frames(True), 30.0)
    assert dx.size >= 30
    assert np.max(np.hypot(dx, dy)) <= 0.1, np.sort(np.hypot(dx, dy))[-5:]
    # With noise: no systematic shift along the streak (y) or across it.
    dx, dy = _smear_errors(_smeared_frames(False), 20.0)
    assert dx.size >= 100
    assert abs(np.mean(dy)) <= 0.01
    assert abs(np.mean(dx)) <= 0.01
