"""Night-sky frames taken with a star-tracking mount (seed paper sections 3.2.2-3.2.4).

The mount tracks the sky, so each pointing's stars stay put on the detector
while ``n_frames`` frames are taken; their centroids are averaged.  Stars are
identified by truth (what the identification stage would return), so the
output is the project's "matches" table: ``frame, hip, x_px, y_px, sigma_px,
ux_icrs, uy_icrs, uz_icrs`` (``frame`` is the pointing index).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import combinations
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from startrack.attitude import from_radec_roll
from startrack.calibrate.ground.equipment import Measure
from startrack.catalog import Catalog
from startrack.errors import CalibrationError, ConfigError
from startrack.identified import ICRS_COLUMNS, IdentifiedStars, per_star
from startrack.sky import project_stars

__all__ = ["SkyObservations", "lsq_sigmas", "observe_night_sky", "star_pairs"]


@dataclass(frozen=True, kw_only=True)
class SkyObservations(IdentifiedStars):
    """Averaged centroids of catalog stars over several pointings.

    Attributes
    ----------
    frame : ndarray of int
        Pointing index of each star.
    hip : ndarray of int
        Catalog id.
    x_px, y_px : ndarray
        Centroids averaged over the pointing's frames, px.
    sigma_px : ndarray
        Expected per-axis error of the averaged centroid, px (NaN if unknown).
    vectors_icrs : ndarray, shape (N, 3)
        Catalog unit vectors.
    mag : ndarray
        Catalog magnitude (NaN when unknown, the default).
    n_frames : int
        Frames averaged per pointing.

    The table type and its validation are
    :class:`startrack.identified.IdentifiedStars`'s; :meth:`to_table` gives
    the project's matches columns (``ux_icrs, uy_icrs, uz_icrs``).
    """

    vectors_icrs: NDArray[np.float64] = field(metadata=per_star("unit", columns=ICRS_COLUMNS))
    mag: NDArray[np.float64] = field(default=math.nan, metadata=per_star("float"))
    n_frames: int

    what: ClassVar[str] = "night-sky observations"
    sigma_weights: ClassVar[bool] = False

    def to_table(self):
        """The observations as the project's matches table (astropy Table, without ``mag``)."""
        table = super().to_table()
        table.remove_column("mag")
        return table


def observe_night_sky(
    measure: Measure,
    catalog: Catalog,
    *,
    n_pointings: int = 40,
    n_frames: int = 10,
    mag_limit: float = 6.5,
    site_latitude_deg: float = 39.9,
    spread_deg: float = 10.0,
    min_separation_px: float = 8.0,
    progress: bool = False,
    rng: np.random.Generator | int | None = None,
) -> SkyObservations:
    """Simulate night-sky frames near the zenith of a site with a star-tracking mount.

    Parameters
    ----------
    measure : Measure
        The sensor (truth camera inside).
    catalog : Catalog
        Star catalog (ICRS); stars brighter than ``mag_limit`` are used.
    n_pointings : int
        Number of boresight pointings ("frames" in the output).
    n_frames : int
        Frames averaged per pointing.
    mag_limit : float
        Faintest star used, mag.
    site_latitude_deg : float
        Pointings are drawn with declination within ``spread_deg`` of this
        (zenith region), uniform right ascension and roll.
    min_separation_px : float
        Stars closer than this to another are dropped (blends).
    progress : bool
        Show a progress bar (tqdm, only on a terminal).
    rng : Generator, int or None
    """
    if n_pointings < 1:
        raise ConfigError(f"n_pointings must be >= 1, got {n_pointings}")
    rng = np.random.default_rng(rng)
    cam = measure.camera
    sigma = getattr(measure, "sigma_px", math.nan) / math.sqrt(n_frames)
    out: dict[str, list] = {k: [] for k in ("frame", "hip", "x", "y", "v", "mag")}
    pointings = range(n_pointings)
    if progress:
        import sys

        from tqdm import tqdm

        pointings = tqdm(pointings, desc="night sky", disable=not sys.stderr.isatty())
    for k in pointings:
        dec = float(np.clip(site_latitude_deg + rng.uniform(-spread_deg, spread_deg), -89, 89))
        ra = rng.uniform(0.0, 360.0)
        roll = rng.uniform(0.0, 360.0)
        stars = project_stars(
            catalog, cam, from_radec_roll(ra, dec, roll), mag_limit_mag=mag_limit
        )
        stars = stars[_isolated(stars.x_px, stars.y_px, min_separation_px)]
        if len(stars) == 0:
            continue
        x, y = measure(
            stars.s_cam, n_frames=n_frames, rng=rng, together=True, magnitudes_mag=stars.mag
        )
        ok = np.isfinite(x) & np.isfinite(y)
        out["frame"].append(np.full(int(ok.sum()), k))
        out["hip"].append(stars.hip[ok])
        out["x"].append(x[ok])
        out["y"].append(y[ok])
        out["v"].append(stars.u_icrs[ok])
        out["mag"].append(stars.mag[ok])
    if not out["frame"]:
        raise CalibrationError("night sky: no star was measured in any pointing")
    n = sum(a.size for a in out["frame"])
    return SkyObservations(
        frame=np.concatenate(out["frame"]).astype(np.int64),
        hip=np.concatenate(out["hip"]).astype(np.int64),
        x_px=np.concatenate(out["x"]),
        y_px=np.concatenate(out["y"]),
        sigma_px=np.full(n, sigma),
        vectors_icrs=np.concatenate(out["v"]),
        mag=np.concatenate(out["mag"]),
        n_frames=n_frames,
    )


def _isolated(x_px: NDArray, y_px: NDArray, min_separation_px: float) -> NDArray[np.bool_]:
    """Stars with no other star within ``min_separation_px`` (blends are dropped)."""
    if x_px.size < 2:
        return np.ones(x_px.size, dtype=bool)
    d = np.hypot(x_px[:, None] - x_px[None, :], y_px[:, None] - y_px[None, :])
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1) >= min_separation_px


def lsq_sigmas(sol, names: tuple[str, ...] | list[str]) -> dict[str, float]:
    """1-sigma of each fitted parameter of a ``scipy.optimize.least_squares`` result.

    Covariance ``(J^T J)^-1 * chi2 / dof``: the residual scatter sets the scale,
    since the pair residuals are in arcsec, not normalised.  NaN when singular.
    """
    res = sol.fun
    dof = max(res.size - len(names), 1)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * float(res @ res) / dof
    except np.linalg.LinAlgError:
        return dict.fromkeys(names, math.nan)
    return {n: float(math.sqrt(cov[k, k])) for k, n in enumerate(names)}


def star_pairs(
    obs: SkyObservations,
    *,
    radius_px: NDArray[np.float64],
    max_radius_px: float | None = None,
    central_radius_px: float | None = None,
    max_pairs_per_frame: int = 200,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Index pairs ``(i, j)`` of stars in the same frame.

    Parameters
    ----------
    obs : SkyObservations
    radius_px : ndarray
        Each star's distance from the (estimated) principal point, px.
    max_radius_px : float, optional
        Keep pairs with both stars within this radius (focal length, 3.2.2).
    central_radius_px : float, optional
        Keep pairs whose first star is within this radius and the second
        outside it (distortion, 3.2.4: one star near the centre).
    max_pairs_per_frame : int
        Cap per frame (closest-to-centre first stars win).
    """
    ii, jj = [], []
    for k in np.unique(obs.frame):
        members = np.flatnonzero(obs.frame == k)
        members = members[np.argsort(radius_px[members])]
        pairs: list[tuple[int, int]] = []
        if central_radius_px is not None:
            central = members[radius_px[members] <= central_radius_px]
            outer = members[radius_px[members] > central_radius_px]
            pairs = [(int(a), int(b)) for a in central for b in outer]
        else:
            use = members
            if max_radius_px is not None:
                use = members[radius_px[members] <= max_radius_px]
            pairs = [(int(a), int(b)) for a, b in combinations(use, 2)]
        for a, b in pairs[:max_pairs_per_frame]:
            ii.append(a)
            jj.append(b)
    return np.asarray(ii, dtype=np.int64), np.asarray(jj, dtype=np.int64)
