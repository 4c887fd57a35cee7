"""Match measured centroids to truth stars: errors, completeness, false detections.

Pairs are one-to-one: all centroid-truth pairs closer than ``radius_px`` are
taken in order of increasing distance, each centroid and each truth star at
most once.  A centroid matched to any truth star (even one too faint to count
for completeness) is not a false detection.

:func:`merge_unresolved` makes one truth star of stars too close to be told
apart (their photocentre), and :func:`pull_bins` the pull statistics of
matched centroids per magnitude bin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from astropy.table import Table
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from startrack.errors import ConfigError

__all__ = [
    "TruthMatch",
    "match_pairs",
    "match_to_truth",
    "merge_unresolved",
    "pull_bins",
    "truth_snr",
]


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


def match_pairs(
    cx: ArrayLike, cy: ArrayLike, tx: ArrayLike, ty: ArrayLike, radius_px: float
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """One-to-one centroid-truth pairs closer than ``radius_px``, nearest first.

    All pairs closer than ``radius_px`` are taken in order of increasing
    distance, each centroid and each truth star at most once (NaN positions
    never match).

    Parameters
    ----------
    cx, cy : array_like
        Centroid positions, px.
    tx, ty : array_like
        Truth positions, px.
    radius_px : float
        Largest accepted distance, px.

    Returns
    -------
    centroid_index, truth_index : ndarray of int64
        Matched rows, in order of increasing distance.
    distance_px : ndarray
        Their distances, px.
    """
    cx, cy = np.asarray(cx, dtype=float), np.asarray(cy, dtype=float)
    tx, ty = np.asarray(tx, dtype=float), np.asarray(ty, dtype=float)
    ci_all = np.flatnonzero(np.isfinite(cx) & np.isfinite(cy))
    ti_all = np.flatnonzero(np.isfinite(tx) & np.isfinite(ty))
    # Candidates: the truth stars within radius_px in x of each centroid (a
    # sorted sweep: a k-d tree costs ~1 ms to build for a frame's few hundred
    # stars), then those within radius_px in distance.
    by_x = ti_all[np.argsort(tx[ti_all], kind="stable")]
    tx_sorted = tx[by_x]
    lo = np.searchsorted(tx_sorted, cx[ci_all] - radius_px, side="left")
    n = np.searchsorted(tx_sorted, cx[ci_all] + radius_px, side="right") - lo
    c_cand = np.repeat(ci_all, n)
    t_cand = by_x[np.arange(int(n.sum())) + np.repeat(lo - (np.cumsum(n) - n), n)]
    dx, dy = cx[c_cand] - tx[t_cand], cy[c_cand] - ty[t_cand]
    dist = np.sqrt(dx * dx + dy * dy)
    near = dist <= radius_px
    order = np.argsort(dist[near], kind="stable")
    c_cand, t_cand, dist = c_cand[near][order], t_cand[near][order], dist[near][order]
    # A candidate whose centroid and truth star are in no other candidate is
    # taken whatever the order; only the contested ones need the greedy pass.
    contested = (np.bincount(t_cand, minlength=tx.size)[t_cand] > 1) | (
        np.bincount(c_cand, minlength=cx.size)[c_cand] > 1
    )
    take = ~contested
    used_t: set[int] = set()
    used_c: set[int] = set()
    for k in np.flatnonzero(contested).tolist():
        t, c = int(t_cand[k]), int(c_cand[k])
        if t not in used_t and c not in used_c:
            used_t.add(t)
            used_c.add(c)
            take[k] = True
    return c_cand[take].astype(np.int64), t_cand[take].astype(np.int64), dist[take]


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
    pc, pt, dist = match_pairs(cx, cy, tx, ty, radius_px)
    pairs = Table(
        {
            "centroid_index": pc,
            "truth_index": pt,
            "dx_px": cx[pc] - tx[pt],
            "dy_px": cy[pc] - ty[pt],
            "distance_px": dist,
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


def merge_unresolved(truth_stars: Table, radius_px: float) -> Table:
    """Truth stars closer than ``radius_px`` to each other as one star: their photocentre.

    A pair much closer than the PSF is one star image whose only observable
    position is the flux-weighted mean of its members.  Groups are the
    connected components of the pairs closer than ``radius_px``; each keeps
    the row of its brightest member with ``x_px, y_px`` the photocentre (of
    ``electrons``), ``electrons`` the sum and ``mag`` the combined magnitude;
    the other members are dropped.  Adds ``n_merged`` (members per row).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    t = Table(truth_stars, copy=True)
    n = len(t)
    t["n_merged"] = np.ones(n, dtype=np.int64)
    if n < 2:
        return t
    x, y = np.asarray(t["x_px"], float), np.asarray(t["y_px"], float)
    e = np.asarray(t["electrons"], float)
    pairs = cKDTree(np.column_stack([x, y])).query_pairs(radius_px, output_type="ndarray")
    if pairs.size == 0:
        return t
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    order = np.lexsort((-e, label))  # by group, brightest first
    first = np.ones(n, dtype=bool)
    first[1:] = label[order][1:] != label[order][:-1]
    head = order[first]  # brightest member of each group, in label order
    grp = label[head]
    count = np.bincount(label, minlength=label.max() + 1)
    wsum = np.bincount(label, weights=e)
    t["x_px"][head] = np.bincount(label, weights=e * x)[grp] / wsum[grp]
    t["y_px"][head] = np.bincount(label, weights=e * y)[grp] / wsum[grp]
    t["electrons"][head] = wsum[grp]
    if "mag" in t.colnames:
        lum = np.bincount(label, weights=10.0 ** (-0.4 * np.asarray(t["mag"], float)))
        t["mag"][head] = -2.5 * np.log10(lum[grp])
    t["n_merged"][head] = count[grp]
    return t[np.sort(head)]


def pull_bins(
    mag: ArrayLike,
    error_px: ArrayLike,
    sigma_px: ArrayLike,
    *,
    excused: ArrayLike | None = None,
    width_mag: float = 1.0,
) -> list[dict[str, float]]:
    """Pull (error / reported sigma) statistics of matched stars per magnitude bin.

    Parameters
    ----------
    mag : array_like, shape (N,)
    error_px, sigma_px : array_like, shape (N, 2)
        Measured minus true position (x, y) and the reported 1-sigma per axis.
    excused : array_like of bool, shape (N,), optional
        Stars left out (counted in ``n_excused``).
    width_mag : float

    Returns
    -------
    list of dict
        Per non-empty bin ``[mag_lo, mag_hi)``: ``n`` (stars counted),
        ``n_excused``, ``pull_std`` (root mean square of the x and y pulls
        together, about a zero mean), ``pull_std_x``, ``pull_std_y``,
        ``rms_px`` (both axes), ``rms_px_x``, ``rms_px_y`` and ``median_sigma_px``.
    """
    mag = np.asarray(mag, float)
    err = np.asarray(error_px, float).reshape(-1, 2)
    sig = np.asarray(sigma_px, float).reshape(-1, 2)
    exc = np.zeros(mag.size, bool) if excused is None else np.asarray(excused, bool)
    rows: list[dict[str, float]] = []
    if mag.size == 0:
        return rows
    lo = math.floor(np.nanmin(mag) / width_mag) * width_mag
    for a in np.arange(lo, np.nanmax(mag) + width_mag, width_mag):
        inside = (mag >= a) & (mag < a + width_mag)
        if not inside.any():
            continue
        k = inside & ~exc
        pull = err[k] / sig[k]
        rows.append(
            {
                "mag_lo": float(a),
                "mag_hi": float(a + width_mag),
                "n": int(k.sum()),
                "n_excused": int((inside & exc).sum()),
                "pull_std": _rms(pull),
                "pull_std_x": _rms(pull[:, 0]),
                "pull_std_y": _rms(pull[:, 1]),
                "rms_px": _rms(err[k]),
                "rms_px_x": _rms(err[k, 0]),
                "rms_px_y": _rms(err[k, 1]),
                "median_sigma_px": float(np.median(sig[k])) if k.any() else math.nan,
            }
        )
    return rows


def _rms(values: NDArray) -> float:
    """Root mean square (NaN for no values)."""
    return float(np.sqrt(np.mean(np.square(values)))) if values.size else math.nan
