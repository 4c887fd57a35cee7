"""Stars fainter than the catalog's completeness, so that a twin shows as many stars as the sky.

Hipparcos is complete to about V = 7.3-9 (ESA 1997, *The Hipparcos and
Tycho Catalogues*, vol. 1): a camera that detects stars to magnitude 9-10
sees many stars the catalog does not hold.  The twin adds them
statistically, with random positions: in each 0.25-mag bin fainter than
:data:`COMPLETE_MAG` (to where a star's flux is twice the background noise,
far below detection) it draws (Poisson) the number of stars the all-sky
counts predict for the field beyond those the catalog has there.  The counts
are :data:`ALL_SKY_COUNTS`, the number of stars brighter than each magnitude
over the whole sky in the combined Tycho-2 and UCAC4 catalogues (HNSKY's
star-count table, hnsky.com/star_count.htm: about 2.8x per magnitude at
7-11), scaled to the field by the catalog's own count in its complete range
(:data:`NORMALISE_MAG`), which carries the field's star density at the
bright end.  Toward the galactic plane the counts steepen with magnitude
more than the all-sky average does, so there the twin adds too few.  The
added stars get the colours of the catalog's faint stars in the field.
"""

from __future__ import annotations

import math

import numpy as np

from startrack.camera import Camera
from startrack.catalog import Catalog, vectors_to_radec

__all__ = ["ALL_SKY_COUNTS", "COMPLETE_MAG", "FIRST_FAINT_ID", "NORMALISE_MAG", "add_faint_stars"]

#: (magnitude, number of stars brighter over the whole sky): Tycho-2 + UCAC4 (HNSKY).
ALL_SKY_COUNTS = (
    (3.0, 191.0),
    (4.0, 558.0),
    (5.0, 1744.0),
    (6.0, 5326.0),
    (7.0, 16503.0),
    (8.0, 48559.0),
    (9.0, 139375.0),
    (10.0, 382925.0),
    (11.0, 1048084.0),
    (12.0, 2955951.0),
    (13.0, 7346735.0),
)
#: Fainter than this the catalog is topped up.
COMPLETE_MAG = 7.5
#: Magnitude range where the catalog is complete: it scales the counts to the field.
NORMALISE_MAG = (5.0, 7.5)
#: Star ids of the added stars start here (above every HIP number).
FIRST_FAINT_ID = 10_000_000
_BIN_MAG = 0.25


def _cumulative(mag: np.ndarray) -> np.ndarray:
    """All-sky number of stars brighter than ``mag`` (log-linear interpolation)."""
    m, n = np.array(ALL_SKY_COUNTS).T
    return 10.0 ** np.interp(mag, m, np.log10(n), left=None, right=None)


def _cone_vectors(axis: np.ndarray, radius_rad: float, n: int, rng: np.random.Generator):
    """``n`` unit vectors uniform over the cone of ``radius_rad`` about ``axis``."""
    cos_t = rng.uniform(math.cos(radius_rad), 1.0, n)
    phi = rng.uniform(0.0, 2.0 * math.pi, n)
    sin_t = np.sqrt(1.0 - cos_t**2)
    local = np.column_stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t])
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return local @ np.vstack([x, y, z])


def add_faint_stars(
    catalog: Catalog,
    real,
    camera: Camera,
    *,
    noise_adu: float,
    rng: np.random.Generator | int | None = None,
) -> tuple[Catalog, int]:
    """The twin's catalog with the stars fainter than its completeness added.

    Parameters
    ----------
    catalog : Catalog
        The stars around the field (instrumental magnitudes).
    real : startrack.twin.measure.FrameMeasurement
        The frame (its attitude and zero point).
    camera : Camera
    noise_adu : float
        Background noise per pixel: stars are added to where their flux is
        twice it (ADU), far fainter than a detection.
    rng : Generator, int or None

    Returns
    -------
    (Catalog, int)
        The catalog with the added stars, and how many were added.
    """
    from startrack.attitude import boresight_icrs

    gen = np.random.default_rng(rng)
    axis = boresight_icrs(real.attitude)
    cos_sep = catalog.vectors @ axis
    radius = float(np.arccos(np.clip(np.min(cos_sep), -1.0, 1.0))) if len(catalog) else 0.0
    lo, hi = NORMALISE_MAG
    in_range = np.count_nonzero((catalog.mag >= lo) & (catalog.mag < hi))
    if in_range == 0 or radius <= 0:
        return catalog, 0
    scale = in_range / float(np.ptp(_cumulative(np.array([lo, hi]))))
    faint_limit = real.zero_point.zero_point_mag - 2.5 * math.log10(max(2.0 * noise_adu, 1e-9))
    edges = np.arange(COMPLETE_MAG, max(faint_limit, COMPLETE_MAG) + _BIN_MAG, _BIN_MAG)
    if edges.size < 2:
        return catalog, 0
    expected = scale * np.diff(_cumulative(edges))
    have = np.histogram(catalog.mag, bins=edges)[0]
    draw = gen.poisson(np.clip(expected - have, 0.0, None))
    n = int(draw.sum())
    if n == 0:
        return catalog, 0
    mag = np.concatenate(
        [gen.uniform(a, a + _BIN_MAG, k) for a, k in zip(edges[:-1], draw, strict=True)]
    )
    ra, dec = vectors_to_radec(_cone_vectors(axis, radius, n, gen))
    pool = catalog.bv_mag[(catalog.mag >= COMPLETE_MAG - 1.0) & np.isfinite(catalog.bv_mag)]
    bv = gen.choice(pool, n) if pool.size else np.full(n, np.nan)
    hip = FIRST_FAINT_ID + np.arange(n)
    merged = Catalog.from_arrays(
        hip=np.concatenate([catalog.hip, hip]),
        ra_rad=np.concatenate([catalog.ra_rad, ra]),
        dec_rad=np.concatenate([catalog.dec_rad, dec]),
        mag=np.concatenate([catalog.mag, mag]),
        pm_ra_mas_per_yr=np.concatenate([catalog.pm_ra_mas_per_yr, np.zeros(n)]),
        pm_dec_mas_per_yr=np.concatenate([catalog.pm_dec_mas_per_yr, np.zeros(n)]),
        parallax_mas=np.concatenate([catalog.parallax_mas, np.zeros(n)]),
        bv_mag=np.concatenate([catalog.bv_mag, bv]),
        epoch_jyear=catalog.epoch_jyear,
        name="twin+faint",
    )
    return merged, n
