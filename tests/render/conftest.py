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
