"""Tracking: identification from a prior attitude by direct matching, compiled.

The database stars around the prior boresight are projected with the prior
attitude.  An attitude error of ``delta`` shifts every star by nearly the same
image displacement (the cross-boresight part) plus a small rotation (the roll
part), so the displacement ``centroid - prediction`` of the true pairs
clusters while chance pairs scatter over a disc of radius
``g * sigma_prior / rho``.  The candidate pairs among the brightest centroids
within that radius vote: the displacement with most neighbours within
``n_sigma sqrt(2) s + sigma_prior * g * h_px / 2`` (noise plus the roll spread
over the half diagonal ``h_px``) wins, its pairs give an attitude (Wahba),
which is iterated once with all centroids and then verified (null: any two of
the ``n_d`` candidate pairs, ``H = n_d^2``) and refined like a lost-in-space
solution.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from startrack.identify.centroid_field import _clean_sort
from startrack.identify.numerics import stable_argsort, wahba_matrix
from startrack.identify.solution import _context_arrays
from startrack.identify.verify import (
    cam_vectors,
    empty_result,
    finalize_kernel,
    finalize_on,
    match_kernel,
    no_hypothesis,
    project_kernel,
    record_rejection,
    verify_kernel,
    with_grid,
)
from startrack.medians import median_of

__all__ = [
    "radec_roll_deg",
    "track_frame",
    "track_solve",
    "tracked_arrays",
    "tracking_catalog",
    "tracking_params",
]

_N_BRIGHT = 20
_EMPTY_V = np.zeros((0, 3))
_RAD_TO_ARCSEC = 180.0 / math.pi * 3600.0


@njit(cache=True, nogil=True)
def _track_on(cat, img, prior, prior_sigma_rad, stage, cfg, state, mag_cut):
    """A hypothesis from a prior ``R_cam_from_icrs``: ``(code, hypothesis)``, 1 verified.

    ``img`` is an image context with its grid (:func:`with_grid`); ``stage``,
    ``cfg`` and ``state`` as for
    :func:`startrack.identify.triangle.triangle_search`; ``cfg[8]`` is the
    tracking gate in prior sigmas.
    """
    vectors = cat[0]
    q = img[0]
    geom = img[5]
    f_px, width, height, med_sigma = geom[0], geom[2], geom[3], geom[4]
    model_error = stage[2]
    n_sigma, min_verified, max_fmp, gate = cfg[0], cfg[4], cfg[5], cfg[8]
    n = q.shape[0]
    empty = no_hypothesis()
    base = n_sigma * med_sigma * math.sqrt(2.0) + model_error + 1.0
    half_diag_px = 0.5 * math.hypot(width, height)
    search_px = gate * prior_sigma_rad * f_px + base
    star, u = project_kernel(cat, prior, 1.0, img, search_px, mag_cut)
    if star.shape[0] < 2:
        return 0, empty
    n_bright = min(_N_BRIGHT, n)
    # Candidate pairs: every prediction within search_px of a bright centroid.
    cap = n_bright * star.shape[0]
    cen = np.empty(cap, dtype=np.int64)
    pre = np.empty(cap, dtype=np.int64)
    dx = np.empty(cap)
    dy = np.empty(cap)
    nd = 0
    r2 = search_px * search_px
    for i in range(n_bright):
        for p in range(star.shape[0]):
            ex = q[i, 0] - u[p, 0]
            ey = q[i, 1] - u[p, 1]
            if ex * ex + ey * ey <= r2:
                cen[nd] = i
                pre[nd] = p
                dx[nd] = ex
                dy[nd] = ey
                nd += 1
    if nd < 2:
        return 0, empty
    delta = base + prior_sigma_rad * gate * 0.5 * half_diag_px
    d2 = delta * delta
    best = 0
    best_votes = -1
    for a in range(nd):
        votes = 0
        for b in range(nd):
            ex = dx[a] - dx[b]
            ey = dy[a] - dy[b]
            if ex * ex + ey * ey <= d2:
                votes += 1
        if votes > best_votes:
            best_votes = votes
            best = a
    members = np.empty(best_votes, dtype=np.int64)
    c = 0
    for b in range(nd):
        ex = dx[best] - dx[b]
        ey = dy[best] - dy[b]
        if ex * ex + ey * ey <= d2:
            members[c] = b
            c += 1
    mx = median_of(dx[members])
    my = median_of(dy[members])
    err = np.empty(members.shape[0])
    for t in range(members.shape[0]):
        err[t] = math.hypot(dx[members[t]] - mx, dy[members[t]] - my)
    members = members[stable_argsort(err)]
    # One pair per centroid and per catalog star: keep the closest to the mode.
    seen_c = np.zeros(n, dtype=np.bool_)
    seen_p = np.zeros(star.shape[0], dtype=np.bool_)
    keep = np.empty(members.shape[0], dtype=np.int64)
    nk = 0
    for t in range(members.shape[0]):
        mb = members[t]
        if seen_c[cen[mb]] or seen_p[pre[mb]]:
            continue
        seen_c[cen[mb]] = True
        seen_p[pre[mb]] = True
        keep[nk] = mb
        nk += 1
    if nk < 2:
        return 0, empty
    keep = keep[:nk]
    b = cam_vectors(q, cen[keep], 1.0, f_px)
    r = np.empty((nk, 3))
    for t in range(nk):
        for d in range(3):
            r[t, d] = vectors[star[pre[keep[t]]], d]
    m = wahba_matrix(b, r, np.zeros(0))
    # Second pass over all centroids with a radius for the remaining roll error.
    star2, u2 = project_kernel(cat, m, 1.0, img, 0.0, mag_cut)
    radius = np.full(n, base + delta)
    p2, c2, _ = match_kernel(img, u2, radius, base + delta)
    if c2.shape[0] >= 3:
        b2 = cam_vectors(q, c2, 1.0, f_px)
        r2v = np.empty((c2.shape[0], 3))
        for t in range(c2.shape[0]):
            for d in range(3):
                r2v[t, d] = vectors[star2[p2[t]], d]
        m = wahba_matrix(b2, r2v, np.zeros(0))
    # Any two candidate pairs define an attitude: the null hypothesis is a
    # chance alignment formed from two of the n_d^2 candidate pairs.
    state[0] += float(nd) * float(nd)
    used = np.zeros(n, dtype=np.bool_)
    # The two lowest-index centroids of the winning cluster formed the hypothesis.
    n_used = 0
    for i in range(n):
        if seen_c[i] and n_used < 2:
            used[i] = True
            n_used += 1
    matched, fmp, p_star, p_cen = verify_kernel(cat, img, m, 1.0, used, base, state[0], mag_cut)
    if record_rejection(state, matched, fmp, min_verified, max_fmp):
        return 0, empty
    return 1, (m, 1.0, base, p_star, p_cen, fmp)


@njit(cache=True, nogil=True)
def track_solve(
    cat, image, prior, prior_sigma_rad, stage, cfg, state, mag_cut, settings, fit_focal
):
    """Tracking and the refinement of its answer in one call: ``(ok, fmp, finalize tuple)``.

    :func:`_track_on` then :func:`~startrack.identify.verify.finalize_kernel`
    (``settings`` and ``fit_focal`` as there); ``ok`` is True for a verified,
    refined solution.
    """
    # One plane grid of the centroids serves the search and the refinement.
    img = with_grid(image)
    code, hyp = _track_on(cat, img, prior, prior_sigma_rad, stage, cfg, state, mag_cut)
    if code != 1:
        return False, 1.0, empty_result()
    m, k, radius, p_star, p_cen, fmp = hyp
    fin = finalize_on(cat, img, m, k, radius, p_star, p_cen, fit_focal, settings, mag_cut)
    return fin[0], fmp, fin


@njit(cache=True, nogil=True)
def _rows(a, idx):
    """``a[idx]`` of a 2-D array (rows gathered into a new C array)."""
    out = np.empty((idx.shape[0], a.shape[1]))
    for t in range(idx.shape[0]):
        for d in range(a.shape[1]):
            out[t, d] = a[idx[t], d]
    return out


#: Layout of :func:`track_frame`'s ``params`` (see :func:`tracking_params`).
_P_INV_AFF, _P_AFF, _P_GEO, _P_STAGE, _P_CFG, _P_SETTINGS, _P_FLAGS = 0, 6, 12, 16, 20, 29, 33
_N_PARAMS = 38
#: Header of :func:`track_frame`'s ``floats``: state (4), fmp, k, n_predicted, n_centroids,
#: n_matches, M (9, row major), ra, dec, roll (deg), code; the per-match arrays follow.
_HEADER = 22
_H_CODE = 21


def tracking_params(
    geometry: tuple, stage, cfg, settings, *, fit_focal: bool, n_search: int,
    default_sigma_px: float, want_apparent: bool,
) -> np.ndarray:  # fmt: skip
    """:func:`track_frame`'s constant inputs in one array (one argument to unbox, not twenty).

    ``geometry`` is ``(inv_aff, aff, [f_px, t_max, W, H])``; ``stage``, ``cfg``
    and ``settings`` the kernels' arrays (:func:`track_solve`,
    :func:`~startrack.identify.verify.finalize_kernel`).
    """
    inv_aff, aff, geo4 = geometry
    flags = [float(fit_focal), float(n_search), float(default_sigma_px), float(want_apparent), 0.0]
    out = np.concatenate(
        [np.ravel(inv_aff), np.ravel(aff), geo4, stage, cfg, settings, flags]
    ).astype(np.float64)
    if out.shape[0] != _N_PARAMS:
        raise ValueError(f"tracking parameters: {out.shape[0]} values, expected {_N_PARAMS}")
    return out


@njit(cache=True, nogil=True)
def radec_roll_deg(m):
    """Boresight ``(ra, dec, roll)`` of ``R_cam_from_icrs``, deg, compiled.

    :func:`startrack.attitude.matrix_to_radec_roll` of one matrix, its
    formulas in its order (the result's angles come with the solve instead of
    a Python call on first read).
    """
    x0, x1, x2 = m[0, 0], m[0, 1], m[0, 2]
    b0, b1, b2 = m[2, 0], m[2, 1], m[2, 2]
    rxy = math.hypot(b0, b1)
    dec = math.atan2(b2, rxy)
    ra = 0.0 if rxy < 1e-12 else math.atan2(b1, b0)
    sr, cr, sd, cd = math.sin(ra), math.cos(ra), math.sin(dec), math.cos(dec)
    roll = math.degrees(math.atan2(-sd * cr * x0 - sd * sr * x1 + cd * x2, -sr * x0 + cr * x1))
    if roll <= -180.0:
        roll += 360.0
    return math.degrees(ra) % 360.0, math.degrees(dec), roll


def tracking_catalog(cat: tuple, hip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`track_frame`'s database arrays, the stars in sky-cell order: ``(floats, ints)``.

    ``cat`` is a kernel catalog ``(vectors (S, 3), mag (S,), sky grid)`` and
    ``hip`` its HIP numbers; ``floats = [vectors (row major), mag, grid
    params]``, ``ints = [S, sizes (3), cell_start, cell_star, band_offset,
    band_nra, hip]``, every star array reordered cell by cell (``cell_star``
    becomes ``0..S-1``): the stars around a field, which a tracking call
    reads, lie together in memory instead of scattered over the catalog (the
    call runs on caches the frame between two calls has emptied).  Cone
    queries visit the same stars in the same order, so the results do not
    change.  Two arrays unbox in a fraction of the time of a nested tuple of
    seven (whose type numba's dispatcher works out in Python on every call).
    """
    vectors, mag, (cell_start, cell_star, band_offset, band_nra, grid_params) = cat
    n_stars = vectors.shape[0]
    if mag.shape != (n_stars,) or hip.shape != (n_stars,) or cell_star.shape != (n_stars,):
        raise ValueError("tracking catalog: mag, hip and the grid must hold every star")
    order = np.asarray(cell_star, dtype=np.int64)
    floats = np.concatenate([np.ravel(vectors[order]), mag[order], grid_params])
    sizes = [n_stars, cell_start.shape[0], band_offset.shape[0], band_nra.shape[0]]
    parts = [sizes, cell_start, np.arange(n_stars), band_offset, band_nra, hip[order]]
    ints = np.concatenate([np.asarray(a, dtype=np.int64) for a in parts])
    return floats.astype(np.float64), ints


@njit(cache=True, nogil=True)
def _unpack_catalog(cat_f, cat_i):
    """The kernel catalog and HIP numbers of :func:`tracking_catalog`'s arrays (views)."""
    n_stars, n_start, n_offset, n_nra = cat_i[0], cat_i[1], cat_i[2], cat_i[3]
    o = 4
    cell_start = cat_i[o : o + n_start]
    o += n_start
    cell_star = cat_i[o : o + n_stars]
    o += n_stars
    band_offset = cat_i[o : o + n_offset]
    o += n_offset
    band_nra = cat_i[o : o + n_nra]
    o += n_nra
    hip = cat_i[o : o + n_stars]
    grid = (cell_start, cell_star, band_offset, band_nra, cat_f[4 * n_stars : 4 * n_stars + 2])
    vectors = cat_f[: 3 * n_stars].reshape((n_stars, 3))
    return (vectors, cat_f[3 * n_stars : 4 * n_stars], grid), hip


@njit(cache=True, nogil=True)
def _param_block(params, start, n):
    """``params[start:start + n]`` as a new C array."""
    out = np.empty(n)
    for t in range(n):
        out[t] = params[start + t]
    return out


@njit(cache=True, nogil=True)
def track_frame(
    x, y, sigma, flux, q_raw, params, prior, prior_sigma_rad, apparent, icrs, cat_f, cat_i
):
    """One frame tracked from its raw centroid columns to the result's arrays, in one call.

    What :func:`startrack.identify.identify` does with a prior, compiled:
    clean and sort the centroids
    (:meth:`~startrack.identify.centroid_field.CentroidField.from_columns`),
    their ideal pixels (:func:`~startrack.identify.solution.image_context`),
    :func:`track_solve` on the ``n_search`` brightest (0: all), the re-match
    of a solution against every centroid when there are more, and the
    matched pairs gathered as :func:`~startrack.identify.solution.to_identification`
    does.  Few arguments: unboxing each costs about a microsecond per call.

    Parameters
    ----------
    x, y : ndarray (N,)
        Centroids as the input gave them, px.
    sigma, flux : ndarray (N,) or (0,)
        Their columns (empty when the input has none).
    q_raw : ndarray (N, 2) or (0, 2)
        Ideal pixels of every input row (cameras that are not affine), else empty.
    params : ndarray
        :func:`tracking_params` of the camera, configuration and stage.
    prior : ndarray (3, 3)
        Prior ``R_cam_from_icrs``; ``prior_sigma_rad`` its uncertainty.
    apparent, icrs : ndarray (S, 3) or (0, 3)
        With ``want_apparent``: the apparent directions of the database stars
        matched against and their ICRS directions, in the order of
        :func:`tracking_catalog`
        (:attr:`~startrack.identify.database.PairDatabase.tracking_stars`); else empty (the
        catalog directions of ``cat_f`` are matched).
    cat_f, cat_i : ndarray
        The database (:func:`tracking_catalog`).

    Returns
    -------
    ndarray
        One float64 array (one array to box and hand back, not a tuple of
        three): the header (:data:`_HEADER` values: the search state (4;
        after a failure, the hypotheses counted against lost-in-space's
        answer), fmp, k, n_predicted, n_centroids, n_matches, ``M`` (9, row
        major), its ``ra, dec, roll`` (deg, :func:`radec_roll_deg`), the code:
        1 identified, 2 tracking failed, 0 fewer than 3 centroids), then per
        match ``x_px, y_px, sigma_px, residual_arcsec`` (M each), the ICRS,
        apparent (only with ``want_apparent``) and camera vectors ((M, 3)
        each, row major), the centroid indices and the HIP numbers (M each,
        integers, exact in float64).
    """
    cat, hip = _unpack_catalog(cat_f, cat_i)
    inv_aff = _param_block(params, _P_INV_AFF, 6).reshape((2, 3))
    aff = _param_block(params, _P_AFF, 6).reshape((2, 3))
    geo4 = _param_block(params, _P_GEO, 4)
    stage = _param_block(params, _P_STAGE, 4)
    cfg = _param_block(params, _P_CFG, 9)
    settings = _param_block(params, _P_SETTINGS, 4)
    fit_focal = params[_P_FLAGS] != 0.0
    n_search = int(params[_P_FLAGS + 1])
    default_sigma = params[_P_FLAGS + 2]
    want_apparent = params[_P_FLAGS + 3] != 0.0
    vectors = cat[0]
    if want_apparent:
        vectors = icrs
        cat = (apparent, cat[1], cat[2])
    has_sigma = sigma.shape[0] > 0
    has_flux = flux.shape[0] > 0
    idx, xs, ys, ss, fs = _clean_sort(x, y, sigma, flux, has_sigma, has_flux, default_sigma)
    n_full = xs.shape[0]
    e_i = np.zeros(0, dtype=np.int64)
    head = np.zeros(_HEADER)
    head[2] = 1.0
    head[4] = 1.0
    head[5] = 1.0
    head[7] = n_full
    if n_full < 3:
        return head
    state = np.array([0.0, 0.0, 1.0, 0.0])
    q_in = q_raw if q_raw.shape[0] == 0 else _rows(q_raw, idx)
    q, inst, med_full = _context_arrays(xs, ys, ss, fs, has_flux, q_in, inv_aff)
    n = n_full if n_search <= 0 else min(n_search, n_full)
    # The search sees the n brightest (a prefix of the sorted field).
    med = med_full if n == n_full else median_of(ss[:n])
    geom = np.array([geo4[0], geo4[1], geo4[2], geo4[3], med])
    image = (q[:n], ss[:n], inst[:n], aff, geom)
    ok, fmp, fin = track_solve(
        cat, image, prior, prior_sigma_rad, stage, cfg, state, np.inf, settings, fit_focal
    )
    if not ok:
        head[:4] = state
        head[4] = fmp
        head[_H_CODE] = 2.0
        return head
    _, m, k, cen, stars, res, n_pred, b = fin
    if n_full > n:
        # The fainter centroids join (the answer is kept if they lose pairs):
        # core._rematch with the result's plate scale 1 / (1 / k).
        model_error, n_sigma = settings[0], settings[1]
        radius = n_sigma * math.hypot(med_full, model_error / n_sigma)
        geom_full = np.array([geo4[0], geo4[1], geo4[2], geo4[3], med_full])
        full = finalize_kernel(
            cat, (q, ss, inst, aff, geom_full), m, 1.0 / (1.0 / k), max(radius, 1.0), e_i, e_i,
            fit_focal, settings, np.inf,
        )  # fmt: skip
        if full[0] and full[3].shape[0] >= stars.shape[0]:
            _, m, k, cen, stars, res, n_pred, b = full
    nm = cen.shape[0]
    n_vec = 3 if want_apparent else 2
    floats = np.empty(_HEADER + 6 * nm + 3 * n_vec * nm)
    floats[:4] = state
    floats[4] = fmp
    floats[5] = k
    floats[6] = n_pred
    floats[7] = n_full
    floats[8] = nm
    floats[_H_CODE] = 1.0
    oi = _HEADER + 4 * nm + 3 * n_vec * nm
    for r in range(3):
        for c in range(3):
            floats[9 + 3 * r + c] = m[r, c]
    floats[18], floats[19], floats[20] = radec_roll_deg(m)
    o = _HEADER
    for t in range(nm):
        i, j = cen[t], stars[t]
        floats[o + t] = xs[i]
        floats[o + nm + t] = ys[i]
        floats[o + 2 * nm + t] = ss[i]
        floats[o + 3 * nm + t] = res[t] * _RAD_TO_ARCSEC
        floats[oi + t] = idx[i]
        floats[oi + nm + t] = hip[j]
        v = o + 4 * nm + 3 * t
        for d in range(3):
            floats[v + d] = vectors[j, d]
            floats[v + 3 * nm + d] = cat[0][j, d] if want_apparent else b[t, d]
            if want_apparent:
                floats[v + 6 * nm + d] = b[t, d]
    return floats


def tracked_arrays(floats: np.ndarray, apparent: bool) -> dict:
    """The result's per-match arrays of :func:`track_frame`'s answer (views, and two int64).

    The :data:`~startrack.identify.result.MATCH_ARRAYS` fields, the apparent
    vectors empty unless ``apparent`` (the call's ``want_apparent``).
    """
    nm = int(floats[8])
    o = _HEADER + 4 * nm
    v = 3 * nm
    oi = o + (3 if apparent else 2) * v
    return {
        "centroid_index": floats[oi : oi + nm].astype(np.int64),
        "hip": floats[oi + nm : oi + 2 * nm].astype(np.int64),
        "x_px": floats[_HEADER : _HEADER + nm],
        "y_px": floats[_HEADER + nm : _HEADER + 2 * nm],
        "sigma_px": floats[_HEADER + 2 * nm : o - nm],
        "residual_arcsec": floats[o - nm : o],
        "icrs_vectors": floats[o : o + v].reshape(nm, 3),
        "cam_vectors": floats[o + 2 * v : o + 3 * v].reshape(nm, 3)
        if apparent
        else floats[o + v : o + 2 * v].reshape(nm, 3),
        "apparent_vectors": floats[o + v : o + 2 * v].reshape(nm, 3) if apparent else _EMPTY_V,
    }
