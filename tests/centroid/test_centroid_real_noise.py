"""Detection on the noise of real sensors: clipped, quantised, row/column patterns,
non-uniform read noise.

On blank frames of each kind (the full detector model, no stars) at most 5
detections; on rendered star fields of each kind, completeness at truth SNR
>= 10 of at least 0.98 and at most 5 false detections per frame.  The truth
SNR comes from the renderer's exact electrons and the detector's noise
settings at each star (read noise at its pixel, row and column noise and
quantisation added in quadrature), independent of the centroid code.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.attitude import random_attitudes
from startrack.camera import Camera
from startrack.centroid import estimate_background, find_stars, match_to_truth, truth_snr
from startrack.centroid.pattern import remove_pattern, row_column_pattern
from startrack.render import Detector, render_frame

BACKGROUND_E = 6.0  # sky 4 + dark 2 e- per pixel in the default 0.1 s
KINDS = {
    "black-level clipped": {"bias_adu": 0.0},
    "8-bit": {"adc_bits": 8, "gain_e_per_adu": 2.0, "bias_adu": 3.0},
    "8-bit clipped": {"adc_bits": 8, "gain_e_per_adu": 6.0, "bias_adu": 0.0},
    "row noise": {"row_noise_e": 8.0},
    "column noise": {"column_noise_e": 8.0},
    "non-uniform read noise": {"read_noise_gradient": (1.6, 0.8)},
}
MAX_FALSE = 5


@pytest.mark.parametrize("kind", list(KINDS))
def test_blank_frames_of_sensor_noise(kind):
    det = Detector(**KINDS[kind])
    for seed in range(3):
        zero = np.zeros((1024, 1024), np.float32)
        img = det.read_out(zero, exposure_s=0.1, rng=np.random.default_rng(seed)).image
        tab = find_stars(img, gain_e_per_adu=det.gain_e_per_adu, saturation_adu=det.max_adu)
        assert len(tab) <= MAX_FALSE, (kind, seed, len(tab))


def _truth_snr(det: Detector, stars) -> np.ndarray:
    read = det.read_noise_map_e((1024, 1024))
    if np.ndim(read):
        yi = np.clip(np.rint(stars["y_px"]).astype(int), 0, 1023)
        xi = np.clip(np.rint(stars["x_px"]).astype(int), 0, 1023)
        read = read[yi, xi]
    noise2 = np.square(read) + det.row_noise_e**2 + det.column_noise_e**2
    noise2 = noise2 + det.gain_e_per_adu**2 / 12.0
    return truth_snr(
        stars["electrons"],
        sigma_psf_px=stars["psf_width_px"],
        background_e=BACKGROUND_E,
        read_noise_e=np.sqrt(noise2),
    )


@pytest.mark.parametrize("kind", list(KINDS))
def test_star_fields_on_sensor_noise(kind):
    det = Detector(**KINDS[kind])
    cam = Camera.seed_default()
    # 8 frames (~2,200 counted stars): a completeness near 0.988 is then known
    # to +-0.0023, so the 0.98 target sits 3.5 sigma below it (3 frames put it
    # at 2 sigma, and a new noise realisation failed it).
    atts = random_attitudes(8, rng=11)
    matched = counted = 0
    for i, att in enumerate(atts):
        fr = render_frame(cam, att, detector=det, rng=100 + i)
        snr = _truth_snr(det, fr.stars)
        mt = match_to_truth(find_stars(fr), fr.stars, 1.5, count_mask=snr >= 10)
        matched += int((mt.truth_matched & mt.counted).sum())
        counted += int(mt.counted.sum())
        assert mt.n_false <= MAX_FALSE, (kind, i, mt.n_false)
    assert counted > 1500
    assert matched / counted >= 0.98, (kind, matched, counted)


def test_row_column_pattern_removal_leaves_white_noise():
    rng = np.random.default_rng(8)
    h, w, sigma = 512, 640, 3.0
    base = rng.normal(0.0, sigma, (h, w))
    img = 200.0 + base + rng.normal(0.0, 1.5, h)[:, None] + rng.normal(0.0, 1.0, w)[None, :]
    img[100:110, 200:210] += 5000.0  # a star: clipped out of the line means
    pat = row_column_pattern(img, estimate_background(img))
    assert pat.found
    fixed = remove_pattern(img, pat)
    resid = fixed - estimate_background(fixed).level_map()
    resid[95:115, 195:215] = np.nan
    # After removal, row and column means scatter no more than white noise,
    # sigma / sqrt(n) (known to 1 / sqrt(2 n_lines)); the pattern was 1.5 and
    # 1.0 ADU, >= 8x that.  (Removal also takes the white part of each mean.)
    for axis, n_lines in ((1, h), (0, w)):
        means = np.nanmean(resid, axis=axis)
        white = sigma / math.sqrt(resid.shape[axis])
        assert np.std(means) <= white * (1 + 4 / math.sqrt(2 * n_lines))
    # White noise alone: nothing is removed (a 5-sigma chi-square test).
    assert not row_column_pattern(base + 200.0, estimate_background(base + 200.0)).found
