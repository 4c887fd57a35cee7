"""Shared fixtures of the twin tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def known_detector():
    """Factory of detectors of known gain, bias, read noise and sky, without fixed pattern."""
    from startrack.render import Detector

    def make(camera=None, *, gain, bias, read_e, sky_e_per_s, **more):
        if camera is not None:
            more.setdefault("pitch_mm", camera.pitch_mm)
        # No dark current, fixed pattern or hot pixels: the sky term is the whole background.
        quiet = {"full_well_e": None, "dark_current_e_per_s": 0.0, "prnu_rms": 0.0}
        quiet |= {"dsnu_rms": 0.0, "hot_pixel_fraction": 0.0, "adc_bits": 16}
        return Detector(
            read_noise_e=read_e, bias_adu=bias, gain_e_per_adu=gain,
            sky_e_per_px_per_s=sky_e_per_s, **quiet, **more,
        )  # fmt: skip

    return make
