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
  errors: 2 % of the peak off, against 0.1 % annealed).  Shot noise is
  weighted from the model, not the data.  Pixels off the model by more
  than 5 sigma (cosmic rays, hot pixels) and stars fitting far worse than
  the rest (unseen blends) are dropped, once the penalty is weak.  Then the
  pixel-phase warp is removed (:func:`_unwarp_phases`: the data cannot see
  it, the stars' uniform sub-pixel phases can), twice alternating with the
  star fits, and the last solve uses the penalty two-fold cross-validation
  over the stars prefers (a smooth PSF wants a strong one, a sharp-edged
  spot a weak one).
* ``"epsfbuilder"`` -- photutils' ``EPSFBuilder`` (iterative stacking of the
  stars' residuals, each deposited at the nearest oversampled sample, with
  a smoothing kernel); slower, and no better here.

The pixel-phase warp: an ePSF ``psi(u + w(frac u))`` warped periodically in
the pixel phase, with every star moved to ``x + eps(frac x)`` to match,
gives exactly the same pixels, so the fit cannot tell the two apart; the
stars' first positions (``find_stars``' centroids, biased in the phase for
a non-Gaussian spot) leave such a warp in, and the weak late penalty barely
moves it (16 passes instead of 8: unchanged).  On the defocused spot it was
the residual's floor: the fitted positions' error against the truth ran
+-0.015 px over the phase (808 stars), which the spot's steep rim (a
gradient of ~1.5 peak/px) turns into 2.3 % of the peak, in a pattern with
the pixel grid's 4-fold symmetry, and it did not fall with more stars
(2.26 % with 3096 stars, 2.4 % at the penalty forced to 1e-3).  What fixes
it is physics, not tuning: the stars' true phases are uniform, so the
warp's first harmonic is the fitted phases' circular moment (shrunk by
Wiener's factor against its sampling noise ``1/n``).  Its noise is
``~1 / (pi sqrt(n))`` px, so it needs stars: 800 (8 frames) leave 0.011 px
(no better than the warp itself), 3000 (32 frames) 0.006 px.

Measured on rendered frames of the default detector (largest difference
from the rendering effective PSF within 5 px, in units of its peak, at the
best sub-pixel shift and flux scale: the ePSF's origin and scale are
conventions the stars' positions and fluxes absorb; ``docs/render.md``): a
Gaussian of sigma 1.2 px, a Moffat (FWHM 3 px, beta 4) and the default
defocused optical PSF, seeds 11 / 21, 32 frames: 0.40 % / 0.52 %, 0.72 % /
0.62 % and 1.73 % / 1.58 % (8 frames before the un-warping: 0.50 % / 0.80 %,
1.41 % / 1.59 %, 3.28 % / 3.28 %; the spot on 32 frames without it: 2.26 %,
seed 11), within the issue's 2 %.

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
from numpy.typing import NDArray

from startrack.errors import ConfigError
from startrack.render.psf.epsf_solver import (
    SplineSolver,
    Stars,
    evaluate_stars,
    fit_stars,
    knot_samples,
    shift_coefficients,
    star_model,
)
from startrack.render.psf.sampled import SampledPSF, half_max_width_px

__all__ = ["BUILDERS", "EmpiricalPSF", "fit_empirical_psf", "select_psf_stars"]

#: The ePSF builders (module docstring).
BUILDERS = ("lsq", "epsfbuilder")
_PASSES = 8
_CLIP_SIGMA = 5.0
# Pixel-phase un-warping (``_unwarp_phases``): rounds of un-warp, solve and star fits
# before the final solve, and the harmonics of the warp it removes.
_UNWARP_ROUNDS = 2
_UNWARP_HARMONICS = 1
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


def _fit_zone(st: Stars, size_px: int, oversampling: int) -> tuple[NDArray, NDArray, float]:
    """Least-squares effective PSF of one zone: (samples (M, M), kept-star mask, chi2)."""
    solve = SplineSolver(size_px, oversampling)
    keep = np.ones(st.x.size, bool)
    pix_ok = np.ones(st.data.shape, bool)
    chi2 = math.nan
    for smoothing in _SMOOTHING:
        grid = _recentre(solve(st, pix_ok & keep[:, None, None], smoothing), st, solve)
        fit_stars(st, grid, size_px, oversampling, solve.centre, pix_ok & keep[:, None, None])
        model = star_model(st, grid, size_px, oversampling, solve.centre)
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
    for _ in range(_UNWARP_ROUNDS):
        _unwarp_phases(st, keep)
        grid = _recentre(solve(st, use, _SMOOTHING[-1]), st, solve)
        fit_stars(st, grid, size_px, oversampling, solve.centre, use)
    if _UNWARP_ROUNDS:
        _unwarp_phases(st, keep)
    grid = _recentre(solve(st, use, _cross_validated_smoothing(st, use, solve)), st, solve)
    return knot_samples(grid), keep, chi2


def _unwarp_phases(st: Stars, keep: NDArray) -> None:
    """Remove the pixel-phase warp from the stars' positions: their phases made uniform.

    The ePSF and the positions are degenerate under any warp periodic in the
    pixel phase (a star's position ``x + eps(frac x)`` and an ePSF
    ``psi(u + w(frac u))`` give the same pixels), so the data cannot fix it;
    what does is that the stars' true sub-pixel phases are uniform.  A warp
    ``phi' = phi + eps(phi)`` makes ``<exp(2 pi i m phi')> = 2 pi i m
    conj(eps_m)`` (first order), so its lowest harmonics are read off the
    phases' circular moments and removed, per axis.
    """
    n = int(keep.sum())
    for pos in (st.x, st.y):
        phase = pos[keep] - np.floor(pos[keep])
        corr = np.zeros(pos.size)
        for m in range(1, _UNWARP_HARMONICS + 1):
            c_m = np.mean(np.exp(2j * np.pi * m * phase))
            # Uniform phases leave |c_m|^2 ~ 1/n of sampling noise: shrunk by
            # Wiener's factor, a warp below the noise is left alone.
            c_m *= max(0.0, 1.0 - 1.0 / (n * abs(c_m) ** 2 + 1e-300))
            eps_m = np.conj(c_m / (2j * np.pi * m))
            corr += 2.0 * np.real(eps_m * np.exp(2j * np.pi * m * (pos - np.floor(pos))))
        pos -= corr


def _recentre(grid: NDArray, st: Stars, solve: SplineSolver) -> NDArray:
    """The grid moved so that its reference point is the centre; the stars moved with it."""
    sx, sy = _reference_point(knot_samples(grid), solve.gg, solve.oversampling)
    st.x += sx
    st.y += sy
    return shift_coefficients(grid, sx * solve.oversampling, sy * solve.oversampling)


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


def _cross_validated_smoothing(st: Stars, use: NDArray, solve: SplineSolver) -> float:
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
            e = evaluate_stars(grid, st, solve.size_px, solve.oversampling, solve.centre)[held]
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
            st = Stars(cut, var, x0, y0, x, y, flux, np.zeros(x.size), n2, gain)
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
