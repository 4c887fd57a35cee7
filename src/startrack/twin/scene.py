"""The stars beyond the catalog taken from the real frame itself (``faint_source="frame"``).

The statistical model (:mod:`startrack.twin.faint`) predicts how many stars
a field holds beyond Hipparcos's completeness; it cannot say where they are,
and on the ESA frames its numbers are 1.35-1.5x short of the frame's own
non-catalog detections in the three fields within 10 deg of the galactic
plane (docs/twin.md).  The twin of *one* frame can instead
reproduce that frame's scene: every detection of the frame that the
identification left unmatched, and that lies on no catalog star, becomes a
star of the twin

* at its position: the centroid through the calibrated camera and the
  solved attitude to an ICRS direction;
* at its brightness: the centroider's flux ``F`` over the vignetting ``V``
  at the centroid through the frame's fitted zero point,
  ``m = ZP - 2.5 log10(F / V)``, an instrumental magnitude in the
  catalog's system (the twin renders the catalog's stars at
  ``Hp + c (B-V)`` through the zero point tuned so that they *measure* as
  the frame's: the same star measures the same flux).

Then the twin's detected count tests the rendering and detection chain
(PSF, noise, zero point near the threshold) on the frame's own scene, not
a star-count model.  What it cannot hold: the frame's stars just below its
threshold (not detected, so not copied), and its detections' noise (a
near-threshold star was detected partly because its noise was up: its
measured flux is biased high, and it is rendered so).
"""

from __future__ import annotations

import math

import numpy as np

from startrack.camera import Camera
from startrack.catalog import Catalog, vectors_to_radec
from startrack.twin.faint import with_stars
from startrack.twin.measure import illumination_at

__all__ = ["CATALOG_MATCH_RADIUS_PX", "FIRST_FRAME_STAR_ID", "frame_stars"]

#: Star ids of the stars copied from the frame start here (above every HIP and model id).
FIRST_FRAME_STAR_ID = 20_000_000
#: An unmatched detection this close to a catalog star in the field is that star (a catalog
#: star the re-match missed, or a split of it), not a new one, px.
CATALOG_MATCH_RADIUS_PX = 2.0


def _unmatched_rows(real, catalog: Catalog, camera: Camera) -> np.ndarray:
    """Rows of ``real.stars`` neither identified nor within reach of a catalog star."""
    from scipy.spatial import cKDTree

    stars = real.stars
    n = len(stars)
    free = np.ones(n, bool)
    free[np.asarray(real.identification.centroid_index, np.int64)] = False
    x = np.asarray(stars["x_px"], float)
    y = np.asarray(stars["y_px"], float)
    flux = np.asarray(stars["flux"], float)
    free &= np.isfinite(x) & np.isfinite(y) & np.isfinite(flux) & (flux > 0)
    if len(catalog) and np.any(free):
        # Off the detector too: a star just outside the frame can be detected at its edge.
        cx, cy, _ = camera.vector_to_pixel(real.attitude.apply(catalog.vectors))
        ok = np.isfinite(cx) & np.isfinite(cy)
        if np.any(ok):
            near, _ = cKDTree(np.column_stack([cx[ok], cy[ok]])).query(
                np.column_stack([x, y]), distance_upper_bound=CATALOG_MATCH_RADIUS_PX
            )
            free &= ~np.isfinite(near)
    return np.flatnonzero(free)


def frame_stars(
    real,
    catalog: Catalog,
    camera: Camera,
    *,
    vignetting: tuple[float, ...] = (),
) -> tuple[Catalog, int]:
    """The catalog with the frame's unmatched detections added as stars (see the module).

    Parameters
    ----------
    real : startrack.twin.measure.FrameMeasurement
        The real frame measured (centroids, identification, attitude, zero point).
    catalog : Catalog
        The catalog stars around the field, at instrumental magnitudes (the twin's).
    camera : Camera
        The calibrated camera.
    vignetting : tuple of float
        Relative illumination coefficients the fluxes are divided by.

    Returns
    -------
    (Catalog, int)
        ``catalog`` with the added stars (``mag`` the instrumental magnitude, no
        B-V, ids from :data:`FIRST_FRAME_STAR_ID`), and how many were added.
    """
    rows = _unmatched_rows(real, catalog, camera)
    if rows.size == 0:
        return catalog, 0
    stars = real.stars
    x = np.asarray(stars["x_px"], float)[rows]
    y = np.asarray(stars["y_px"], float)[rows]
    flux = np.asarray(stars["flux"], float)[rows]
    flux = flux / illumination_at(camera.shape, vignetting, x, y)
    mag = real.zero_point.zero_point_mag - 2.5 * np.log10(flux)
    s_icrs = real.attitude.inv().apply(camera.pixel_to_vector(x, y))
    ra, dec = vectors_to_radec(s_icrs)
    n = int(rows.size)
    merged = with_stars(
        catalog, first_id=FIRST_FRAME_STAR_ID, ra_rad=ra, dec_rad=dec, mag=mag,
        bv_mag=np.full(n, math.nan), suffix="frame",
    )  # fmt: skip
    return merged, n
