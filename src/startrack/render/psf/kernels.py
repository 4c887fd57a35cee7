"""Compiled star-drawing kernels: postage stamps added into the frame's canvas.

Every kernel walks the stars in order, and each star's stamp row by row, and
adds ``float32(value)`` into the float32 canvas, so the canvas is a pure
function of its inputs (no threads, no reordering): the same bytes on any
machine and for any thread count.  Each kernel also returns every star's
peak (largest expected electrons in an on-detector pixel, 0 when none is on
the detector).  A value is formed in float64 in the same order as the numpy
expressions it replaced (``((cy * w) * cx) * electrons``), so the canvas is
bit-identical to the former ``np.add.at`` scatter for unsmeared stars.

Kernels (``njit(cache=True, nogil=True)``, no Python objects):

* :func:`add_separable` -- stamps that are sums of outer products
  ``sum_k w_k cy_k (x) cx_k`` (the pixel-integrated Gaussian);
* :func:`add_stamps` -- precomputed stamps (any PSF's :meth:`~.PSF.draw`);
* :func:`add_moffat` -- the Moffat profile integrated by Gauss-Legendre
  quadrature inside each pixel;
* :func:`add_sampled` -- oversampled effective-PSF stamps (cubic B-spline
  coefficients) of up to four field nodes blended bilinearly
  (:class:`~startrack.render.psf.sampled.SampledPSF`), and
  :func:`sampled_stamps`, the same as unit-flux float64 stamps.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = [
    "add_moffat",
    "add_sampled",
    "add_separable",
    "add_stamps",
    "bspline3_weights",
    "sampled_stamps",
]


@numba.njit(cache=True, nogil=True)
def _add_one(canvas, stamp, e, x0, y0):
    """Add ``stamp * e`` (ny, nx) at ``(y0, x0)``, off-canvas pixels skipped; its largest value.

    The one inner loop of every kernel: each value is ``stamp[r, c] * e``,
    formed in float64 and added as float32 in row order.
    """
    h, wd = canvas.shape
    ny, nx = stamp.shape
    best = 0.0
    for r in range(ny):
        yy = y0 + r
        if yy < 0 or yy >= h:
            continue
        for c in range(nx):
            xx = x0 + c
            if xx < 0 or xx >= wd:
                continue
            v = stamp[r, c] * e
            canvas[yy, xx] += np.float32(v)
            if v > best:
                best = v
    return best


@numba.njit(cache=True, nogil=True)
def add_separable(canvas, cx, cy, w, electrons, x0, y0, peak):
    """Add ``electrons[i] * sum_k (cy[i, k, r] w[i, k]) cx[i, k, c]`` at ``(y0 + r, x0 + c)``.

    ``cx`` (N, K, nx) and ``cy`` (N, K, ny) are 1-D pixel fractions, ``w`` (N, K)
    the sub-exposure weights; pixels off the canvas are skipped.  ``peak`` (N,)
    receives each star's largest on-canvas value.
    """
    n, k, nx = cx.shape
    ny = cy.shape[2]
    stamp = np.empty((ny, nx))
    for i in range(n):
        for r in range(ny):
            for c in range(nx):
                if k == 1:
                    v = (cy[i, 0, r] * w[i, 0]) * cx[i, 0, c]
                else:
                    v = 0.0
                    for j in range(k):
                        v += (cy[i, j, r] * w[i, j]) * cx[i, j, c]
                stamp[r, c] = v
        peak[i] = _add_one(canvas, stamp, electrons[i], x0[i], y0[i])


@numba.njit(cache=True, nogil=True)
def add_stamps(canvas, stamps, electrons, x0, y0, peak):
    """Add ``electrons[i] * stamps[i]`` (N, ny, nx) at ``(y0[i], x0[i])``; peaks into ``peak``."""
    for i in range(stamps.shape[0]):
        peak[i] = _add_one(canvas, stamps[i], electrons[i], x0[i], y0[i])


@numba.njit(cache=True, nogil=True)
def _moffat(t, beta, ibeta):
    # (1 + r^2/a^2)^-beta with t = 1 + r^2/a^2; integer beta by multiplication.
    if ibeta > 0:
        inv = 1.0 / t
        p = inv
        for _ in range(ibeta - 1):
            p *= inv
        return p
    return t ** (-beta)


@numba.njit(cache=True, nogil=True)
def add_moffat(
    canvas, x, y, w, inv_a2, norm, beta, ibeta, nodes, qw, electrons, x0, y0, nx, ny, peak
):
    """Moffat stamps by Gauss-Legendre quadrature in each pixel, added into ``canvas``.

    ``x, y`` (N, K) star centres relative to each stamp's pixel [0, 0], ``w``
    (N, K) sub-exposure weights, ``inv_a2`` and ``norm`` (N,) ``1/a^2`` and
    ``(beta - 1)/(pi a^2)``; ``nodes, qw`` the quadrature on [-1/2, 1/2].
    """
    n, k = x.shape
    q = nodes.size
    stamp = np.empty((ny, nx))
    for i in range(n):
        for r in range(ny):
            for c in range(nx):
                total = 0.0
                for j in range(k):
                    acc = 0.0
                    for a in range(q):
                        dy = r + nodes[a] - y[i, j]
                        dy2 = dy * dy * inv_a2[i]
                        row = 0.0
                        for b in range(q):
                            dx = c + nodes[b] - x[i, j]
                            row += qw[b] * _moffat(1.0 + dx * dx * inv_a2[i] + dy2, beta, ibeta)
                        acc += qw[a] * row
                    total += w[i, j] * acc
                stamp[r, c] = total * norm[i]
        peak[i] = _add_one(canvas, stamp, electrons[i], x0[i], y0[i])


@numba.njit(cache=True, nogil=True)
def bspline3_weights(t):
    """The four cubic B-spline weights at fractional offset ``t`` in [0, 1)."""
    s = 1.0 - t
    w0 = s * s * s / 6.0
    w1 = (3.0 * t * t * t - 6.0 * t * t + 4.0) / 6.0
    w2 = (-3.0 * t * t * t + 3.0 * t * t + 3.0 * t + 1.0) / 6.0
    w3 = t * t * t / 6.0
    return w0, w1, w2, w3


@numba.njit(cache=True, nogil=True)
def _axis_weights(pos, oversampling, centre, m_size, idx, wts):
    """B-spline base index and weights along one axis for stamp pixels 0..len(idx)-1.

    The grid coordinate of pixel ``p`` is ``(p - pos) * oversampling + centre``;
    ``idx[p] = -1`` when the 4-tap support leaves the coefficient array.
    """
    for p in range(idx.size):
        g = (p - pos) * oversampling + centre
        f = np.floor(g)
        i0 = int(f)
        if i0 < 1 or i0 + 2 >= m_size:
            idx[p] = -1
            continue
        idx[p] = i0 - 1
        wts[p, 0], wts[p, 1], wts[p, 2], wts[p, 3] = bspline3_weights(g - f)


@numba.njit(cache=True, nogil=True)
def _sampled_pixel(coef, nodes_i, node_w_i, w_i, ix, iy, wx, wy, r, c):
    """Unit-flux value of one stamp pixel: sub-exposures x field nodes x 4x4 spline taps."""
    total = 0.0
    for j in range(w_i.size):
        by = iy[j, r]
        bx = ix[j, c]
        if by < 0 or bx < 0:
            continue
        acc = 0.0
        for m in range(4):
            nw = node_w_i[m]
            if nw == 0.0:
                continue
            node = nodes_i[m]
            s = 0.0
            for a in range(4):
                s += wy[j, r, a] * (
                    wx[j, c, 0] * coef[node, by + a, bx]
                    + wx[j, c, 1] * coef[node, by + a, bx + 1]
                    + wx[j, c, 2] * coef[node, by + a, bx + 2]
                    + wx[j, c, 3] * coef[node, by + a, bx + 3]
                )
            acc += nw * s
        total += w_i[j] * acc
    return total


@numba.njit(cache=True, nogil=True)
def _star_weights(x_i, y_i, oversampling, centre, m_size, ix, iy, wx, wy):
    for j in range(x_i.size):
        _axis_weights(x_i[j], oversampling, centre, m_size, ix[j], wx[j])
        _axis_weights(y_i[j], oversampling, centre, m_size, iy[j], wy[j])


@numba.njit(cache=True, nogil=True)
def add_sampled(
    canvas, coef, centre, oversampling, nodes, node_w, x, y, w, electrons, x0, y0, nx, ny, peak
):
    """Effective-PSF stamps (cubic B-spline on an oversampled grid) added into ``canvas``.

    ``coef`` (n_nodes, M, M) B-spline coefficients of each field node's
    pixel-integrated PSF sampled at ``1/oversampling`` px, whose reference
    (chief-ray) point is at grid coordinate ``centre`` on both axes;
    ``nodes`` and ``node_w`` (N, 4) the nodes each star blends and their
    bilinear weights; ``x, y`` (N, K) star centres relative to each stamp's
    pixel [0, 0] and ``w`` (N, K) the sub-exposure weights.  A pixel at offset
    ``d`` from the star holds the effective PSF at ``d`` (already the integral
    over the pixel); outside the coefficient array the PSF is zero.
    """
    k = x.shape[1]
    m_size = coef.shape[1]
    ix, iy = np.empty((k, nx), np.int64), np.empty((k, ny), np.int64)
    wx, wy = np.empty((k, nx, 4)), np.empty((k, ny, 4))
    stamp = np.empty((ny, nx))
    for i in range(x.shape[0]):
        _star_weights(x[i], y[i], oversampling, centre, m_size, ix, iy, wx, wy)
        _sampled_stamp(stamp, coef, nodes[i], node_w[i], w[i], ix, iy, wx, wy)
        peak[i] = _add_one(canvas, stamp, electrons[i], x0[i], y0[i])


@numba.njit(cache=True, nogil=True)
def _sampled_stamp(stamp, coef, nodes_i, node_w_i, w_i, ix, iy, wx, wy):
    """One star's unit-flux stamp (ny, nx) from its spline weights."""
    ny, nx = stamp.shape
    for r in range(ny):
        for c in range(nx):
            stamp[r, c] = _sampled_pixel(coef, nodes_i, node_w_i, w_i, ix, iy, wx, wy, r, c)


@numba.njit(cache=True, nogil=True)
def sampled_stamps(out, coef, centre, oversampling, nodes, node_w, x, y, w):
    """:func:`add_sampled`'s unit-flux stamps written into ``out`` (N, ny, nx), float64."""
    n, ny, nx = out.shape
    k = x.shape[1]
    m_size = coef.shape[1]
    ix = np.empty((k, nx), np.int64)
    iy = np.empty((k, ny), np.int64)
    wx = np.empty((k, nx, 4))
    wy = np.empty((k, ny, 4))
    for i in range(n):
        _star_weights(x[i], y[i], oversampling, centre, m_size, ix, iy, wx, wy)
        _sampled_stamp(out[i], coef, nodes[i], node_w[i], w[i], ix, iy, wx, wy)
