"""Lost-in-space identification by the triangle method (with a pyramid check).

Search order
------------
Triangles are formed from the ``n`` brightest centroids in Mortari's
pattern-shifting order (Mortari et al. 2004, "The Pyramid Star Identification
Technique"): for ``dj = 1..n-2``, ``dk = 1..n-dj-1``, ``i = 1..n-dj-dk`` the
triangle is ``(i, i+dj, i+dj+dk)``.  Consecutive triangles share few stars, so
a false star among the bright ones spoils only a few triangles before the
search moves past it.

Side matching and camera uncertainty
------------------------------------
With per-centroid position sigma ``s_i`` (px) and plate scale ``rho`` (rad/px),
a side ``theta_ij`` between two centroids is uncertain by
``d_ij = n_sigma * rho * sqrt(s_i^2 + s_j^2) + 2 rho e_model``.  A relative
focal-length uncertainty ``eps`` scales every angle by a common unknown factor
``k in [1/(1+eps), 1/(1-eps)]``, so a catalog pair can match side ``ij`` when its
separation lies in ``[theta_ij (1 - eps) - d_ij, theta_ij (1 + eps) + d_ij]``
(k-vector range search).  The three sides of one triangle must, however, share
the same ``k``: each catalog side gives ``k_ij = theta_cat / theta_ij`` and the
join keeps only triangles whose ``k`` agree within
``d_ij/theta_ij + d_ik/theta_ik + nu``, where
``nu = eps * (2/3) tan^2(h) * 1.5 + e_pp / f_px * tan(h)`` covers the departure
of a gnomonic projection from a uniform scale (``h`` the half diagonal,
``e_pp`` the principal-point uncertainty).  The ratios of the sides (the
triangle's shape) are thus matched tightly while its size is free: that is
what lets an uncalibrated camera (focal length off by up to ~10 %) be
identified.  A mirror-image triangle is rejected by the sign of the triple
product.

Disambiguation and acceptance
-----------------------------
Each catalog triangle gives an attitude (SVD Wahba on the three pairs, camera
rescaled by the triangle's ``k``).  A pyramid check then asks a fourth bright
centroid to sit on a catalog star whose distances to the three triangle stars
match; survivors are verified by projecting every database star in the field
and counting those that land on other centroids.  The false-match
probability bound ``P <= H * P(X >= m | n, p)`` (see
:mod:`startrack.identify.matching`) must fall below the configured limit.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

from startrack.identify.matching import half_diagonal_rad
from startrack.identify.result import Identification
from startrack.identify.solution import Problem, Stage, finalize, verify_hypothesis

__all__ = ["lost_in_space", "pattern_shifting_triangles"]


# A calibrated-stage solution matching fewer than this fraction of the stars
# it predicts (or of the centroids, if fewer) is held back for the wide stage.
_MIN_MATCH_FRACTION = 0.3


def pattern_shifting_triangles(n: int) -> Iterator[tuple[int, int, int]]:
    """All ``C(n, 3)`` index triangles in Mortari's pattern-shifting order."""
    for dj in range(1, n - 1):
        for dk in range(1, n - dj):
            for i in range(0, n - dj - dk):
                yield i, i + dj, i + dj + dk


def _angles(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Pairwise angles (rad) of unit vectors (n, 3), accurate at small angles."""
    dots = np.clip(v @ v.T, -1.0, 1.0)
    return np.arccos(dots)


def _directed(pairs: NDArray[np.int32], angle: NDArray, theta_obs: float):
    a = np.concatenate([pairs[:, 0], pairs[:, 1]]).astype(np.int64)
    b = np.concatenate([pairs[:, 1], pairs[:, 0]]).astype(np.int64)
    k = np.concatenate([angle, angle]).astype(np.float64) / theta_obs
    return a, b, k


def _k_window(eps: float) -> tuple[float, float]:
    """Scale range mapped into [0.25, 0.75] of a join key (covers 1 +- (eps + 0.5))."""
    return 1.0 - eps - 0.5, 2.0 * eps + 1.0


def _side_range(cache: dict, db, theta, tol, eps: float, a: int, b: int) -> tuple[int, int]:
    """k-vector index range of catalog pairs that may match image side (a, b), cached."""
    key = (min(a, b), max(a, b))
    hit = cache.get(key)
    if hit is None:
        t, d = theta[a, b], tol[a, b]
        hit = db.range_indices(t * (1.0 - eps) - d, t * (1.0 + eps) + d)
        cache[key] = hit
    return hit


def _directed_side(cache: dict, db, theta, tol, eps: float, c: int, o: int):
    """Directed candidate pairs (star at c, star at o, scale) and their sorted join keys."""
    key = ("dir", c, o)
    hit = cache.get(key)
    if hit is None:
        start, stop = _side_range(cache, db, theta, tol, eps, c, o)
        a, b, k = _directed(db.pair_star[start:stop], db.pair_angle_rad[start:stop], theta[c, o])
        k_lo, k_span = _k_window(eps)
        key2 = a + 0.25 + 0.5 * (k - k_lo) / k_span
        order = np.argsort(key2, kind="stable")
        hit = (a, b, k, (order, key2[order]))
        cache[key] = hit
    return hit


def _match_triangle(
    cache: dict,
    prob: Problem,
    v: NDArray[np.float64],
    theta: NDArray[np.float64],
    tol: NDArray[np.float64],
    tri: tuple[int, int, int],
    stage: Stage,
    nu: float,
) -> tuple[NDArray[np.int64], NDArray[np.float64], tuple[int, int, int]] | None:
    """Catalog triangles matching the image triangle ``tri``.

    Returns (stars (K, 3) in the order of the returned vertex triple, scale k
    per candidate, vertex triple) or None.
    """
    db = prob.db
    eps = stage.focal_uncertainty
    i, j, k = tri
    counts = {}
    for a, b in ((i, j), (i, k), (j, k)):
        start, stop = _side_range(cache, db, theta, tol, eps, a, b)
        if stop == start:
            return None
        counts[(a, b)] = stop - start
    # Centre the join on the vertex opposite the most populated side.
    worst = max(counts, key=counts.get)
    c = ({i, j, k} - set(worst)).pop()
    p, q = worst
    a1, b1, k1, _ = _directed_side(cache, db, theta, tol, eps, c, p)
    _, c2, k2, (order, key2s) = _directed_side(cache, db, theta, tol, eps, c, q)
    tol_k = tol[c, p] / theta[c, p] + tol[c, q] / theta[c, q] + nu
    # Join on the shared catalog star with a scale window: the float key
    # star + frac(k) sorts by star, then by scale, so one searchsorted finds
    # every partner with the same star and a compatible scale.
    k_lo, k_span = _k_window(eps)
    lo = np.searchsorted(key2s, a1 + 0.25 + 0.5 * (k1 - tol_k - k_lo) / k_span, side="left")
    hi = np.searchsorted(key2s, a1 + 0.25 + 0.5 * (k1 + tol_k - k_lo) / k_span, side="right")
    cnt = hi - lo
    total = int(cnt.sum())
    if total == 0:
        return None
    rep = np.repeat(np.arange(a1.size), cnt)
    offs = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    idx2 = order[lo[rep] + offs]
    sa, sb, sc = a1[rep], b1[rep], c2[idx2]
    ka, kb = k1[rep], k2[idx2]
    ok = sb != sc
    sa, sb, sc, ka, kb = sa[ok], sb[ok], sc[ok], ka[ok], kb[ok]
    if sa.size == 0:
        return None
    vec = db.vectors
    vb, vc = vec[sb], vec[sc]
    theta_bc = np.arccos(np.clip(np.einsum("ij,ij->i", vb, vc), -1.0, 1.0))
    kc = theta_bc / theta[p, q]
    tol_c = tol[p, q] / theta[p, q]
    ok = (np.abs(kc - ka) <= tol_c + tol[c, p] / theta[c, p] + nu) & (
        np.abs(kc - kb) <= tol_c + tol[c, q] / theta[c, q] + nu
    )
    ok &= np.abs(kc - 1.0) <= eps + tol_c
    if not np.any(ok):
        return None
    sa, sb, sc, ka, kb, kc = sa[ok], sb[ok], sc[ok], ka[ok], kb[ok], kc[ok]
    # Handedness: a rotation keeps the sign of the triple product.
    t_obs = float(np.dot(np.cross(v[c], v[p]), v[q]))
    t_noise = 3.0 * max(tol[c, p], tol[c, q], tol[p, q]) * max(theta[c, p], theta[c, q])
    if abs(t_obs) > t_noise:
        t_cat = np.einsum("ij,ij->i", np.cross(vec[sa], vec[sb]), vec[sc])
        ok = np.sign(t_cat) == np.sign(t_obs)
        if not np.any(ok):
            return None
        sa, sb, sc, ka, kb, kc = sa[ok], sb[ok], sc[ok], ka[ok], kb[ok], kc[ok]
    kmean = (ka + kb + kc) / 3.0
    spread = np.maximum(np.abs(ka - kb), np.maximum(np.abs(ka - kc), np.abs(kb - kc)))
    best = np.argsort(spread, kind="stable")[: prob.config.max_candidates_per_triangle]
    stars = np.column_stack([sa[best], sb[best], sc[best]])
    return stars, kmean[best], (c, p, q)


def _batch_wahba(b: NDArray, r: NDArray) -> NDArray:
    """SVD Wahba for a stack: ``b, r`` of shape (K, 3, 3) -> matrices (K, 3, 3)."""
    bm = np.einsum("kni,knj->kij", b, r)
    u, _, vt = np.linalg.svd(bm)
    d = np.linalg.det(u) * np.linalg.det(vt)
    u[:, :, 2] *= d[:, None]
    return u @ vt


def _pyramid_hits(
    prob: Problem,
    v: NDArray,
    stars: NDArray[np.int64],
    scales: NDArray,
    verts: tuple[int, int, int],
    fit_focal: bool,
    tol_rad: float,
) -> tuple[NDArray[np.int64], NDArray]:
    """Per candidate: how many other bright centroids land on a catalog star (pyramid).

    Every candidate triangle gives an attitude (batched SVD); the other pattern
    centroids are rotated to ICRS and looked up in the star tree.  A true
    triangle puts most of them within ``tol_rad`` of a catalog star; a chance
    triangle almost none.  Returns (hits, matrices).
    """
    n = v.shape[0]
    k = stars.shape[0]
    if fit_focal:
        # Rescale the tangent-plane coordinates by each candidate's scale.
        vk = v[None, :, :] * np.stack([scales, scales, np.ones_like(scales)], -1)[:, None, :]
        vk /= np.linalg.norm(vk, axis=2, keepdims=True)
    else:
        vk = np.broadcast_to(v, (k, n, 3))
    tri = list(verts)
    mats = _batch_wahba(vk[:, tri, :], prob.db.vectors[stars])
    others = [r for r in range(n) if r not in verts]
    if not others:
        return np.ones(k, dtype=np.int64), mats
    icrs = np.einsum("kni,kij->knj", vk[:, others, :], mats)  # row vectors: b @ M = M^T b
    chord = 2.0 * math.sin(tol_rad / 2.0)
    dist, _ = prob.db.tree.query(icrs.reshape(-1, 3), k=1, distance_upper_bound=chord)
    hits = np.isfinite(dist).reshape(k, len(others)).sum(axis=1)
    return hits, mats


def theta_min_tri(theta: NDArray, idx: NDArray) -> float:
    """Shortest side (rad) of the triangle ``idx``."""
    a, b, c = (int(t) for t in idx)
    return float(min(theta[a, b], theta[a, c], theta[b, c]))


def lost_in_space(
    prob: Problem, stage: Stage, *, start: int = 0, stop: int | None = None
) -> Identification | None:
    """Triangle search over the brightest centroids; the accepted result or None.

    Only triangles ``start:stop`` of the pattern-shifting order are tried, so
    that stages can be interleaved.

    Returns None when no hypothesis passed verification (``prob.n_hypotheses``
    counts the catalog triangles examined).
    """
    cfg = prob.config
    camera = prob.camera
    n_pattern = min(cfg.n_pattern_stars, prob.field.n)
    v = prob.vectors(camera)[:n_pattern]
    theta = _angles(v)
    rho = prob.rad_per_px
    sig = prob.field.sigma_px[:n_pattern]
    tol = cfg.n_sigma * rho * np.sqrt(sig[:, None] ** 2 + sig[None, :] ** 2)
    tol = tol + 2.0 * rho * stage.model_error_px
    half_diag = half_diagonal_rad(camera)
    f_px = camera.f_mm / camera.pitch_mm
    diag_px = math.hypot(camera.width_px, camera.height_px)
    nu = stage.focal_uncertainty * (2.0 / 3.0) * math.tan(half_diag) ** 2 * 1.5
    nu += stage.principal_point_px / f_px * math.tan(half_diag)
    # Sides below ~4 noise widths carry no shape information.
    min_side = 4.0 * float(np.max(tol)) if tol.size else 0.0
    theta_max = float(np.max(theta)) if theta.size else 0.0
    # Without a fitted scale the focal uncertainty remains in every angle.
    scale_slack = 0.0 if stage.fit_focal else stage.focal_uncertainty
    base_radius = cfg.n_sigma * float(np.max(sig)) * math.sqrt(2.0) + stage.model_error_px + 1.0
    base_radius += stage.focal_uncertainty * 0.5 * diag_px if not stage.fit_focal else 0.0
    cache: dict = {}  # per image side: k-vector range, directed pairs, join keys
    for tri in itertools.islice(pattern_shifting_triangles(n_pattern), start, stop):
        if prob.n_hypotheses >= cfg.max_hypotheses or (
            time.perf_counter() - prob.t0 > cfg.max_time_s
        ):
            return None
        i, j, k = tri
        if min(theta[i, j], theta[i, k], theta[j, k]) < min_side:
            continue
        if max(theta[i, j], theta[i, k], theta[j, k]) * (1 - stage.focal_uncertainty) > (
            prob.db.max_separation_rad
        ):
            continue
        found = _match_triangle(cache, prob, v, theta, tol, tri, stage, nu)
        if found is None:
            continue
        stars, scales, verts = found
        obs_idx = np.asarray(verts, dtype=np.int64)
        prob.n_hypotheses += int(stars.shape[0])
        tol_4 = float(np.max(tol)) * 1.5 + (nu + scale_slack) * theta_max
        hits, mats = _pyramid_hits(prob, v, stars, scales, verts, stage.fit_focal, tol_4)
        # Wide scale windows admit many chance triangles: ask for two pyramid stars.
        need = 0 if n_pattern <= 3 else (2 if stage.fit_focal and n_pattern >= 7 else 1)
        order = np.argsort(-hits, kind="stable")[: cfg.max_verifications_per_triangle]
        for c in order:
            if hits[c] < need:
                break
            scale = float(scales[c])
            cam = camera
            if stage.fit_focal and abs(scale - 1.0) > 1e-9:
                cam = camera.replace(f_mm=camera.f_mm / scale)
            radius = base_radius
            if stage.fit_focal:
                # A 3-star scale is uncertain by ~ tol/theta + nu; that error
                # grows with distance from the triangle across the field.
                rel = float(np.max(tol[obs_idx][:, obs_idx])) / max(
                    theta_min_tri(theta, obs_idx), 1e-9
                )
                radius += (rel + nu) * 0.5 * diag_px
            verified = verify_hypothesis(prob, mats[c], cam, used=obs_idx, radius_px=radius)
            if verified is None:
                continue
            result = finalize(prob, verified, stage=stage, mode="lost_in_space")
            if (
                not stage.fit_focal
                and result.identified
                and result.n_matches
                < (_MIN_MATCH_FRACTION * min(prob.field.n, result.n_predicted))
            ):
                # Few of the expected stars agree: typical of a wrong plate
                # scale matching near the triangle only.  Keep it as a last
                # resort and let the plate-scale (wide) stage look.
                if prob.weak is None or result.n_matches > prob.weak.n_matches:
                    prob.weak = result
                continue
            return result
    return None
