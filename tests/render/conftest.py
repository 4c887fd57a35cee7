"""Fixtures of the render tests: small catalogs placing stars at chosen pixels."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.attitude import from_radec_roll
from startrack.catalog import Catalog, vectors_to_radec

EPOCH = 2026.0


def catalog_at_pixels(camera, attitude, xy_px, mags, *, hip0: int = 1) -> Catalog:
    """A catalog (epoch J2026, no proper motion) with stars exactly at pixel positions."""
    xy = np.atleast_2d(np.asarray(xy_px, float))
    v_cam = camera.pixel_to_vector(xy[:, 0], xy[:, 1])
    v_icrs = attitude.inv().apply(v_cam)
    ra, dec = vectors_to_radec(v_icrs)
    return Catalog.from_arrays(
        hip=np.arange(hip0, hip0 + len(xy)),
        ra_rad=ra,
        dec_rad=dec,
        mag=np.broadcast_to(np.asarray(mags, float), (len(xy),)),
        epoch_jyear=EPOCH,
    )


def _intensity_centroid(image) -> tuple[float, float]:
    img = np.asarray(image, float)
    rows, cols = np.indices(img.shape)
    total = img.sum()
    return (img * cols).sum() / total, (img * rows).sum() / total


@pytest.fixture(scope="session")
def intensity_centroid():
    """``intensity_centroid(image)`` -> intensity-weighted (x_px, y_px) of a whole image."""
    return _intensity_centroid


@pytest.fixture(scope="session")
def ideal_star():
    """``ideal_star(camera, attitude, xy_px, *, sigma_px)``: noiseless frame of one Hp 3 star."""
    from startrack.render import Detector, GaussianPSF, render_frame

    def render(camera, attitude, xy_px, *, sigma_px: float):
        return render_frame(
            camera,
            attitude,
            catalog=catalog_at_pixels(camera, attitude, xy_px, [3.0]),
            detector=Detector.ideal(),
            psf=GaussianPSF(sigma_px=sigma_px),
            epoch_jyear=EPOCH,
        )

    return render


@pytest.fixture(scope="session")
def place_stars():
    """``place_stars(camera, attitude, xy_px, mags)`` -> a catalog with stars at those pixels."""
    return catalog_at_pixels


@pytest.fixture(scope="session")
def attitude():
    return from_radec_roll(40.0, 25.0, 15.0)


@pytest.fixture(scope="session")
def empty_catalog() -> Catalog:
    return Catalog.from_arrays(hip=[], ra_rad=[], dec_rad=[], mag=[], epoch_jyear=EPOCH)
