"""Detector vignetting: the relative illumination dims sky and stars alike."""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.render import Detector


def _noiseless(**kw) -> Detector:
    return Detector(
        full_well_e=None,
        dark_current_e_per_s=0.0,
        bias_adu=0.0,
        gain_e_per_adu=1.0,
        adc_bits=None,
        sky_e_per_px_per_s=1000.0,
        **kw,
    ).noiseless()


def test_vignetting_of_sky_and_star():
    """V = 1 + a1 rho^2 + a2 rho^4, rho = distance from the centre / half-diagonal."""
    h, w = 60, 80
    a1, a2 = -0.3, 0.05
    signal = np.zeros((h, w), np.float32)
    signal[2, 3] = 500.0  # a "star" near the corner
    det = _noiseless(vignetting=(a1, a2))
    out = det.read_out(signal, exposure_s=1.0, rng=np.random.default_rng(0)).image
    half_diag = 0.5 * math.hypot(w, h)

    def v(y, x):
        r2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / half_diag**2
        return 1 + a1 * r2 + a2 * r2**2

    assert out[0, 0] == pytest.approx(1000.0 * v(0, 0), rel=1e-5)
    assert out[h // 2, w // 2] == pytest.approx(1000.0 * v(h // 2, w // 2), rel=1e-5)
    assert out[2, 3] == pytest.approx(1500.0 * v(2, 3), rel=1e-5)


def test_no_vignetting_by_default():
    det = _noiseless()
    assert det.vignetting == ()
    assert det.fixed_pattern((10, 10)).prnu is None
    out = det.read_out(
        np.zeros((10, 10), np.float32), exposure_s=1.0, rng=np.random.default_rng(0)
    )
    assert np.all(out.image == 1000.0)
