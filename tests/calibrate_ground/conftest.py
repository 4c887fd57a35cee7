"""Fixtures of the ground-calibration tests."""

from __future__ import annotations

import math

import pytest


def _shrinking_sigma_px(
    camera,
    *,
    sigma_px: float,
    n_frames: int,
    n_positions: int,
    wobble_arcsec: float,
    angle_error_arcsec: float,
    misalignment_arcsec: float,
) -> float:
    scale = camera.f_mm / camera.pitch_mm / 206264.806  # px per arcsec
    per_image = (
        sigma_px**2 / n_frames
        + (scale * wobble_arcsec) ** 2
        + 0.5 * (scale * angle_error_arcsec) ** 2
    )
    return math.sqrt(per_image / n_positions + (scale * misalignment_arcsec) ** 2)


@pytest.fixture(scope="session")
def shrinking_sigma_px():
    """``shrinking_sigma_px(camera, *, sigma_px, n_frames, n_positions, wobble_arcsec,
    angle_error_arcsec, misalignment_arcsec)``: expected per-axis error of the
    shrinking-circle principal point, px.

    The estimate is the mean image of the last revolution (``n_positions``
    images of ``n_frames`` frames): per image and axis, centroid noise
    ``sigma^2 / K``, roll-axis wobble ``f w / p`` and half the azimuth error
    ``f e / p`` (radial), averaged over the positions; plus the fixed offset
    of the roll axis from the boresight, ``f m / p`` per axis.
    """
    return _shrinking_sigma_px
