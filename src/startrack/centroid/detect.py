"""Star detection: matched filter, threshold, connected components, blends.

:func:`detect_sources` runs these steps, one function each:

1. :func:`_filtered_background`: the threshold reference.  The image is
   smoothed with the 3 x 3 binomial filter (:mod:`startrack.centroid.binomial`);
   ``threshold = level + k * rho * noise`` per background box, where ``rho``
   (0.375 for white noise) is measured on a sub-grid of the filtered image, so
   correlated noise (e.g. JPEG) sets its own threshold.
2. :func:`_filter_and_threshold`: the filter over cache-sized bands of rows,
   fused with the threshold.  The outermost row and column are never detected.
3. :func:`_label_regions`: pixels above threshold grouped into 8-connected
   regions with :func:`skimage.measure.label` on the 2 x 2-binned mask (4x
   fewer pixels); areas from ``np.bincount`` over the detected pixels only
   (``regionprops`` would cost a Python loop per region).
4. :func:`_local_maxima`: every 3 x 3 local maximum of the filtered image
   inside a region is a candidate.
5. :func:`_split_blends`: a region's secondary maxima are kept (and the
   region's stars flagged blended) when they rise at least ``deblend_sigma``
   filtered-noise units (plus shot noise, at least 5 %) above the lowest
   point of the straight path to every brighter kept maximum of the region.
6. :func:`_raw_peaks`: the brightest raw pixel next to each maximum, and its
   sharpness ratios (:func:`startrack.centroid.sharpness.neighbour_ratios`),
   with which hot pixels and cosmic rays are told from stars.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from skimage.measure import label

from startrack.centroid.background import Background, _box_stats
from startrack.centroid.binomial import WHITE_NOISE_RATIO, binomial_sum
from startrack.centroid.sharpness import neighbour_ratios
from startrack.errors import ConfigError

__all__ = ["Detections", "detect_sources"]


@dataclass(frozen=True, kw_only=True)
class Detections:
    """Candidate stars found by :func:`detect_sources` (one entry per local maximum).

    Attributes
    ----------
    x_px, y_px : ndarray of int
        Column and row of the filtered-image maximum.
    peak_adu : ndarray of float
        Highest raw pixel in the 3 x 3 pixels around it.
    peak_x_px, peak_y_px : ndarray of int
        Position of that raw pixel.
    filtered_snr : ndarray of float
        Filtered peak above the filtered background, in filtered-noise units.
    area_px : ndarray of int
        Area of the connected region above threshold.
    region : ndarray of int
        Region label (blended stars share it).
    blended : ndarray of bool
    ratio_axis, ratio_diag : ndarray of float
        Smallest neighbour/peak ratio along the two axes and the two diagonals.
    ratio_noise : ndarray of float
        1-sigma noise of those ratios (from the local background noise).
    filtered_background : Background
        The filtered image's background mesh (threshold reference).
    n_regions : int
    """

    x_px: NDArray[np.int64]
    y_px: NDArray[np.int64]
    peak_adu: NDArray[np.float64]
    peak_x_px: NDArray[np.int64]
    peak_y_px: NDArray[np.int64]
    filtered_snr: NDArray[np.float64]
    area_px: NDArray[np.int64]
    region: NDArray[np.int64]
    blended: NDArray[np.bool_]
    ratio_axis: NDArray[np.float64]
    ratio_diag: NDArray[np.float64]
    ratio_noise: NDArray[np.float64]
    filtered_background: Background | None
    n_regions: int

    def __len__(self) -> int:
        return int(self.x_px.size)

    def select(self, keep: NDArray[np.bool_]) -> Detections:
        """A copy with only the candidates where ``keep`` is true."""
        fields = {
            name: getattr(self, name)[keep]
            for name in self.__dataclass_fields__
            if isinstance(getattr(self, name), np.ndarray)
        }
        return Detections(
            **fields, filtered_background=self.filtered_background, n_regions=self.n_regions
        )

    @classmethod
    def empty(cls, filtered_background: Background | None = None) -> Detections:
        i = np.zeros(0, dtype=np.int64)
        f = np.zeros(0, dtype=np.float64)
        return cls(
            x_px=i,
            y_px=i,
            peak_adu=f,
            peak_x_px=i,
            peak_y_px=i,
            filtered_snr=f,
            area_px=i,
            region=i,
            blended=np.zeros(0, dtype=bool),
            ratio_axis=f,
            ratio_diag=f,
            ratio_noise=f,
            filtered_background=filtered_background,
            n_regions=0,
        )


def _filtered_background(
    image: NDArray, background: Background, *, scale: float = 1.0
) -> Background:
    """Background of the filtered image: the raw level, and the raw noise times
    the filter's noise ratio measured on the frame (0.375 for white noise;
    more for correlated noise such as JPEG's).

    The ratio comes from the filter evaluated on a sub-grid of pixels only.
    """
    h, w = image.shape
    ny, nx = background.mesh_level_adu.shape
    step = max(1, min(4, (h - 2) // (4 * ny), (w - 2) // (4 * nx)))
    rows, cols = (h - 2) // step, (w - 2) // step
    sub = binomial_sum(image[: rows * step + 2, : cols * step + 2], step=step, dtype=np.float32)
    by, bx = max(1, rows // ny), max(1, cols // nx)
    _, fstd = _box_stats(sub, min(ny, rows), min(nx, cols), by, bx, 1)
    raw_noise = background.mesh_noise_adu
    ratio = float(np.median(fstd) / max(float(np.median(raw_noise)) * scale, 1e-30))
    if not (math.isfinite(ratio) and ratio > 0):
        ratio = WHITE_NOISE_RATIO
    ratio *= scale
    return Background(
        level_adu=background.level_adu * scale,
        noise_adu=background.noise_adu * ratio,
        mesh_level_adu=background.mesh_level_adu * scale,
        mesh_noise_adu=raw_noise * ratio,
        box_y_px=background.box_y_px,
        box_x_px=background.box_x_px,
        shape=background.shape,
    )


def _filter_and_threshold(
    image: NDArray, thr_mesh: NDArray, bkg: Background, band_px: int = 32
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """16x binomial sum and ``sum > threshold`` in cache-sized bands of rows.

    The outermost rows and columns are ``-inf`` (never detected).
    """
    h, w = image.shape
    ny, nx = thr_mesh.shape
    by, bx = bkg.box_y_px, bkg.box_x_px
    filtered = np.empty((h, w), dtype=np.float32)
    filtered[0] = filtered[-1] = -np.inf
    filtered[:, 0] = filtered[:, -1] = -np.inf
    mask = np.zeros((h, w), dtype=bool)
    col_box = np.minimum(np.arange(w) // bx, nx - 1)
    thr_rows = thr_mesh[:, col_box].astype(np.float32)
    for r0 in range(1, h - 1, band_px):
        r1 = min(r0 + band_px, h - 1)
        binomial_sum(image[r0 - 1 : r1 + 1], out=filtered[r0:r1, 1:-1], dtype=np.float32)
        # Threshold row vector per mesh row (bands may straddle two mesh rows).
        jb = np.minimum(np.arange(r0, r1) // by, ny - 1)
        if jb[0] == jb[-1]:
            np.greater(filtered[r0:r1], thr_rows[jb[0]], out=mask[r0:r1])
        else:
            np.greater(filtered[r0:r1], thr_rows[jb], out=mask[r0:r1])
    return filtered, mask


def _label_regions(idx: NDArray, shape: tuple[int, int]) -> tuple[NDArray, NDArray]:
    """Region label of each detected pixel (flat indices ``idx``) and the areas.

    Connected components on a 2x2-binned mask: 4x fewer pixels to label.
    Fine 8-connectivity implies coarse 8-connectivity, so a coarse region is
    a union of fine ones; neighbours closer than ~2 px share a region and are
    split later by their local maxima.
    """
    h, w = shape
    iy, ix = np.divmod(idx, w)
    coarse = np.zeros(((h + 1) // 2, (w + 1) // 2), dtype=bool)
    coarse[iy >> 1, ix >> 1] = True
    labels = label(coarse, connectivity=2)
    lab = labels[iy >> 1, ix >> 1]
    return lab, np.bincount(lab)


def _local_maxima(fv: NDArray, idx: NDArray, w: int) -> NDArray[np.bool_]:
    """Which detected pixels are 3 x 3 maxima of the (flattened) filtered image ``fv``.

    Strict against earlier neighbours, non-strict against later ones: one
    maximum per plateau (saturated tops are flat).
    """
    v = fv[idx]
    is_max = np.ones(idx.size, dtype=bool)
    for off in (-w - 1, -w, -w + 1, -1):
        is_max &= v > fv[idx + off]
    for off in (1, w - 1, w, w + 1):
        is_max &= v >= fv[idx + off]
    return is_max


def _prominent(
    fv: NDArray, width: int, idx_sorted: NDArray, values: NDArray, min_drop: float
) -> NDArray[np.bool_]:
    """Which maxima of one region (sorted brightest first) stand out of the others."""
    keep = np.zeros(idx_sorted.size, dtype=bool)
    keep[0] = True
    ry, rx = np.divmod(idx_sorted, width)
    for k in range(1, idx_sorted.size):
        ok = True
        for m in np.flatnonzero(keep[:k]):
            n = int(max(abs(ry[k] - ry[m]), abs(rx[k] - rx[m]))) + 1
            t = np.linspace(0.0, 1.0, n + 1)
            py = np.rint(ry[k] + t * (ry[m] - ry[k])).astype(np.int64)
            px = np.rint(rx[k] + t * (rx[m] - rx[k])).astype(np.int64)
            saddle = np.min(fv[py * width + px])
            if values[k] - saddle < min_drop:
                ok = False
                break
        keep[k] = ok
    return keep


def _split_blends(
    fv: NDArray,
    w: int,
    mi: NDArray,
    ml: NDArray,
    mv: NDArray,
    fbkg: Background,
    deblend_sigma: float,
    gain_e_per_adu: float,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Which maxima (sorted by region, brightest first in each) are separate stars.

    Returns ``keep`` and ``blended`` (kept maxima of regions holding several).
    """
    starts = np.flatnonzero(np.r_[True, ml[1:] != ml[:-1]])
    counts = np.diff(np.r_[starts, ml.size])
    keep = np.zeros(mi.size, dtype=bool)
    keep[starts] = True
    blended = np.zeros(mi.size, dtype=bool)
    my, mx = np.divmod(mi, w)
    fnoise = fbkg.mesh_noise_adu
    for s, c in zip(starts[counts > 1], counts[counts > 1], strict=True):
        sl = slice(s, s + c)
        jy = np.minimum(my[s] // fbkg.box_y_px, fnoise.shape[0] - 1)
        jx = np.minimum(mx[s] // fbkg.box_x_px, fnoise.shape[1] - 1)
        noise = fnoise[jy, jx]
        # The shot noise of a bright star's wings adds bumps: the required
        # drop grows with the filtered signal (a 16x sum v of a smooth signal has
        # shot variance 36 (v / 16) / g), and is at least 5 % of the fainter peak.
        signal = max(float(mv[s + 1] - fbkg.mesh_level_adu[jy, jx]), 0.0)
        drop = max(
            deblend_sigma * math.sqrt(noise**2 + 2.25 * signal / gain_e_per_adu),
            0.05 * signal,
        )
        k = _prominent(fv, w, mi[sl], mv[sl], drop)
        keep[sl] = k
        if k.sum() > 1:
            blended[sl] = k
    return keep, blended


def _raw_peaks(img: NDArray, mi: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Flat index and value of the brightest raw pixel in the 3 x 3 around each ``mi``."""
    w = img.shape[1]
    offs = np.array([-w - 1, -w, -w + 1, -1, 0, 1, w - 1, w, w + 1])
    nb = mi[:, None] + offs[None, :]
    vals = img.ravel()[nb].astype(np.float64)
    best = np.argmax(vals, axis=1)
    pi = nb[np.arange(mi.size), best]
    return pi, vals[np.arange(mi.size), best].astype(np.float64)


def detect_sources(
    image: NDArray,
    background: Background,
    *,
    threshold_sigma: float = 5.0,
    min_area_px: int = 1,
    max_area_px: int | None = None,
    deblend_sigma: float = 3.0,
    gain_e_per_adu: float = 1.0,
    max_regions: int = 20000,
) -> Detections:
    """Find candidate stars in a finite 2-D image.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        Finite pixel values (dark/flat corrected, NaN replaced).
    background : Background
        The raw image's background (level and noise at each candidate).
    threshold_sigma : float
        Detection threshold ``k`` in filtered-noise units above the filtered background.
    min_area_px, max_area_px : int
        Limits on the area of a connected region above threshold.
    deblend_sigma : float
        Minimum depth of the saddle between two maxima of one region, in
        filtered-noise units (plus the shot noise of the fainter peak), for
        them to count as two stars.
    gain_e_per_adu : float
        Gain, for the shot noise of the image (1 for images in electrons).
    max_regions : int
        Only the ``max_regions`` regions with the brightest peaks are kept.

    Returns
    -------
    Detections
    """
    if not (threshold_sigma > 0 and math.isfinite(threshold_sigma)):
        raise ConfigError(f"threshold_sigma must be positive and finite, got {threshold_sigma!r}")
    if min_area_px < 1:
        raise ConfigError(f"min_area_px must be >= 1, got {min_area_px}")
    img = np.asarray(image)
    if not (np.issubdtype(img.dtype, np.floating) or np.issubdtype(img.dtype, np.integer)):
        raise ConfigError(f"image must be numeric, got dtype {img.dtype}")
    h, w = img.shape
    if h < 3 or w < 3:
        return Detections.empty()
    # The filtered image is kept as the unnormalised sum (16x) to save a pass;
    # its background mesh is scaled to match.
    fbkg = _filtered_background(img, background, scale=16.0)
    thr_mesh = fbkg.mesh_level_adu + threshold_sigma * fbkg.mesh_noise_adu
    filtered, mask = _filter_and_threshold(img, thr_mesh, fbkg)
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return Detections.empty(fbkg)
    lab, area = _label_regions(idx, (h, w))
    fv = filtered.ravel()
    is_max = _local_maxima(fv, idx, w)
    mi, ml, mv = idx[is_max], lab[is_max], fv[idx][is_max]
    good_area = area[ml] >= min_area_px
    if max_area_px is not None:
        good_area &= area[ml] <= max_area_px
    mi, ml, mv = mi[good_area], ml[good_area], mv[good_area]
    if mi.size == 0:
        return Detections.empty(fbkg)
    order = np.lexsort((-mv, ml))
    mi, ml, mv = mi[order], ml[order], mv[order]
    keep, blended = _split_blends(fv, w, mi, ml, mv, fbkg, deblend_sigma, gain_e_per_adu)
    mi, ml, mv, blended = mi[keep], ml[keep], mv[keep], blended[keep]
    # Brightest first; cap the number of candidates.
    order = np.argsort(-mv, kind="stable")[:max_regions]
    mi, ml, mv, blended = mi[order], ml[order], mv[order], blended[order]
    my, mx = np.divmod(mi, w)
    pi, peak = _raw_peaks(img, mi)
    py, px = np.divmod(pi, w)
    level, noise = background.at(px, py)
    jy = np.minimum(my // fbkg.box_y_px, fbkg.mesh_level_adu.shape[0] - 1)
    jx = np.minimum(mx // fbkg.box_x_px, fbkg.mesh_level_adu.shape[1] - 1)
    fsnr = (mv - fbkg.mesh_level_adu[jy, jx]) / fbkg.mesh_noise_adu[jy, jx]
    ratio_axis, ratio_diag, ratio_noise = neighbour_ratios(
        img, px, py, peak, level, noise, gain_e_per_adu
    )
    return Detections(
        x_px=mx.astype(np.int64),
        y_px=my.astype(np.int64),
        peak_adu=peak,
        peak_x_px=px.astype(np.int64),
        peak_y_px=py.astype(np.int64),
        filtered_snr=fsnr.astype(np.float64),
        area_px=area[ml].astype(np.int64),
        region=ml.astype(np.int64),
        blended=blended,
        ratio_axis=ratio_axis,
        ratio_diag=ratio_diag,
        ratio_noise=ratio_noise,
        filtered_background=fbkg,
        n_regions=int(area.size - 1),
    )
