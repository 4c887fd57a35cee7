"""Identification against apparent directions (aberration, parallax, light deflection).

A star tracker sees the apparent sky: the observer's velocity (Earth's 30 km/s
plus the spacecraft's 7.5 km/s in LEO) moves every star by up to ``v / c``,
about 25 arcsec, nearly uniformly across a field.  That shift is far inside
the search's tolerances, so the search itself runs on the databases' catalog
directions; the final matching and attitude refinement then run again with
the apparent directions of the database stars in the field
(:func:`startrack.sky.star_directions`, the one apparent-place chain of the
project), so that the attitude is ``R_cam_from_icrs`` of the true ICRS axes
and not biased by ``v / c``.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from startrack.errors import IdentificationError

__all__ = ["apparent_catalog", "check_observer", "default_catalog"]

# Stars this far beyond the field's corner cone are corrected too (deg): more
# than the largest apparent shift (~25 arcsec) and the plate-scale freedom.
_MARGIN_DEG = 2.0


@lru_cache(maxsize=1)
def default_catalog():
    """Hipparcos-2 (the databases' default source), loaded once per process."""
    from startrack.catalog import Catalog

    return Catalog.load()


def check_observer(observer: Any):
    """``observer`` if it is a :class:`startrack.sky.Observer` with a time, None if it has none.

    Raises
    ------
    IdentificationError
        For anything else, or an observer holding several frames (one image,
        one time).
    """
    if observer is None:
        return None
    from startrack.sky import Observer

    if not isinstance(observer, Observer):
        raise IdentificationError(
            f"observer must be a startrack.sky.Observer, got {type(observer).__name__}"
        )
    if not observer.has_time:
        return None
    if observer.n_frames not in (None, 1):
        raise IdentificationError(
            f"the observer holds {observer.n_frames} frames; one image needs one "
            "(Observer.frame(i))"
        )
    return observer


def apparent_catalog(
    cat: tuple,
    hip: NDArray[np.int64],
    attitude_matrix: NDArray[np.float64],
    half_angle_rad: float,
    observer,
    catalog=None,
) -> tuple[tuple, NDArray[np.float64]]:
    """A database's kernel catalog with apparent directions for the stars around a field.

    Parameters
    ----------
    cat : tuple
        The database's ``(vectors (S, 3), mag (S,), sky grid)`` (kernel form).
    hip : ndarray (S,)
        HIP number of each database star.
    attitude_matrix : ndarray (3, 3)
        ``R_cam_from_icrs`` found on catalog directions.
    half_angle_rad : float
        Angle from the boresight to the detector's farthest corner, rad.
    observer : Observer
        With a time (:func:`check_observer`).
    catalog : Catalog, optional
        The catalog the database was built from (for proper motion to the
        observer's epoch and parallax); default Hipparcos-2.

    Returns
    -------
    cat_apparent : tuple
        ``cat`` with the apparent directions of the stars within the field's
        cone plus a margin (the sky grid is kept: its cells are degrees wide,
        the shifts arcseconds).
    icrs_vectors : ndarray (S, 3)
        Catalog directions at the observer's epoch for those stars (the
        database's for the others).
    """
    from startrack.errors import CatalogError
    from startrack.sky import star_directions

    vectors = cat[0]
    boresight = np.asarray(attitude_matrix)[2]
    cos_r = math.cos(min(math.pi, half_angle_rad + math.radians(_MARGIN_DEG)))
    near = np.flatnonzero(vectors @ boresight >= cos_r)
    try:
        u_icrs, u_app = star_directions(
            catalog if catalog is not None else default_catalog(), hip[near], observer=observer
        )
    except CatalogError as exc:
        raise IdentificationError(
            f"apparent directions need the database's catalog (give catalog=): {exc}"
        ) from None
    app = vectors.copy()
    app[near] = u_app
    icrs = vectors.copy()
    icrs[near] = u_icrs
    return (app, cat[1], cat[2]), icrs
