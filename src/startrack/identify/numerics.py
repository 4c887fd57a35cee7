"""Compiled numerical primitives of identification: Wahba's problem, binomial tail, sorts.

Every function here is ``numba.njit(cache=True)`` and takes plain arrays, so
the search kernels (:mod:`startrack.identify.triangle`, ``patterns_search``,
``tracking``, ``verify``) call them without leaving compiled code.

Wahba's problem is solved by Davenport's q-method: the optimal quaternion is
the eigenvector of the largest eigenvalue of the symmetric 4x4 matrix ``K``
built from ``B = sum w b r^T`` (Markley & Crassidis 2014, sec. 5.5).  A cyclic
Jacobi iteration diagonalises ``K`` to rounding in a few sweeps; it has no
singular attitudes (unlike QUEST near 180 deg) and gives the same rotation as
the SVD method (:func:`startrack.attitude.wahba_svd`) to ~1e-12, at a small
fraction of a LAPACK call's overhead.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "angle_between",
    "binomial_sf",
    "matrix_quat",
    "matrix_rotvec",
    "propagate_prior",
    "rotvec_matrix",
    "sort_small",
    "stable_argsort",
    "triad_matrix",
    "wahba_matrix",
]


@njit(cache=True, nogil=True)
def _jacobi_max_eigvec(k: np.ndarray) -> np.ndarray:
    """Unit eigenvector of the largest eigenvalue of a symmetric 4x4 matrix (cyclic Jacobi)."""
    a = k.copy()
    v = np.eye(4)
    for _sweep in range(30):
        off = 0.0
        for p in range(3):
            for q in range(p + 1, 4):
                off += a[p, q] * a[p, q]
        scale = 0.0
        for p in range(4):
            scale += a[p, p] * a[p, p]
        if off <= 1e-30 * (scale + 1e-300):
            break
        for p in range(3):
            for q in range(p + 1, 4):
                apq = a[p, q]
                if apq == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for r in range(4):
                    arp = a[r, p]
                    arq = a[r, q]
                    a[r, p] = c * arp - s * arq
                    a[r, q] = s * arp + c * arq
                for r in range(4):
                    apr = a[p, r]
                    aqr = a[q, r]
                    a[p, r] = c * apr - s * aqr
                    a[q, r] = s * apr + c * aqr
                for r in range(4):
                    vrp = v[r, p]
                    vrq = v[r, q]
                    v[r, p] = c * vrp - s * vrq
                    v[r, q] = s * vrp + c * vrq
    best = 0
    for p in range(1, 4):
        if a[p, p] > a[best, best]:
            best = p
    out = np.empty(4)
    n = 0.0
    for r in range(4):
        out[r] = v[r, best]
        n += out[r] * out[r]
    n = math.sqrt(n)
    for r in range(4):
        out[r] /= n
    return out


@njit(cache=True, nogil=True)
def wahba_matrix(b: np.ndarray, r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotation ``M`` minimising ``sum_i w_i |b_i - M r_i|^2`` (q-method).

    Parameters
    ----------
    b, r : ndarray, shape (N, 3)
        Camera-frame and reference (ICRS) unit vectors.
    w : ndarray, shape (N,)
        Non-negative weights (an empty array: all ones).

    Returns
    -------
    ndarray, shape (3, 3)
        ``R_cam_from_icrs``.
    """
    bm = np.zeros((3, 3))
    n = b.shape[0]
    unit = w.shape[0] == 0
    for i in range(n):
        wi = 1.0 if unit else w[i]
        for p in range(3):
            for q in range(3):
                bm[p, q] += wi * b[i, p] * r[i, q]
    sigma = bm[0, 0] + bm[1, 1] + bm[2, 2]
    k = np.empty((4, 4))
    for p in range(3):
        for q in range(3):
            k[p, q] = bm[p, q] + bm[q, p]
        k[p, p] -= sigma
    z0 = bm[1, 2] - bm[2, 1]
    z1 = bm[2, 0] - bm[0, 2]
    z2 = bm[0, 1] - bm[1, 0]
    k[0, 3] = k[3, 0] = z0
    k[1, 3] = k[3, 1] = z1
    k[2, 3] = k[3, 2] = z2
    k[3, 3] = sigma
    q = _jacobi_max_eigvec(k)
    q1, q2, q3, q4 = q[0], q[1], q[2], q[3]
    # Attitude matrix of the quaternion (vector part first), Markley's convention.
    m = np.empty((3, 3))
    m[0, 0] = q1 * q1 - q2 * q2 - q3 * q3 + q4 * q4
    m[0, 1] = 2.0 * (q1 * q2 + q3 * q4)
    m[0, 2] = 2.0 * (q1 * q3 - q2 * q4)
    m[1, 0] = 2.0 * (q1 * q2 - q3 * q4)
    m[1, 1] = -q1 * q1 + q2 * q2 - q3 * q3 + q4 * q4
    m[1, 2] = 2.0 * (q2 * q3 + q1 * q4)
    m[2, 0] = 2.0 * (q1 * q3 + q2 * q4)
    m[2, 1] = 2.0 * (q2 * q3 - q1 * q4)
    m[2, 2] = -q1 * q1 - q2 * q2 + q3 * q3 + q4 * q4
    return m


@njit(cache=True, nogil=True)
def _triad(src: np.ndarray) -> np.ndarray:
    """Orthonormal triad (rows) of the first two vectors of ``src``."""
    t = np.empty((3, 3))
    for d in range(3):
        t[0, d] = src[0, d]
    c0 = src[0, 1] * src[1, 2] - src[0, 2] * src[1, 1]
    c1 = src[0, 2] * src[1, 0] - src[0, 0] * src[1, 2]
    c2 = src[0, 0] * src[1, 1] - src[0, 1] * src[1, 0]
    nn = max(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), 1e-300)
    t[1, 0], t[1, 1], t[1, 2] = c0 / nn, c1 / nn, c2 / nn
    t[2, 0] = t[0, 1] * t[1, 2] - t[0, 2] * t[1, 1]
    t[2, 1] = t[0, 2] * t[1, 0] - t[0, 0] * t[1, 2]
    t[2, 2] = t[0, 0] * t[1, 1] - t[0, 1] * t[1, 0]
    return t


@njit(cache=True, nogil=True)
def triad_matrix(b: np.ndarray, r: np.ndarray) -> np.ndarray:
    """TRIAD attitude from the first two rows of ``b`` (camera) and ``r`` (reference).

    Exact for the first pair, the second fixes the rotation about it (Shuster
    & Oh 1981); a tenth of the q-method's cost, for screening hypotheses.
    """
    tb = _triad(b)
    tr = _triad(r)
    # M = sum_k tb_k tr_k^T maps the reference triad onto the camera triad.
    m = np.empty((3, 3))
    for p in range(3):
        for q in range(3):
            m[p, q] = tb[0, p] * tr[0, q] + tb[1, p] * tr[1, q] + tb[2, p] * tr[2, q]
    return m


@njit(cache=True, nogil=True)
def angle_between(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float) -> float:
    """Angle between two unit vectors, rad (atan2 of |cross| and dot: exact at small angles)."""
    c0 = a1 * b2 - a2 * b1
    c1 = a2 * b0 - a0 * b2
    c2 = a0 * b1 - a1 * b0
    return math.atan2(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), a0 * b0 + a1 * b1 + a2 * b2)


@njit(cache=True, nogil=True)
def binomial_sf(m: int, n: int, p: float) -> float:
    """``P(X >= m)`` for ``X ~ Binomial(n, p)`` (the tail of the false-match bound).

    Summed in log space from whichever end is shorter; equals
    ``scipy.special.bdtrc(m - 1, n, p)`` to ~1e-12 relative.
    """
    if m <= 0:
        return 1.0
    if m > n:
        return 0.0
    if p <= 0.0:
        return 0.0
    if p >= 1.0:
        return 1.0
    lp = math.log(p)
    lq = math.log1p(-p)
    lgn = math.lgamma(n + 1.0)
    mode = (n + 1) * p
    if m > mode:
        # Terms decrease from k = m on: sum until they stop mattering.
        total = 0.0
        for kk in range(m, n + 1):
            t = math.exp(
                lgn - math.lgamma(kk + 1.0) - math.lgamma(n - kk + 1.0) + kk * lp + (n - kk) * lq
            )
            total += t
            if t < 1e-17 * total:
                break
        return min(1.0, total)
    head = 0.0
    for kk in range(0, m):
        head += math.exp(
            lgn - math.lgamma(kk + 1.0) - math.lgamma(n - kk + 1.0) + kk * lp + (n - kk) * lq
        )
    return min(1.0, max(0.0, 1.0 - head))


@njit(cache=True, nogil=True)
def stable_argsort(keys: np.ndarray) -> np.ndarray:
    """Indices that sort ``keys`` (float64) ascending, ties in input order (merge sort).

    A small hand-written sort: numpy's sorts cost seconds of compile time each
    inside numba, this one a fraction.
    """
    n = keys.shape[0]
    if n < 2:
        return np.arange(n)
    # Two rows used alternately as source and destination (no array swaps in
    # the loop: reassigned arrays are slow in numba).
    buf = np.empty((2, n), dtype=np.int64)
    for i in range(n):
        buf[0, i] = i
    # Insertion-sorted runs of 16, then bottom-up merges.
    run = 16
    for lo in range(0, n, run):
        hi = min(lo + run, n)
        for i in range(lo + 1, hi):
            v = buf[0, i]
            j = i - 1
            while j >= lo and keys[buf[0, j]] > keys[v]:
                buf[0, j + 1] = buf[0, j]
                j -= 1
            buf[0, j + 1] = v
    src = 0
    width = run
    while width < n:
        dst = 1 - src
        for lo in range(0, n, 2 * width):
            mid = min(lo + width, n)
            hi = min(lo + 2 * width, n)
            i, j, k = lo, mid, lo
            while i < mid and j < hi:
                if keys[buf[src, j]] < keys[buf[src, i]]:
                    buf[dst, k] = buf[src, j]
                    j += 1
                else:
                    buf[dst, k] = buf[src, i]
                    i += 1
                k += 1
            while i < mid:
                buf[dst, k] = buf[src, i]
                i += 1
                k += 1
            while j < hi:
                buf[dst, k] = buf[src, j]
                j += 1
                k += 1
        src = dst
        width *= 2
    return buf[src].copy()


@njit(cache=True, nogil=True)
def sort_small(a: np.ndarray) -> None:
    """Sort a short float64 array in place (insertion sort)."""
    for i in range(1, a.shape[0]):
        v = a[i]
        j = i - 1
        while j >= 0 and a[j] > v:
            a[j + 1] = a[j]
            j -= 1
        a[j + 1] = v


@njit(cache=True, nogil=True)
def rotvec_matrix(v: np.ndarray) -> np.ndarray:
    """Matrix of the rotation by the rotation vector ``v`` (rad): scipy's ``from_rotvec``.

    Rodrigues' formula, with the series of its coefficients below 1e-4 rad.
    """
    x, y, z = v[0], v[1], v[2]
    th2 = x * x + y * y + z * z
    if th2 < 1e-8:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    m = np.empty((3, 3))
    m[0, 0] = 1.0 - b * (y * y + z * z)
    m[1, 1] = 1.0 - b * (x * x + z * z)
    m[2, 2] = 1.0 - b * (x * x + y * y)
    m[0, 1] = b * x * y - a * z
    m[1, 0] = b * x * y + a * z
    m[0, 2] = b * x * z + a * y
    m[2, 0] = b * x * z - a * y
    m[1, 2] = b * y * z - a * x
    m[2, 1] = b * y * z + a * x
    return m


@njit(cache=True, nogil=True)
def propagate_prior(last: np.ndarray, w0: np.ndarray, w1: np.ndarray, n_rates: int, dt: float):
    """``Rot(-w dt) @ last`` with ``w`` the mean of the first ``n_rates`` of ``w0, w1`` (rad/s).

    A tracked sequence's prior propagation (:class:`startrack.pipeline.run.tracking.Tracker`)
    in one compiled call; ``n_rates`` is 1 (``w0`` alone) or 2.
    """
    v = np.empty(3)
    for d in range(3):
        w = 0.5 * (w0[d] + w1[d]) if n_rates == 2 else w0[d] + w1[d]
        v[d] = -w * dt
    return rotvec_matrix(v) @ last


@njit(cache=True, nogil=True)
def matrix_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` of a rotation matrix (scipy's order), ``w >= 0``.

    Shepperd's method: the largest of ``w, x, y, z`` is taken from the
    diagonal, the others from the off-diagonal sums (no loss of precision).
    """
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    q = np.empty(4)
    if tr >= m[0, 0] and tr >= m[1, 1] and tr >= m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q[3] = 0.25 * s
        q[0] = (m[2, 1] - m[1, 2]) / s
        q[1] = (m[0, 2] - m[2, 0]) / s
        q[2] = (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        q[0] = 0.25 * s
        q[3] = (m[2, 1] - m[1, 2]) / s
        q[1] = (m[0, 1] + m[1, 0]) / s
        q[2] = (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] >= m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 - m[0, 0] + m[1, 1] - m[2, 2], 0.0))
        q[1] = 0.25 * s
        q[3] = (m[0, 2] - m[2, 0]) / s
        q[0] = (m[0, 1] + m[1, 0]) / s
        q[2] = (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 - m[0, 0] - m[1, 1] + m[2, 2], 0.0))
        q[2] = 0.25 * s
        q[3] = (m[1, 0] - m[0, 1]) / s
        q[0] = (m[0, 2] + m[2, 0]) / s
        q[1] = (m[1, 2] + m[2, 1]) / s
    nn = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sign = -1.0 if q[3] < 0.0 else 1.0
    for d in range(4):
        q[d] = sign * q[d] / nn
    return q


@njit(cache=True, nogil=True)
def matrix_rotvec(m: np.ndarray) -> np.ndarray:
    """Rotation vector (rad, angle <= pi) of a rotation matrix: scipy's ``as_rotvec``."""
    q = matrix_quat(m)
    s = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
    angle = 2.0 * math.atan2(s, q[3])
    # angle / sin(angle / 2), its series near zero.
    scale = 2.0 + angle * angle / 12.0 if s < 1e-6 else angle / s
    out = np.empty(3)
    for d in range(3):
        out[d] = scale * q[d]
    return out
