"""Deblending: neighbours' PSF models subtracted, faint companions found in residuals.

Two steps of :func:`~startrack.centroid.core.find_stars`:

* :func:`deblend_neighbours` -- every measured star whose centre lies within
  ``half + 3 sigma`` of another star's stamp centre is modelled there as a
  pixel-integrated Gaussian (its measured position and flux) and subtracted;
  the affected stars are measured again, a few passes, each with the latest
  neighbours.
* :func:`residual_candidates` -- faint neighbours hidden in bright stars'
  wings: significant peaks of the residual (stamps minus the PSF models of
  all measured stars); :func:`residual_detections` makes them candidates,
  :func:`residual_round` the part of the frame a second deblending round
  can change (they and their close pairs, :class:`ResidualRound`),
  :func:`undo_dropped` takes back what the candidates dropped did, and
  :func:`append_candidates` adds the kept ones to the detections.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from startrack.centroid.background import Background
from startrack.centroid.deblend_kernels import (
    CONVERGED_PX,
    bare_passes,
    distinct_candidates,
    dropped_neighbours,
    kept_pairs,
    measured_and_unsure,
    neighbour_pairs,
    off_centre_peaks,
    pairs_within,
    quantile_linear,
    residual_peaks,
    round_members,
    subtract_models,
)
from startrack.centroid.detect import _DETECTION_ARRAYS, Detections
from startrack.centroid.iwcog import remeasure_iwcog
from startrack.centroid.methods import MethodConfig
from startrack.centroid.sharpness import neighbour_ratios
from startrack.centroid.stamps import (
    PIXEL_VAR,
    RESULT_FIELDS,
    MethodResult,
    Stamps,
    concat_fields,
)

__all__ = [
    "ResidualRound",
    "append_candidates",
    "close_pairs",
    "deblend_neighbours",
    "residual_candidates",
    "residual_detections",
    "residual_round",
    "undo_dropped",
]


def _clip(a: NDArray, lo: int, hi: int) -> NDArray:
    """``numpy.clip`` of integers (a third of its cost on a few hundred)."""
    return np.minimum(np.maximum(a, lo), hi)


def close_pairs(
    stamps: Stamps, psf_sigma_px: float, *, added: Stamps | None = None
) -> NDArray[np.int64]:
    """Pairs ``(i, j)``, shape (K, 2), of stamps whose centres are close enough for
    one star's model to reach into the other's stamp (``half + 3 s_e``), sorted.

    ``added``: stamps appended to ``stamps`` (numbered from ``len(stamps)`` on).
    """
    reach = stamps.half_px + 3.0 * math.sqrt(psf_sigma_px**2 + PIXEL_VAR)
    x, y = np.asarray(stamps.x_px), np.asarray(stamps.y_px)
    if added is not None:
        x = np.concatenate([x, added.x_px])
        y = np.concatenate([y, added.y_px])
    out = np.empty((4 * x.size, 2), np.int64)
    n = pairs_within(x, y, reach, out)
    if n > out.shape[0]:
        out = np.empty((n, 2), np.int64)
        pairs_within(x, y, reach, out)
    return out[:n]


def _merge(out: MethodResult, targets: NDArray, again: MethodResult) -> MethodResult:
    """``out`` with the stars ``targets`` replaced by ``again`` (where ``again``
    failed and ``out`` had a position, the old values stay)."""
    new = np.isfinite(again.dx_px) | ~np.isfinite(out.dx_px[targets])
    into, rows = targets[new], np.flatnonzero(new)
    fields = {}
    for name in RESULT_FIELDS:
        arr = getattr(out, name).copy()
        arr[into] = getattr(again, name)[rows]
        fields[name] = arr
    return MethodResult(**fields)


def deblend_neighbours(
    res: MethodResult,
    stamps: Stamps,
    config: MethodConfig,
    *,
    n_pass: int = 3,
    fresh: NDArray[np.bool_] | None = None,
    pairs: NDArray[np.int64] | None = None,
    measured_outside: int = 0,
) -> MethodResult:
    """Re-measure stars with neighbours after subtracting the neighbours' PSF models.

    Parameters
    ----------
    res : MethodResult
        First measurement of the stars of ``stamps``.
    stamps : Stamps
    config : MethodConfig
        The measurement's method and settings.
    n_pass : int
        Passes (doubled in a second round, when only new candidates matter).
    fresh : ndarray of bool, optional
        Stars new since a previous round (residual candidates): only pairs
        with one of them are deblended again, and they start unsubtracted.
    pairs : ndarray, shape (K, 2), optional
        :func:`close_pairs` of ``stamps`` when already known.
    measured_outside : int
        Measured stars of the frame left out of ``stamps`` (a second round
        restricted to the stars it can change, :class:`ResidualRound`): they
        count toward the two measured stars the deblending needs.

    Returns
    -------
    MethodResult
        ``res`` with the deblended stars re-measured.
    """
    psf_sigma_px = config.psf_sigma_px
    n = res.dx_px.size
    is_new = np.zeros(n, dtype=bool) if fresh is None else fresh
    # A star that wandered off its detection peak (pulled by a brighter
    # neighbour), or a new residual candidate, is not subtracted from its
    # neighbours in the first pass.
    unsure = np.empty(n, dtype=bool)
    xi, yi = stamps.x_px, stamps.y_px
    n_ok = measured_and_unsure(xi, yi, res.dx_px, res.dy_px, res.flux_adu, is_new, unsure)
    if n_ok + measured_outside < 2:
        return res
    if pairs is None:
        pairs = close_pairs(stamps, psf_sigma_px)
    if pairs.size == 0:
        return res
    # Only neighbours that matter (see :func:`neighbour_pairs`); a second
    # round (``fresh``: the others were deblended already) only deblends
    # pairs with a new candidate and affords more passes (few stars).
    a = np.empty(2 * len(pairs), np.int64)  # stamp that receives the model
    b = np.empty(2 * len(pairs), np.int64)  # star that is subtracted
    m = neighbour_pairs(
        pairs,
        stamps.x_px,
        stamps.y_px,
        res.dx_px,
        res.dy_px,
        res.flux_adu,
        stamps.noise_adu,
        float(stamps.half_px),
        math.sqrt(psf_sigma_px**2 + PIXEL_VAR),
        is_new,
        fresh is not None,
        a,
        b,
    )
    if fresh is not None:
        n_pass *= 2
    a, b = a[:m], b[:m]
    if a.size == 0:
        return res
    targets = np.unique(a)
    if config.method in ("iwcog", "gauss"):
        return _deblend_bare(res, stamps, config, a, b, targets, unsure, n_pass)
    return _deblend_method(res, stamps, config, a, b, targets, unsure, n_pass)


def _deblend_bare(res, stamps, config, a, b, targets, unsure, n_pass) -> MethodResult:
    """Deblending for IWCoG and the Gaussian fit: the intermediate passes run the
    bare IWCoG fixed point (compiled, :func:`bare_passes`), the full method once,
    on the final neighbour-subtracted stamps, after the positions have settled.

    A fresh start at the detection pixel in every pass lets a star that
    drifted to its brighter neighbour come back once the neighbour is
    subtracted (warm starts lose such stars).
    """
    dx, dy, flux = res.dx_px.copy(), res.dy_px.copy(), res.flux_adu.copy()
    data = np.empty((targets.size, *stamps.data.shape[1:]))
    bare_passes(
        stamps.data,
        stamps.valid,
        stamps.x_px,
        stamps.y_px,
        stamps.noise_adu**2,
        float(config.psf_sigma_px),
        float(config.gain_e_per_adu),
        a,
        b,
        targets,
        np.searchsorted(targets, a),
        dx,
        dy,
        flux,
        unsure,
        int(n_pass),
        data,
    )
    out = res.select(slice(None), dx_px=dx, dy_px=dy, flux_adu=flux)
    if config.method == "iwcog":
        # Measured and merged in one compiled loop, straight into the result.
        psf, gain = config.psf_sigma_px, config.gain_e_per_adu
        return remeasure_iwcog(out, stamps, targets, data, psf, gain)
    again = config.run(stamps.select(targets, data=data), out.select(targets))
    return _merge(out, targets, again)


def _deblend_method(res, stamps, config, a, b, targets, unsure, n_pass) -> MethodResult:
    """Deblending for the one-pass methods (CoG, WCoG): every pass runs the method,
    until 90 % of the targets moved less than :data:`CONVERGED_PX` (unresolved
    pairs may keep trading places; the pass limit stops them)."""
    out = res
    for k in range(n_pass):
        x = stamps.x_px + out.dx_px
        y = stamps.y_px + out.dy_px
        flux = np.where(unsure, 0.0, out.flux_adu) if k == 0 else out.flux_adu
        use = np.isfinite(x[b]) & np.isfinite(y[b]) & (flux[b] > 0)
        aa, bb = a[use], b[use]
        # Only the targets' stamps are copied and modified (every pair's
        # receiving stamp is a target by construction).
        data = stamps.data[targets]
        subtract_models(
            data,
            np.searchsorted(targets, aa),
            stamps.valid,
            aa,
            stamps.x_px.astype(np.float64),
            stamps.y_px.astype(np.float64),
            x[bb],
            y[bb],
            flux[bb],
            np.full(aa.size, config.psf_sigma_px),
        )
        again = config.run(stamps.select(targets, data=data))
        moved = np.hypot(again.dx_px - out.dx_px[targets], again.dy_px - out.dy_px[targets])
        moved = moved[np.isfinite(moved)]
        change = float(quantile_linear(moved, 0.9)) if moved.size else 0.0
        out = _merge(out, targets, again)
        if k > 0 and change < CONVERGED_PX:
            break
    return out


def residual_candidates(
    stamps: Stamps,
    res: MethodResult,
    psf_sigma_px: float,
    gain: float,
    threshold_sigma: float,
    *,
    pairs: NDArray[np.int64] | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Significant peaks of the residual (stamps minus all measured PSF models).

    ``pairs``: :func:`close_pairs` of ``stamps`` when already known.

    Returns
    -------
    x_px, y_px : ndarray of int
        Image positions (integer pixels) of new candidates.
    parents : ndarray of int
        Indices of the stars in whose stamps they were found.
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))
    h = stamps.half_px
    # A stamp centred on a residual peak is looked for only among the close
    # pairs (off_centre_peaks): exact while the farthest inside pixel,
    # (h - 1) sqrt 2 from the centre, lies within the pairs' reach.
    if (h - 1) * math.sqrt(2.0) >= h + 3.0 * math.sqrt(psf_sigma_px**2 + PIXEL_VAR):
        raise ValueError(
            f"stamps of half-size {h} px are too large for psf_sigma_px={psf_sigma_px:g}: "
            "a residual peak could lie beyond the close pairs' reach; cut the stamps "
            "with stamp_half_px(psf_sigma_px)"
        )
    if pairs is None:
        pairs = close_pairs(stamps, psf_sigma_px)
    peaks = np.empty((2, len(stamps)))
    ok = residual_peaks(
        stamps.data,
        stamps.valid,
        stamps.saturated,
        stamps.noise_adu,
        stamps.x_px,
        stamps.y_px,
        res.dx_px,
        res.dy_px,
        res.flux_adu,
        res.width_px,
        float(psf_sigma_px),
        pairs,
        float(gain),
        max(float(threshold_sigma), 0.0),
        peaks,
    )
    # Not on a stamp's own centre pixel: a star measured more than 1.5 px
    # from its detection pixel leaves a residual there, and a candidate there
    # would get the same stamp, be measured to the same star and duplicate it.
    rows, cols = stamps._image_shape
    found = np.empty((3, len(stamps)), np.int64)
    z = np.empty(len(stamps))
    n = off_centre_peaks(
        peaks, float(threshold_sigma), stamps.x_px, stamps.y_px, h, pairs, rows, cols, found, z
    )
    if n == 0:
        return empty
    hit, nx, ny = found[0, :n], found[1, :n], found[2, :n]
    # Drop duplicates (found from two stamps) and anything near a known star.
    order = np.argsort(-z[:n])
    keep = distinct_candidates(
        nx[order], ny[order], stamps.x_px, stamps.y_px, res.dx_px, res.dy_px, ok
    )
    keep = order[keep]
    return nx[keep], ny[keep], hit[keep]


def residual_detections(
    det: Detections, x_px: NDArray, y_px: NDArray, img: NDArray, bkg: Background, gain: float
) -> Detections:
    """Candidates at integer pixels (area 0, blended) with their sharpness, as
    detections of ``det``'s frame (to be appended to it)."""
    h, w = img.shape
    xs = _clip(x_px, 1, w - 2)
    ys = _clip(y_px, 1, h - 2)
    peak = img[ys, xs].astype(np.float64)
    level, noise = bkg.at(xs, ys)
    r_axis, r_diag, r_noise, r_ring, ring_noise = neighbour_ratios(
        img, xs, ys, peak, level, noise, gain
    )
    n = xs.size
    fields = {
        "x_px": xs,
        "y_px": ys,
        "peak_adu": peak,
        "peak_x_px": xs,
        "peak_y_px": ys,
        "filtered_snr": np.full(n, np.nan),
        "area_px": np.zeros(n, dtype=np.int64),
        "region": np.full(n, -1, dtype=np.int64),
        "blended": np.ones(n, dtype=bool),
        "ratio_axis": r_axis,
        "ratio_diag": r_diag,
        "ratio_noise": r_noise,
        "ratio_ring": r_ring,
        "ring_noise": ring_noise,
    }
    return Detections(
        **fields, filtered_background=det.filtered_background, n_regions=det.n_regions
    )


def append_candidates(det: Detections, added: Detections, rows: NDArray) -> Detections:
    """``det`` followed by the candidates ``rows`` of ``added``.

    Parameters
    ----------
    det : Detections
        The frame's detections (N rows).
    added : Detections
        Residual candidates of the same frame (:func:`residual_detections`).
    rows : ndarray of int, shape (M,)
        The candidates of ``added`` to append (indices, in the order given).

    Returns
    -------
    Detections
        N + M rows: ``det``'s, then the chosen candidates' (positions in px,
        peak values in ADU, as given); the frame-wide ``filtered_background``
        and ``n_regions`` are ``det``'s.
    """
    fields = concat_fields(det, added, _DETECTION_ARRAYS, other_rows=rows)
    return Detections(
        **fields, filtered_background=det.filtered_background, n_regions=det.n_regions
    )


@dataclass(frozen=True)
class ResidualRound:
    """The stars a round of residual candidates can change: the new ones and the
    earlier stars paired with them (:func:`residual_round`).

    The second round deblends only pairs with a new star (:func:`neighbour_pairs`),
    so no other star gives or receives a model, every star is measured on
    its own stamp and the passes' convergence test sees the same targets:
    deblending these stars alone (the pairs in their order, the measured
    stars left out counted) gives the values of the whole frame's round,
    bit for bit.

    Attributes
    ----------
    old : ndarray of int
        The earlier stars paired with a new one (ascending indices).
    stamps : Stamps
        Their stamps, then the new stars'.
    first : MethodResult
        Their measurements before the round (the new stars' unsubtracted).
    pairs : ndarray, shape (K, 2)
        The close pairs with a new star, in indices of ``stamps`` (sorted).
    fresh : ndarray of bool
        The new stars (the last ones).
    measured_outside : int
        Measured earlier stars left out (see :func:`deblend_neighbours`).
    """

    old: NDArray[np.int64]
    stamps: Stamps
    first: MethodResult
    pairs: NDArray[np.int64]
    fresh: NDArray[np.bool_]
    measured_outside: int

    @property
    def new(self) -> slice:
        """The new stars' rows."""
        return slice(self.old.size, None)

    def deblend(self, config: MethodConfig, keep: NDArray[np.bool_] | None = None) -> MethodResult:
        """The round's deblending: :func:`deblend_neighbours` of these stars alone.

        Parameters
        ----------
        config : MethodConfig
            The frame's method and PSF.
        keep : ndarray of bool, optional
            Only these of :attr:`stamps` (their pairs renumbered); all when omitted.

        Returns
        -------
        MethodResult
            One row per star deblended (all of :attr:`stamps`, or those ``keep``).
        """
        first, stamps, fresh, pairs = self.first, self.stamps, self.fresh, self.pairs
        if keep is not None:
            first, stamps, fresh = first.select(keep), stamps.select(keep), fresh[keep]
            pairs = kept_pairs(pairs, keep)
        return deblend_neighbours(
            first,
            stamps,
            config,
            fresh=fresh,
            pairs=pairs,
            measured_outside=self.measured_outside,
        )

    def result(
        self, res: MethodResult, local: MethodResult, kept: NDArray, back: NDArray
    ) -> MethodResult:
        """The frame's result after the round: the earlier stars, then the new
        ones kept.

        Parameters
        ----------
        res : MethodResult
            The earlier stars' results before the round (N rows; offsets
            ``dx_px``, ``dy_px`` in px, ``flux_adu`` in ADU).
        local : MethodResult
            The round's result, one row per star of :attr:`stamps` (the rows
            of :attr:`old`, then the new stars').
        kept : ndarray of int, shape (M,)
            The new stars kept (indices among the new stars, ascending).
        back : ndarray of int
            Rows of :attr:`stamps` whose values come from :attr:`first`
            instead of ``local`` (their state before the round, see
            :func:`undo_dropped`); empty when none.

        Returns
        -------
        MethodResult
            N + M rows: ``res`` with the rows :attr:`old` replaced by
            ``local``'s (or :attr:`first`'s for ``back``), then the rows of
            the new stars ``kept`` taken the same way.
        """
        # One gather of ``res``, ``local`` and ``first`` one after the other.
        n_old, k, n = res.dx_px.size, self.old.size, local.dx_px.size
        src = n_old + np.arange(n)
        src[back] += n
        idx = np.concatenate([np.arange(n_old), src[k + kept]])
        idx[self.old] = src[:k]
        parts = (res, local, self.first)
        return MethodResult(
            **{
                name: np.concatenate([getattr(p, name) for p in parts]).take(idx)
                for name in RESULT_FIELDS
            }
        )


def residual_round(
    stamps: Stamps,
    res: MethodResult,
    new_stamps: Stamps,
    new_res: MethodResult,
    pairs: NDArray[np.int64],
) -> ResidualRound:
    """The stars a round of residual candidates can change, and their pairs.

    Parameters
    ----------
    stamps : Stamps
        The earlier stars' stamps (N).
    res : MethodResult
        Their results after the first deblending (offsets in px, flux in
        ADU).
    new_stamps : Stamps
        The new residual candidates' stamps (M).
    new_res : MethodResult
        The new candidates' first measurement (unsubtracted).
    pairs : ndarray of int, shape (K, 2)
        The :func:`close_pairs` of all N + M stars, the new ones numbered
        from N on (sorted).

    Returns
    -------
    ResidualRound
        The earlier stars paired with a new one and the new ones: their
        stamps and results, the pairs with a new star re-numbered among
        them, and the measured earlier stars left out.
    """
    local = np.empty((pairs.shape[0], 2), np.int64)
    old, n, outside = round_members(
        pairs, len(stamps), stamps.x_px, stamps.y_px, res.dx_px, res.dy_px, res.flux_adu, local
    )
    return ResidualRound(
        old=old,
        stamps=stamps.concat(new_stamps, rows=old),
        first=res.concat(new_res, rows=old),
        pairs=local[:n],
        fresh=np.arange(old.size + len(new_stamps)) >= old.size,
        measured_outside=int(outside),
    )


def undo_dropped(
    config: MethodConfig, rnd: ResidualRound, res: MethodResult, drop: NDArray[np.bool_]
) -> tuple[MethodResult, NDArray[np.int64]]:
    """The round ``rnd`` (its result ``res``) without the dropped residual candidates.

    The stars next to a dropped candidate were deblended against it (a
    spurious candidate in a bright star's core takes its flux and moves it):
    those without a kept new neighbour go back to their state before the
    round (``rnd.first``, where it has a position or ``res`` has none);
    where a kept candidate is involved, the round is run again without the
    dropped ones.  Returns the result of all of ``rnd``'s stars (the
    dropped ones' rows unchanged) and the rows that go back (for
    :meth:`ResidualRound.result`).
    """
    hit = np.empty(len(rnd.stamps), dtype=bool)
    if dropped_neighbours(rnd.pairs, rnd.fresh, drop, hit):
        keep = ~drop
        again = rnd.deblend(config, keep)
        return _merge(res, np.flatnonzero(keep), again), np.zeros(0, np.int64)
    restore = np.flatnonzero(hit)
    back = np.isfinite(rnd.first.dx_px[restore]) | ~np.isfinite(res.dx_px[restore])
    return res, restore[back]
