"""Compiled kernels of the honest uncertainties (numba).

* :func:`star_terms_kernel` -- per star, the PRNU, residual, Cramer-Rao and
  second-moment terms of :mod:`startrack.centroid.uncertainty` in one pass
  over its stamp;
* :func:`nearest_medians` -- per star, the median of each quantity over its
  nearest reference stars (the local PSF shape);
* :func:`reference_stars` -- the stars that may set that local reference;
* :func:`combine_terms` -- every term applied to the method's variances: the
  PRNU factor, the Cramer-Rao floor, the residual test, the companion test
  (the reference stars' spread, the chi-square of the excess moments, the
  intrinsic excess) and the final sigmas, one loop over the stars instead of
  some sixty whole-array numpy operations.

The formulas are those of the module docstring of
:mod:`~startrack.centroid.uncertainty`; its rows of the per-star terms array
are :data:`TERM_ROWS`.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from startrack.jit_options import NO_REFCOUNT
from startrack.medians import median_of_9, median_of_sorted
from startrack.pixel_gaussian import fill_fractions_and_derivatives_tabulated

__all__ = [
    "TERM_ROWS",
    "combine_terms",
    "nearest_medians",
    "reference_stars",
    "star_terms_kernel",
]

# Reassociation lets the per-pixel sums vectorise (results change by rounding only).
_JIT = {"cache": True, "nogil": True, "error_model": "numpy", "fastmath": {"reassoc", "contract"}}
# The per-star combination: exact IEEE arithmetic (NaN tests must hold).
_EXACT = {"cache": True, "nogil": True, "error_model": "numpy"}

#: Rows of the per-star terms array (see :class:`~startrack.centroid.uncertainty.StarTerms`).
TERM_ROWS = (
    "prnu_x",
    "prnu_y",
    "rho_x",
    "rho_y",
    "dof_x",
    "dof_y",
    "crb_var_x",
    "crb_var_y",
    "e1",
    "e2",
    "e1_sigma",
    "e2_sigma",
    "model_moment",
    "trace",
    "trace_sigma",
)
# Rows of the companion test's quantities (trace, e1, e2) and of their noise.
_VALUE_ROWS = (13, 8, 9)
_NOISE_ROWS = (14, 10, 11)
# Bright, clean stars that set the local PSF anisotropy (SNR, at least how many).
_REFERENCE_SNR, _REFERENCE_MIN = 30.0, 5
# Weighted moments saturate at the weight's own variance: cap the inversion.
_MAX_MOMENT_FRACTION = 0.95
# Band height of the sweep over the stars in :func:`nearest_medians` (px).
_SWEEP_BAND_PX = 64.0
# Robust standard deviation of a normal sample from its median absolute deviation.
_MAD_TO_SIGMA = 1.4826


@numba.njit(**_JIT, **NO_REFCOUNT)
def _one_star(
    d, v, sat, edges, u, x, y, psf, flux, n2, inv_gain, q2, bufs, flat, out, k
):  # pragma: no cover
    """The terms of one star into column ``k`` of ``out`` (rows :data:`TERM_ROWS`).

    One pass over the pixels: every sum that depends on a quantity known only
    at the end (the Fisher information in the leverage, the moments in their
    noise) is expanded into sums of its own (the leverage to first order,
    ``1 / (1 - h) ~ 1 + h``: ``h`` is at most the peak pixel's flux fraction).
    The pass runs over the stamp's pixels as one flat loop (``flat``, (8, S^2):
    each pixel's profiles, offsets, use and value), which vectorises, where
    rows of nine pixels with thirty sums do not.
    """
    ex, dex, dsx, ey, dey, dsy = bufs
    fill_fractions_and_derivatives_tabulated(edges, x, psf, ex, dex, dsx)
    fill_fractions_and_derivatives_tabulated(edges, y, psf, ey, dey, dsy)
    s = u.size
    f = max(flux, 0.0)
    # Row by row, one quantity at a time: short loops without branches that
    # vectorise (one loop storing all eight kept them in memory).
    for i in range(s):
        c = i * s
        eyi, deyi, uyi = ey[i], dey[i], u[i] - y
        for j in range(s):
            flat[0, c + j] = ex[j]
        for j in range(s):
            flat[1, c + j] = dex[j]
        for j in range(s):
            flat[2, c + j] = eyi
        for j in range(s):
            flat[3, c + j] = deyi
        for j in range(s):
            flat[4, c + j] = u[j] - x
        for j in range(s):
            flat[5, c + j] = uyi
        for j in range(s):
            # A masked pixel has p = 0 (valid and not saturated: v > sat).
            flat[6, c + j] = np.float64(v[i, j] > sat[i, j])
        for j in range(s):
            flat[7, c + j] = d[i, j]
    ixx = iyy = iff = 0.0
    a0x = a0y = aqx = aqy = sx4 = sy4 = 0.0
    r0x = rxx = rxy = rxf = r0y = ryx = ryy = ryf = 0.0
    n0 = nxx = nyy = nxy = k0 = kxx = kyy = kxy = 0.0
    spp = s1 = s11 = s2 = s22 = st = stt = 0.0
    for c in range(s * s):
        exj, dexj, eyi, deyi = flat[0, c], flat[1, c], flat[2, c], flat[3, c]
        ux, uy, use, dij = flat[4, c], flat[5, c], flat[6, c], flat[7, c]
        p = eyi * exj * use
        m = f * p
        v0 = n2 + m * inv_gain
        vq = v0 + q2 * m * m
        iv = 1.0 / vq
        jx = f * eyi * dexj * use
        jy = f * deyi * exj * use
        jxx, jyy, pp2 = jx * jx * iv, jy * jy * iv, p * p * iv
        ixx += jxx
        iyy += jyy
        iff += pp2
        w = p / v0
        ax2 = (w * ux) ** 2
        ay2 = (w * uy) ** 2
        a0x += ax2 * v0
        a0y += ay2 * v0
        aqx += ax2 * vq
        aqy += ay2 * vq
        sx4 += (ax2 * vq) ** 2
        sy4 += (ay2 * vq) ** 2
        r = dij - m
        rr = r * r
        r0x += ax2 * rr
        rxx += ax2 * rr * jxx
        rxy += ax2 * rr * jyy
        rxf += ax2 * rr * pp2
        r0y += ay2 * rr
        ryx += ay2 * rr * jxx
        ryy += ay2 * rr * jyy
        ryf += ay2 * rr * pp2
        xx, yy, xy = ux * ux, uy * uy, ux * uy
        pd = p * dij
        pm = p * m
        n0 += pd
        nxx += pd * xx
        nyy += pd * yy
        nxy += pd * xy
        k0 += pm
        kxx += pm * xx
        kyy += pm * yy
        kxy += pm * xy
        pp = p * p * vq
        q1, q2_, qt = xx - yy, 2.0 * xy, xx + yy
        spp += pp
        s1 += pp * q1
        s11 += pp * q1 * q1
        s2 += pp * q2_
        s22 += pp * q2_ * q2_
        st += pp * qt
        stt += pp * qt * qt
    if not (ixx > 0 and iyy > 0 and iff > 0 and a0x > 0 and a0y > 0):
        out[:, k] = np.nan
        return
    rx = r0x + rxx / ixx + rxy / iyy + rxf / iff
    ry = r0y + ryx / ixx + ryy / iyy + ryf / iff
    # The moments need a positive weighted flux (a faint star after its
    # neighbours' subtraction may have none): NaN, the test is not made.
    if n0 > 0 and k0 > 0:
        mxx, myy, mxy = nxx / n0, nyy / n0, nxy / n0
        bxx, byy, bxy = kxx / k0, kyy / k0, kxy / k0
    else:
        mxx = myy = mxy = bxx = byy = bxy = np.nan
    c1, c2, ct = mxx - myy, 2.0 * mxy, mxx + myy
    var1 = max(s11 - 2.0 * c1 * s1 + c1 * c1 * spp, 0.0)
    var2 = max(s22 - 2.0 * c2 * s2 + c2 * c2 * spp, 0.0)
    var_t = max(stt - 2.0 * ct * st + ct * ct * spp, 0.0)
    out[0, k] = aqx / a0x
    out[1, k] = aqy / a0y
    out[2, k] = rx / aqx
    out[3, k] = ry / aqy
    out[4, k] = aqx * aqx / sx4
    out[5, k] = aqy * aqy / sy4
    out[6, k] = 1.0 / ixx
    out[7, k] = 1.0 / iyy
    out[8, k] = (mxx - myy) - (bxx - byy)
    out[9, k] = 2.0 * (mxy - bxy)
    out[10, k] = math.sqrt(var1) / n0
    out[11, k] = math.sqrt(var2) / n0
    out[12, k] = 0.5 * (bxx + byy)
    out[13, k] = (mxx + myy) - (bxx + byy)
    out[14, k] = math.sqrt(var_t) / n0


@numba.njit(**_JIT)
def star_terms_kernel(
    data, sub, sub_of, valid, saturated, noise2, psf, gain, q2, dx, dy, flux, out
):  # pragma: no cover
    """The terms of every star (rows :data:`TERM_ROWS`) into ``out`` (15, N);
    NaN for a star without a finite position and a positive flux.

    Star ``k``'s stamp is ``data[k]``, or ``sub[sub_of[k]]`` where ``sub_of[k]
    >= 0`` (a version with its neighbours subtracted).
    """
    n, s = data.shape[0], data.shape[1]
    h = s // 2
    u = np.arange(-h, h + 1).astype(np.float64)
    edges = np.arange(-h, h + 2).astype(np.float64) - 0.5
    b = np.empty((6, s))
    bufs = (b[0], b[1], b[2], b[3], b[4], b[5])
    flat = np.empty((8, s * s))
    inv_gain = 1.0 / gain
    for k in range(n):
        if not (math.isfinite(dx[k]) and math.isfinite(dy[k]) and flux[k] > 0):
            out[:, k] = np.nan
            continue
        _one_star(
            data[k] if sub_of[k] < 0 else sub[sub_of[k]],
            valid[k],
            saturated[k],
            edges,
            u,
            dx[k],
            dy[k],
            psf,
            flux[k],
            noise2[k],
            inv_gain,
            q2,
            bufs,
            flat,
            out,
            k,
        )


@numba.njit(cache=True, nogil=True, **NO_REFCOUNT)
def _median_at(v, at, k, vals):  # pragma: no cover - compiled
    """The median of ``v[at[:k]]`` (finite values; ``vals``: a work array of ``k``)."""
    if k == 9:
        return median_of_9(v[at[0]], v[at[1]], v[at[2]], v[at[3]], v[at[4]],
                            v[at[5]], v[at[6]], v[at[7]], v[at[8]])  # fmt: skip
    for q in range(k):  # insertion sort: k is a handful
        val = v[at[q]]
        p = q
        while p > 0 and vals[p - 1] > val:
            vals[p] = vals[p - 1]
            p -= 1
        vals[p] = val
    return 0.5 * (vals[(k - 1) // 2] + vals[k // 2])


@numba.njit(cache=True, nogil=True, **NO_REFCOUNT)
def _farthest(best_d, best_p, k):  # pragma: no cover - compiled
    """The slot of the largest ``(best_d, best_p)``: the farthest kept star, of
    equal distances the latest in ``idx`` (the one a nearer star displaces)."""
    far = 0
    for q in range(1, k):
        d, f = best_d[q], best_d[far]
        far = q if d > f or (d == f and best_p[q] > best_p[far]) else far
    return far


@numba.njit(cache=True, nogil=True)
def _sweep_order(x, y, good):  # pragma: no cover - compiled
    """``good`` in bands of :data:`_SWEEP_BAND_PX` rows, along x and back (a
    boustrophedon): consecutive stars are neighbours."""
    lo, hi = np.inf, -np.inf
    for g in good:
        lo, hi = min(lo, x[g]), max(hi, x[g])
    span = hi - lo + 1.0
    key = np.empty(good.size)
    for q in range(good.size):
        g = good[q]
        band = math.floor(y[g] / _SWEEP_BAND_PX)
        along = x[g] - lo if band % 2 == 0 else hi - x[g]
        key[q] = band * span + along
    return good[np.argsort(key)]


@numba.njit(cache=True, nogil=True)
def nearest_medians(x, y, values, idx, good, k, out):  # pragma: no cover - compiled
    """``out[:, g]``: per row of ``values`` (finite), the median over the ``k``
    stars of ``idx`` nearest to each star ``g`` of ``good``.

    ``idx``: the reference stars (positionless ones at infinite distance; of
    equal distances the first in ``idx`` counts: the kept set is the ``k``
    smallest ``(distance, position in idx)``; ``k <= idx.size``).  Every
    distance is computed (a few hundred stars: one vectorised loop per star),
    and the k nearest are kept unsorted, the farthest replaced when a nearer
    one comes.  The stars are visited in a sweep (:func:`_sweep_order`) and
    each starts from its predecessor's set: nearly always close to its own,
    so few references displace one (every displacement a mispredicted
    branch), and where none does, its medians are the predecessor's.  The
    set, and so the median's value, does not depend on the start; the slots'
    order does, so a median of zero may come out as -0.0 or +0.0 (equal
    values; the medians are only subtracted).
    """
    m = idx.size
    xs, ys = x[idx], y[idx]
    d2 = np.empty(m)
    best_d = np.empty(k)
    best_i = np.empty(k, np.int64)
    best_p = np.arange(k)
    vals = np.empty(k)
    prev = -1
    for g in _sweep_order(x, y, good):
        xg, yg = x[g], y[g]
        for q in range(m):
            dist = (xg - xs[q]) ** 2 + (yg - ys[q]) ** 2
            d2[q] = dist if dist < math.inf else math.inf
        for q in range(k):
            best_d[q] = d2[best_p[q]]
            d2[best_p[q]] = math.nan  # in the set: never compared again
        far = _farthest(best_d, best_p, k)
        same = prev >= 0
        for q in range(m):
            d, f = d2[q], best_d[far]
            if d < f or (d == f and q < best_p[far]):
                best_d[far], best_p[far] = d, q
                far = _farthest(best_d, best_p, k)
                same = False
        if same:  # the predecessor's set: its medians
            for row in range(values.shape[0]):
                out[row, g] = out[row, prev]
        else:
            for q in range(k):
                best_i[q] = idx[best_p[q]]
            for row in range(values.shape[0]):
                out[row, g] = _median_at(values[row], best_i, k, vals)
        prev = g


@numba.njit(**_EXACT)
def reference_stars(t, reference, out):  # pragma: no cover - compiled
    """``out``: the stars that may set the local reference of the companion test.

    Bright (a Gaussian's position CRB is about ``s_e / SNR``, ``s_e`` about
    the model moment's root; SNR above 30) and in ``reference``, with finite
    moments; when fewer than five are, every star with finite moments.
    """
    n = t.shape[1]
    count = 0
    for k in range(n):
        finite = math.isfinite(t[8, k]) and math.isfinite(t[13, k])
        bright = math.sqrt(t[6, k]) < math.sqrt(2.0 * t[12, k]) / _REFERENCE_SNR
        out[k] = finite and bright and reference[k]
        count += out[k]
    if count < _REFERENCE_MIN:
        for k in range(n):
            out[k] = math.isfinite(t[8, k]) and math.isfinite(t[13, k])


@numba.njit(**_EXACT)
def _fmax(a, b):  # pragma: no cover - compiled
    """``numpy.fmax``: the larger, ignoring a NaN."""
    if math.isnan(a):
        return b
    if math.isnan(b):
        return a
    return a if a >= b else b


@numba.njit(**_EXACT)
def _minimum(a, b):  # pragma: no cover - compiled
    """``numpy.minimum``: the smaller, NaN if either is."""
    if math.isnan(a) or math.isnan(b):
        return math.nan
    return a if a <= b else b


@numba.njit(**_EXACT)
def _positive_part(a):  # pragma: no cover - compiled
    """``numpy.maximum(a, 0)`` (NaN stays NaN)."""
    return 0.0 if a < 0.0 else a


@numba.njit(**_EXACT)
def _chi2_quantile(dof, z):  # pragma: no cover - compiled
    """Wilson-Hilferty quantile of chi-square / dof at the normal quantile ``z``."""
    c = 2.0 / (9.0 * dof)
    q = 1.0 - c + z * math.sqrt(c)
    return q * q * q


@numba.njit(**_EXACT)
def _intrinsic_excess(exx, eyy, exy, model_moment):  # pragma: no cover - compiled
    """Diagonal ``(S - T)_xx, (S - T)_yy`` of the intrinsic second-moment excess.

    A Gaussian star of covariance ``S`` weighted by a circular Gaussian of
    covariance ``T = t^2 I`` has the weighted moment ``M = S T (S + T)^-1``,
    so ``S = t^2 M (t^2 I - M)^-1``; the model (``S = T``) has ``M = t^2 / 2``,
    which fixes ``t^2``.  ``M`` is the model's plus the excess ``E``; its
    eigenvalues are kept below 95 % of ``t^2`` (where the weighted moment
    saturates).
    """
    t2 = 2.0 * model_moment
    mxx, myy, mxy = model_moment + exx, model_moment + eyy, exy
    half_tr = 0.5 * (mxx + myy)
    rad = math.hypot(0.5 * (mxx - myy), mxy)
    theta = 0.5 * math.atan2(2.0 * mxy, mxx - myy)
    c2, s2 = math.cos(theta) ** 2, math.sin(theta) ** 2
    cap = _MAX_MOMENT_FRACTION * t2
    lam1 = _minimum(half_tr + rad, cap)
    lam2 = _minimum(half_tr - rad, cap)
    d1 = lam1 * t2 / (t2 - lam1) - t2
    d2 = lam2 * t2 / (t2 - lam2) - t2
    return d1 * c2 + d2 * s2, d1 * s2 + d2 * c2


@numba.njit(**_EXACT)
def _reference_spread(t, local, ref):  # pragma: no cover - compiled
    """Per quantity of the companion test, the reference stars' spread about
    their local median beyond their own measurement noise (1.4826 MAD, in
    quadrature); zeros with fewer than five reference stars."""
    spread = np.zeros(3)
    n_ref = 0
    for k in range(ref.size):
        n_ref += ref[k]
    if n_ref < _REFERENCE_MIN:
        return spread
    dev = np.empty(n_ref)
    noise2 = np.empty(n_ref)
    for q in range(3):
        c = 0
        for k in range(ref.size):
            if ref[k]:
                dev[c] = abs(t[_VALUE_ROWS[q], k] - local[q, k])
                noise2[c] = t[_NOISE_ROWS[q], k] ** 2
                c += 1
        mad = _MAD_TO_SIGMA * median_of_sorted(np.sort(dev))
        excess = mad * mad - median_of_sorted(np.sort(noise2))
        spread[q] = math.sqrt(0.0 if excess < 0.0 else excess)
    return spread


@numba.njit(**_EXACT)
def combine_terms(
    t, sigma_x, sigma_y, saturated, local, ref, use, z_residual, chi2_companion, out
):  # pragma: no cover - compiled
    """Every term applied to the method's sigmas: ``out`` (3, N) = sigma_x,
    sigma_y, sigma (px).

    ``t``: the per-star terms (rows :data:`TERM_ROWS`); ``saturated``: the
    stamps' saturated pixels (N, S, S): a saturated star's clipped core is no
    residual or companion, it keeps the method's sigma (with PRNU and floor);
    ``local``: the local reference of (trace, e1, e2) (3, N); ``ref``: the
    reference stars; ``use``: the terms applied, (prnu, residual, companion,
    floor) as booleans.  The residual variance factor ``rho`` applies beyond
    its null quantile at ``z_residual``; the companion's diagonal excess
    when the chi-square of its excess moments exceeds ``chi2_companion`` with
    a positive trace.
    """
    use_prnu, use_residual, use_companion, use_floor = use[0], use[1], use[2], use[3]
    spread2 = _reference_spread(t, local, ref) ** 2 if use_companion else np.zeros(3)
    n, s = t.shape[1], saturated.shape[1]
    for k in range(n):
        sat = False
        for i in range(s):
            for j in range(s):
                sat |= saturated[k, i, j]  # no branch per pixel: it vectorises
        vx, vy = sigma_x[k] ** 2, sigma_y[k] ** 2
        if use_prnu:
            vx *= t[0, k] if math.isfinite(t[0, k]) else 1.0
            vy *= t[1, k] if math.isfinite(t[1, k]) else 1.0
        if use_floor:
            vx = _fmax(vx, t[6, k])
            vy = _fmax(vy, t[7, k])
        if use_residual and not sat:
            if t[2, k] > _chi2_quantile(t[4, k], z_residual):
                vx *= t[2, k]
            if t[3, k] > _chi2_quantile(t[5, k], z_residual):
                vy *= t[3, k]
        if use_companion and not sat:
            tr = t[13, k] - local[0, k]
            e1 = t[8, k] - local[1, k]
            e2 = t[9, k] - local[2, k]
            chi2 = (
                tr**2 / (t[14, k] ** 2 + spread2[0])
                + e1**2 / (t[10, k] ** 2 + spread2[1])
                + e2**2 / (t[11, k] ** 2 + spread2[2])
            )
            if chi2 > chi2_companion and tr > 0:
                dxx, dyy = _intrinsic_excess(0.5 * (tr + e1), 0.5 * (tr - e1), 0.5 * e2, t[12, k])
                vx += _positive_part(dxx)
                vy += _positive_part(dyy)
        out[0, k] = math.sqrt(vx)
        out[1, k] = math.sqrt(vy)
        out[2, k] = math.sqrt(0.5 * (vx + vy))
