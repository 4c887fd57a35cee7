"""Star detection: matched filter, threshold, connected components, blends.

:func:`detect_sources` runs these steps, the heavy ones compiled
(:mod:`startrack.centroid.detect_kernels`):

1. :func:`_filtered_background`: the threshold reference.  The image is
   smoothed with the 3 x 3 binomial filter (:mod:`startrack.centroid.binomial`);
   ``threshold = level + k * rho * noise`` per background box, where ``rho``
   (0.375 for white noise) is measured on a sub-grid of the filtered image, so
   correlated noise (e.g. JPEG) sets its own threshold.
2. :func:`_detected_pixels`: one pass over the frame (the filter row by row,
   fused with the threshold and the 3 x 3 local-maximum test); only the
   pixels above threshold come out.  Integer pixels are summed exactly in
   integers (uint16 for pixels of up to 12 bits, which halves the work of
   float32), so the threshold is its floor.  The outermost row and column
   are never detected.
3. :func:`~startrack.centroid.detect_kernels.label_regions`: those pixels
   grouped into 8-connected regions of the 2 x 2-binned mask (union-find
   over the occupied cells), with their areas.
4. every 3 x 3 local maximum of the filtered image inside a region of
   acceptable area is a candidate;
5. :func:`~startrack.centroid.detect_kernels.split_blends`: a region's
   secondary maxima are kept (and the region's stars flagged blended) when
   they rise at least ``deblend_sigma`` filtered-noise units (plus shot
   noise, at least 5 %) above the lowest point of the straight path to
   every brighter kept maximum of the region.
6. :func:`~startrack.centroid.detect_kernels.raw_peaks`: the brightest raw
   pixel next to each maximum (steps 4 to 6 in one compiled call,
   :func:`~startrack.centroid.detect_kernels.candidates`), and its
   sharpness ratios (:func:`startrack.centroid.sharpness.neighbour_ratios`),
   with which hot pixels and cosmic rays are told from stars.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from startrack.centroid.background import Background, _box_stats, axis_geometry
from startrack.centroid.binomial import WHITE_NOISE_RATIO, _binomial_stack
from startrack.centroid.detect_kernels import (
    candidates,
    column_thresholds,
    filter_threshold_maxima,
    label_regions,
)
from startrack.centroid.sharpness import neighbour_ratios
from startrack.errors import ConfigError
from startrack.medians import median

__all__ = ["Detections", "detect_sources", "selection_indices"]


def selection_indices(keep: NDArray | slice, n: int) -> NDArray[np.intp] | slice:
    """``keep`` (a boolean mask of ``n``, indices or a slice) as indices or the slice.

    A mask is turned into indices once, so that selecting every field of a
    record of arrays costs one ``take`` each, not one mask scan each.
    """
    if isinstance(keep, slice):
        return keep
    keep = np.asarray(keep)
    if keep.dtype == np.bool_:
        if keep.shape != (n,):
            raise IndexError(f"boolean selection of shape {keep.shape} for {n}")
        return np.flatnonzero(keep)
    return keep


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
    ratio_ring, ring_noise : ndarray of float
        Sum of the 8 neighbours over the peak (above background), and its noise.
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
    ratio_ring: NDArray[np.float64]
    ring_noise: NDArray[np.float64]
    filtered_background: Background | None
    n_regions: int

    def __len__(self) -> int:
        return int(self.x_px.size)

    def select(self, keep: NDArray | slice) -> Detections:
        """The candidates ``keep`` (boolean mask, indices or a slice)."""
        keep = selection_indices(keep, len(self))
        if isinstance(keep, slice):
            fields = {name: getattr(self, name)[keep] for name in _DETECTION_ARRAYS}
        else:
            fields = {name: getattr(self, name).take(keep) for name in _DETECTION_ARRAYS}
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
            ratio_ring=f,
            ring_noise=f,
            filtered_background=filtered_background,
            n_regions=0,
        )


#: The per-candidate array fields of :class:`Detections`.
_DETECTION_ARRAYS = tuple(
    f.name
    for f in dataclasses.fields(Detections)
    if f.name not in ("filtered_background", "n_regions")
)


def _filtered_background(
    image: NDArray, background: Background, *, scale: float = 1.0, small: bool = False
) -> Background:
    """Background of the filtered image: the raw level, and the raw noise times
    the filter's noise ratio measured on the frame (0.375 for white noise;
    more for correlated noise such as JPEG's).

    The ratio comes from the filter evaluated on a sub-grid of pixels only
    (integer sums for integer images: exact, and histogrammed; uint16
    arithmetic when ``small``: the pixels' 16x sums fit in it).
    """
    h, w = image.shape
    ny, nx = background.mesh_level_adu.shape
    step = max(1, min(4, (h - 2) // (4 * ny), (w - 2) // (4 * nx)))
    rows, cols = (h - 2) // step, (w - 2) // step
    sub_type = np.float32
    if np.issubdtype(image.dtype, np.integer):  # exact sums; int32 holds 16-bit pixels' sums
        sub_type = np.int32 if image.dtype.itemsize <= 2 else np.int64
    sub = np.empty((1, rows, cols), sub_type)
    _binomial_stack(image[None], step, sub, np.empty(w, np.uint16 if small else sub_type))
    by, bx = max(1, rows // ny), max(1, cols // nx)
    _, fstd = _box_stats(sub[0], min(ny, rows), min(nx, cols), by, bx, 1)
    raw_noise = background.mesh_noise_adu
    ratio = float(median(fstd) / max(median(raw_noise) * scale, 1e-30))
    if not (math.isfinite(ratio) and ratio > 0):
        ratio = WHITE_NOISE_RATIO
    ratio *= scale
    mesh_noise = raw_noise * ratio
    return Background(
        level_adu=background.level_adu * scale,
        noise_adu=background.noise_adu * ratio,
        mesh_level_adu=background.mesh_level_adu * scale,
        mesh_noise_adu=mesh_noise,
        box_y_px=background.box_y_px,
        box_x_px=background.box_x_px,
        shape=background.shape,
    )


def _small_integers(image: NDArray) -> bool:
    """Whether the 16x binomial sums of ``image`` fit in uint16 (pixels of 0..4095)."""
    if image.dtype.kind != "u" or image.dtype.itemsize > 2:
        return False
    return image.dtype.itemsize == 1 or int(image.max()) <= 0xFFFF // 16


def _column_thresholds(
    image: NDArray, thr_mesh: NDArray, col_box: NDArray, small: bool
) -> tuple[NDArray, np.generic]:
    """The threshold of every column per mesh row, in the type of the filter's
    arithmetic, and the border value (below every threshold).

    Integer images get exact integer sums (an integer exceeds a threshold iff
    it exceeds its floor): uint16 when the 16x sums fit in it (``small``) and no
    threshold is negative, int32 for other pixels of up to 16 bits; other
    images float32 (each threshold rounded to float32 first, in every case).
    """
    out_shape = (thr_mesh.shape[0], col_box.size)
    if not (np.issubdtype(image.dtype, np.integer) and image.dtype.itemsize <= 2):
        lo, hi, lowest = -np.inf, np.inf, np.float32(-np.inf)
    elif small and not (np.floor(thr_mesh.astype(np.float32)) < 0).any():
        lo, hi, lowest = 0.0, float(0xFFFF), np.uint16(0)
    else:
        info = np.iinfo(np.int32)
        lo, hi, lowest = info.min + 1.0, float(info.max), np.int32(info.min)
    out = np.empty(out_shape, lowest.dtype)
    column_thresholds(np.ascontiguousarray(thr_mesh, dtype=np.float64), col_box, lo, hi, out)
    return out, lowest


def _detected_pixels(
    image: NDArray, thr_mesh: NDArray, bkg: Background, small: bool
) -> tuple[NDArray[np.int64], NDArray[np.float32], NDArray[np.bool_]]:
    """Flat index, 16x binomial sum and local-maximum flag of the pixels above threshold."""
    h, w = image.shape
    ny, nx = thr_mesh.shape
    col_box = axis_geometry(w, bkg.box_x_px, nx)[4]
    thr_rows, lowest = _column_thresholds(image, thr_mesh, col_box, small)
    row_box = axis_geometry(h, bkg.box_y_px, ny)[4]
    capacity = max(1024, h * w // 64)
    while True:
        idx = np.empty(capacity, np.int64)
        val = np.empty(capacity, np.float32)
        is_max = np.empty(capacity, np.bool_)
        n = filter_threshold_maxima(image, thr_rows, lowest, row_box, idx, val, is_max)
        if n <= capacity:
            return idx[:n], val[:n], is_max[:n]
        capacity = n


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
    # The filtered image is the unnormalised sum (16x) to save a pass; its
    # background mesh is scaled to match.
    img = np.ascontiguousarray(img)
    small = _small_integers(img)
    fbkg = _filtered_background(img, background, scale=16.0, small=small)
    thr_mesh = fbkg.mesh_level_adu + threshold_sigma * fbkg.mesh_noise_adu
    idx, val, is_max = _detected_pixels(img, thr_mesh, fbkg, small)
    if idx.size == 0:
        return Detections.empty(fbkg)
    lab, area = label_regions(idx, h, w)
    n_maxima, mx, my, px, py, region_area, ml, blended, peak, fsnr = candidates(
        img,
        idx,
        val,
        is_max,
        lab,
        area,
        min_area_px,
        -1 if max_area_px is None else max_area_px,
        np.ascontiguousarray(fbkg.mesh_level_adu, dtype=np.float64),
        np.ascontiguousarray(fbkg.mesh_noise_adu, dtype=np.float64),
        fbkg.box_y_px,
        fbkg.box_x_px,
        float(deblend_sigma),
        float(gain_e_per_adu),
        max_regions,
    )
    if n_maxima == 0:
        return Detections.empty(fbkg)
    level, noise = background.at(px, py)
    ratio_axis, ratio_diag, ratio_noise, ratio_ring, ring_noise = neighbour_ratios(
        img, px, py, peak, level, noise, gain_e_per_adu
    )
    return Detections(
        x_px=mx,
        y_px=my,
        peak_adu=peak,
        peak_x_px=px,
        peak_y_px=py,
        filtered_snr=fsnr,
        area_px=region_area,
        region=ml,
        blended=blended,
        ratio_axis=ratio_axis,
        ratio_diag=ratio_diag,
        ratio_noise=ratio_noise,
        ratio_ring=ratio_ring,
        ring_noise=ring_noise,
        filtered_background=fbkg,
        n_regions=int(area.size - 1),
    )
