"""The background maps (compiled, one pass) against the detector model written out in float64."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.render.detector import Detector
from startrack.render.noise import background_model

SHAPE = (48, 80)
EXPOSURE_S = 0.2
# float32 maps of float64 quantities: a few float32 ulps of relative error.
RTOL = 4 * np.finfo(np.float32).eps


def _reference(det: Detector) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance (output units) per pixel: sky x PRNU + dark, shot + read^2."""
    h, w = SHAPE
    fp = det.fixed_pattern(SHAPE)
    y, x = np.mgrid[0:h, 0:w].astype(float)

    def gradient(value: float, g: tuple[float, float]) -> np.ndarray:
        f = 1.0 + g[0] * (x - (w - 1) / 2) / w + g[1] * (y - (h - 1) / 2) / h
        return np.clip(value * f, 0.0, None)

    prnu = np.ones(SHAPE) if fp.prnu is None else fp.prnu.astype(float)
    dark_rate = det.dark_current_e_per_s if fp.dark_e_per_s is None else fp.dark_e_per_s
    photo = gradient(det.sky_e_per_px_per_s * EXPOSURE_S, det.sky_gradient) * prnu
    dark = np.broadcast_to(np.asarray(dark_rate, float) * EXPOSURE_S, SHAPE)
    read = gradient(det.read_noise_e, det.read_noise_gradient)
    shot = photo * det.shot_noise + dark * det.dark_shot_noise
    scale = 1.0 / det.gain_e_per_adu
    return (photo + dark) * scale + det.bias_adu + 0.5, (shot + read**2) * scale**2


@pytest.mark.parametrize(
    "changes",
    [
        {},
        {"sky_gradient": (0.4, -0.3)},
        {"read_noise_gradient": (0.3, 0.2)},
        {"shot_noise": False},
        {"dark_shot_noise": False},
        {"prnu_rms": 0.0, "dsnu_rms": 0.0, "hot_pixel_fraction": 0.0, "sky_gradient": (0.5, 0)},
    ],
)
def test_background_maps_follow_the_detector_model(changes):
    base = Detector(**changes)
    # Skies of one sensor in turn (a scenario's stray light): the sensor's own
    # maps are shared between them, the sky's part must be each frame's own.
    for sky in (40.0, 913.0, 55.5):
        det = base.replace(sky_e_per_px_per_s=sky)
        bg = background_model(det, SHAPE, EXPOSURE_S)
        mean_ref, var_ref = _reference(det)
        np.testing.assert_allclose(bg.mean_out, mean_ref, rtol=RTOL)
        np.testing.assert_allclose(bg.var_out, var_ref, rtol=RTOL)
        np.testing.assert_allclose(
            bg.mean_e, (mean_ref - det.bias_adu - 0.5) * det.gain_e_per_adu, rtol=RTOL, atol=1e-4
        )
