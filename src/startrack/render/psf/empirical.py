"""The empirical PSF: an effective PSF built from the stars of real (or rendered) frames.

Per frame, :func:`startrack.centroid.find_stars` detects and centroids the
stars; the clean ones (no flag: not saturated, blended, at the edge or
failed), bright enough (``snr >= min_snr``) and isolated (no other detection
within a cutout's width) are cut out of the background-subtracted image
(:func:`startrack.centroid.estimate_background`'s mesh).  With
``grid_nodes > 1`` the detector is split into ``grid_nodes x grid_nodes``
zones, each with its own effective PSF at the zone's centre: a PSF grid in
detector pixels.  Two builders (Anderson & King 2000's effective PSF):

* ``"lsq"`` (default) -- the PSF in the renderer's own representation, cubic
  B-spline coefficients on the ``1/oversampling`` px grid
  (:class:`~startrack.render.psf.sampled.SampledPSF`), fitted to every pixel
  of every star by weighted linear least squares (sparse, ``scipy.sparse.
  linalg.spsolve`` on the normal equations), alternating with per-star
  Gauss-Newton fits of position, flux and a local background; the PSF
  vanishes outside the cutout's inscribed circle (which fixes the
  background/pedestal degeneracy), its lattice sums are held equal at every
  pixel phase (``sum_k E(k - phi)`` the same for all ``phi``, as for any
  pixel-integrated PSF on pixels that tile the plane: this fixes the flux
  one, a modulation of the PSF periodic in the pixel phase that the stars'
  fluxes absorb -- noiseless spot, true positions, no penalty, 8/px: 1.09 %
  of the peak off without it, 0.05 % with; equality constraints solved with
  the normal equations as one sparse KKT system) and it is re-centred on its
  windowed centroid after each pass (which fixes the shift one; the window
  keeps the noisy far wings out of it).  A curvature penalty is annealed from strong
  (1e2 of the data's weight) to weak (1e-2) over the passes: with a weak one
  from the start the PSF absorbs part of every star's initial position
  error and the alternation stalls (noiseless stars with 0.05 px start
  errors: 2 % of the peak off, against 0.1 % annealed).  The last solve
  uses the penalty two-fold cross-validation over the stars prefers (a
  smooth PSF wants a strong one, a sharp-edged spot a weak one).  Shot
  noise is weighted from the model, not the data.  Pixels off the model by
  more than 5 sigma (cosmic rays, hot pixels) and stars fitting far worse
  than the rest (unseen blends) are dropped, once the penalty is weak.
* ``"epsfbuilder"`` -- photutils' ``EPSFBuilder`` (iterative stacking of the
  stars' residuals, each deposited at the nearest oversampled sample, with
  a smoothing kernel); slower, and no better here.

Measured on 8 rendered frames of the default detector (largest difference
from the rendering effective PSF within 5 px, in units of its peak, at the
best sub-pixel shift and flux scale: the ePSF's origin and scale are
conventions the stars' positions and fluxes absorb; ``docs/render.md``): a
Gaussian of sigma 1.2 px, a Moffat (FWHM 3 px, beta 4) and the default
defocused optical PSF, seeds 11 and 21: the optical spot 3.3 % on both, above
the issue's 2 %.  It is not a translation (the best shift is < 0.005 px),
nor chiefly the positions' warp: with the true positions held, 3.9 % at
the cross-validated penalty, 2.9 % / 1.9 % with the final penalty forced to
1e-3 (noise then dominates: the two seeds' residual maps
correlate at 0.35, against 0.94 with the cross-validated penalty).  What is
left is the curvature penalty, which flattens the spot's sharp rim and
interior ripple (the free fit with the final penalty forced to 1e-3: 2.8 %,
seed 11), and the 4/px spline's own limit (0.9 % for the best fit of the
spot); cross-validation prefers the stronger penalty.

The result is a :class:`~startrack.render.psf.sampled.SampledPSF` (written by
:func:`~startrack.render.psf.grid_file.write_psf_fits`, read back like any
PSF grid): ``startrack render --psf psf.fits`` draws with it.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import NDArray
from scipy import ndimage

from startrack.errors import ConfigError
from startrack.render.psf.kernels import bspline3_weights
from startrack.render.psf.sampled import SampledPSF, half_max_width_px

__all__ = ["BUILDERS", "EmpiricalPSF", "fit_empirical_psf", "select_psf_stars"]

#: The ePSF builders (module docstring).
BUILDERS = ("lsq", "epsfbuilder")
_PASSES = 8
_CLIP_SIGMA = 5.0
# Outliers are clipped only once the penalty is this weak (``_fit_zone``).
_CLIP_MAX_SMOOTHING = 0.1
# Reference-point window, in units of the PSF's half-max-equivalent sigma.
_WINDOW_PER_WIDTH = 1.5
# Final curvature weights the cross-validation chooses from (relative to the data's).
_FINAL_SMOOTHING = (1e-2, 1e-1, 1.0)
# Curvature-penalty weight of each pass, relative to the data's (annealed: docstring).
_SMOOTHING = tuple(np.logspace(2.0, -2.0, _PASSES))


@dataclass(frozen=True)
class EmpiricalPSF:
    """An empirical PSF and what it was built from.

    Attributes
    ----------
    psf : SampledPSF
        The effective PSF (pixel coordinates; one node per zone).
    n_stars : ndarray of int, shape (grid_nodes, grid_nodes)
        Stars used per zone (after rejection).
    n_frames : int
    size_px : int
        Cutout size, px.
    chi2_per_pixel : ndarray, shape (grid_nodes, grid_nodes)
        Mean squared normalised residual of the kept pixels (1 for a model
        at the noise level; NaN for the ``epsfbuilder`` builder).
    """

    psf: SampledPSF
    n_stars: NDArray[np.int64]
    n_frames: int
    size_px: int
    chi2_per_pixel: NDArray[np.float64]


def select_psf_stars(table: Any, *, size_px: int, min_snr: float, shape: tuple[int, int]):
    """Indices of the clean, bright, isolated stars of a ``find_stars`` table.

    Isolated: no other detection (of any brightness) within ``size_px``
    (Chebyshev distance), so a neighbour's light never enters the cutout.
    """
    x = np.asarray(table["x_px"], float)
    y = np.asarray(table["y_px"], float)
    ok = (np.asarray(table["flags"]) == 0) & (np.asarray(table["snr"], float) >= min_snr)
    half = size_px / 2.0
    h, w = shape
    ok &= (x - half >= 0) & (x + half <= w - 1) & (y - half >= 0) & (y + half <= h - 1)
    if x.size > 1:
        from scipy.spatial import cKDTree

        tree = cKDTree(np.column_stack([x, y]))
        pairs = tree.query_pairs(float(size_px), p=np.inf, output_type="ndarray")
        crowded = np.zeros(x.size, bool)
        crowded[pairs.ravel()] = True
        ok &= ~crowded
    return np.flatnonzero(ok)


@dataclass
class _Stars:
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


def _cutouts(prepared, size_px: int, min_snr: float, shape, n_zones: int) -> list[list]:
    zones: list[list] = [[] for _ in range(n_zones * n_zones)]
    h, w = shape
    for data, noise2, gain, table in prepared:
        idx = select_psf_stars(table, size_px=size_px, min_snr=min_snr, shape=shape)
        for i in idx:
            x, y = float(table["x_px"][i]), float(table["y_px"][i])
            x0 = round(x) - size_px // 2
            y0 = round(y) - size_px // 2
            cut = data[y0 : y0 + size_px, x0 : x0 + size_px]
            var = noise2[y0 : y0 + size_px, x0 : x0 + size_px] + np.clip(cut, 0.0, None) / gain
            iz = min(int((y + 0.5) * n_zones // h), n_zones - 1) * n_zones
            iz += min(int((x + 0.5) * n_zones // w), n_zones - 1)
            n2 = noise2[y0 : y0 + size_px, x0 : x0 + size_px]
            zones[iz].append((cut, var, x0, y0, x - x0, y - y0, float(table["flux"][i]), n2, gain))
    return zones


def _spline_rows(x, y, size_px, oversampling, centre, m):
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


def _smoothness(m: int, free: NDArray) -> scipy.sparse.csr_matrix:
    """Second differences of the coefficient grid along both axes (free coefficients)."""
    d1 = scipy.sparse.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(m - 2, m))
    eye = scipy.sparse.identity(m)
    d = scipy.sparse.vstack([scipy.sparse.kron(eye, d1), scipy.sparse.kron(d1, eye)]).tocsc()
    return d[:, free].tocsc()


def _phase_sums(m: int, oversampling: int, free: NDArray) -> scipy.sparse.csr_matrix:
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


def _fit_zone(st: _Stars, size_px: int, oversampling: int) -> tuple[NDArray, NDArray, float]:
    """Least-squares effective PSF of one zone: (samples (M, M), kept-star mask, chi2)."""
    solve = _Solver(size_px, oversampling)
    keep = np.ones(st.x.size, bool)
    pix_ok = np.ones(st.data.shape, bool)
    chi2 = math.nan
    for smoothing in _SMOOTHING:
        grid = _recentre(solve(st, pix_ok & keep[:, None, None], smoothing), st, solve)
        _fit_stars(st, grid, size_px, oversampling, solve.centre, pix_ok & keep[:, None, None])
        model = _model(st, grid, size_px, oversampling, solve.centre)
        # Shot noise from the model, not the data: weights from the data favour
        # the pixels that fluctuate low (a Moffat's core 0.9 % of its peak high
        # against its wings, 8 frames).
        signal = np.clip(model - st.bkg[:, None, None], 0.0, None)
        st.var = st.noise2 + signal / st.gain[:, None, None]
        z2 = (st.data - model) ** 2 / st.var
        # Outliers only against a sharp model: against the smoothed one of the
        # first passes a sharp core is all "outliers", and once dropped it
        # cannot sharpen again.
        if smoothing <= _CLIP_MAX_SMOOTHING:
            pix_ok = z2 <= _CLIP_SIGMA**2
            per_star = np.array([z2[i][pix_ok[i]].mean() for i in range(st.x.size)])
            med = float(np.median(per_star[keep]))
            keep &= per_star <= 3.0 * med + 1.0
        chi2 = float(z2[pix_ok & keep[:, None, None]].mean())
    use = pix_ok & keep[:, None, None]
    grid = _recentre(solve(st, use, _cross_validated_smoothing(st, use, solve)), st, solve)
    return _samples(grid), keep, chi2


class _Solver:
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
        smooth = _smoothness(m, free)
        self.reg = (smooth.T @ smooth).tocsc()
        self.phase_sums = _phase_sums(m, oversampling, self.free_idx)

    def __call__(self, st: _Stars, use: NDArray, smoothing: float) -> NDArray:
        """Unit-flux coefficient grid (M, M) from the stars' pixels ``use``."""
        m, o = self.m, self.oversampling
        col, wt, valid = _spline_rows(st.x, st.y, self.size_px, o, self.centre, m)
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
        return grid / (_samples(grid).sum() / o**2)  # unit flux


def _recentre(grid: NDArray, st: _Stars, solve: _Solver) -> NDArray:
    """The grid moved so that its reference point is the centre; the stars moved with it."""
    sx, sy = _reference_point(_samples(grid), solve.gg, solve.oversampling)
    st.x += sx
    st.y += sy
    return _shift(grid, sx * solve.oversampling, sy * solve.oversampling)


def _reference_point(samples: NDArray, gg: NDArray, oversampling: int) -> tuple[float, float]:
    """The PSF's windowed centroid, px from the grid's centre (pins the shift degeneracy).

    The fixed point of the centroid under a Gaussian window of 1.5 times the
    PSF's half-max-equivalent sigma centred on it: for a symmetric PSF its
    centre, as for the plain centroid, but without the lever arm of the noisy
    far wings (which moved a Moffat's plain centroid by 0.015 px: 1.5 % of
    its peak at the core's flank).
    """
    s2 = 2.0 * (_WINDOW_PER_WIDTH * half_max_width_px(samples, oversampling)) ** 2
    cx = cy = 0.0
    for _ in range(50):
        w = samples * np.exp(-((gg[None, :] - cx) ** 2 + (gg[:, None] - cy) ** 2) / s2)
        w /= w.sum()
        nx, ny = float((w * gg[None, :]).sum()), float((w * gg[:, None]).sum())
        # Over-relaxed: a window under-reports the offset of a PSF of its width.
        nx, ny = cx + 2.0 * (nx - cx), cy + 2.0 * (ny - cy)
        done = abs(nx - cx) + abs(ny - cy) < 1e-7
        cx, cy = nx, ny
        if done:
            break
    return cx, cy


def _cross_validated_smoothing(st: _Stars, use: NDArray, solve: _Solver) -> float:
    """The final curvature weight: the candidate whose PSF best predicts held-out stars.

    Two-fold over the stars: the PSF of one half (each candidate weight)
    predicts the other half's pixels, each held-out star's flux and
    background re-fitted linearly, positions as converged; the weight of the
    least held-out chi-square wins.  A smooth PSF from noisy stars wants a
    strong penalty (the samples' noise at 2-3 cycles/px is not the PSF's), a
    sharp-edged spot a weak one.
    """
    folds = np.arange(st.x.size) % 2
    # The same penalty on the PSF's curvature in px whatever the sample spacing h:
    # the relative weight of second differences of the coefficients goes as h^-4.
    scale = (solve.oversampling / 4.0) ** 4
    best, best_chi2 = math.nan, math.inf
    for smoothing in np.array(_FINAL_SMOOTHING) * scale:
        chi2 = 0.0
        for k in (0, 1):
            held = folds == k
            grid = solve(st, use & ~held[:, None, None], smoothing)
            e = _evaluate(grid, st, solve.size_px, solve.oversampling, solve.centre)[held]
            d, w = st.data[held], use[held] / st.var[held]
            s_ee, s_e1, s_11 = (w * e * e).sum((1, 2)), (w * e).sum((1, 2)), w.sum((1, 2))
            s_de, s_d1 = (w * d * e).sum((1, 2)), (w * d).sum((1, 2))
            det = s_ee * s_11 - s_e1**2
            flux = (s_de * s_11 - s_d1 * s_e1) / np.where(det > 0, det, 1.0)
            bkg = (s_d1 - flux * s_e1) / np.where(s_11 > 0, s_11, 1.0)
            chi2 += float((w * (d - flux[:, None, None] * e - bkg[:, None, None]) ** 2).sum())
        if chi2 < best_chi2:
            best, best_chi2 = smoothing, chi2
    return best


def _samples(coef: NDArray) -> NDArray:
    """Values of a cubic B-spline at its knots: ``(c[-1] + 4 c + c[+1]) / 6`` per axis."""
    k = np.array([1.0, 4.0, 1.0]) / 6.0
    out = ndimage.convolve1d(coef, k, axis=0, mode="constant")
    return ndimage.convolve1d(out, k, axis=1, mode="constant")


def _shift(coef: NDArray, dx: float, dy: float) -> NDArray:
    """Coefficients of the spline moved by ``(-dx, -dy)`` samples (its point ``(dx, dy)`` to 0)."""
    m = coef.shape[0]
    yy, xx = np.mgrid[0:m, 0:m].astype(float)
    vals = ndimage.map_coordinates(
        coef, [yy + dy, xx + dx], order=3, prefilter=False, mode="constant"
    )
    return ndimage.spline_filter(vals, order=3, mode="mirror")


def _evaluate(coef, st: _Stars, size_px, oversampling, centre, dx=0.0, dy=0.0) -> NDArray:
    p = np.arange(size_px, dtype=float)
    gx = (p[None, None, :] - st.x[:, None, None] - dx) * oversampling + centre
    gy = (p[None, :, None] - st.y[:, None, None] - dy) * oversampling + centre
    gx, gy = np.broadcast_arrays(gx, gy)
    return ndimage.map_coordinates(coef, [gy, gx], order=3, prefilter=False, mode="constant")


def _model(st: _Stars, coef, size_px, oversampling, centre) -> NDArray:
    e = _evaluate(coef, st, size_px, oversampling, centre)
    return st.flux[:, None, None] * e + st.bkg[:, None, None]


def _fit_stars(st: _Stars, coef, size_px, oversampling, centre, use) -> None:
    """Gauss-Newton steps for every star's (x, y, flux, background) at once."""
    eps = 1e-3  # px: central differences of a C2 spline
    w = use / st.var
    for _ in range(3):
        e = _evaluate(coef, st, size_px, oversampling, centre)
        ex = (
            _evaluate(coef, st, size_px, oversampling, centre, dx=eps)
            - _evaluate(coef, st, size_px, oversampling, centre, dx=-eps)
        ) / (2 * eps)
        ey = (
            _evaluate(coef, st, size_px, oversampling, centre, dy=eps)
            - _evaluate(coef, st, size_px, oversampling, centre, dy=-eps)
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


def _epsfbuilder(zone, size_px: int, oversampling: int, max_iters: int) -> NDArray:
    from astropy.nddata import NDData
    from astropy.table import Table
    from photutils.psf import EPSFBuilder, EPSFStars, extract_stars

    stars = []
    for cut, _var, _x0, _y0, x, y, *_ in zone:
        stars += list(extract_stars(NDData(cut), Table({"x": [x], "y": [y]}), size=size_px))
    builder = EPSFBuilder(oversampling=oversampling, maxiters=max_iters, progress_bar=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # per-star fit warnings: EPSFBuilder drops those stars
        epsf, _ = builder(EPSFStars(stars))
    data = np.asarray(epsf.data, float)
    m = size_px * oversampling + 1
    out = np.zeros((m, m))
    k = min(m, data.shape[0], data.shape[1])
    k -= 1 - k % 2
    cy, cx = (data.shape[0] - k) // 2, (data.shape[1] - k) // 2
    o = (m - k) // 2
    out[o : o + k, o : o + k] = data[cy : cy + k, cx : cx + k]
    return out


def fit_empirical_psf(
    frames: Sequence[Any],
    *,
    oversampling: int = 4,
    grid_nodes: int = 1,
    size_px: int | None = None,
    min_snr: float = 30.0,
    min_stars: int = 10,
    builder: str = "lsq",
    max_iters: int = 10,
    progress: Callable[[int], None] | None = None,
) -> EmpiricalPSF:
    """Build the effective PSF of frames from their stars.

    Parameters
    ----------
    frames : sequence of Frame or 2-D arrays
        Frames of one camera (same shape).  A Frame's gain weights the
        stars' shot noise (1 e-/unit otherwise).
    oversampling : int
        ePSF samples per pixel (default 4).
    grid_nodes : int
        Zones per axis (default 1: one PSF for the whole detector).
    size_px : int, optional
        Cutout size, odd (default ``2 ceil(4 w + 2) + 1`` with ``w`` the
        median width ``find_stars`` measured).
    min_snr : float
        Least signal-to-noise ratio of a star used (default 30).
    min_stars : int
        Least stars per zone (default 10); fewer is an error.
    builder : {"lsq", "epsfbuilder"}
        How the PSF is built (module docstring; default ``"lsq"``).
    max_iters : int
        EPSFBuilder iterations (default 10; ``"lsq"`` makes 8 passes).
    progress : callable, optional
        Called with 1 after each frame is prepared (e.g. a tqdm's ``update``).

    Returns
    -------
    EmpiricalPSF

    Raises
    ------
    ConfigError
        No frames, frames of different shapes, a bad option, or too few
        usable stars in a zone.
    """
    from startrack.centroid import estimate_background, find_stars

    if not frames:
        raise ConfigError("fit_empirical_psf needs at least one frame")
    if builder not in BUILDERS:
        raise ConfigError(f"builder must be one of {', '.join(BUILDERS)}, got {builder!r}")
    for name, value in (("oversampling", oversampling), ("grid_nodes", grid_nodes)):
        if isinstance(value, bool) or int(value) != value or value < 1:
            raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
    oversampling, n_zones = int(oversampling), int(grid_nodes)
    shape = None
    prepared = []
    for frame in frames:
        image = np.asarray(getattr(frame, "image", frame), dtype=np.float64)
        if image.ndim != 2:
            raise ConfigError(f"PSF frames must be 2-D images, got shape {image.shape}")
        if shape is None:
            shape = image.shape
        elif image.shape != shape:
            raise ConfigError(f"PSF frames must share one shape: {shape} and {image.shape}")
        gain = getattr(frame, "gain_e_per_adu", None) or 1.0
        table = find_stars(frame)
        bkg = estimate_background(image)
        prepared.append((image - bkg.level_map(), bkg.noise_map().astype(float) ** 2, gain, table))
        if progress is not None:
            progress(1)
    if size_px is None:
        widths = np.concatenate([np.asarray(t["width_px"], float) for *_, t in prepared])
        widths = widths[np.isfinite(widths)]
        w = float(np.median(widths)) if widths.size else 1.0
        size_px = 2 * math.ceil(4.0 * w + 2.0) + 1
    size_px = int(size_px) | 1  # odd
    zones = _cutouts(prepared, size_px, float(min_snr), shape, n_zones)
    counts = np.array([len(z) for z in zones], np.int64)
    if np.any(counts < min_stars):
        raise ConfigError(
            f"too few isolated stars with snr >= {min_snr:g} per zone for a "
            f"{n_zones}x{n_zones} PSF grid: {counts.reshape(n_zones, n_zones).tolist()} "
            f"(need >= {min_stars}); use more frames, a coarser grid or a lower min_snr"
        )
    m = size_px * oversampling + 1
    cube = np.empty((n_zones * n_zones, m, m))
    chi2 = np.full(n_zones * n_zones, np.nan)
    for k, zone in enumerate(zones):
        if builder == "epsfbuilder":
            samples = _epsfbuilder(zone, size_px, oversampling, max_iters)
        else:
            cut, var, x0, y0, x, y, flux, n2, gain = (
                np.asarray(v, float) for v in zip(*zone, strict=True)
            )
            flux = np.maximum(flux, 1e-9)
            st = _Stars(cut, var, x0, y0, x, y, flux, np.zeros(x.size), n2, gain)
            samples, keep, chi2[k] = _fit_zone(st, size_px, oversampling)
            counts[k] = int(keep.sum())
        cube[k] = samples / samples.sum() * oversampling**2  # the stamp holds all the flux
    h, w = shape
    node_x = (np.arange(n_zones) + 0.5) * w / n_zones - 0.5
    node_y = (np.arange(n_zones) + 0.5) * h / n_zones - 0.5
    psf = SampledPSF(
        cube.reshape(n_zones, n_zones, m, m),
        oversampling=oversampling,
        node_x=node_x,
        node_y=node_y,
        coordinates="px",
        source=f"empirical ({builder}) ePSF of {int(counts.sum())} stars in {len(frames)} frames",
    )
    return EmpiricalPSF(
        psf=psf,
        n_stars=counts.reshape(n_zones, n_zones),
        n_frames=len(frames),
        size_px=size_px,
        chi2_per_pixel=chi2.reshape(n_zones, n_zones),
    )
