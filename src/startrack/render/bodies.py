"""Planets as point sources in a rendered frame (rows added to the scene's stars).

Mercury to Neptune are drawn like stars, by the same PSF and photometry, at
their apparent directions (:func:`startrack.sky.ephemeris.solar_system`:
light time, the Sun's deflection, the observer's aberration) with their V
magnitudes (Mallama & Hilton 2018, :func:`startrack.sky.bodies.body_magnitude`).
The largest disks (Venus up to 66 arcsec, Jupiter 50) are below a pixel of a
star tracker (~70 arcsec), so a point source is the right model.

Photometry: a planet's V magnitude goes on the Hp scale with its colour,
``Hp = V + (Hp - V)(B-V)``, and the colour term applies as for a star
(:mod:`startrack.render.photometry`).  B-V of each body,
:data:`BODY_BV_MAG`: Harris (1961), "Photometry and colorimetry of planets
and satellites", in *Planets and Satellites* (Kuiper & Middlehurst, eds.),
the values tabulated in Allen's *Astrophysical Quantities*: Mercury 0.93,
Venus 0.82, Earth 0.20, Mars 1.36, Jupiter 0.83, Saturn 1.04, Uranus 0.56,
Neptune 0.41, Moon 0.92, and the Sun 0.65 (Ramirez et al. 2012, ApJ 752, 5:
0.653).  A body's B-V changes with phase and season by a few hundredths;
0.1 mag of B-V moves the electrons by ~3 %.

In the truth table a planet is a row with ``hip = -1``, ``body`` its name,
``mag`` its Hp-scale magnitude (the photometry's input, like a star's Hp) and
``bv_mag`` its colour; ``ra_deg``, ``dec_deg`` are its astrometric (light-time
corrected, ICRS) direction, ``x_px``, ``y_px`` the apparent (imaged) position.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from startrack.render.colour import hp_from_v_mag
from startrack.sky import ProjectedStars

__all__ = ["BODY_BV_MAG", "PLANETS", "append_rows", "planet_rows"]

#: The planets drawn as point sources (the Earth is drawn as an extended body).
PLANETS = ("mercury", "venus", "mars", "jupiter", "saturn", "uranus", "neptune")
#: B-V colour of each body, mag (see the module docstring for the sources).
BODY_BV_MAG: Mapping[str, float] = {
    "mercury": 0.93,
    "venus": 0.82,
    "earth": 0.20,
    "mars": 1.36,
    "jupiter": 0.83,
    "saturn": 1.04,
    "uranus": 0.56,
    "neptune": 0.41,
    "moon": 0.92,
    "sun": 0.65,
}
_ROWS = ("frame", "index", "hip", "mag", "bv_mag", "u_icrs", "u_app", "s_cam", "x_px", "y_px")


def planet_rows(
    camera,
    rotation: NDArray[np.float64],
    *,
    names: Sequence[str],
    apparent: NDArray[np.float64],
    astrometric: NDArray[np.float64],
    v_mag: NDArray[np.float64],
    margin_px: float,
    epoch_jyear: float,
) -> tuple[ProjectedStars, tuple[str, ...]]:
    """The planets of one frame that land on the detector grown by ``margin_px``.

    Parameters
    ----------
    camera : camera model
        With ``vector_to_pixel``, ``width_px``, ``height_px``.
    rotation : ndarray, shape (3, 3)
        ``R_cam_from_icrs`` as a matrix.
    names : sequence of str
        Planet names, one per row of the arrays below.
    apparent, astrometric : ndarray, shape (P, 3)
        Apparent and astrometric unit vectors (ICRS axes).
    v_mag : ndarray, shape (P,)
        V magnitudes, mag.
    margin_px : float
        As for the stars: PSF stamp and smear margin, px.
    epoch_jyear : float
        The frame's epoch (recorded in the rows).

    Returns
    -------
    rows : ProjectedStars
        One row per planet near the detector (``index = hip = -1``).
    names : tuple of str
        The planet of each row.
    """
    bv = np.array([BODY_BV_MAG[n] for n in names], dtype=np.float64)
    s_cam = np.asarray(apparent, float) @ np.asarray(rotation, float).T
    if len(names):
        x, y, inside = camera.vector_to_pixel(s_cam)
    else:
        x = y = np.zeros(0)
        inside = np.zeros(0, bool)
    with np.errstate(invalid="ignore"):
        keep = (
            (s_cam[:, 2] > 0)
            & (x >= -0.5 - margin_px)
            & (x <= camera.width_px - 0.5 + margin_px)
            & (y >= -0.5 - margin_px)
            & (y <= camera.height_px - 0.5 + margin_px)
        )
    k = np.flatnonzero(keep)
    rows = ProjectedStars(
        frame=np.zeros(k.size, np.int64),
        index=np.full(k.size, -1, np.int64),
        hip=np.full(k.size, -1, np.int64),
        mag=hp_from_v_mag(np.asarray(v_mag, float)[k], bv[k]),
        bv_mag=bv[k],
        u_icrs=np.asarray(astrometric, float)[k],
        u_app=np.asarray(apparent, float)[k],
        s_cam=s_cam[k],
        x_px=np.asarray(x, float)[k],
        y_px=np.asarray(y, float)[k],
        in_frame=np.asarray(inside, bool)[k],
        n_frames=1,
        epoch_jyear=epoch_jyear,
    )
    return rows, tuple(names[i] for i in k)


def append_rows(stars: ProjectedStars, extra: ProjectedStars) -> ProjectedStars:
    """``stars`` followed by ``extra`` (one frame's rows), as one :class:`ProjectedStars`."""
    if len(extra) == 0:
        return stars
    columns = {k: np.concatenate([getattr(stars, k), getattr(extra, k)]) for k in _ROWS}
    columns["in_frame"] = np.concatenate([stars.in_frame, extra.in_frame])
    return ProjectedStars(**columns, n_frames=stars.n_frames, epoch_jyear=stars.epoch_jyear)
