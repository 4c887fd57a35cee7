"""Apparent directions: what the observer sees of a catalog direction.

The one place where the sky seen by the sensor departs from the catalog.  The
chain, in the order ERFA's ``atciq`` applies it, is: the catalog direction at
the observation epoch (proper motion, done before this step by
:meth:`startrack.catalog.Catalog.vectors_at_epoch`), annual parallax for the
observer's barycentric position, light deflection by the Sun, then
relativistic aberration for the observer's barycentric velocity (Earth's at
the frame time plus the spacecraft's relative to Earth).

The physics is :func:`startrack.sky.apparent_place.apparent_place` (checked
against astropy's ICRS -> GCRS transformation to 0.0014 mas); the observer's
barycentric state is :attr:`startrack.sky.Observer.state`, computed once per
observer for all its frame times.  Every simulator, the renderer and the
identification get apparent directions from here through
:func:`startrack.sky.project_stars`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.catalog import Catalog
from startrack.errors import CatalogError, ConfigError
from startrack.sky.apparent_place import apparent_place
from startrack.sky.observer import Observer

__all__ = ["apparent_directions", "star_directions"]


def apparent_directions(
    u_icrs: ArrayLike,
    *,
    observer: Observer | None = None,
    parallax_mas: ArrayLike | None = None,
    frame: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Apparent unit directions (ICRS axes) of stars with catalog directions ``u_icrs``.

    Parameters
    ----------
    u_icrs : array_like, shape (N, 3)
        Catalog unit vectors at the observation epoch (proper motion applied).
    observer : Observer, optional
        When and from where; without one, or without its ``time``, no
        parallax, deflection or aberration applies.
    parallax_mas : array_like, shape (N,), optional
        Catalog parallax of each row, mas (NaN or <= 0: none).
    frame : array_like of int, shape (N,), optional
        Row ``i`` is seen from ``observer``'s entry ``frame[i]`` when the
        observer holds one state per frame (needed then, unless it holds one).

    Returns
    -------
    ndarray, shape (N, 3)
        Unit vectors toward where the stars appear, ICRS axes (GCRS axes for
        the observer): parallax, the Sun's light deflection and relativistic
        aberration applied when the observer has a time.
    """
    u = np.asarray(u_icrs, dtype=float).reshape(-1, 3)
    n = u.shape[0]
    for name, value in (("parallax_mas", parallax_mas), ("frame", frame)):
        if value is not None and np.shape(value) != (n,):
            raise ConfigError(
                f"{name} must have one value per direction ({n}), got {np.shape(value)}"
            )
    if observer is None or not observer.has_time:
        return u / np.linalg.norm(u, axis=1, keepdims=True)
    state = observer.state
    if state.position_bcrs_au.ndim == 2:  # one state per frame
        n_states = state.position_bcrs_au.shape[0]
        if frame is None:
            if n_states != 1:
                raise ConfigError(
                    f"the observer holds {n_states} frames: give frame= (the frame of each "
                    "direction)"
                )
            rows = np.zeros(n, dtype=np.intp)
        else:
            rows = np.asarray(frame, dtype=np.intp)
            if n and (rows.min() < 0 or rows.max() >= n_states):
                raise ConfigError(
                    f"frame indices must be within 0..{n_states - 1} (the observer's frames), "
                    f"got {rows.min()}..{rows.max()}"
                )
        state = state[rows]
    return apparent_place(u, observer=state, parallax_mas=parallax_mas)


def star_directions(
    catalog: Catalog,
    hip: ArrayLike,
    *,
    observer: Observer | None = None,
    frame: ArrayLike | None = None,
    epoch_jyear: float | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Catalog and apparent directions of stars named by HIP number (e.g. matched stars).

    Parameters
    ----------
    catalog : Catalog
        Stars at any epoch (propagated here).
    hip : array_like of int, shape (N,)
        HIP numbers (each must be in ``catalog``).
    observer : Observer, optional
        As for :func:`apparent_directions`; without a time ``u_app`` equals ``u_icrs``.
    frame : array_like of int, shape (N,), optional
        Observer entry of each star (an observer with one state per frame).
    epoch_jyear : float, optional
        Proper-motion epoch, Julian year; default the observer's (the
        mid-point of its times, one epoch for the call, as the projector),
        else the catalog's own.

    Returns
    -------
    u_icrs, u_app : ndarray, shape (N, 3)
        Catalog unit vectors at the epoch, and the apparent ones (ICRS axes).

    Raises
    ------
    CatalogError
        For a HIP number the catalog lacks.
    """
    hip = np.asarray(hip, dtype=np.int64).ravel()
    rows = catalog.index_of(hip)
    if np.any(rows < 0):
        raise CatalogError(f"HIP {hip[rows < 0][0]} is not in the catalog {catalog.name}")
    if epoch_jyear is None:
        has_time = observer is not None and observer.has_time
        epoch_jyear = observer.epoch_jyear if has_time else catalog.epoch_jyear
    u_icrs = catalog.vectors_at_epoch(epoch_jyear, rows=rows)
    u_app = apparent_directions(
        u_icrs, observer=observer, parallax_mas=catalog.parallax_mas[rows], frame=frame
    )
    return u_icrs, u_app
