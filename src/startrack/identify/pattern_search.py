"""Lost-in-space search with an unknown plate scale: 4-star pattern hash, compiled.

Image patterns are 4-subsets of the brightest centroids in breadth-first
brightness order (every subset of the brightest 4, then of the brightest 5 with
the 5th in it, ...).  Edge ratios depend weakly on the plate scale assumed to
turn pixels into angles: a relative scale error ``e`` changes them by about
``0.5 t^2 e`` (``t`` the tangent of the field's half diagonal), so the scale
range ``[k_lo, k_hi]`` is walked in steps whose half-width keeps that term
below :data:`RATIO_BUDGET`, and each step's ratios are looked up with a
tolerance of the centroid noise plus that term.  A catalog pattern whose
ratios agree gives the scale ``k = L_cat / L_img`` (largest edges), the star
correspondence (the permutation of the four stars that best matches all six
edges, with the handedness of the triple product), and an attitude (Wahba on
the four pairs); it is then verified against every centroid and refined with
the focal length fitted (:mod:`startrack.identify.verify`).
"""

from __future__ import annotations

import itertools
import math
from functools import lru_cache

import numpy as np
from numba import njit

from startrack.identify.database import STARS_PER_FIELD
from startrack.identify.numerics import angle_between, sort_small, wahba_matrix
from startrack.identify.patterns import pattern_edges, pattern_hash
from startrack.identify.verify import (
    cam_vectors,
    no_hypothesis,
    record_rejection,
    verify_kernel,
    with_grid,
)

__all__ = ["RATIO_BUDGET", "pattern_order", "pattern_search", "scale_steps"]

#: Largest edge-ratio change allowed from the plate-scale step of the search.
RATIO_BUDGET = 5e-4

# Bin combinations probed per lookup at most (else the pattern is skipped):
# three bins per ratio.
_MAX_PROBES = 243
_MAX_FOUND = 256
_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


@lru_cache(maxsize=16)
def pattern_order(n: int) -> np.ndarray:
    """4-subsets of ``range(n)`` in breadth-first brightness order, (C(n, 4), 4) int64."""
    combos = sorted(itertools.combinations(range(n), 4), key=lambda c: c[::-1])
    arr = np.array(combos, dtype=np.int64).reshape(-1, 4)
    arr.setflags(write=False)
    return arr


def scale_steps(k_lo: float, k_hi: float, t_max: float) -> np.ndarray:
    """Plate-scale factors ``(k, half_width)`` covering ``[k_lo, k_hi]``, nearest 1 first.

    ``t_max`` is the tangent of the half diagonal at ``k = 1``; a step at
    ``k`` spans ``k (1 +- e)`` with ``0.5 (k t_max)^2 e = RATIO_BUDGET``.
    """
    steps = []
    k = k_lo
    while True:
        e = min(0.5, RATIO_BUDGET / (0.5 * (k * t_max) ** 2 + 1e-12))
        centre = k * (1.0 + e)
        steps.append((centre, e))
        k = centre * (1.0 + e)
        if k >= k_hi:
            break
    arr = np.array(steps)
    order = np.argsort(np.abs(np.log(arr[:, 0])), kind="stable")
    return np.ascontiguousarray(arr[order])


@njit(cache=True, nogil=True)
def _edges_of(b, i0, i1, i2, i3, out):
    idx = (i0, i1, i2, i3)
    for t in range(6):
        a = idx[_PAIRS[t][0]]
        c = idx[_PAIRS[t][1]]
        out[t] = angle_between(b[a, 0], b[a, 1], b[a, 2], b[c, 0], b[c, 1], b[c, 2])


@njit(cache=True, nogil=True)
def _triple(v0, v1, v2):
    return (
        (v0[1] * v1[2] - v0[2] * v1[1]) * v2[0]
        + (v0[2] * v1[0] - v0[0] * v1[2]) * v2[1]
        + (v0[0] * v1[1] - v0[1] * v1[0]) * v2[2]
    )


@njit(cache=True, nogil=True)
def _best_permutation(e_img, e_cat_pair, scale, perms):
    """Permutation of catalog stars minimising the largest edge mismatch; (index, error)."""
    best = -1
    best_err = np.inf
    for p in range(perms.shape[0]):
        err = 0.0
        for t in range(6):
            a = perms[p, _PAIRS[t][0]]
            c = perms[p, _PAIRS[t][1]]
            lo = min(a, c)
            hi = max(a, c)
            # Edge index of the pair (lo, hi) in _PAIRS order.
            ei = lo * 3 - (lo * (lo - 1)) // 2 + (hi - lo - 1)
            d = abs(e_img[t] * scale - e_cat_pair[ei])
            if d > err:
                err = d
                if err >= best_err:
                    break
        if err < best_err:
            best_err = err
            best = p
    return best, best_err


@njit(cache=True, nogil=True)
def pattern_search(
    pat,
    cat,
    image,
    n_img,
    combos,
    start,
    resume,
    stop,
    steps,
    k_range,
    stage,
    cfg,
    state,
    mag_auto,
    mag_cut,
):
    """Image patterns ``start:stop`` against the hash; the first verified hypothesis.

    Parameters
    ----------
    pat : tuple
        ``(vectors, patterns, keys, table, [bin_width])``.
    cat, image : tuple
        Verification catalog and image contexts (:mod:`startrack.identify.verify`).
    combos : ndarray (C, 4)
        :func:`pattern_order` of ``n_img``.
    resume : (int, int)
        Scale step and candidate of pattern ``start`` to resume at ((0, 0): its start).
    steps : ndarray (S, 2)
        :func:`scale_steps`: plate-scale factors and half-widths.
    k_range : ndarray
        ``[k_lo, k_hi]``: accepted plate-scale factors.
    stage, cfg, state : ndarray
        As for :func:`startrack.identify.triangle.triangle_search`.
    mag_auto : bool
        Verify against the catalog stars expected for the found field
        (about 35 per field; the catalog is sorted brightest first), else
        those brighter than ``mag_cut``.

    Returns
    -------
    tuple
        ``(code, hypothesis, mag_cut used, resume)``: code 1 a hypothesis passed
        verification (resume the search at ``resume = (pattern, step,
        candidate + 1)``), 0 none, 2 the work bound was reached.
    """
    img = with_grid(image)
    p_vec, patterns, keys, table, pparams = pat
    bin_width = pparams[0]
    q, sigma = img[0], img[1]
    geom = img[5]
    f_px, t_max, width, height = geom[0], geom[1], geom[2], geom[3]
    pp_px, model_error = stage[1], stage[2]
    n_sigma, max_hyp, min_verified, max_fmp = cfg[0], cfg[3], cfg[4], cfg[5]
    n = q.shape[0]
    n_slots = table.shape[0]
    bits = 0
    while (1 << bits) < n_slots:
        bits += 1
    mask = n_slots - 1
    diag_px = math.hypot(width, height)
    sig_max = 0.0
    for i in range(n_img):
        sig_max = max(sig_max, sigma[i])
    base_radius = n_sigma * sig_max * math.sqrt(2.0) + model_error + 1.0
    perms = np.empty((24, 4), dtype=np.int64)
    pi = 0
    for a in range(4):
        for b in range(4):
            for c in range(4):
                for d in range(4):
                    if a != b and a != c and a != d and b != c and b != d and c != d:
                        perms[pi, 0], perms[pi, 1], perms[pi, 2], perms[pi, 3] = a, b, c, d
                        pi += 1
    cat_mag = cat[1]
    n_cat = cat_mag.shape[0]
    used = np.zeros(n, dtype=np.bool_)
    e_img = np.empty(6)
    e_cat = np.empty(6)
    e_sorted = np.empty(6)
    ratios = np.empty(5)
    b_lo = np.empty(5, dtype=np.int64)
    b_hi = np.empty(5, dtype=np.int64)
    bcur = np.empty(5, dtype=np.int64)
    # Candidates kept per lookup (beyond this, a pattern is too unspecific).
    found = np.empty(_MAX_FOUND, dtype=np.int64)
    n_found = 0
    box_of = -1
    empty = no_hypothesis()
    stop = min(stop, combos.shape[0])
    for ci in range(start, stop):
        i0, i1, i2, i3 = combos[ci, 0], combos[ci, 1], combos[ci, 2], combos[ci, 3]
        for si in range(resume[0] if ci == start else 0, steps.shape[0]):
            if state[0] >= max_hyp:
                return 2, empty, mag_cut, (ci, si, 0)
            k_h, e_half = steps[si, 0], steps[si, 1]
            b = cam_vectors(q, combos[ci], k_h, f_px)
            _edges_of(b, 0, 1, 2, 3, e_img)
            l_img = 0.0
            for t in range(6):
                e_sorted[t] = e_img[t]
                l_img = max(l_img, e_img[t])
            sort_small(e_sorted)
            if l_img <= 0.0:
                continue
            rho = k_h / f_px
            d_e = 0.0
            for t in range(6):
                ia = combos[ci, _PAIRS[t][0]]
                ib = combos[ci, _PAIRS[t][1]]
                d_e = max(d_e, n_sigma * rho * math.sqrt(sigma[ia] ** 2 + sigma[ib] ** 2))
            t_k = k_h * t_max
            # Ratio errors: centroid noise on the edges; a smooth camera-model
            # error (distortion) changes every edge by about the same fraction,
            # at most model_error over the half diagonal; the scale step; a
            # principal point off by pp_px.
            nu = e_half * 0.5 * t_k * t_k * 1.5 + pp_px / f_px * k_h * t_k
            nu += model_error / (0.5 * diag_px)
            tol_r = 2.0 * d_e / l_img + nu
            n_probe = 1
            same_box = si > 0 or ci != start
            for t in range(5):
                ratios[t] = e_sorted[t] / l_img
                lo_t = max(0, math.floor((ratios[t] - tol_r) / bin_width))
                hi_t = min(255, math.floor((ratios[t] + tol_r) / bin_width))
                same_box = same_box and lo_t == b_lo[t] and hi_t == b_hi[t]
                b_lo[t], b_hi[t] = lo_t, hi_t
                bcur[t] = lo_t
                n_probe *= hi_t - lo_t + 1
            if n_probe > _MAX_PROBES:
                # Too imprecise a pattern (small against the centroid noise).
                box_of = -1
                continue
            # Probe every bin combination within the tolerance (unless this
            # pattern's previous scale step probed the same bins).
            if same_box and box_of == ci:
                n_probe = 0
            else:
                n_found = 0
                box_of = ci
            while n_probe > 0:
                key = np.int64(0)
                for t in range(5):
                    key = key * np.int64(256) + np.int64(bcur[t])
                s = pattern_hash(key, bits)
                while table[s] >= 0:
                    pid = table[s]
                    if keys[pid] == key and n_found < found.shape[0]:
                        found[n_found] = pid
                        n_found += 1
                    s = (s + 1) & mask
                t = 4
                while t >= 0:
                    bcur[t] += 1
                    if bcur[t] <= b_hi[t]:
                        break
                    bcur[t] = b_lo[t]
                    t -= 1
                if t < 0:
                    n_probe = 0
            fi0 = resume[1] if (ci == start and si == resume[0]) else 0
            for fi in range(fi0, n_found):
                pid = found[fi]
                s0, s1, s2, s3 = (
                    patterns[pid, 0],
                    patterns[pid, 1],
                    patterns[pid, 2],
                    patterns[pid, 3],
                )
                pattern_edges(p_vec, s0, s1, s2, s3, e_sorted)
                l_cat = e_sorted[5]
                ok = True
                for t in range(5):
                    if abs(e_sorted[t] / l_cat - ratios[t]) > tol_r:
                        ok = False
                        break
                if not ok:
                    continue
                k_est = k_h * l_cat / l_img
                if (
                    abs(k_est / k_h - 1.0) > e_half + tol_r
                    or k_est < k_range[0]
                    or k_est > k_range[1]
                ):
                    continue
                # Correspondence: catalog edges in _PAIRS order of (s0, s1, s2, s3).
                _edges_of(p_vec, s0, s1, s2, s3, e_cat)
                sidx = (s0, s1, s2, s3)
                perm_i, perm_err = _best_permutation(e_img, e_cat, l_cat / l_img, perms)
                if perm_i < 0 or perm_err > tol_r * l_cat * 1.5:
                    continue
                r = np.empty((4, 3))
                for t in range(4):
                    st = sidx[perms[perm_i, t]]
                    r[t, 0], r[t, 1], r[t, 2] = p_vec[st, 0], p_vec[st, 1], p_vec[st, 2]
                bk = cam_vectors(q, combos[ci], k_est, f_px)
                t_img = _triple(bk[0], bk[1], bk[2])
                t_cat = _triple(r[0], r[1], r[2])
                if abs(t_img) > 3.0 * d_e * l_img and (t_img > 0.0) != (t_cat > 0.0):
                    continue
                m = wahba_matrix(bk, r, np.zeros(0))
                state[0] += 1.0
                cut = mag_cut
                if mag_auto:
                    # Stars expected in a field of this scale: ~35 per field.
                    fx = 2.0 * math.atan(0.5 * width * k_est / f_px)
                    fy = 2.0 * math.atan(0.5 * height * k_est / f_px)
                    omega = 4.0 * math.asin(math.sin(fx / 2.0) * math.sin(fy / 2.0))
                    rank = min(n_cat - 1, math.ceil(STARS_PER_FIELD * 4.0 * math.pi / omega))
                    cut = cat_mag[rank]
                radius = base_radius + (2.0 * d_e / l_img + nu) * 0.5 * diag_px
                used[:] = False
                used[i0] = used[i1] = used[i2] = used[i3] = True
                matched, fmp, p_star, p_cen = verify_kernel(
                    cat, img, m, k_est, used, radius, state[0], cut
                )
                if record_rejection(state, matched, fmp, min_verified, max_fmp):
                    continue
                return 1, (m, k_est, radius, p_star, p_cen, fmp), cut, (ci, si, fi + 1)
    return 0, empty, mag_cut, (stop, 0, 0)
