"""Compiled verification and refinement of an attitude hypothesis.

Geometry
--------
Kernels work in the *ideal pixels* of the camera given to
:func:`startrack.identify.identify`: a centroid's unit vector ``s`` (through
the camera's full model, distortion included) becomes
``q = f_px (s_x / s_z, s_y / s_z)``, a gnomonic (tangent-plane) position in
pixel units.  A hypothesis is an attitude ``M`` (``R_cam_from_icrs``) and a
plate-scale factor ``k`` (true focal length = given / ``k``): a catalog star
``r`` is predicted at ``q = f_px (w_x, w_y) / (w_z k)`` with ``w = M r``, and
the centroid whose ``q`` is nearest within the radius (px) is its match.  For
a pinhole camera ideal and measured pixels differ by a translation and a
sign, so distances are exact; with distortion they are exact where the
centroids are (those were undistorted exactly) and the image outline is the
affine fit ``aff`` of the ideal to the measured pixels.

Verification and the false-match bound
--------------------------------------
Under a wrong hypothesis each of the ``n`` centroids not used to form it lands
within ``r`` of one of the ``n_pred`` predicted stars with probability at most
``p = min(1, n_pred pi r^2 / (W H))``; ``m`` or more such coincidences after
``H`` hypotheses have probability at most ``H P(X >= m | n, p)`` (union bound).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from startrack.identify.numerics import binomial_sf, wahba_matrix
from startrack.identify.skygrid import build_plane_grid, cone_query, nearest_in_plane
from startrack.medians import median_of

__all__ = [
    "cam_vectors",
    "empty_result",
    "false_match_probability",
    "finalize_kernel",
    "finalize_on",
    "match_kernel",
    "no_hypothesis",
    "project_kernel",
    "record_rejection",
    "verify_kernel",
    "with_grid",
]

# A companion this much fainter moves a blended centroid by < 10 % of the separation.
_BLEND_DMAG = 2.5
# Saturation compresses the fluxes of the stars this close to the brightest one (mag).
_SATURATION_RANGE_MAG = 2.5
_HALF_DEG_RAD = math.radians(0.5)


def false_match_probability(
    *,
    n_trials: int,
    n_matched: int,
    n_predicted: int,
    radius_px: float,
    area_px2: float,
    n_hypotheses: int = 1,
) -> float:
    """Union bound on a chance alignment: ``H * P(X >= m)``, ``X ~ Binomial(n, p)``.

    ``p = min(1, n_predicted * pi * radius_px**2 / area_px2)``; see the module
    docstring.  The same (compiled) tail as the search kernels use.
    """
    if n_matched <= 0 or n_trials <= 0:
        return 1.0
    p = min(1.0, n_predicted * math.pi * radius_px**2 / area_px2)
    tail = binomial_sf(int(n_matched), int(n_trials), float(p))
    return min(1.0, max(1, n_hypotheses) * tail)


@njit(cache=True, nogil=True)
def project_kernel(cat, m, k, img, margin_px, mag_cut):
    """Catalog stars predicted in the image at ``(M, k)``: (star, u (P, 2) ideal px).

    ``img`` is the image context (see :func:`finalize_kernel`); only stars with
    ``mag <= mag_cut`` are projected.
    """
    vectors, mag, grid = cat
    geom = img[5]
    f_px, t_max, width, height = geom[0], geom[1], geom[2], geom[3]
    aff = img[4]
    radius = math.atan(k * t_max) + _HALF_DEG_RAD + margin_px * k / f_px
    buf = np.empty(vectors.shape[0], dtype=np.int64)
    n_cone = cone_query(grid, vectors, m[2, 0], m[2, 1], m[2, 2], radius, buf)
    star = np.empty(n_cone, dtype=np.int64)
    u = np.empty((n_cone, 2))
    n = 0
    s = f_px / k
    for t in range(n_cone):
        j = buf[t]
        if mag[j] > mag_cut:
            continue
        r0, r1, r2 = vectors[j, 0], vectors[j, 1], vectors[j, 2]
        wz = m[2, 0] * r0 + m[2, 1] * r1 + m[2, 2] * r2
        if wz <= 1e-6:
            continue
        ux = s * (m[0, 0] * r0 + m[0, 1] * r1 + m[0, 2] * r2) / wz
        uy = s * (m[1, 0] * r0 + m[1, 1] * r1 + m[1, 2] * r2) / wz
        px = aff[0, 0] * ux + aff[0, 1] * uy + aff[0, 2]
        py = aff[1, 0] * ux + aff[1, 1] * uy + aff[1, 2]
        if (
            px >= -0.5 - margin_px
            and px <= width - 0.5 + margin_px
            and py >= -0.5 - margin_px
            and py <= height - 0.5 + margin_px
        ):
            star[n] = j
            u[n, 0] = ux
            u[n, 1] = uy
            n += 1
    return star[:n], u[:n]


@njit(cache=True, nogil=True)
def match_kernel(img, u, radius, r_max):
    """One-to-one pairs (pred, centroid, dist px) of predictions ``u`` and centroids.

    Each prediction takes its nearest centroid within ``r_max``, kept when the
    distance is within that centroid's ``radius``; a centroid claimed twice
    keeps the closer prediction.  Pairs come in centroid order.
    """
    q = img[0]
    grid = img[3]
    n = q.shape[0]
    best_p = np.full(n, -1, dtype=np.int64)
    best_d = np.full(n, np.inf)
    for p in range(u.shape[0]):
        i, d = nearest_in_plane(grid, q, u[p, 0], u[p, 1], r_max)
        if i >= 0 and d <= radius[i] and d < best_d[i]:
            best_p[i] = p
            best_d[i] = d
    cnt = 0
    for i in range(n):
        if best_p[i] >= 0:
            cnt += 1
    pred = np.empty(cnt, dtype=np.int64)
    cen = np.empty(cnt, dtype=np.int64)
    dist = np.empty(cnt)
    c = 0
    for i in range(n):
        if best_p[i] >= 0:
            pred[c] = best_p[i]
            cen[c] = i
            dist[c] = best_d[i]
            c += 1
    return pred, cen, dist


@njit(cache=True, nogil=True)
def verify_kernel(cat, img, m, k, used, radius_px, n_hypotheses, mag_cut):
    """Count catalog stars landing on centroids other than ``used``: (m, fmp, pred, cen, star).

    ``used`` is a boolean mask over the centroids that formed the hypothesis.
    """
    q = img[0]
    geom = img[5]
    n = q.shape[0]
    star, u = project_kernel(cat, m, k, img, 0.0, mag_cut)
    radius = np.full(n, radius_px)
    pred, cen, _ = match_kernel(img, u, radius, radius_px)
    n_used = 0
    for i in range(n):
        if used[i]:
            n_used += 1
    matched = 0
    for t in range(cen.shape[0]):
        if not used[cen[t]]:
            matched += 1
    area = geom[2] * geom[3]
    p = min(1.0, star.shape[0] * math.pi * radius_px * radius_px / area)
    n_trials = n - n_used
    if matched <= 0 or n_trials <= 0:
        fmp = 1.0
    else:
        fmp = min(1.0, max(1.0, float(n_hypotheses)) * binomial_sf(matched, n_trials, p))
    return matched, fmp, star[pred], cen


@njit(cache=True, nogil=True)
def with_grid(image):
    """The kernels' image tuple from Python's ``(q, sigma_px, inst_mag, aff, geom)``.

    Adds the plane grid of the centroids (built here: arrays handed back to
    Python cost more than building it).
    """
    q = image[0]
    return (image[0], image[1], image[2], build_plane_grid(q, 8.0), image[3], image[4])


@njit(cache=True, nogil=True)
def no_hypothesis():
    """An empty search hypothesis ``(M, k, radius_px, pair stars, pair centroids, fmp)``."""
    return (np.eye(3), 1.0, 0.0, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), 1.0)


@njit(cache=True, nogil=True)
def empty_result():
    """A :func:`finalize_kernel` result that holds nothing (``ok`` False)."""
    return (
        False,
        np.eye(3),
        1.0,
        np.zeros(0, dtype=np.int64),
        np.zeros(0, dtype=np.int64),
        np.zeros(0),
        0,
        np.zeros((0, 3)),
    )


@njit(cache=True, nogil=True)
def _fit_scale(q, cen, vectors, star, m, f_px):
    """Plate-scale factor ``k`` that best maps catalog tangent radii onto the measured ones.

    Radii about the principal point (a detector rotation does not matter):
    ``k = sum |a|^2 / sum |t| |a|`` with ``t = q / f_px`` and ``a`` the catalog
    star's tangent-plane position.
    """
    num = 0.0
    den = 0.0
    for t in range(cen.shape[0]):
        j = star[t]
        r0, r1, r2 = vectors[j, 0], vectors[j, 1], vectors[j, 2]
        wz = m[2, 0] * r0 + m[2, 1] * r1 + m[2, 2] * r2
        ax = (m[0, 0] * r0 + m[0, 1] * r1 + m[0, 2] * r2) / wz
        ay = (m[1, 0] * r0 + m[1, 1] * r1 + m[1, 2] * r2) / wz
        a = math.sqrt(ax * ax + ay * ay)
        i = cen[t]
        tr = math.sqrt(q[i, 0] * q[i, 0] + q[i, 1] * q[i, 1]) / f_px
        num += a * a
        den += tr * a
    if den <= 0.0:
        return -1.0
    return num / den


@njit(cache=True, nogil=True)
def cam_vectors(q, cen, k, f_px):
    """Unit camera-frame vectors of centroids ``cen`` for plate-scale factor ``k``."""
    b = np.empty((cen.shape[0], 3))
    for t in range(cen.shape[0]):
        i = cen[t]
        x = k * q[i, 0] / f_px
        y = k * q[i, 1] / f_px
        nn = math.sqrt(x * x + y * y + 1.0)
        b[t, 0] = x / nn
        b[t, 1] = y / nn
        b[t, 2] = 1.0 / nn
    return b


@njit(cache=True, nogil=True)
def _gather(vectors, star):
    r = np.empty((star.shape[0], 3))
    for t in range(star.shape[0]):
        r[t, 0] = vectors[star[t], 0]
        r[t, 1] = vectors[star[t], 1]
        r[t, 2] = vectors[star[t], 2]
    return r


@njit(cache=True, nogil=True)
def _weighted_wahba(q, cen, k, f_px, vectors, stars, sigma, model_sigma, floor_sigma):
    """Attitude from pairs, weights ``1 / (max(sigma, floor)^2 + model_sigma^2)``: (M, b, r).

    The floor (the field's median sigma) keeps a saturated star, whose
    centroider sigma is often far too small, from pulling the attitude alone.
    """
    b = cam_vectors(q, cen, k, f_px)
    r = _gather(vectors, stars)
    w = np.empty(cen.shape[0])
    for t in range(cen.shape[0]):
        s = max(sigma[cen[t]], floor_sigma)
        w[t] = 1.0 / (s * s + model_sigma**2)
    return wahba_matrix(b, r, w), b, r


@njit(cache=True, nogil=True)
def record_rejection(state, matched, fmp, min_verified, max_fmp) -> bool:
    """True when a verification is rejected; then ``state`` keeps the best rejected one.

    ``state = [n_hypotheses, best_rejected_matches, best_rejected_fmp, ...]``.
    """
    if matched >= min_verified and fmp <= max_fmp:
        return False
    if fmp < state[2]:
        state[2] = fmp
        state[1] = matched
    return True


@njit(cache=True, nogil=True)
def _unblended(pred, u, mag_pred, radius_cen):
    """False for pairs whose catalog star has a comparable neighbour within 2 gate radii."""
    keep = np.ones(pred.shape[0], dtype=np.bool_)
    for a in range(pred.shape[0]):
        p = pred[a]
        lim = max(2.0 * radius_cen[a], 2.0)
        for o in range(u.shape[0]):
            if o == p:
                continue
            dx = u[o, 0] - u[p, 0]
            dy = u[o, 1] - u[p, 1]
            if dx * dx + dy * dy <= lim * lim and mag_pred[o] - mag_pred[p] < _BLEND_DMAG:
                keep[a] = False
                break
    return keep


@njit(cache=True, nogil=True)
def _magnitude_consistent(inst, mag, tol_mag, inst_brightest):
    """Pairs whose catalog magnitude agrees with ``inst + zp`` (zp the median) within tolerance.

    The tolerance widens to 3 robust standard deviations when those are larger.
    A saturated star measures fainter than it is: a catalog star brighter than
    its estimate is kept when the centroid is within
    :data:`_SATURATION_RANGE_MAG` of the field's brightest detection, where
    saturation compresses the measured fluxes.
    """
    n = inst.shape[0]
    keep = np.ones(n, dtype=np.bool_)
    d = mag - inst
    good = np.isfinite(d)
    if np.count_nonzero(good) < 5:
        return keep
    dg = d[good]
    zp = median_of(dg)
    spread = 1.4826 * median_of(np.abs(dg - zp))
    tol = max(tol_mag, 3.0 * spread)
    for i in range(n):
        if good[i] and abs(d[i] - zp) > tol:
            saturated = d[i] < zp and inst[i] <= inst_brightest + _SATURATION_RANGE_MAG
            keep[i] = saturated
    return keep


@njit(cache=True, nogil=True)
def finalize_kernel(
    cat, image, m, k, radius_px, pairs_star, pairs_cen, fit_focal, settings, mag_cut
):
    """Match every centroid, refine attitude (and plate scale), choose the final pairs.

    Parameters
    ----------
    cat : tuple
        ``(vectors (S, 3), mag (S,), sky grid)``.
    image : tuple
        ``(q (N, 2) ideal px, sigma_px (N,), inst_mag (N,) or NaN, aff (2, 3),
        geom [f_px, t_max, W, H, median_sigma_px])`` (:func:`with_grid` adds
        the plane grid the other kernels take as ``img``).
    m, k : hypothesis (``R_cam_from_icrs``, plate-scale factor).
    radius_px : float
        Match radius of the hypothesis, px.
    pairs_star, pairs_cen : ndarray
        The verification's pairs (used in the first pass).
    settings : ndarray
        ``[model_error_px, n_sigma, final_gate_sigma, mag_tolerance_mag]``.

    Returns
    -------
    tuple
        ``(ok, M, k, cen, star, residual_rad, n_predicted, cam_vectors)``.
    """
    img = with_grid(image)
    return finalize_on(
        cat, img, m, k, radius_px, pairs_star, pairs_cen, fit_focal, settings, mag_cut
    )


@njit(cache=True, nogil=True)
def finalize_on(cat, img, m, k, radius_px, pairs_star, pairs_cen, fit_focal, settings, mag_cut):
    """:func:`finalize_kernel` on an image context that has its grid (:func:`with_grid`).

    For a caller that built the grid already (tracking verifies and refines
    on one image).
    """
    vectors = cat[0]
    mag = cat[1]
    q, sigma, inst = img[0], img[1], img[2]
    geom = img[5]
    f_px, med_sigma = geom[0], geom[4]
    model_error_px, n_sigma, gate_sigma, mag_tol = (
        settings[0],
        settings[1],
        settings[2],
        settings[3],
    )
    n = q.shape[0]
    radius = np.full(n, radius_px)
    model_sigma = model_error_px / n_sigma
    n_iter = 3 if fit_focal else 1
    stars = pairs_star
    cen = pairs_cen
    for it in range(n_iter):
        if it > 0 or stars.shape[0] == 0:
            star_all, u = project_kernel(cat, m, k, img, 0.0, mag_cut)
            pred, cen, _ = match_kernel(img, u, radius, np.max(radius))
            stars = star_all[pred]
        if cen.shape[0] < 2:
            break
        if fit_focal and cen.shape[0] >= 4:
            k_new = _fit_scale(q, cen, vectors, stars, m, f_px)
            if k_new > 0.0 and math.isfinite(k_new):
                k = k_new
        m, b, r = _weighted_wahba(q, cen, k, f_px, vectors, stars, sigma, model_sigma, med_sigma)
        if cen.shape[0] >= 10:
            # Residual scatter beyond the centroid noise is camera-model error;
            # the median of a 2-D Gaussian radius is 1.177 sigma.
            res = np.empty(cen.shape[0])
            for t in range(cen.shape[0]):
                e0 = b[t, 0] - (m[0, 0] * r[t, 0] + m[0, 1] * r[t, 1] + m[0, 2] * r[t, 2])
                e1 = b[t, 1] - (m[1, 0] * r[t, 0] + m[1, 1] * r[t, 1] + m[1, 2] * r[t, 2])
                e2 = b[t, 2] - (m[2, 0] * r[t, 0] + m[2, 1] * r[t, 1] + m[2, 2] * r[t, 2])
                res[t] = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2) * f_px / k
            sigma_tot = median_of(res) / 1.1774
            model_sigma = math.sqrt(max(0.0, sigma_tot**2 - med_sigma**2))
        # A centroid claiming more precision than the field's median (saturated
        # stars often do) is gated as the median one: too small a sigma must
        # not drop a star that lies where the catalog puts it.
        for i in range(n):
            s_i = max(sigma[i], med_sigma)
            radius[i] = gate_sigma * math.sqrt(s_i * s_i + model_sigma**2)
    # Final pairs: gate by residual, drop blends, then check magnitudes.
    star_all, u = project_kernel(cat, m, k, img, 0.0, mag_cut)
    pred, cen, _ = match_kernel(img, u, radius, np.max(radius))
    n_pred = star_all.shape[0]
    mag_pred = np.empty(n_pred)
    for t in range(n_pred):
        mag_pred[t] = mag[star_all[t]]
    keep = _unblended(pred, u, mag_pred, radius[cen])
    pred = pred[keep]
    cen = cen[keep]
    stars = star_all[pred]
    inst_brightest = np.inf
    for i in range(n):
        if inst[i] < inst_brightest:
            inst_brightest = inst[i]
    if cen.shape[0] >= 5 and math.isfinite(mag_tol) and math.isfinite(inst_brightest):
        keep = _magnitude_consistent(inst[cen], mag[stars], mag_tol, inst_brightest)
        cen = cen[keep]
        stars = stars[keep]
    if cen.shape[0] < 2:
        return False, m, k, cen, stars, np.zeros(0), n_pred, np.zeros((0, 3))
    m, b, r = _weighted_wahba(q, cen, k, f_px, vectors, stars, sigma, model_sigma, med_sigma)
    res = np.empty(cen.shape[0])
    for t in range(cen.shape[0]):
        p0 = m[0, 0] * r[t, 0] + m[0, 1] * r[t, 1] + m[0, 2] * r[t, 2]
        p1 = m[1, 0] * r[t, 0] + m[1, 1] * r[t, 1] + m[1, 2] * r[t, 2]
        p2 = m[2, 0] * r[t, 0] + m[2, 1] * r[t, 1] + m[2, 2] * r[t, 2]
        c0 = b[t, 1] * p2 - b[t, 2] * p1
        c1 = b[t, 2] * p0 - b[t, 0] * p2
        c2 = b[t, 0] * p1 - b[t, 1] * p0
        res[t] = math.atan2(
            math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), b[t, 0] * p0 + b[t, 1] * p1 + b[t, 2] * p2
        )
    return True, m, k, cen, stars, res, n_pred, b
