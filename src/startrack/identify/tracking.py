"""Tracking: identification from a prior attitude by direct matching.

The database stars around the prior boresight are projected with the prior
attitude.  An attitude error of ``delta`` shifts every star by nearly the same
image displacement (the cross-boresight part) plus a small rotation (the roll
part), so the displacement ``centroid - prediction`` of the true pairs
clusters while chance pairs scatter over a disc of radius
``g * sigma_prior / rho``.  The candidate pairs among the brightest centroids
within that radius vote: the displacement with most neighbours within
``n_sigma sqrt(2) s + sigma_prior * h_px`` (noise plus the roll spread over the
half diagonal ``h_px``) wins, its pairs give an attitude (SVD Wahba), which is
iterated once with a tighter radius and then verified and refined like a
lost-in-space solution.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from startrack.identify.matching import (
    fast_wahba_matrix,
    match_predictions,
    predict_catalog,
    project_stars,
)
from startrack.identify.result import Identification
from startrack.identify.solution import Problem, Stage, finalize, verify_hypothesis

__all__ = ["track"]

_N_BRIGHT = 20


def track(
    prob: Problem, prior_matrix: NDArray[np.float64], prior_sigma_rad: float, stage: Stage
) -> Identification | None:
    """Identify from a prior ``R_cam_from_icrs``; the accepted result or None."""
    cfg = prob.config
    field = prob.field
    camera = prob.camera
    rho = prob.rad_per_px
    sig = prob.median_sigma_px
    base = cfg.n_sigma * sig * math.sqrt(2.0) + stage.model_error_px + 1.0
    half_diag_px = 0.5 * math.hypot(camera.width_px, camera.height_px)
    search_px = cfg.tracking_gate_sigma * prior_sigma_rad / rho + base
    star, px, py = predict_catalog(prob.db, prior_matrix, camera, margin_px=search_px)
    if star.size < 2:
        return None
    n_bright = min(_N_BRIGHT, field.n)
    from scipy.spatial import cKDTree

    pred_tree = cKDTree(np.column_stack([px, py]))
    cx, cy = field.x_px[:n_bright], field.y_px[:n_bright]
    lists = pred_tree.query_ball_point(np.column_stack([cx, cy]), search_px)
    counts = np.fromiter((len(lst) for lst in lists), dtype=np.int64, count=n_bright)
    if counts.sum() < 2:
        return None
    cen = np.repeat(np.arange(n_bright), counts)
    pre = np.fromiter((p for lst in lists for p in lst), dtype=np.int64, count=int(counts.sum()))
    d = np.column_stack([cx[cen] - px[pre], cy[cen] - py[pre]])
    delta = base + prior_sigma_rad * cfg.tracking_gate_sigma * 0.5 * half_diag_px
    dd = np.hypot(d[:, None, 0] - d[None, :, 0], d[:, None, 1] - d[None, :, 1])
    close = dd <= delta
    votes = close.sum(axis=1)
    best = int(np.argmax(votes))
    members = np.flatnonzero(close[best])
    # One pair per centroid and per catalog star: keep the closest to the mode.
    mode = np.median(d[members], axis=0)
    err = np.hypot(*(d[members] - mode).T)
    members = members[np.argsort(err)]
    _, first_c = np.unique(cen[members], return_index=True)
    members = members[np.sort(first_c)]
    _, first_p = np.unique(pre[members], return_index=True)
    members = members[np.sort(first_p)]
    if members.size < 2:
        return None
    v = prob.vectors(camera)
    matrix = fast_wahba_matrix(v[cen[members]], prob.db.vectors[star[pre[members]]])
    # Second pass over all centroids with a radius for the remaining roll error
    # (the star list of the prior, with its margin, still covers the field).
    star2, px2, py2 = project_stars(prob.db, star, matrix, camera)
    p2, c2, _ = match_predictions(field, px2, py2, base + delta)
    if c2.size >= 3:
        matrix = fast_wahba_matrix(v[c2], prob.db.vectors[star2[p2]])
    # Any two candidate pairs define an attitude: the null hypothesis is a
    # chance alignment formed from two pairs, chosen among n_d^2 (union bound),
    # verified by all the other centroids.
    prob.n_hypotheses += int(d.shape[0]) ** 2
    used = np.unique(cen[members])[:2]
    # The prior's star list (with its margin) covers the field: no new cone query.
    verified = verify_hypothesis(prob, matrix, camera, used=used, radius_px=base, near=star)
    if verified is None:
        return None
    return finalize(prob, verified, stage=stage, mode="tracking")
