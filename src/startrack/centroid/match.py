"""Match measured centroids to truth stars: errors, completeness, false detections.

Pairs are one-to-one: all centroid-truth pairs closer than ``radius_px`` are
taken in order of increasing distance, each centroid and each truth star at
most once.  A centroid matched to any truth star (even one too faint to count
for completeness) is not a false detection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from astropy.table import Table
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from startrack.errors import ConfigError

__all__ = ["TruthMatch", "match_to_truth", "truth_snr"]


@dataclass(frozen=True, kw_only=True)
class TruthMatch:
    """Result of :func:`match_to_truth`.

    Attributes
    ----------
    pairs : astropy.table.Table
        One row per matched pair: ``centroid_index, truth_index, dx_px, dy_px,
        distance_px`` (``dx = measured - truth``), plus the centroid's
        ``sigma_px`` and ``flags`` when present.
    truth_matched : ndarray of bool
        Per truth star.
    centroid_matched : ndarray of bool
        Per centroid.
    counted : ndarray of bool
        Truth stars that count for completeness (in frame and, if asked, above
        the SNR limit).
    completeness : float
        Fraction of counted truth stars that were matched (NaN if none count).
    n_false : int
        Centroids matched to no truth star.
    """

    pairs: Table
    truth_matched: NDArray[np.bool_]
    centroid_matched: NDArray[np.bool_]
    counted: NDArray[np.bool_]
    completeness: float
    n_false: int

    @property
    def false_indices(self) -> NDArray[np.int64]:
        """Indices of the centroids matched to no truth star."""
        return np.flatnonzero(~self.centroid_matched)

    @property
    def missed_indices(self) -> NDArray[np.int64]:
        """Indices of counted truth stars that were not found."""
        return np.flatnonzero(self.counted & ~self.truth_matched)


def _column(table, name: str) -> NDArray[np.float64]:
    try:
        return np.asarray(table[name], dtype=float)
    except (KeyError, ValueError, IndexError) as exc:
        raise ConfigError(f"table has no usable column {name!r}") from exc


def match_to_truth(
    centroids,
    truth_stars,
    radius_px: float = 1.5,
    *,
    count_mask: ArrayLike | None = None,
) -> TruthMatch:
    """Match centroids to truth stars within ``radius_px``.

    Parameters
    ----------
    centroids : Table or mapping
        Columns ``x_px, y_px`` (``sigma_px`` and ``flags`` copied when present).
    truth_stars : Table or mapping
        Columns ``x_px, y_px`` and optionally ``in_frame``.
    radius_px : float
        Largest accepted distance.
    count_mask : array_like of bool, optional
        Truth stars that count for completeness (e.g. ``truth_snr >= 10``);
        always restricted to ``in_frame`` when that column exists.

    Returns
    -------
    TruthMatch
    """
    if not (radius_px > 0 and math.isfinite(radius_px)):
        raise ConfigError(f"radius_px must be positive and finite, got {radius_px!r}")
    cx, cy = _column(centroids, "x_px"), _column(centroids, "y_px")
    tx, ty = _column(truth_stars, "x_px"), _column(truth_stars, "y_px")
    counted = np.ones(tx.size, dtype=bool)
    names = getattr(truth_stars, "colnames", None) or list(getattr(truth_stars, "keys", list)())
    if "in_frame" in names:
        counted &= np.asarray(truth_stars["in_frame"], dtype=bool)
    if count_mask is not None:
        counted &= np.asarray(count_mask, dtype=bool)
    good_c = np.isfinite(cx) & np.isfinite(cy)
    good_t = np.isfinite(tx) & np.isfinite(ty)
    ci_all = np.flatnonzero(good_c)
    ti_all = np.flatnonzero(good_t)
    pairs_c, pairs_t, dist = [], [], []
    if ci_all.size and ti_all.size:
        tree = cKDTree(np.column_stack([tx[ti_all], ty[ti_all]]))
        sdm = tree.sparse_distance_matrix(
            cKDTree(np.column_stack([cx[ci_all], cy[ci_all]])), radius_px, output_type="ndarray"
        )
        order = np.argsort(sdm["v"], kind="stable")
        used_t: set[int] = set()
        used_c: set[int] = set()
        for k in order:
            t, c = int(ti_all[sdm["i"][k]]), int(ci_all[sdm["j"][k]])
            if t in used_t or c in used_c:
                continue
            used_t.add(t)
            used_c.add(c)
            pairs_c.append(c)
            pairs_t.append(t)
            dist.append(float(sdm["v"][k]))
    pc = np.asarray(pairs_c, dtype=np.int64)
    pt = np.asarray(pairs_t, dtype=np.int64)
    pairs = Table(
        {
            "centroid_index": pc,
            "truth_index": pt,
            "dx_px": cx[pc] - tx[pt],
            "dy_px": cy[pc] - ty[pt],
            "distance_px": np.asarray(dist, dtype=float),
        }
    )
    cnames = getattr(centroids, "colnames", None) or list(getattr(centroids, "keys", list)())
    for name in ("sigma_px", "sigma_x_px", "sigma_y_px", "flags", "flux", "snr"):
        if name in cnames:
            pairs[name] = np.asarray(centroids[name])[pc]
    truth_matched = np.zeros(tx.size, dtype=bool)
    truth_matched[pt] = True
    centroid_matched = np.zeros(cx.size, dtype=bool)
    centroid_matched[pc] = True
    n_counted = int(counted.sum())
    completeness = float((truth_matched & counted).sum() / n_counted) if n_counted else math.nan
    return TruthMatch(
        pairs=pairs,
        truth_matched=truth_matched,
        centroid_matched=centroid_matched,
        counted=counted,
        completeness=completeness,
        n_false=int((~centroid_matched).sum()),
    )


def truth_snr(
    electrons: ArrayLike,
    *,
    sigma_psf_px: ArrayLike,
    background_e: ArrayLike,
    read_noise_e: ArrayLike,
) -> NDArray[np.float64]:
    """Signal-to-noise ratio of a Gaussian star measured by optimal PSF weighting.

    ``SNR = N / sqrt(N + 4 pi s_e^2 (b + r^2))`` with ``s_e^2 = s^2 + 1/12``:
    ``4 pi s_e^2`` is the noise-equivalent area of a Gaussian PSF.
    """
    n = np.asarray(electrons, dtype=float)
    se2 = np.asarray(sigma_psf_px, dtype=float) ** 2 + 1.0 / 12.0
    noise2 = np.asarray(background_e, dtype=float) + np.asarray(read_noise_e, dtype=float) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return n / np.sqrt(np.maximum(n, 0.0) + 4.0 * math.pi * se2 * noise2)
