"""Lost-in-space identification by the triangle method (with a pyramid check), compiled.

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
``k``, so a catalog pair can match side ``ij`` when its separation lies in
``[theta_ij (1 - eps) - d_ij, theta_ij (1 + eps) + d_ij]`` (k-vector range
search).  The three sides of one triangle must share the same ``k``: each
catalog side gives ``k_ij = theta_cat / theta_ij`` and the join on the shared
vertex keeps only triangles whose ``k`` agree within
``d_ij/theta_ij + d_ik/theta_ik + nu``, where
``nu = eps * (2/3) tan^2(h) * 1.5 + e_pp / f_px * tan(h)`` covers the departure
of a gnomonic projection from a uniform scale (``h`` the half diagonal,
``e_pp`` the principal-point uncertainty).  A mirror-image triangle is
rejected by the sign of the triple product.  (A plate scale known to a few
percent only is searched by the scale-free pattern hash of
:mod:`startrack.identify.patterns` instead: wide side windows make this join
costly.)

Disambiguation and acceptance
-----------------------------
Each catalog triangle gives an attitude (Wahba on the three pairs, camera
rescaled by the triangle's ``k``).  A pyramid check then asks the other bright
centroids to sit on catalog stars; survivors are verified
(:func:`startrack.identify.verify.verify_kernel`) and refined.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numba import njit

from startrack.identify.database import kvector_range
from startrack.identify.numerics import angle_between, stable_argsort, triad_matrix, wahba_matrix
from startrack.identify.skygrid import cone_query
from startrack.identify.verify import (
    cam_vectors,
    no_hypothesis,
    record_rejection,
    verify_kernel,
    with_grid,
)

__all__ = ["pattern_shifting_triangles", "triangle_order", "triangle_search"]


def pattern_shifting_triangles(n: int):
    """All ``C(n, 3)`` index triangles in Mortari's pattern-shifting order."""
    for dj in range(1, n - 1):
        for dk in range(1, n - dj):
            for i in range(0, n - dj - dk):
                yield i, i + dj, i + dj + dk


@lru_cache(maxsize=16)
def triangle_order(n: int) -> np.ndarray:
    """:func:`pattern_shifting_triangles` as an (C(n, 3), 3) int64 array (read-only)."""
    arr = np.array(list(pattern_shifting_triangles(n)), dtype=np.int64).reshape(-1, 3)
    arr.setflags(write=False)
    return arr


@njit(cache=True, nogil=True)
def _side_ranges(pairs, theta, tol, eps):
    """k-vector index range [start, stop) of catalog pairs for every image side."""
    _, pair_angle, kvec, kv = pairs
    n = theta.shape[0]
    lo = np.zeros((n, n), dtype=np.int64)
    hi = np.zeros((n, n), dtype=np.int64)
    for a in range(n):
        for b in range(a + 1, n):
            t, d = theta[a, b], tol[a, b]
            s, e = kvector_range(
                kvec, pair_angle, kv[0], kv[1], t * (1.0 - eps) - d, t * (1.0 + eps) + d
            )
            lo[a, b] = lo[b, a] = s
            hi[a, b] = hi[b, a] = e
    return lo, hi


@njit(cache=True, nogil=True)
def _join(pair_star, pair_angle, vectors, head, partner, kval, nxt, s1, e1, lims, check_hand,
          out_s, out_k, out_spread):  # fmt: skip
    """Join side (c, p)'s pairs with the linked side (c, q) on the star at c; the count.

    The first ``len(out_s)`` candidates are written (the caller joins again
    with larger arrays when the count exceeds them).
    """
    theta_cp, theta_pq, tol_k, tol_pq, tol_cp, tol_cq, nu, eps, t_obs = (
        lims[0], lims[1], lims[2], lims[3], lims[4], lims[5], lims[6], lims[7], lims[8]
    )  # fmt: skip
    cap = out_s.shape[0]
    # The third side must lie within theta_pq (1 +- (eps + tol_pq)): a dot-product
    # window rejects most chance pairs before the angle is computed.
    dot_hi = math.cos(max(0.0, theta_pq * (1.0 - eps - tol_pq))) + 1e-12
    dot_lo = math.cos(min(math.pi, theta_pq * (1.0 + eps + tol_pq))) - 1e-12
    cnt = 0
    for t in range(e1 - s1):
        a0 = pair_star[s1 + t, 0]
        a1 = pair_star[s1 + t, 1]
        k1 = pair_angle[s1 + t] / theta_cp
        for d in range(2):
            sa = a0 if d == 0 else a1
            sb = a1 if d == 0 else a0
            e = head[sa]
            while e >= 0:
                sc = partner[e]
                k2 = kval[e]
                e = nxt[e]
                if sc == sb or abs(k1 - k2) > tol_k:
                    continue
                dot = (
                    vectors[sb, 0] * vectors[sc, 0]
                    + vectors[sb, 1] * vectors[sc, 1]
                    + vectors[sb, 2] * vectors[sc, 2]
                )
                if dot > dot_hi or dot < dot_lo:
                    continue
                tbc = angle_between(
                    vectors[sb, 0], vectors[sb, 1], vectors[sb, 2],
                    vectors[sc, 0], vectors[sc, 1], vectors[sc, 2],
                )  # fmt: skip
                kc = tbc / theta_pq
                if abs(kc - k1) > tol_pq + tol_cp + nu or abs(kc - k2) > tol_pq + tol_cq + nu:
                    continue
                if abs(kc - 1.0) > eps + tol_pq:
                    continue
                if check_hand:
                    t_cat = (
                        (vectors[sa, 1] * vectors[sb, 2] - vectors[sa, 2] * vectors[sb, 1])
                        * vectors[sc, 0]
                        + (vectors[sa, 2] * vectors[sb, 0] - vectors[sa, 0] * vectors[sb, 2])
                        * vectors[sc, 1]
                        + (vectors[sa, 0] * vectors[sb, 1] - vectors[sa, 1] * vectors[sb, 0])
                        * vectors[sc, 2]
                    )
                    if (t_cat > 0.0) != (t_obs > 0.0):
                        continue
                if cnt < cap:
                    out_s[cnt, 0] = sa
                    out_s[cnt, 1] = sb
                    out_s[cnt, 2] = sc
                    out_k[cnt] = (k1 + k2 + kc) / 3.0
                    out_spread[cnt] = max(abs(k1 - k2), max(abs(k1 - kc), abs(k2 - kc)))
                cnt += 1
    return cnt


@njit(cache=True, nogil=True)
def _match_triangle(pairs, vectors, v, theta, tol, lo, hi, i, j, l, eps, nu, head, bufs, max_cand):
    """Catalog triangles matching image triangle (i, j, l): (stars (K, 3), k (K,), verts (3,))."""
    pair_star = pairs[0]
    pair_angle = pairs[1]
    # Centre the join on the vertex opposite the most populated side.
    n_ij = hi[i, j] - lo[i, j]
    n_il = hi[i, l] - lo[i, l]
    n_jl = hi[j, l] - lo[j, l]
    verts = np.empty(3, dtype=np.int64)
    empty = (np.zeros((0, 3), dtype=np.int64), np.zeros(0), verts)
    if n_ij == 0 or n_il == 0 or n_jl == 0:
        return empty
    if n_ij >= n_il and n_ij >= n_jl:
        c, p, q = l, i, j
    elif n_il >= n_jl:
        c, p, q = j, i, l
    else:
        c, p, q = i, j, l
    verts[0], verts[1], verts[2] = c, p, q
    # Directed pairs of side (c, q) linked by their star at c.
    s2, e2 = lo[c, q], hi[c, q]
    m2 = 2 * (e2 - s2)
    nxt = np.empty(m2, dtype=np.int64)
    partner = np.empty(m2, dtype=np.int64)
    kval = np.empty(m2)
    at = np.empty(m2, dtype=np.int64)
    for t in range(e2 - s2):
        a0 = pair_star[s2 + t, 0]
        a1 = pair_star[s2 + t, 1]
        kk = pair_angle[s2 + t] / theta[c, q]
        for d in range(2):
            e = 2 * t + d
            s_at = a0 if d == 0 else a1
            s_ot = a1 if d == 0 else a0
            at[e] = s_at
            partner[e] = s_ot
            kval[e] = kk
            nxt[e] = head[s_at]
            head[s_at] = e
    tol_cp = tol[c, p] / theta[c, p]
    tol_cq = tol[c, q] / theta[c, q]
    tol_pq = tol[p, q] / theta[p, q]
    tol_k = tol_cp + tol_cq + nu
    t_obs = (
        (v[c, 1] * v[p, 2] - v[c, 2] * v[p, 1]) * v[q, 0]
        + (v[c, 2] * v[p, 0] - v[c, 0] * v[p, 2]) * v[q, 1]
        + (v[c, 0] * v[p, 1] - v[c, 1] * v[p, 0]) * v[q, 2]
    )
    t_noise = 3.0 * max(tol[c, p], tol[c, q], tol[p, q]) * max(theta[c, p], theta[c, q])
    check_hand = abs(t_obs) > t_noise
    s1, e1 = lo[c, p], hi[c, p]
    # Into the caller's buffers; joined again into larger ones if they overflow
    # (arrays that grow inside the loop are slow in numba).
    lims = np.array([theta[c, p], theta[p, q], tol_k, tol_pq, tol_cp, tol_cq, nu, eps, t_obs])
    out_s, out_k, out_spread = bufs
    cnt = _join(pair_star, pair_angle, vectors, head, partner, kval, nxt, s1, e1, lims,
                check_hand, out_s, out_k, out_spread)  # fmt: skip
    if cnt > out_s.shape[0]:
        out_s = np.empty((cnt, 3), dtype=np.int64)
        out_k = np.empty(cnt)
        out_spread = np.empty(cnt)
        _join(pair_star, pair_angle, vectors, head, partner, kval, nxt, s1, e1, lims,
              check_hand, out_s, out_k, out_spread)  # fmt: skip
    for e in range(m2):
        head[at[e]] = -1
    if cnt == 0:
        return empty
    order = stable_argsort(out_spread[:cnt])[:max_cand]
    n_out = order.shape[0]
    stars = np.empty((n_out, 3), dtype=np.int64)
    scales = np.empty(n_out)
    for t in range(n_out):
        o = order[t]
        stars[t, 0], stars[t, 1], stars[t, 2] = out_s[o, 0], out_s[o, 1], out_s[o, 2]
        scales[t] = out_k[o]
    return stars, scales, verts


@njit(cache=True, nogil=True)
def _pyramid_hits(cat, v, q, f_px, stars, scales, verts, n_pat, fit_focal, tol_rad):
    """Per candidate: other pattern centroids landing on a catalog star (TRIAD attitude)."""
    vectors, _, grid = cat
    k_n = stars.shape[0]
    hits = np.zeros(k_n, dtype=np.int64)
    buf = np.empty(4, dtype=np.int64)
    b = np.empty((3, 3))
    r = np.empty((3, 3))
    vk = v
    for c in range(k_n):
        if fit_focal:
            vk = cam_vectors(q, np.arange(n_pat), scales[c], f_px)
        for t in range(3):
            for d in range(3):
                b[t, d] = vk[verts[t], d]
                r[t, d] = vectors[stars[c, t], d]
        m = triad_matrix(b, r)
        h = 0
        for o in range(n_pat):
            if o == verts[0] or o == verts[1] or o == verts[2]:
                continue
            # Rotate to ICRS: M^T b.
            x0 = m[0, 0] * vk[o, 0] + m[1, 0] * vk[o, 1] + m[2, 0] * vk[o, 2]
            x1 = m[0, 1] * vk[o, 0] + m[1, 1] * vk[o, 1] + m[2, 1] * vk[o, 2]
            x2 = m[0, 2] * vk[o, 0] + m[1, 2] * vk[o, 1] + m[2, 2] * vk[o, 2]
            if cone_query(grid, vectors, x0, x1, x2, tol_rad, buf) > 0:
                h += 1
        hits[c] = h
    return hits


@njit(cache=True, nogil=True)
def triangle_search(
    pairs, cat, image, n_pat, tri_order, start, stop, skip, stage, cfg, state, mag_cut
):
    """Triangles ``start:stop`` of the pattern-shifting order; the first accepted result.

    Parameters
    ----------
    pairs : tuple
        ``(pair_star (P, 2) int32, pair_angle_rad (P,) float32, kvector, [slope, intercept])``.
    cat, image : tuple
        Catalog and image contexts (see :func:`startrack.identify.verify.finalize_kernel`).
    n_pat : int
        Pattern (brightest) centroids.
    stage : ndarray
        ``[focal_uncertainty, principal_point_px, model_error_px, fit_focal]``.
    cfg : ndarray
        ``[n_sigma, max_candidates, max_verifications, max_hypotheses, min_verified,
        max_fmp, final_gate_sigma, mag_tolerance_mag]``.
    state : ndarray
        ``[n_hypotheses, best_rejected_matches, best_rejected_fmp, weak_matches]``, updated.

    skip : int
        Candidates of triangle ``start`` already verified (to resume after one).

    Returns
    -------
    tuple
        ``(code, hypothesis, triangle, candidate)``: code 1 a hypothesis passed
        verification (``hypothesis`` as :func:`startrack.identify.verify.no_hypothesis`;
        resume with ``start=triangle, skip=candidate + 1``), 0 none in the
        range, 2 the work bound was reached.
    """
    img = with_grid(image)
    vectors = cat[0]
    q, sigma = img[0], img[1]
    geom = img[5]
    f_px, t_max, width, height = geom[0], geom[1], geom[2], geom[3]
    eps, pp_px, model_error, fit_focal = stage[0], stage[1], stage[2], stage[3] > 0.5
    n_sigma, max_cand, max_verif, max_hyp = cfg[0], int(cfg[1]), int(cfg[2]), cfg[3]
    min_verified, max_fmp = cfg[4], cfg[5]
    rho = 1.0 / f_px
    v = cam_vectors(q, np.arange(n_pat), 1.0, f_px)
    theta = np.zeros((n_pat, n_pat))
    tol = np.zeros((n_pat, n_pat))
    tol_max = 0.0
    theta_max = 0.0
    sig_max = 0.0
    for a in range(n_pat):
        sig_max = max(sig_max, sigma[a])
        for b in range(n_pat):
            if a != b:
                theta[a, b] = angle_between(v[a, 0], v[a, 1], v[a, 2], v[b, 0], v[b, 1], v[b, 2])
                tol[a, b] = (
                    n_sigma * rho * math.sqrt(sigma[a] ** 2 + sigma[b] ** 2)
                    + 2.0 * rho * model_error
                )
                tol_max = max(tol_max, tol[a, b])
                theta_max = max(theta_max, theta[a, b])
    half = math.atan(t_max)
    diag_px = math.hypot(width, height)
    nu = eps * (2.0 / 3.0) * math.tan(half) ** 2 * 1.5 + pp_px / f_px * math.tan(half)
    min_side = 4.0 * tol_max
    scale_slack = 0.0 if fit_focal else eps
    base_radius = n_sigma * sig_max * math.sqrt(2.0) + model_error + 1.0
    if not fit_focal:
        base_radius += eps * 0.5 * diag_px
    lo, hi = _side_ranges(pairs, theta, tol, eps)
    head = np.full(vectors.shape[0], -1, dtype=np.int64)
    bufs = (np.empty((4096, 3), dtype=np.int64), np.empty(4096), np.empty(4096))
    used = np.zeros(q.shape[0], dtype=np.bool_)
    need = 0 if n_pat <= 3 else (2 if fit_focal and n_pat >= 7 else 1)
    tol_4 = tol_max * 1.5 + (nu + scale_slack) * theta_max
    stop = min(stop, tri_order.shape[0])
    for ti in range(start, stop):
        if state[0] >= max_hyp:
            return 2, no_hypothesis(), ti, 0
        i, j, l = tri_order[ti, 0], tri_order[ti, 1], tri_order[ti, 2]
        if min(theta[i, j], theta[i, l], theta[j, l]) < min_side:
            continue
        if max(theta[i, j], theta[i, l], theta[j, l]) * (1.0 - eps) > pairs[3][2]:
            continue
        stars, scales, verts = _match_triangle(
            pairs, vectors, v, theta, tol, lo, hi, i, j, l, eps, nu, head, bufs, max_cand
        )
        if stars.shape[0] == 0:
            continue
        first = skip if ti == start else 0
        if first == 0:
            state[0] += stars.shape[0]
        hits = _pyramid_hits(cat, v, q, f_px, stars, scales, verts, n_pat, fit_focal, tol_4)
        neg = np.empty(hits.shape[0])
        for t in range(hits.shape[0]):
            neg[t] = -float(hits[t])
        order = stable_argsort(neg)[:max_verif]
        rel = max(tol[verts[0], verts[1]], tol[verts[0], verts[2]], tol[verts[1], verts[2]]) / max(
            min(theta[verts[0], verts[1]], theta[verts[0], verts[2]], theta[verts[1], verts[2]]),
            1e-9,
        )
        for rank in range(first, order.shape[0]):
            c = order[rank]
            if hits[c] < need:
                break
            kk = scales[c] if fit_focal else 1.0
            radius = base_radius
            if fit_focal:
                # A 3-star scale is uncertain by ~ tol/theta + nu across the field.
                radius += (rel + nu) * 0.5 * diag_px
            used[:] = False
            used[verts[0]] = used[verts[1]] = used[verts[2]] = True
            vk = cam_vectors(q, verts, kk, f_px)
            r3 = np.empty((3, 3))
            for t in range(3):
                for d in range(3):
                    r3[t, d] = vectors[stars[c, t], d]
            m = wahba_matrix(vk, r3, np.zeros(0))
            matched, fmp, p_star, p_cen = verify_kernel(
                cat, img, m, kk, used, radius, state[0], mag_cut
            )
            if record_rejection(state, matched, fmp, min_verified, max_fmp):
                continue
            return 1, (m, kk, radius, p_star, p_cen, fmp), ti, rank
    return 0, no_hypothesis(), stop, 0
