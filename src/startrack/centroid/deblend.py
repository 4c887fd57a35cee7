"""Deblending: neighbours' PSF models subtracted, faint companions found in residuals.

Two steps of :func:`~startrack.centroid.core.find_stars`:

* :func:`deblend_neighbours` -- every measured star whose centre lies within
  ``half + 3 sigma`` of another star's stamp centre is modelled there as a
  pixel-integrated Gaussian (its measured position and flux) and subtracted;
  the affected stars are measured again, a few passes, each with the latest
  neighbours.
* :func:`residual_candidates` -- faint neighbours hidden in bright stars'
  wings: significant peaks of the residual (stamps minus the PSF models of
  all measured stars); :func:`append_candidates` adds them to the detections.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from startrack.centroid.background import Background
from startrack.centroid.binomial import binomial_sum
from startrack.centroid.detect import Detections
from startrack.centroid.iwcog import iwcog_positions
from startrack.centroid.methods import MethodConfig
from startrack.centroid.sharpness import neighbour_ratios
from startrack.centroid.stamps import PIXEL_VAR, MethodResult, Stamps
from startrack.pixel_gaussian import pixel_fractions

__all__ = ["append_candidates", "deblend_neighbours", "residual_candidates"]

# Converged when 90 % of the re-measured stars moved less than this (px).
_CONVERGED_PX = 2e-3


def _close_pairs(stamps: Stamps, psf_sigma_px: float) -> NDArray[np.int64]:
    """Pairs ``(i, j)``, shape (K, 2), of stamps whose centres are close enough for
    one star's model to reach into the other's stamp (``half + 3 s_e``)."""
    reach = stamps.half_px + 3.0 * math.sqrt(psf_sigma_px**2 + PIXEL_VAR)
    centres = np.column_stack([stamps.x_px, stamps.y_px]).astype(float)
    return cKDTree(centres).query_pairs(reach, output_type="ndarray").reshape(-1, 2)


def _placed_models(
    stamps: Stamps, a: NDArray, x_b: NDArray, y_b: NDArray, flux_b: NDArray, sigma_b: NDArray
) -> NDArray[np.float64]:
    """Stars at image positions ``(x_b, y_b)`` drawn on the grids of stamps ``a``, (K, S, S)."""
    u = stamps.offsets
    ex = pixel_fractions(u, x_b - stamps.x_px[a], sigma_b)
    ey = pixel_fractions(u, y_b - stamps.y_px[a], sigma_b)
    return flux_b[:, None, None] * ey[:, :, None] * ex[:, None, :]


def _merge(out: MethodResult, targets: NDArray, again: MethodResult) -> MethodResult:
    """``out`` with the stars ``targets`` replaced by ``again`` (where ``again``
    failed and ``out`` had a position, the old values stay)."""
    keep_old = ~np.isfinite(again.dx_px) & np.isfinite(out.dx_px[targets])
    fields = {}
    for f in dataclasses.fields(MethodResult):
        arr = getattr(out, f.name).copy()
        arr[targets] = np.where(keep_old, arr[targets], getattr(again, f.name))
        fields[f.name] = arr
    return MethodResult(**fields)


def deblend_neighbours(
    res: MethodResult,
    stamps: Stamps,
    config: MethodConfig,
    *,
    n_pass: int = 3,
    fresh: NDArray[np.bool_] | None = None,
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

    Returns
    -------
    MethodResult
        ``res`` with the deblended stars re-measured.
    """
    psf_sigma_px = config.psf_sigma_px
    x = stamps.x_px + res.dx_px
    y = stamps.y_px + res.dy_px
    ok = np.isfinite(x) & np.isfinite(y) & (res.flux_adu > 0)
    if ok.sum() < 2:
        return res
    pairs = _close_pairs(stamps, psf_sigma_px)
    if pairs.size == 0:
        return res
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])  # stamp that receives the model
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])  # star that is subtracted
    # Only neighbours that matter: their model somewhere in the stamp exceeds
    # half the pixel noise (a faint star 7 px away changes nothing).
    fb = np.where(np.isfinite(res.flux_adu[b]), np.maximum(res.flux_adu[b], 0.0), 0.0)
    xb = np.where(np.isfinite(x[b]), x[b], stamps.x_px[b]) - stamps.x_px[a]
    yb = np.where(np.isfinite(y[b]), y[b], stamps.y_px[b]) - stamps.y_px[a]
    se = math.sqrt(psf_sigma_px**2 + PIXEL_VAR)
    gap2 = (
        np.maximum(np.abs(xb) - stamps.half_px, 0.0) ** 2
        + np.maximum(np.abs(yb) - stamps.half_px, 0.0) ** 2
    )
    peak_in_stamp = fb / (2.0 * math.pi * se**2) * np.exp(-0.5 * gap2 / se**2)
    is_new = np.zeros(res.dx_px.size, dtype=bool) if fresh is None else fresh
    matter = (peak_in_stamp > 0.5 * stamps.noise_adu[a]) | is_new[a] | is_new[b]
    if fresh is not None:
        # Second round: the others were deblended already; only pairs with a
        # new candidate change (few stars: afford more passes).
        matter &= is_new[a] | is_new[b]
        n_pass *= 2
    a, b = a[matter], b[matter]
    if a.size == 0:
        return res
    targets = np.unique(a)
    out = res
    change = np.inf
    # A star that wandered off its detection peak (pulled by a brighter
    # neighbour), or a new residual candidate, is not subtracted from its
    # neighbours in the first pass.
    unsure = np.hypot(res.dx_px, res.dy_px) > 1.5
    if fresh is not None:
        unsure |= fresh
    bare_iwcog = config.method in ("iwcog", "gauss")
    for k in range(n_pass):
        x = stamps.x_px + out.dx_px
        y = stamps.y_px + out.dy_px
        flux = out.flux_adu
        if k == 0:
            flux = np.where(unsure, 0.0, flux)
        use = np.isfinite(x[b]) & np.isfinite(y[b]) & (flux[b] > 0)
        aa, bb = a[use], b[use]
        # Only the targets' stamps are copied and modified (every pair's
        # receiving stamp is a target by construction).
        data = stamps.data[targets]
        if aa.size:
            psf = np.full(aa.size, psf_sigma_px)
            models = _placed_models(stamps, aa, x[bb], y[bb], flux[bb], psf)
            np.subtract.at(data, np.searchsorted(targets, aa), models * stamps.valid[aa])
        sub = stamps.select(targets, data=data)
        # Intermediate passes only place the neighbours' models, so for IWCoG
        # and the Gaussian fit they run the bare IWCoG fixed point (no phase
        # correction, no uncertainties); the full method runs once, on the
        # final neighbour-subtracted stamps, after the positions have settled.
        last = k == n_pass - 1
        prev = out.select(targets)
        if bare_iwcog:
            # A fresh start at the detection pixel in every pass lets a star that
            # drifted to its brighter neighbour come back once the neighbour is
            # subtracted (warm starts lose such stars).
            if last or (k > 0 and change < _CONVERGED_PX):
                again = config.run(sub, prev if config.method == "gauss" else None)
                last = True
            else:
                dxp, dyp, fp = iwcog_positions(
                    sub,
                    psf_sigma_px=psf_sigma_px,
                    gain_e_per_adu=config.gain_e_per_adu,
                    # Enough to place a neighbour's model; the final pass converges.
                    max_iter=5,
                )
                again = dataclasses.replace(prev, dx_px=dxp, dy_px=dyp, flux_adu=fp)
        else:
            again = config.run(sub)
        # Converged when 90 % of the targets moved < 0.002 px (unresolved pairs
        # may keep trading places; the pass limit stops them).
        moved = np.hypot(again.dx_px - out.dx_px[targets], again.dy_px - out.dy_px[targets])
        moved = moved[np.isfinite(moved)]
        change = float(np.percentile(moved, 90)) if moved.size else 0.0
        out = _merge(out, targets, again)
        if last or (not bare_iwcog and k > 0 and change < _CONVERGED_PX):
            break
    return out


def residual_candidates(
    stamps: Stamps, res: MethodResult, psf_sigma_px: float, gain: float, threshold_sigma: float
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Significant peaks of the residual (stamps minus all measured PSF models).

    Returns
    -------
    x_px, y_px : ndarray of int
        Image positions (integer pixels) of new candidates.
    parents : ndarray of int
        Indices of the stars in whose stamps they were found.
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))
    n = stamps.data.shape[0]
    x = stamps.x_px + res.dx_px
    y = stamps.y_px + res.dy_px
    ok = np.isfinite(x) & np.isfinite(y) & (res.flux_adu > 0)
    if not ok.any():
        return empty
    h = stamps.half_px
    pairs = _close_pairs(stamps, psf_sigma_px)
    a = np.concatenate([np.arange(n), pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([np.arange(n), pairs[:, 1], pairs[:, 0]])
    use = ok[b]
    a, b = a[use], b[use]
    u = stamps.offsets
    # Each star's own measured width where it has one: a bright star's wings
    # must not leave a ring of residual "stars" when the frame's PSF differs.
    width = np.where(np.isfinite(res.width_px) & (res.width_px > 0.3), res.width_px, psf_sigma_px)
    model = np.zeros_like(stamps.data)
    np.add.at(model, a, _placed_models(stamps, a, x[b], y[b], res.flux_adu[b], width[b]))
    resid = np.where(stamps.valid, stamps.data - model, 0.0)
    rf = binomial_sum(resid)
    mf = binomial_sum(model)
    var = stamps.noise_adu[:, None, None] ** 2 + np.maximum(model[:, 1:-1, 1:-1], 0.0) / gain
    z = rf / (6.0 * np.sqrt(var))
    # Only where the model is well inside the stamp, away from the star's own
    # centre (closer than 1.5 px is unresolved), and clearly above the model's
    # own imperfections (10 % of the local model).
    uu = u[1:-1]
    r2 = (uu[None, None, :] - res.dx_px[:, None, None]) ** 2 + (
        uu[None, :, None] - res.dy_px[:, None, None]
    ) ** 2
    good = (r2 > 1.5**2) & (rf > 0.1 * mf) & stamps.valid[:, 1:-1, 1:-1]
    bad_star = ~ok | (stamps.saturated.reshape(n, -1).any(axis=1))
    z = np.where(good & ~bad_star[:, None, None], z, -np.inf)
    k = np.argmax(z.reshape(n, -1), axis=1)
    zmax = z.reshape(n, -1)[np.arange(n), k]
    hit = np.flatnonzero(zmax > threshold_sigma)
    if hit.size == 0:
        return empty
    iy, ix = np.divmod(k[hit], z.shape[2])
    nx = stamps.x_px[hit] + ix + 1 - h
    ny = stamps.y_px[hit] + iy + 1 - h
    # Drop duplicates (found from two stamps) and anything near a known star.
    keep = []
    known = cKDTree(np.column_stack([x[ok], y[ok]]))
    taken: list[tuple[int, int]] = []
    for j in np.argsort(-zmax[hit]):
        if known.query([nx[j], ny[j]])[0] < 1.5:
            continue
        if any(abs(nx[j] - tx) <= 1 and abs(ny[j] - ty) <= 1 for tx, ty in taken):
            continue
        taken.append((int(nx[j]), int(ny[j])))
        keep.append(j)
    keep = np.asarray(keep, dtype=np.int64)
    return nx[keep].astype(np.int64), ny[keep].astype(np.int64), hit[keep]


def append_candidates(
    det: Detections, x_px: NDArray, y_px: NDArray, img: NDArray, bkg: Background, gain: float
) -> Detections:
    """``det`` plus candidates at integer pixels (area 0, blended) with their sharpness."""
    h, w = img.shape
    xs = np.clip(x_px, 1, w - 2)
    ys = np.clip(y_px, 1, h - 2)
    peak = img[ys, xs].astype(np.float64)
    level, noise = bkg.at(xs, ys)
    r_axis, r_diag, r_noise = neighbour_ratios(img, xs, ys, peak, level, noise, gain)
    add = {
        "x_px": xs,
        "y_px": ys,
        "peak_adu": peak,
        "peak_x_px": xs,
        "peak_y_px": ys,
        "filtered_snr": np.full(xs.size, np.nan),
        "area_px": np.zeros(xs.size, dtype=np.int64),
        "region": np.full(xs.size, -1, dtype=np.int64),
        "blended": np.ones(xs.size, dtype=bool),
        "ratio_axis": r_axis,
        "ratio_diag": r_diag,
        "ratio_noise": r_noise,
    }
    fields = {k: np.concatenate([getattr(det, k), v]) for k, v in add.items()}
    return Detections(
        **fields, filtered_background=det.filtered_background, n_regions=det.n_regions
    )
