"""Star detection: matched filter, threshold, connected components, blends, sharpness.

1. The image is smoothed with the separable binomial kernel ``[1, 2, 1] / 4``
   (a light matched filter, close to a Gaussian of sigma 0.71 px), written as
   array slices over cache-sized bands of rows and fused with the threshold
   (``scipy.ndimage`` filters cost 15-40 ms per 1024 x 1024 frame here).  The
   outermost row and column are never detected.
2. ``threshold = level + k * rho * noise`` per background box, where ``rho``
   (0.375 for white noise) is measured on a sub-grid of the filtered image, so
   correlated noise (e.g. JPEG) sets its own threshold.
3. Pixels above it are grouped into 8-connected regions with
   :func:`skimage.measure.label` on the 2 x 2-binned mask (4x fewer pixels);
   areas come from ``np.bincount`` over the detected pixels only
   (``regionprops`` would cost a Python loop per region).
4. Every 3 x 3 local maximum of the filtered image inside a region is a
   candidate; a region's secondary maxima are kept (and the region's stars
   flagged blended) when they rise at least ``deblend_sigma`` filtered-noise
   units (plus shot noise, at least 5 %) above the lowest point of the
   straight path to every brighter kept maximum of the region.
5. Sharpness statistics for hot pixels and cosmic-ray hits: around the raw
   peak pixel, the mean of the two neighbours along each of the four
   directions divided by the peak (above background).  A PSF of width sigma
   never goes below the centred-star ratio ``E(1)/E(0)`` (axes) or its square
   (diagonals), ``E(k)`` being the pixel-integrated Gaussian; a hot pixel is
   near 0 in every direction, a cosmic-ray track across its direction.
   :func:`sharp_mask` flags candidates below half the PSF's ratio minus twice
   the ratio's noise; :func:`classify_sharp` gives them a second look with the
   peak pixel masked (a star under a hot pixel survives).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.special import erf
from skimage.measure import label

from startrack.centroid.background import Background, _box_stats
from startrack.errors import ConfigError

# Noise of the [1,2,1]/4 x [1,2,1]/4 filter over white noise: 6/16.
_WHITE_NOISE_RATIO = 0.375
# (dy, dx, weight) of the unnormalised 3 x 3 binomial kernel.
_BINOMIAL_TAPS = tuple(
    (dy, dx, (2 - abs(dy)) * (2 - abs(dx))) for dy in (-1, 0, 1) for dx in (-1, 0, 1)
)

__all__ = [
    "Detections",
    "binomial_filter",
    "classify_sharp",
    "detect_sources",
    "psf_neighbour_ratio",
    "sharp_mask",
]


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


def _binomial_sum(a: NDArray[np.float32]) -> NDArray[np.float32]:
    """Unnormalised 3 x 3 binomial sum (16x the filter); the border is left unset."""
    out = np.empty_like(a)
    rows = np.add(a[:-2], a[2:])
    rows += a[1:-1]
    rows += a[1:-1]
    inner = out[1:-1, 1:-1]
    np.add(rows[:, :-2], rows[:, 2:], out=inner)
    inner += rows[:, 1:-1]
    inner += rows[:, 1:-1]
    return out


def binomial_filter(image: NDArray) -> NDArray[np.float32]:
    """3 x 3 binomial smoothing (``[1,2,1]/4`` separably); border pixels are NaN."""
    a = np.asarray(image, dtype=np.float32)
    if a.shape[0] < 3 or a.shape[1] < 3:
        return np.full(a.shape, np.nan, dtype=np.float32)
    out = _binomial_sum(a)
    out *= 1.0 / 16.0
    out[0, :] = out[-1, :] = np.nan
    out[:, 0] = out[:, -1] = np.nan
    return out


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

    def tap(dy: int, dx: int) -> NDArray[np.float32]:
        return image[1 + dy : 1 + dy + rows * step : step, 1 + dx : 1 + dx + cols * step : step]

    sub = np.zeros((rows, cols), dtype=np.float32)
    for dy, dx, k in _BINOMIAL_TAPS:
        sub += np.float32(k) * tap(dy, dx)
    by, bx = max(1, rows // ny), max(1, cols // nx)
    _, fstd = _box_stats(sub, min(ny, rows), min(nx, cols), by, bx, 1)
    raw_noise = background.mesh_noise_adu
    ratio = float(np.median(fstd) / max(float(np.median(raw_noise)) * scale, 1e-30))
    if not (math.isfinite(ratio) and ratio > 0):
        ratio = _WHITE_NOISE_RATIO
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
        a = image[r0 - 1 : r1 + 1].astype(np.float32)
        filtered[r0:r1, 1:-1] = _binomial_sum(a)[1:-1, 1:-1]
        # Threshold row vector per mesh row (bands may straddle two mesh rows).
        jb = np.minimum(np.arange(r0, r1) // by, ny - 1)
        if jb[0] == jb[-1]:
            np.greater(filtered[r0:r1], thr_rows[jb[0]], out=mask[r0:r1])
        else:
            np.greater(filtered[r0:r1], thr_rows[jb], out=mask[r0:r1])
    return filtered, mask


def psf_neighbour_ratio(sigma_px: float) -> tuple[float, float]:
    """Neighbour/peak ratios ``(axis, diagonal)`` of a centred pixel-integrated Gaussian."""
    s = max(float(sigma_px), 1e-3) * math.sqrt(2.0)
    e0 = erf(0.5 / s)
    e1 = 0.5 * (erf(1.5 / s) - erf(0.5 / s))
    r = float(e1 / e0)
    return r, r * r


def _is_sharp(r_axis, r_diag, r_noise, psf_sigma_px: float) -> NDArray[np.bool_]:
    e_axis, e_diag = psf_neighbour_ratio(psf_sigma_px)
    return (r_axis < 0.5 * e_axis - 2.0 * r_noise) | (r_diag < 0.5 * e_diag - 2.0 * r_noise)


def sharp_mask(
    det: Detections, psf_sigma_px: float, *, saturation_adu: float | None = None
) -> NDArray[np.bool_]:
    """Candidates whose peak pixel is sharper than a PSF of width ``psf_sigma_px``.

    A candidate is sharp when, along the axes or the diagonals, its smallest
    neighbour/peak ratio is below ``0.5 * expected - 2 * noise``.  Saturated
    peaks are never sharp (their flat tops have ratios near 1).
    """
    sharp = _is_sharp(det.ratio_axis, det.ratio_diag, det.ratio_noise, psf_sigma_px)
    if saturation_adu is not None:
        sharp &= det.peak_adu < saturation_adu
    return sharp


def classify_sharp(
    image: NDArray,
    det: Detections,
    background: Background,
    psf_sigma_px: float,
    *,
    saturation_adu: float | None = None,
    gain_e_per_adu: float = 1.0,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Hot pixels and cosmic rays to reject, and stars with a hot pixel on top.

    A sharp candidate gets a second look with its peak pixel masked: if the
    ring of its 8 neighbours holds a 5-sigma signal and the brightest of them
    is not sharp itself, the candidate is a star whose peak pixel is hot (kept, with
    that pixel masked); otherwise it is rejected.  A cosmic-ray track stays
    sharp across its direction at the second look.

    Returns
    -------
    reject, mask_peak : ndarray of bool
    """
    first = sharp_mask(det, psf_sigma_px, saturation_adu=saturation_adu)
    reject = first.copy()
    mask_peak = np.zeros_like(first)
    idx = np.flatnonzero(first)
    if idx.size == 0:
        return reject, mask_peak
    h, w = image.shape
    py, px = det.peak_y_px[idx], det.peak_x_px[idx]
    level, noise = background.at(px, py)
    d = np.arange(-2, 3)
    rows = np.clip(py[:, None] + d, 0, h - 1)
    cols = np.clip(px[:, None] + d, 0, w - 1)
    patch = image[rows[:, :, None], cols[:, None, :]].astype(np.float64) - level[:, None, None]
    patch[:, 2, 2] = np.nan
    inner = patch[:, 1:4, 1:4].reshape(idx.size, 9)
    k = np.nanargmax(inner, axis=1)
    qy, qx = 1 + k // 3, 1 + k % 3
    n = np.arange(idx.size)
    c2 = patch[n, qy, qx]
    c2pos = np.maximum(c2, 1e-30)

    def pair(dy: int, dx: int) -> NDArray[np.float64]:
        a = patch[n, qy + dy, qx + dx]
        b = patch[n, qy - dy, qx - dx]
        with np.errstate(invalid="ignore"):
            return np.nanmean(np.stack([a, b]), axis=0) / c2pos

    with np.errstate(invalid="ignore", divide="ignore"):
        r_axis = np.minimum(pair(0, 1), pair(1, 0))
        r_diag = np.minimum(pair(1, 1), pair(1, -1))
        r_noise = np.sqrt(noise**2 + 0.6 * np.maximum(c2, 0.0) / gain_e_per_adu) / c2pos
    # The ring of 8 pixels around the masked peak must hold a 5-sigma signal.
    ring = np.nansum(inner, axis=1)
    star = (ring > 5.0 * math.sqrt(8.0) * noise) & ~_is_sharp(
        r_axis, r_diag, r_noise, psf_sigma_px
    )
    reject[idx[star]] = False
    mask_peak[idx[star]] = True
    return reject, mask_peak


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
    # Connected components on a 2x2-binned mask: 4x fewer pixels to label.
    # Fine 8-connectivity implies coarse 8-connectivity, so a coarse region is
    # a union of fine ones; neighbours closer than ~2 px share a region and are
    # split below by their local maxima.
    iy, ix = np.divmod(idx, w)
    coarse = np.zeros(((h + 1) // 2, (w + 1) // 2), dtype=bool)
    coarse[iy >> 1, ix >> 1] = True
    labels = label(coarse, connectivity=2)
    lab = labels[iy >> 1, ix >> 1]
    area = np.bincount(lab)
    fv = filtered.ravel()
    v = fv[idx]
    is_max = np.ones(idx.size, dtype=bool)
    # Strict against earlier neighbours, non-strict against later ones: one
    # maximum per plateau (saturated tops are flat).
    for off in (-w - 1, -w, -w + 1, -1):
        is_max &= v > fv[idx + off]
    for off in (1, w - 1, w, w + 1):
        is_max &= v >= fv[idx + off]
    mi, ml, mv = idx[is_max], lab[is_max], v[is_max]
    good_area = area[ml] >= min_area_px
    if max_area_px is not None:
        good_area &= area[ml] <= max_area_px
    mi, ml, mv = mi[good_area], ml[good_area], mv[good_area]
    if mi.size == 0:
        return Detections.empty(fbkg)
    order = np.lexsort((-mv, ml))
    mi, ml, mv = mi[order], ml[order], mv[order]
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
    mi, ml, mv, blended = mi[keep], ml[keep], mv[keep], blended[keep]
    # Brightest first; cap the number of candidates.
    order = np.argsort(-mv, kind="stable")
    if order.size > max_regions:
        order = order[:max_regions]
    mi, ml, mv, blended = mi[order], ml[order], mv[order], blended[order]
    my, mx = np.divmod(mi, w)
    # Raw peak within the 3 x 3 around the filtered maximum.
    iv = img.ravel()
    offs = np.array([-w - 1, -w, -w + 1, -1, 0, 1, w - 1, w, w + 1])
    nb = mi[:, None] + offs[None, :]
    vals = iv[nb].astype(np.float64)
    best = np.argmax(vals, axis=1)
    pi = nb[np.arange(mi.size), best]
    peak = vals[np.arange(mi.size), best].astype(np.float64)
    py, px = np.divmod(pi, w)
    level, noise = background.at(px, py)
    jy = np.minimum(my // fbkg.box_y_px, fbkg.mesh_level_adu.shape[0] - 1)
    jx = np.minimum(mx // fbkg.box_x_px, fbkg.mesh_level_adu.shape[1] - 1)
    fsnr = (mv - fbkg.mesh_level_adu[jy, jx]) / fbkg.mesh_noise_adu[jy, jx]
    # Sharpness ratios around the raw peak (clamped at the border).
    c = peak - level
    cpos = np.maximum(c, 1e-30)

    def pair(dy: int, dx: int) -> NDArray[np.float64]:
        ya = np.clip(py + dy, 0, h - 1)
        xa = np.clip(px + dx, 0, w - 1)
        yb = np.clip(py - dy, 0, h - 1)
        xb = np.clip(px - dx, 0, w - 1)
        return (0.5 * (img[ya, xa].astype(float) + img[yb, xb]) - level) / cpos

    ratio_axis = np.minimum(pair(0, 1), pair(1, 0))
    ratio_diag = np.minimum(pair(1, 1), pair(1, -1))
    # Noise of a pair mean over the peak: background plus the shot noise of
    # neighbours at ~0.6 of the peak.
    ratio_noise = np.sqrt(0.5 * (noise**2 + 0.6 * np.maximum(c, 0.0) / gain_e_per_adu)) / cpos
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
