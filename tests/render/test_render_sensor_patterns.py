"""Sensor behaviours of real cameras: row and column noise, non-uniform read noise,
black-level clipping, 8-bit output.

References are the settings' own statistics: the scatter of row/column means
of a blank frame (``sigma / sqrt(n)`` from the pixel noise removed), the
local standard deviation under a read-noise gradient, and the clipped and
quantised normal distribution (scipy) for the black level.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from startrack.errors import ConfigError
from startrack.render import Detector

SHAPE = (512, 512)
EXPOSURE_S = 0.1


def _quiet(**changes) -> Detector:
    """Only read noise (float32 electrons, no sky, dark, PRNU or hot pixels), plus changes."""
    base = Detector.ideal().replace(read_noise_e=4.0)
    return base.replace(**changes)


def _blank(det: Detector, seed: int) -> np.ndarray:
    zero = np.zeros(SHAPE, np.float32)
    return np.asarray(
        det.read_out(zero, exposure_s=EXPOSURE_S, rng=np.random.default_rng(seed)).image, float
    )


def _line_scatter(means: np.ndarray, pixel_sigma: float, n: int) -> float:
    """RMS of line offsets with the white-noise part (sigma^2 / n) removed."""
    return math.sqrt(max(np.var(means, ddof=1) - pixel_sigma**2 / n, 0.0))


def test_row_noise_is_temporal_with_its_rms():
    det = _quiet(row_noise_e=3.0)
    a, b = _blank(det, 1), _blank(det, 2)
    h, w = SHAPE
    # 512 rows: the RMS of 512 row offsets is known to 1/sqrt(2 * 512) = 3 %.
    for img in (a, b):
        assert _line_scatter(img.mean(axis=1), 4.0, w) == pytest.approx(3.0, rel=4 * 0.031)
        assert _line_scatter(img.mean(axis=0), 4.0, h) < 0.3  # columns untouched
        # Within a row, only the read noise.
        assert np.std(img - img.mean(axis=1, keepdims=True)) == pytest.approx(4.0, rel=0.01)
    # A new draw per frame: the two frames' row offsets are uncorrelated.
    r = np.corrcoef(a.mean(axis=1), b.mean(axis=1))[0, 1]
    assert abs(r) < 4 / math.sqrt(h)


def test_column_noise_is_a_fixed_pattern_of_the_sensor():
    det = _quiet(column_noise_e=2.5)
    a, b = _blank(det, 1), _blank(det, 2)
    other = _blank(det.replace(sensor_seed=9), 1)
    h, _ = SHAPE
    ca, cb, co = a.mean(axis=0), b.mean(axis=0), other.mean(axis=0)
    assert _line_scatter(ca, 4.0, h) == pytest.approx(2.5, rel=4 * 0.031)
    # Same sensor, other frame: the same offsets up to the read noise of the means.
    assert np.std(ca - cb) == pytest.approx(4.0 * math.sqrt(2.0 / h), rel=0.15)
    assert abs(np.corrcoef(ca, co)[0, 1]) < 4 / math.sqrt(SHAPE[1])


def test_read_noise_gradient_sets_the_local_noise():
    gx, gy = 1.2, -0.6
    det = _quiet(read_noise_gradient=(gx, gy))
    img = _blank(det, 3)
    h, w = SHAPE
    for y0, x0 in [(0, 0), (0, 448), (448, 0), (448, 448), (224, 224)]:
        box = img[y0 : y0 + 64, x0 : x0 + 64]
        xc, yc = x0 + 31.5, y0 + 31.5
        expected = 4.0 * (1 + gx * (xc - (w - 1) / 2) / w + gy * (yc - (h - 1) / 2) / h)
        # 4096 pixels: the standard deviation is known to 1/sqrt(2 * 4096) = 1.1 %
        # (plus the gradient's own spread inside the box, < 1 %).
        assert np.std(box) == pytest.approx(expected, rel=0.05)


def test_black_level_clipping_follows_the_clipped_quantised_normal():
    # Bias 0: half the read noise falls below the black level and reads 0.
    det = Detector.ideal().replace(
        read_noise_e=5.0, sky_e_per_px_per_s=0.0, gain_e_per_adu=5.0, bias_adu=0.0, adc_bits=12
    )
    img = _blank(det, 4)
    codes, counts = np.unique(img, return_counts=True)
    assert codes[0] == 0
    # DN = floor(N(0, 1 ADU) + 1/2) clipped at 0: P(0) = Phi(0.5), P(k) = Phi(k+.5) - Phi(k-.5).
    n = img.size
    for k in range(4):
        p = stats.norm.cdf(0.5) if k == 0 else stats.norm.cdf(k + 0.5) - stats.norm.cdf(k - 0.5)
        got = counts[codes == k][0] / n
        assert got == pytest.approx(p, abs=4 * math.sqrt(p * (1 - p) / n))


def test_eight_bit_output():
    det = Detector(adc_bits=8, gain_e_per_adu=2.0, bias_adu=3.0)
    img = det.read_out(
        np.full(SHAPE, 1e4, np.float32), exposure_s=EXPOSURE_S, rng=np.random.default_rng(5)
    ).image
    assert img.dtype == np.uint8 and int(img.max()) == 255 and det.max_adu == 255


def test_pattern_settings_are_checked():
    with pytest.raises(ConfigError, match="row_noise_e"):
        Detector(row_noise_e=-1.0)
    with pytest.raises(ConfigError, match="read_noise_gradient"):
        Detector(read_noise_gradient=(1.0,))
