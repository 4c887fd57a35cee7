"""Stars fainter than the catalog's completeness, so that a twin shows as many stars as the sky.

Hipparcos is complete only to its survey limit, ``V = 7.9 + 1.1 sin|b|``
for spectral types earlier than G5 and ``7.3 + 1.1 sin|b|`` for later ones
(:func:`startrack.twin.starcounts.survey_limit_v_mag`), and that limit is
soft: the survey was selected on the Input Catalogue's magnitudes, which
scatter by 0.25 mag about Hipparcos's (:data:`INPUT_CATALOGUE_SIGMA_MAG`;
in the plane the late types' counts already flatten 0.4 mag short of the
limit).  A camera that detects stars to magnitude 8.5-9 sees many stars the
catalog lacks, most of all toward the galactic plane, where the limit is
lowest.  The twin adds them statistically:

1. the field's galactic (l, b) from its boresight, and there the late and
   early types' completeness: the survey limits less 2 x 0.25 mag;
2. the predicted counts (:func:`startrack.twin.starcounts.all_sky_counts_per_deg2`,
   Tycho-2 + UCAC4), scaled to the field by the catalog's own count where
   it is complete for every spectral type (V from 5 to the late types'
   completeness), which carries the field's star density;
3. in each 0.25 mag bin of V from there to where a star's flux is twice
   the background noise (far below detection), the predicted number less
   the catalog's own stars in that bin (rounded at random, not a Poisson
   draw: the twin is the model's estimate of this field, and a Poisson draw
   would only add scatter), at random positions over the field's cone, with
   an explicit ``rng``;
4. their colours drawn from the catalog's stars of the field in the complete
   range: only late types (B-V >= 0.68, G5) in bins where the early types
   are still complete, all of them beyond; their Hp from V and B-V
   (Bessell 2000).

The added stars are in the catalog's system (Hp, B-V), with ids from
:data:`FIRST_FAINT_ID`; :mod:`startrack.twin.build` renders them as it
does the catalog's.  See ``docs/twin.md`` for the numbers on the ESA frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from startrack.catalog import Catalog, vectors_to_radec
from startrack.twin.starcounts import (
    G5_BV_MAG,
    all_sky_counts_per_deg2,
    survey_limit_v_mag,
    v_minus_hp_mag,
)

__all__ = [
    "FIRST_FAINT_ID",
    "INPUT_CATALOGUE_SIGMA_MAG",
    "NORMALISE_V_MAG",
    "FaintStars",
    "add_faint_stars",
    "galactic_lb_deg",
    "with_stars",
]

#: Bright end of the range where the catalog scales the counts to the field, V mag.
NORMALISE_V_MAG = 5.0
#: Scatter of the Hipparcos Input Catalogue's magnitudes about Hipparcos's (Turon et al.
#: 1995, A&A 304, 82): the survey was selected on them, so its limit is this soft, mag.
INPUT_CATALOGUE_SIGMA_MAG = 0.25
#: Star ids of the added stars start here (above every HIP number).
FIRST_FAINT_ID = 10_000_000
_BIN_MAG = 0.25
# The count tables stop here (V).
_TABLE_FAINT_V_MAG = 16.0


@dataclass(frozen=True, kw_only=True)
class FaintStars:
    """What :func:`add_faint_stars` added, and from which model.

    Attributes
    ----------
    n_added : int
    galactic_l_deg, galactic_b_deg : float
        The field's centre.
    survey_limit_v_mag : tuple of float
        Hipparcos's survey limit there, (earlier than G5, G5 and later), V.
    complete_v_mag : tuple of float
        Where the catalog is taken as complete: the survey limits less 2
        :data:`INPUT_CATALOGUE_SIGMA_MAG`, V.
    n_normalise : int
        Catalog stars of the field that scale the counts (V 5 to the late limit).
    density_scale : float
        The field's count over the model's in that range.
    """

    n_added: int
    galactic_l_deg: float
    galactic_b_deg: float
    survey_limit_v_mag: tuple[float, float]
    complete_v_mag: tuple[float, float]
    n_normalise: int
    density_scale: float


def with_stars(
    catalog: Catalog,
    *,
    first_id: int,
    ra_rad: np.ndarray,
    dec_rad: np.ndarray,
    mag: np.ndarray,
    bv_mag: np.ndarray,
    suffix: str,
) -> Catalog:
    """``catalog`` with stars appended (ids from ``first_id``, no proper motion or parallax)."""
    n = int(np.size(mag))
    zeros = np.zeros(n)
    return Catalog.from_arrays(
        hip=np.concatenate([catalog.hip, first_id + np.arange(n)]),
        ra_rad=np.concatenate([catalog.ra_rad, ra_rad]),
        dec_rad=np.concatenate([catalog.dec_rad, dec_rad]),
        mag=np.concatenate([catalog.mag, mag]),
        pm_ra_mas_per_yr=np.concatenate([catalog.pm_ra_mas_per_yr, zeros]),
        pm_dec_mas_per_yr=np.concatenate([catalog.pm_dec_mas_per_yr, zeros]),
        parallax_mas=np.concatenate([catalog.parallax_mas, zeros]),
        bv_mag=np.concatenate([catalog.bv_mag, bv_mag]),
        epoch_jyear=catalog.epoch_jyear,
        name=f"{catalog.name}+{suffix}",
    )


def galactic_lb_deg(axis_icrs: np.ndarray) -> tuple[float, float]:
    """Galactic longitude and latitude of an ICRS unit vector, deg (astropy)."""
    from astropy import units as u
    from astropy.coordinates import SkyCoord

    ra, dec = vectors_to_radec(np.asarray(axis_icrs, dtype=float)[None, :])
    gal = SkyCoord(ra=ra * u.rad, dec=dec * u.rad, frame="icrs").galactic
    return float(gal.l.deg[0]), float(gal.b.deg[0])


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
    *,
    axis_icrs: np.ndarray,
    radius_rad: float,
    faint_limit_mag: float,
    colour_term: float = 0.0,
    rng: np.random.Generator | int | None = None,
) -> tuple[Catalog, FaintStars]:
    """The catalog of a field with the stars beyond Hipparcos's completeness added.

    Parameters
    ----------
    catalog : Catalog
        Every catalog star of the cone (Hp in ``mag``, B-V; NaN B-V allowed).
    axis_icrs : ndarray
        The cone's axis (the field's boresight), ICRS unit vector.
    radius_rad : float
        The cone's radius: stars are added over it.
    faint_limit_mag : float
        Instrumental magnitude ``Hp + colour_term (B-V)`` to which stars are added.
    colour_term : float
        The camera's colour term, mag per mag of B-V.
    rng : Generator, int or None
        Positions, magnitudes, colours and the rounding of the expected numbers.

    Returns
    -------
    (Catalog, FaintStars)
        The catalog with the added stars (Hp, B-V), and what was added.
    """
    gen = np.random.default_rng(rng)
    axis = np.asarray(axis_icrs, dtype=float)
    l_deg, b_deg = galactic_lb_deg(axis)
    survey = (float(survey_limit_v_mag(b_deg, 0.0)), float(survey_limit_v_mag(b_deg, 1.0)))
    # Complete to 2 sigma of the Input Catalogue's magnitudes short of the survey's limit.
    early_limit, late_limit = (v - 2.0 * INPUT_CATALOGUE_SIGMA_MAG for v in survey)

    def record(n: int, n_norm: int = 0, scale: float = float("nan")) -> FaintStars:
        return FaintStars(
            n_added=n,
            galactic_l_deg=l_deg,
            galactic_b_deg=b_deg,
            survey_limit_v_mag=survey,
            complete_v_mag=(early_limit, late_limit),
            n_normalise=n_norm,
            density_scale=scale,
        )

    bv = catalog.bv_mag.copy()
    known = np.isfinite(bv)
    bv[~known] = float(np.median(bv[known])) if np.any(known) else 0.0
    v_mag = catalog.mag + v_minus_hp_mag(bv)
    complete = (v_mag >= NORMALISE_V_MAG) & (v_mag < late_limit)
    n_norm = int(np.count_nonzero(complete))
    if n_norm == 0 or radius_rad <= 0:
        return catalog, record(0)
    omega_deg2 = 2.0 * math.pi * (1.0 - math.cos(radius_rad)) * (180.0 / math.pi) ** 2

    def predicted(v: np.ndarray) -> np.ndarray:
        return omega_deg2 * all_sky_counts_per_deg2(v)

    scale = n_norm / float(np.ptp(predicted(np.array([NORMALISE_V_MAG, late_limit]))))
    # V reaching the instrumental limit for any colour: V - Hp >= -0.17 and -c (B-V) <= 2|c|.
    v_faint = min(faint_limit_mag + 0.1 + 2.0 * abs(colour_term), _TABLE_FAINT_V_MAG)
    edges = np.arange(late_limit, max(v_faint, late_limit) + _BIN_MAG, _BIN_MAG)
    if edges.size < 2:
        return catalog, record(0, n_norm, scale)
    expected = scale * np.diff(predicted(edges))
    have = np.histogram(v_mag, bins=edges)[0]
    # The expected number, rounded at random, not a Poisson draw: the twin is the model's
    # best estimate of this field, and a Poisson draw would only add scatter to its counts.
    missing = np.clip(expected - have, 0.0, None)
    draw = np.floor(missing + gen.uniform(0.0, 1.0, missing.size)).astype(int)
    pool = catalog.bv_mag[complete & known]
    pool_late = pool[pool >= G5_BV_MAG]
    new_v, new_bv = [], []
    for lo, k in zip(edges[:-1], draw, strict=True):
        if k == 0:
            continue
        # Below the early-type limit only the late types are missing.
        colours = pool_late if lo + 0.5 * _BIN_MAG < early_limit and pool_late.size else pool
        new_v.append(gen.uniform(lo, lo + _BIN_MAG, k))
        new_bv.append(gen.choice(colours, k) if colours.size else np.full(k, np.nan))
    if not new_v:
        return catalog, record(0, n_norm, scale)
    v_new, bv_new = np.concatenate(new_v), np.concatenate(new_bv)
    hp_new = v_new - v_minus_hp_mag(np.nan_to_num(bv_new))
    keep = hp_new + colour_term * np.nan_to_num(bv_new) <= faint_limit_mag
    hp_new, bv_new = hp_new[keep], bv_new[keep]
    n = int(hp_new.size)
    if n == 0:
        return catalog, record(0, n_norm, scale)
    ra, dec = vectors_to_radec(_cone_vectors(axis, radius_rad, n, gen))
    merged = with_stars(
        catalog, first_id=FIRST_FAINT_ID, ra_rad=ra, dec_rad=dec, mag=hp_new, bv_mag=bv_new,
        suffix="faint",
    )  # fmt: skip
    return merged, record(n, n_norm, scale)
