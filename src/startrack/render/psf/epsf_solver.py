"""The least-squares machinery of the empirical PSF (:mod:`.empirical`).

The stars' cutouts and fits (:class:`Stars`), the sparse design of cubic
B-spline taps over every cutout pixel, the curvature penalty and the
lattice-sum constraints, the weighted solve (:class:`SplineSolver`), and the
per-star Gauss-Newton fits of position, flux and background.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import NDArray
from scipy import ndimage

from startrack.render.psf.kernels import bspline3_weights

__all__ = [
    "SplineSolver",
    "Stars",
    "bspline3_weights_np",
    "evaluate_stars",
    "fit_stars",
    "knot_samples",
    "phase_sum_constraints",
    "shift_coefficients",
    "smoothness_matrix",
    "spline_rows",
    "star_model",
]


@dataclass
class Stars:
    """Cutouts of one zone: data and variance (N, S, S), pixel origins, fits."""

    data: NDArray
    var: NDArray
    x0: NDArray  # cutout pixel [0, 0] in frame pixels
    y0: NDArray
    x: NDArray  # star centre relative to the cutout's pixel [0, 0]
    y: NDArray
    flux: NDArray
    bkg: NDArray
    noise2: NDArray  # background variance (N, S, S)
    gain: NDArray  # (N,) e- per unit: the shot noise of a signal s is s / gain


def spline_rows(x, y, size_px, oversampling, centre, m):
    """Sparse design rows: every cutout pixel of every star as 16 B-spline taps.

    Returns (rows, cols, weights) of the taps and a (N, S, S) validity mask
    (False where the 4-tap support leaves the coefficient grid).
    """
    n = x.size
    p = np.arange(size_px, dtype=float)
    gx = (p[None, :] - x[:, None]) * oversampling + centre  # (N, S)
    gy = (p[None, :] - y[:, None]) * oversampling + centre
    fx, fy = np.floor(gx), np.floor(gy)
    wx = np.stack(bspline3_weights_np(gx - fx), axis=-1)  # (N, S, 4)
    wy = np.stack(bspline3_weights_np(gy - fy), axis=-1)
    bx = fx.astype(np.int64) - 1
    by = fy.astype(np.int64) - 1
    okx = (bx >= 0) & (bx + 3 < m)
    oky = (by >= 0) & (by + 3 < m)
    valid = oky[:, :, None] & okx[:, None, :]  # (N, S_y, S_x)
    taps = np.arange(4)
    col = (by[:, :, None, None, None] + taps[None, None, None, :, None]) * m + (
        bx[:, None, :, None, None] + taps[None, None, None, None, :]
    )  # (N, Sy, Sx, 4, 4)
    wt = wy[:, :, None, :, None] * wx[:, None, :, None, :]
    return col.reshape(n, size_px, size_px, 16), wt.reshape(n, size_px, size_px, 16), valid


def bspline3_weights_np(t: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """:func:`~startrack.render.psf.kernels.bspline3_weights` on arrays."""
    return bspline3_weights.py_func(t)


def smoothness_matrix(m: int, free: NDArray) -> scipy.sparse.csr_matrix:
    """Second differences of the coefficient grid along both axes (free coefficients)."""
    d1 = scipy.sparse.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(m - 2, m))
    eye = scipy.sparse.identity(m)
    d = scipy.sparse.vstack([scipy.sparse.kron(eye, d1), scipy.sparse.kron(d1, eye)]).tocsc()
    return d[:, free].tocsc()


def phase_sum_constraints(m: int, oversampling: int, free: NDArray) -> scipy.sparse.csr_matrix:
    """Constraints ``G c = 0``: every pixel phase's lattice sum of coefficients equal.

    The lattice sum ``sum_k E(k - phi)`` of a spline effective PSF is
    ``sum_r C_r P_r(phi)`` with ``C_r`` the sum of the coefficients of residue
    class ``r = (ix mod o, iy mod o)`` and ``sum_r P_r = 1``: all ``C_r``
    equal makes it the same at every phase.  Rows: class ``r`` minus class 0.
    """
    o = oversampling
    iy, ix = np.divmod(free, m)
    cls = (iy % o) * o + (ix % o)
    n_cls = o * o
    if n_cls == 1:
        return scipy.sparse.csr_matrix((0, free.size))
    rows, cols, vals = [], [], []
    j = np.arange(free.size)
    for r in range(1, n_cls):
        sel = cls == r
        rows += [np.full(sel.sum(), r - 1), np.full((cls == 0).sum(), r - 1)]
        cols += [j[sel], j[cls == 0]]
        vals += [np.ones(sel.sum()), -np.ones((cls == 0).sum())]
    return scipy.sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(n_cls - 1, free.size),
    )


class SplineSolver:
    """Weighted linear least-squares B-spline coefficients of one zone's stars.

    The PSF vanishes outside the cutout's inscribed circle (free coefficients
    inside it only); a curvature penalty (second differences along both
    axes) relative to the data's weight fills what the stars constrain badly.
    """

    def __init__(self, size_px: int, oversampling: int):
        m = size_px * oversampling + 1
        self.m, self.size_px, self.oversampling = m, size_px, oversampling
        self.centre = (m - 1) / 2.0
        self.gg = (np.arange(m) - self.centre) / oversampling  # px from the grid's centre
        radius = (size_px - 1) / 2.0
        free = (np.hypot(self.gg[:, None], self.gg[None, :]) <= radius).ravel()
        self.free_idx = np.flatnonzero(free)
        self.remap = np.full(m * m, -1, np.int64)
        self.remap[self.free_idx] = np.arange(self.free_idx.size)
        smooth = smoothness_matrix(m, free)
        self.reg = (smooth.T @ smooth).tocsc()
        self.phase_sums = phase_sum_constraints(m, oversampling, self.free_idx)

    def __call__(self, st: Stars, use: NDArray, smoothing: float) -> NDArray:
        """Unit-flux coefficient grid (M, M) from the stars' pixels ``use``."""
        m, o = self.m, self.oversampling
        col, wt, valid = spline_rows(st.x, st.y, self.size_px, o, self.centre, m)
        use = valid & use
        sig = np.sqrt(st.var)
        rhs = ((st.data - st.bkg[:, None, None]) / sig)[use]
        c = self.remap[col[use]]  # (R, 16); -1 outside the free disc
        v = wt[use] * (st.flux[:, None, None, None] / sig[..., None])[use]
        v[c < 0] = 0.0
        rows = np.repeat(np.arange(rhs.size), 16)
        a = scipy.sparse.csr_matrix(
            (v.ravel(), (rows, np.maximum(c, 0).ravel())), shape=(rhs.size, self.free_idx.size)
        )
        # Normal equations (sparse, banded: a coefficient meets its 7x7 neighbours).
        ata = (a.T @ a).tocsc()
        lam2 = smoothing * ata.diagonal().mean() / max(self.reg.diagonal().mean(), 1e-300)
        h = (ata + lam2 * self.reg).tocsc()
        g = self.phase_sums * math.sqrt(h.diagonal().mean())  # scaled like h: a stable pivot
        n_c = g.shape[0]
        kkt = scipy.sparse.bmat([[h, g.T], [g, None]], format="csc")
        rhs_kkt = np.concatenate([a.T @ rhs, np.zeros(n_c)])
        sol = scipy.sparse.linalg.spsolve(kkt, rhs_kkt)[: self.free_idx.size]
        coef = np.zeros(m * m)
        coef[self.free_idx] = sol
        grid = coef.reshape(m, m)
        return grid / (knot_samples(grid).sum() / o**2)  # unit flux


def knot_samples(coef: NDArray) -> NDArray:
    """Values of a cubic B-spline at its knots: ``(c[-1] + 4 c + c[+1]) / 6`` per axis."""
    k = np.array([1.0, 4.0, 1.0]) / 6.0
    out = ndimage.convolve1d(coef, k, axis=0, mode="constant")
    return ndimage.convolve1d(out, k, axis=1, mode="constant")


def shift_coefficients(coef: NDArray, dx: float, dy: float) -> NDArray:
    """Coefficients of the spline moved by ``(-dx, -dy)`` samples (its point ``(dx, dy)`` to 0)."""
    m = coef.shape[0]
    yy, xx = np.mgrid[0:m, 0:m].astype(float)
    vals = ndimage.map_coordinates(
        coef, [yy + dy, xx + dx], order=3, prefilter=False, mode="constant"
    )
    return ndimage.spline_filter(vals, order=3, mode="mirror")


def evaluate_stars(coef, st: Stars, size_px, oversampling, centre, dx=0.0, dy=0.0) -> NDArray:
    p = np.arange(size_px, dtype=float)
    gx = (p[None, None, :] - st.x[:, None, None] - dx) * oversampling + centre
    gy = (p[None, :, None] - st.y[:, None, None] - dy) * oversampling + centre
    gx, gy = np.broadcast_arrays(gx, gy)
    return ndimage.map_coordinates(coef, [gy, gx], order=3, prefilter=False, mode="constant")


def star_model(st: Stars, coef, size_px, oversampling, centre) -> NDArray:
    e = evaluate_stars(coef, st, size_px, oversampling, centre)
    return st.flux[:, None, None] * e + st.bkg[:, None, None]


def fit_stars(st: Stars, coef, size_px, oversampling, centre, use) -> None:
    """Gauss-Newton steps for every star's (x, y, flux, background) at once."""
    eps = 1e-3  # px: central differences of a C2 spline
    w = use / st.var
    for _ in range(3):
        e = evaluate_stars(coef, st, size_px, oversampling, centre)
        ex = (
            evaluate_stars(coef, st, size_px, oversampling, centre, dx=eps)
            - evaluate_stars(coef, st, size_px, oversampling, centre, dx=-eps)
        ) / (2 * eps)
        ey = (
            evaluate_stars(coef, st, size_px, oversampling, centre, dy=eps)
            - evaluate_stars(coef, st, size_px, oversampling, centre, dy=-eps)
        ) / (2 * eps)
        f = st.flux[:, None, None]
        jac = np.stack([f * ex, f * ey, e, np.ones_like(e)], axis=-1)  # d model / d(x, y, F, b)
        r = st.data - (f * e + st.bkg[:, None, None])
        jtw = jac * w[..., None]
        normal = np.einsum("nyxi,nyxj->nij", jtw, jac) + 1e-12 * np.eye(4)
        step = np.linalg.solve(normal, np.einsum("nyxi,nyx->ni", jtw, r)[..., None])[..., 0]
        step[:, :2] = np.clip(step[:, :2], -0.5, 0.5)
        st.x += step[:, 0]
        st.y += step[:, 1]
        st.flux += step[:, 2]
        st.bkg += step[:, 3]
