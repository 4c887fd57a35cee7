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
  background/pedestal degeneracy) and is re-centred on its centroid after
  each pass (which fixes the shift one).  A curvature penalty is annealed
  from strong (1e2 of the data's weight) to weak (1e-2) over the passes:
  with a weak one from the start the PSF absorbs part of every star's
  initial position error and the alternation stalls (noiseless stars with
  0.05 px start errors: 2 % of the peak off, against 0.1 % annealed).
  Pixels off the model by more than 5 sigma (cosmic rays, hot pixels) and
  stars fitting far worse than the rest (unseen blends) are dropped.
* ``"epsfbuilder"`` -- photutils' ``EPSFBuilder`` (iterative stacking of the
  stars' residuals, each deposited at the nearest oversampled sample, with
  a smoothing kernel); slower, and no better here.

Measured on rendered frames of the default detector (largest difference
from the rendering effective PSF, in units of its peak; ``docs/render.md``):
a Gaussian of sigma 1.2 px 0.8-1.1 % from 4-8 frames; a Moffat (FWHM 3 px,
beta 4) 2-6 %; the default defocused optical PSF 3.7-4.1 % (EPSFBuilder
4.6 %): a sharp-edged spot needs more samples per pixel than the stars
constrain.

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
from startrack.render.psf.sampled import SampledPSF

__all__ = ["BUILDERS", "EmpiricalPSF", "fit_empirical_psf", "select_psf_stars"]

#: The ePSF builders (module docstring).
BUILDERS = ("lsq", "epsfbuilder")
_PASSES = 8
_CLIP_SIGMA = 5.0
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
            zones[iz].append((cut, var, x0, y0, x - x0, y - y0, float(table["flux"][i])))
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


def _fit_zone(st: _Stars, size_px: int, oversampling: int) -> tuple[NDArray, NDArray, float]:
    """Least-squares effective PSF of one zone: (samples (M, M), kept-star mask, chi2)."""
    m = size_px * oversampling + 1
    centre = (m - 1) / 2.0
    gg = (np.arange(m) - centre) / oversampling
    radius = (size_px - 1) / 2.0
    free = (np.hypot(gg[:, None], gg[None, :]) <= radius).ravel()
    free_idx = np.flatnonzero(free)
    remap = np.full(m * m, -1, np.int64)
    remap[free_idx] = np.arange(free_idx.size)
    smooth = _smoothness(m, free)
    keep = np.ones(st.x.size, bool)
    pix_ok = np.ones(st.data.shape, bool)
    coef = np.zeros(m * m)
    chi2 = math.nan
    for smoothing in _SMOOTHING:
        col, wt, valid = _spline_rows(st.x, st.y, size_px, oversampling, centre, m)
        use = valid & pix_ok & keep[:, None, None]
        sig = np.sqrt(st.var)
        rhs = ((st.data - st.bkg[:, None, None]) / sig)[use]
        c = remap[col[use]]  # (R, 16); -1 outside the free disc
        v = wt[use] * (st.flux[:, None, None, None] / sig[..., None])[use]
        v[c < 0] = 0.0
        rows = np.repeat(np.arange(rhs.size), 16)
        a = scipy.sparse.csr_matrix(
            (v.ravel(), (rows, np.maximum(c, 0).ravel())), shape=(rhs.size, free_idx.size)
        )
        # Normal equations (sparse, banded: a coefficient meets its 7x7
        # neighbours) with a weak curvature penalty that fills samples no star
        # constrains well; its scale is ~1e-4 of the data's.
        ata = (a.T @ a).tocsc()
        reg = smooth.T @ smooth
        lam2 = smoothing * ata.diagonal().mean() / max(reg.diagonal().mean(), 1e-300)
        sol = scipy.sparse.linalg.spsolve(ata + lam2 * reg, a.T @ rhs)
        coef = np.zeros(m * m)
        coef[free_idx] = sol
        grid = coef.reshape(m, m)
        samples = _samples(grid)
        # Unit flux, reference point at the centroid (pins the shift degeneracy).
        total = samples.sum() / oversampling**2
        grid /= total
        samples /= total
        w_s = samples / samples.sum()
        sx, sy = float((w_s * gg[None, :]).sum()), float((w_s * gg[:, None]).sum())
        grid = _shift(grid, sx * oversampling, sy * oversampling)
        st.x += sx
        st.y += sy
        _fit_stars(st, grid, size_px, oversampling, centre, pix_ok & keep[:, None, None])
        model = _model(st, grid, size_px, oversampling, centre)
        z2 = (st.data - model) ** 2 / st.var
        pix_ok = z2 <= _CLIP_SIGMA**2
        per_star = np.array([z2[i][pix_ok[i]].mean() for i in range(st.x.size)])
        med = float(np.median(per_star[keep]))
        keep &= per_star <= 3.0 * med + 1.0
        chi2 = float(z2[pix_ok & keep[:, None, None]].mean())
    return _samples(grid), keep, chi2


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
    for cut, _var, _x0, _y0, x, y, _flux in zone:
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
        EPSFBuilder iterations (default 10; ``"lsq"`` makes 6 passes).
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
            cut, var, x0, y0, x, y, flux = (np.asarray(v, float) for v in zip(*zone, strict=True))
            st = _Stars(cut, var, x0, y0, x, y, np.maximum(flux, 1e-9), np.zeros(x.size))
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
