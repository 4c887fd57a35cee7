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


def check_observer(observer: Any, *, frame: int | None = None):
    """``observer`` if it is a :class:`startrack.sky.Observer` with a time, None if it has none.

    ``frame`` selects the entry of an observer holding several frames.

    Raises
    ------
    IdentificationError
        For anything else, an observer holding several frames without
        ``frame`` (one image, one time), or a ``frame`` it does not hold.
    """
    if observer is None:
        if frame is not None:
            raise IdentificationError("observer_frame needs an observer")
        return None
    from startrack.sky import Observer

    if not isinstance(observer, Observer):
        raise IdentificationError(
            f"observer must be a startrack.sky.Observer, got {type(observer).__name__}"
        )
    if not observer.has_time:
        return None
    n = _frames_of(observer)
    if frame is None:
        if n not in (None, 1):
            raise IdentificationError(
                f"the observer holds {n} frames; one image needs one (observer_frame=i, "
                "or Observer.frame(i))"
            )
    elif n is None or not 0 <= int(frame) < n:
        raise IdentificationError(
            f"observer_frame must be within the observer's frames 0..{(n or 1) - 1}, got {frame}"
        )
    return observer


def apparent_catalog(
    cat: tuple,
    hip: NDArray[np.int64],
    attitude_matrix: NDArray[np.float64],
    half_angle_rad: float,
    observer,
    catalog=None,
    *,
    frame: int | None = None,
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
    frame : int, optional
        The observer's entry, when it holds one state per frame.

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
    vectors = cat[0]
    boresight = np.asarray(attitude_matrix)[2]
    reach = min(math.pi, half_angle_rad + math.radians(_MARGIN_DEG))
    catalog = catalog if catalog is not None else default_catalog()
    if frame is not None:
        return _sequence_catalog(cat, hip, boresight, reach, observer, catalog, int(frame))
    near = np.flatnonzero(vectors @ boresight >= math.cos(reach))
    u_icrs, u_app = _directions(catalog, hip[near], observer, None)
    app = vectors.copy()
    app[near] = u_app
    icrs = vectors.copy()
    icrs[near] = u_icrs
    return (app, cat[1], cat[2]), icrs


def _directions(catalog, hip: NDArray, observer, frame: NDArray | None, epoch=None):
    """:func:`startrack.sky.star_directions` at the observer's epoch, errors as ours."""
    from startrack.errors import CatalogError
    from startrack.sky import star_directions

    try:
        return star_directions(
            catalog, hip, observer=observer, frame=frame,
            epoch_jyear=_epoch_jyear(observer) if epoch is None else epoch,
        )  # fmt: skip
    except CatalogError as exc:
        raise IdentificationError(
            f"apparent directions need the database's catalog (give catalog=): {exc}"
        ) from None


# A sequence's frames are corrected in batches: the stars within the field's
# reach plus _BATCH_REACH_DEG of the first frame's boresight, for the next
# _BATCH_FRAMES frames of the observer, in one call of the apparent-place chain
# (each frame with its own state), reused while the boresight stays within
# _BATCH_REACH_DEG of where the batch was made.
_BATCH_FRAMES = 64
_BATCH_REACH_DEG = 6.0
_BATCHES: dict[int, tuple] = {}


def _sequence_catalog(cat, hip, boresight, reach, observer, catalog, frame: int):
    """:func:`apparent_catalog` of frame ``frame`` of a multi-frame observer, from a batch.

    The batch holds the ICRS vectors (one epoch for the observer) and the
    apparent vectors of each of its frames; the returned apparent array is
    the batch's buffer, refilled for each frame (callers copy what they keep).
    """
    vectors = cat[0]
    key = (id(vectors), id(catalog), reach)
    hit = _BATCHES.get(id(observer))
    if not (
        hit is not None
        and hit[0] is observer
        and hit[1] == key
        and hit[2] <= frame < hit[3]
        and float(hit[4] @ boresight) >= hit[5]
    ):
        from startrack.sky.apparent_place import apparent_place

        extra = math.radians(_BATCH_REACH_DEG)
        near = np.flatnonzero(vectors @ boresight >= math.cos(min(math.pi, reach + extra)))
        lo, hi = frame, min(frame + _BATCH_FRAMES, _frames_of(observer))
        # One epoch for the observer: the ICRS directions once, then the
        # apparent ones of every frame of the batch (its own state each).
        u_icrs, _ = _directions(catalog, hip[near], None, None, _epoch_jyear(observer))
        plx = catalog.parallax_mas[catalog.index_of(hip[near])]
        # The batch's states against its stars, (frames, stars, 3) in one call.
        u_app = apparent_place(u_icrs, observer=observer.state[lo:hi][:, None], parallax_mas=plx)
        icrs = vectors.copy()
        icrs[near] = u_icrs
        hit = (
            observer, key, lo, hi, boresight.copy(), math.cos(extra), near, icrs,
            u_app, vectors.copy(),
        )  # fmt: skip
        if len(_BATCHES) > 16:
            _BATCHES.clear()
        _BATCHES[id(observer)] = hit
    lo, near, icrs, u_app, app = hit[2], hit[6], hit[7], hit[8], hit[9]
    app[near] = u_app[frame - lo]
    return (app, cat[1], cat[2]), icrs


_INFO: dict[int, list] = {}


def _info(observer) -> list:
    """``[observer, n_frames, epoch_jyear or None]``, kept per observer (sequences reuse it)."""
    hit = _INFO.get(id(observer))
    if hit is not None and hit[0] is observer:
        return hit
    if len(_INFO) > 16:
        _INFO.clear()
    hit = [observer, observer.n_frames, None]
    _INFO[id(observer)] = hit
    return hit


def _frames_of(observer) -> int | None:
    """:attr:`Observer.n_frames`, kept per observer."""
    return _info(observer)[1]


def _epoch_jyear(observer) -> float:
    """The observer's proper-motion epoch (:attr:`Observer.epoch_jyear`), kept per observer.

    One epoch for all its frames, as the projector uses.
    """
    hit = _info(observer)
    if hit[2] is None:
        hit[2] = float(observer.epoch_jyear)
    return hit[2]
