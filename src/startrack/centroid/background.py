"""Sky background and noise: a local mesh of boxes and a global robust value.

The image is cut into boxes (default 64 x 64 px).  In each box a sigma-clipped
mean and standard deviation are computed from a regular sub-sample of its
pixels (every ``step_px``-th row and column): three order statistics
(15.87, 50, 84.13 %) of the sample (from a histogram of integer pixels, a
sort of float ones; compiled) give a robust first guess, one
3-sigma clipping pass gives the mean and the standard deviation (divided by
0.9865, the standard deviation of a unit normal truncated at +-3).  Star
pixels are a small fraction of a box and fall outside the clip.  The box
values are median-filtered over 3 x 3 boxes (so that a bright star or a
nebula cannot pull one box away from its neighbours) and interpolated
bilinearly between box centres.  The global level and noise are the
medians of the filtered box values.

Sub-sampling by 2 keeps ~1000 samples per box (~3 % error on the noise before
the median filter) and costs ~0.5 ms on a 1024 x 1024 frame of integers.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from startrack.errors import ConfigError, FrameFormatError
from startrack.medians import median, median_of_9

__all__ = ["Background", "apply_dark_flat", "axis_geometry", "estimate_background"]

# Standard deviation of a unit normal truncated at +-3 sigma.
_TRUNCATED_STD_3SIGMA = 0.986_5


@lru_cache(maxsize=16)
def axis_geometry(n: int, box: int, boxes: int) -> tuple[NDArray, ...]:
    """The mesh along one axis of ``n`` pixels and ``boxes`` boxes of ``box`` px.

    Returns, per pixel, read-only: the lower and upper mesh index and the
    weight of the upper one in a bilinear interpolation between box centres
    (float64 and float32; :meth:`Background.at`'s), and the box holding it.
    The same for every frame of a camera: computed once.
    """
    f = np.clip((np.arange(n) + 0.5) / box - 0.5, 0.0, boxes - 1.0)
    i0 = np.floor(f).astype(np.int64)
    i1 = np.minimum(i0 + 1, boxes - 1)
    t = f - i0
    box_of = np.minimum(np.arange(n) // box, boxes - 1)
    out = (i0, i1, t, t.astype(np.float32), box_of)
    for a in out:
        a.flags.writeable = False
    return out


@dataclass(frozen=True, kw_only=True)
class Background:
    """Background level and noise of an image, global and on a mesh of boxes.

    Attributes
    ----------
    level_adu, noise_adu : float
        Global robust background level and per-pixel noise (image units).
    mesh_level_adu, mesh_noise_adu : ndarray, shape (ny, nx)
        Median-filtered box values.
    box_y_px, box_x_px : int
        Box size; box ``(j, i)`` covers rows ``[j*box_y_px, (j+1)*box_y_px)``
        (the last row/column of boxes also covers the remainder).
    shape : tuple of int
        Image shape ``(height, width)``.
    """

    level_adu: float
    noise_adu: float
    mesh_level_adu: NDArray[np.float64]
    mesh_noise_adu: NDArray[np.float64]
    box_y_px: int
    box_x_px: int
    shape: tuple[int, int]

    def at(
        self, x_px: ArrayLike, y_px: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Bilinearly interpolated ``(level, noise)`` at pixel positions (1-D arrays).

        Box centre ``j`` sits at pixel ``(j + 0.5) * box - 0.5``; beyond the
        outermost centres the values are constant.
        """
        x = np.atleast_1d(np.asarray(x_px, dtype=np.float64)).ravel()
        y = np.atleast_1d(np.asarray(y_px, dtype=np.float64)).ravel()
        out = np.empty((2, x.size))
        _mesh_at(self.mesh_level_adu, self.mesh_noise_adu, self.box_y_px, self.box_x_px, x, y, out)
        return out[0], out[1]

    def level_map(self) -> NDArray[np.float32]:
        """Full-size background level map (costs a full-frame interpolation)."""
        return self._full_map(self.mesh_level_adu)

    def noise_map(self) -> NDArray[np.float32]:
        """Full-size per-pixel noise map (costs a full-frame interpolation)."""
        return self._full_map(self.mesh_noise_adu)

    def _full_map(self, mesh: NDArray[np.float64]) -> NDArray[np.float32]:
        h, w = self.shape
        iy = (np.arange(h) + 0.5) / self.box_y_px - 0.5
        ix = (np.arange(w) + 0.5) / self.box_x_px - 0.5
        grid = np.meshgrid(iy, ix, indexing="ij")
        return ndimage.map_coordinates(mesh, grid, order=1, mode="nearest").astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _clipped_stats(m0, m1, m2, p50):  # pragma: no cover - compiled
    """Mean and standard deviation from the clipped sample's count and centred sums."""
    count = max(m0, 2.0)
    m1 /= count
    m2 /= count
    var = max(m2 - m1 * m1, 0.0) * count / (count - 1.0)
    return p50 + m1, math.sqrt(var) / _TRUNCATED_STD_3SIGMA


@numba.njit(cache=True, nogil=True)
def _ranks(n):  # pragma: no cover - compiled
    """Ranks of the 15.87, 50 and 84.13 % order statistics in a sample of ``n``."""
    return round(0.1587 * (n - 1)), (n - 1) // 2, round(0.8413 * (n - 1))


#: Levels of the per-box histogram (above the box's minimum); higher values
#: are counted in an overflow bin (stars: they lie beyond the clip anyway).
_HIST_LEVELS = 4096


@numba.njit(cache=True, nogil=True)
def _gather_box(flat, w, j, i, sy, sx, step, sample, pairs):  # pragma: no cover - compiled
    """Box ``(j, i)``'s sample of a C-contiguous image (flattened, ``w`` wide) into
    ``sample``; returns its minimum and maximum.

    ``pairs``: the image as 32-bit words (16-bit pixels, step 2, little-endian;
    else empty): each sample is the low half of a word, a unit stride that
    vectorises (a stride of two 16-bit pixels does not: -40 %).
    """
    lo = hi = flat[(j * sy * step) * w + i * sx * step]
    t = sample.dtype.type
    for a in range(sy):
        base = ((j * sy + a) * step) * w + i * sx * step
        out = sample[a * sx : (a + 1) * sx]
        if pairs.size:
            src32 = pairs[base >> 1 : (base >> 1) + sx]
            for b in range(sx):
                x = t(src32[b])  # the low 16 bits: the even pixel
                out[b] = x
                lo = min(lo, x)
                hi = max(hi, x)
            continue
        if step <= 2:  # the default, and every pixel: a constant stride vectorises (-30 %)
            src = flat[base : base + step * sx]
            for b in range(sx):
                x = src[step * b] if step == 2 else src[b]
                out[b] = x
                lo = min(lo, x)
                hi = max(hi, x)
            continue
        src = flat[base : base + sx * step : step]
        for b in range(sx):
            x = src[b]
            out[b] = x
            lo = min(lo, x)
            hi = max(hi, x)
    return lo, hi


@numba.njit(cache=True, nogil=True, inline="always")
def _level(x, lo, top):  # pragma: no cover - compiled
    """The histogram bin of pixel ``x``: its level above ``lo``, at most ``top``;
    unsigned, so that indexing with it needs no negative-index wraparound (-25 %)."""
    return np.uint64(min(np.int64(x) - lo, top))


@numba.njit(cache=True, nogil=True)
def _integer_box_stats(image, ny, nx, sy, sx, step, pairs, mean, std):  # pragma: no cover
    """:func:`_box_stats` of integer pixels (C-contiguous), from a histogram of each
    box's sample.

    Exact order statistics without a sort: the sample gathered with its
    minimum and maximum, each value's level above the minimum counted (the
    last bin collects everything beyond :data:`_HIST_LEVELS`), then the
    levels up to the clip range only.  The histogram is cleared level by
    level, up to the clip range when the sample spans more levels than it
    has values (a star in a filtered image) and then the samples beyond it
    one by one.  A box whose 84.13 % point or clip range reaches the
    overflow bin is sorted instead.
    """
    n = sy * sx
    k16, k50, k84 = _ranks(n)
    top = _HIST_LEVELS
    w = image.shape[1]
    flat = image.reshape(-1)
    buf = np.empty(n, np.float64)
    sample = np.empty(n, image.dtype)
    sub = np.zeros((4, top + 1), np.int32)
    for j in range(ny):
        for i in range(nx):
            lo_px, hi_px = _gather_box(flat, w, j, i, sy, sx, step, sample, pairs)
            lo = np.int64(lo_px)
            hi = min(np.int64(hi_px) - lo, top)
            # Four interleaved histograms: background values fall in a few
            # levels, and one counter incremented back to back waits for itself.
            for k in range(0, n - 3, 4):
                for q in range(4):
                    sub[q, _level(sample[k + q], lo, top)] += 1
            for k in range(n - n % 4, n):
                sub[0, _level(sample[k], lo, top)] += 1
            c = 0
            p16 = p50 = p84 = -1
            for v in range(top + 1):
                c += sub[0, v] + sub[1, v] + sub[2, v] + sub[3, v]
                if p16 < 0 and c > k16:
                    p16 = v
                if p50 < 0 and c > k50:
                    p50 = v
                if c > k84:
                    p84 = v
                    break
            sigma0 = max((p84 - p16) / 2.0, 0.5)
            # Keep |v - p50| <= 3 sigma0 (sigma0 a multiple of 1/2: exact bounds).
            reach = math.floor(3.0 * sigma0)
            first = max(0, p50 - reach)
            last = p50 + reach
            m0 = m1 = m2 = 0.0
            if last < top:
                for v in range(first, last + 1):
                    d = float(v - p50)
                    cv = float(sub[0, v] + sub[1, v] + sub[2, v] + sub[3, v])
                    m0 += cv
                    m1 += cv * d
                    m2 += cv * d * d
            # The levels up to the clip range (or all of them) cleared at once,
            # the few samples beyond (stars) one by one.
            cut = hi if hi < n else min(last, top)
            for q in range(4):
                sub[q, : cut + 1] = 0
            if cut < hi:
                for k in range(n):
                    v = _level(sample[k], lo, top)
                    if v > cut:
                        sub[0, v] = sub[1, v] = sub[2, v] = sub[3, v] = 0
            if last >= top:
                k = 0
                for a in range(sy):
                    for b in range(sx):
                        buf[k] = np.float32(image[(j * sy + a) * step, (i * sx + b) * step])
                        k += 1
                mean[j, i], std[j, i] = _sorted_stats(np.sort(buf))
                continue
            mean[j, i], std[j, i] = _clipped_stats(m0, m1, m2, float(p50 + lo))


@numba.njit(cache=True, nogil=True)
def _sorted_stats(srt):  # pragma: no cover - compiled
    """Clipped mean and standard deviation of one sorted (float32-valued) sample."""
    k16, k50, k84 = _ranks(srt.size)
    p16, p50, p84 = np.float32(srt[k16]), np.float32(srt[k50]), np.float32(srt[k84])
    sigma0 = max((p84 - p16) / np.float32(2.0), np.float32(0.5))
    cut = np.float32(3.0) * sigma0
    m0 = m1 = m2 = 0.0
    for x in srt:
        d = np.float32(x) - p50
        if abs(d) <= cut:
            m0 += 1.0
            m1 += float(d)
            m2 += float(d) * float(d)
    return _clipped_stats(m0, m1, m2, float(p50))


@numba.njit(cache=True, nogil=True)
def _sorted_box_stats(blocks, mean, std):  # pragma: no cover - compiled
    for j in range(blocks.shape[0]):
        for i in range(blocks.shape[1]):
            mean[j, i], std[j, i] = _sorted_stats(blocks[j, i])


@numba.njit(cache=True, nogil=True)
def _mesh_at(level, noise, by, bx, x, y, out):  # pragma: no cover - compiled
    """Bilinear interpolation of two meshes at pixel positions (edge values beyond)."""
    ny, nx = level.shape
    for k in range(x.size):
        fy = min(max((y[k] + 0.5) / by - 0.5, 0.0), ny - 1.0)
        fx = min(max((x[k] + 0.5) / bx - 0.5, 0.0), nx - 1.0)
        i0, j0 = int(fy), int(fx)
        i1, j1 = min(i0 + 1, ny - 1), min(j0 + 1, nx - 1)
        ty, tx = fy - i0, fx - j0
        top = (1.0 - tx) * level[i0, j0] + tx * level[i0, j1]
        bottom = (1.0 - tx) * level[i1, j0] + tx * level[i1, j1]
        out[0, k] = (1.0 - ty) * top + ty * bottom
        top = (1.0 - tx) * noise[i0, j0] + tx * noise[i0, j1]
        bottom = (1.0 - tx) * noise[i1, j0] + tx * noise[i1, j1]
        out[1, k] = (1.0 - ty) * top + ty * bottom


@numba.njit(cache=True, nogil=True)
def _median3x3(mesh, out):  # pragma: no cover - compiled
    """The 3 x 3 case of :func:`_median_filter_odd` by the median-of-9 network."""
    ny, nx = mesh.shape
    for j in range(ny):
        r0, r1, r2 = mesh[max(j - 1, 0)], mesh[j], mesh[min(j + 1, ny - 1)]
        for i in range(nx):
            a, b = max(i - 1, 0), min(i + 1, nx - 1)
            p0, p1, p2 = r0[a], r0[i], r0[b]
            p3, p4, p5 = r1[a], r1[i], r1[b]
            p6, p7, p8 = r2[a], r2[i], r2[b]
            out[j, i] = median_of_9(p0, p1, p2, p3, p4, p5, p6, p7, p8)


@numba.njit(cache=True, nogil=True)
def _median_filter_odd(mesh, size, out):  # pragma: no cover - compiled
    """``scipy.ndimage.median_filter(mesh, size, mode="nearest")`` for an odd
    ``size``: the middle value of each edge-extended window (the same values)."""
    if size == 3:
        _median3x3(mesh, out)
        return
    ny, nx = mesh.shape
    r = size // 2
    win = np.empty(size * size)
    for j in range(ny):
        for i in range(nx):
            k = 0
            for a in range(-r, r + 1):
                row = mesh[min(max(j + a, 0), ny - 1)]
                for b in range(-r, r + 1):
                    val = row[min(max(i + b, 0), nx - 1)]
                    p = k  # insertion sort: a window is a handful of values
                    while p > 0 and win[p - 1] > val:
                        win[p] = win[p - 1]
                        p -= 1
                    win[p] = val
                    k += 1
            out[j, i] = win[k // 2]


def _median_filter(mesh: NDArray[np.float64], size: int) -> NDArray[np.float64]:
    """Median filter of a box mesh over ``size`` x ``size`` boxes, edges extended."""
    if size % 2 == 0:
        return ndimage.median_filter(mesh, size=size, mode="nearest")
    out = np.empty_like(mesh)
    _median_filter_odd(mesh, size, out)
    return out


def _pixel_pairs(image: NDArray, columns: int, step: int) -> NDArray:
    """The C-contiguous ``image`` as 32-bit words for :func:`_gather_box`, whose
    boxes sample ``columns`` columns of every row; empty where that does not
    apply: pixels not of 16 bits, a step other than 2, a big-endian machine or array,
    or a row whose last sample is its last pixel (the word would run past it)."""
    if (
        image.dtype.itemsize != 2
        or step != 2
        or sys.byteorder != "little"
        or not image.dtype.isnative
    ):
        return np.empty(0, np.uint32)
    if 2 * columns > image.shape[1]:
        return np.empty(0, np.uint32)
    flat = image.reshape(-1)
    return flat[: flat.size - flat.size % 2].view(
        np.int32 if image.dtype.kind == "i" else np.uint32
    )


def _box_stats(
    image: NDArray, ny: int, nx: int, by: int, bx: int, step: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Clipped mean and standard deviation of each box from a sub-sample.

    Box ``(j, i)``'s sample is every ``step``-th pixel of its rows and columns
    (``sy x sx`` of them); integer images are histogrammed, float images sorted
    (numpy's SIMD sort of all boxes at once).
    """
    sy = -(-ny * by // step) // ny
    sx = -(-nx * bx // step) // nx
    mean = np.empty((ny, nx))
    std = np.empty((ny, nx))
    if np.issubdtype(image.dtype, np.integer):
        image = np.ascontiguousarray(image)
        _integer_box_stats(
            image, ny, nx, sy, sx, step, _pixel_pairs(image, nx * sx, step), mean, std
        )
        return mean, std
    sub = image[: ny * sy * step : step, : nx * sx * step : step]
    blocks = (sub.reshape(ny, sy, nx, sx).transpose(0, 2, 1, 3).reshape(ny, nx, sy * sx)).astype(
        np.float32
    )
    _sorted_box_stats(np.sort(blocks, axis=-1), mean, std)
    return mean, std


def estimate_background(
    image: ArrayLike,
    *,
    box_px: int = 64,
    filter_boxes: int = 3,
    step_px: int = 2,
    noise_floor_adu: float | None = None,
) -> Background:
    """Estimate the background level and noise of a 2-D image.

    Parameters
    ----------
    image : array_like, shape (H, W)
        Finite pixel values (replace NaN before calling).
    box_px : int
        Mesh box size in pixels (clipped to the image size).
    filter_boxes : int
        Size of the median filter over the mesh, in boxes (1 = none).
    step_px : int
        Sub-sampling step inside each box (1 = every pixel).
    noise_floor_adu : float, optional
        Lower bound on the noise; default ``1/sqrt(12)`` (quantisation) for
        integer images and ``1e-6 * max(1, |level|)`` for float images.

    Returns
    -------
    Background
    """
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise FrameFormatError(f"background needs a non-empty 2-D image, got shape {img.shape}")
    if box_px < 1 or step_px < 1 or filter_boxes < 1:
        raise ConfigError("box_px, step_px and filter_boxes must be >= 1")
    h, w = img.shape
    ny, nx = max(1, h // box_px), max(1, w // box_px)
    by, bx = h // ny, w // nx
    step = max(1, min(step_px, by // 4, bx // 4))
    mean, std = _box_stats(img, ny, nx, by, bx, step)
    # The median filter removes the boxes a bright star or a nebula pulled
    # away; the global values are the medians of the filtered mesh.
    if filter_boxes > 1 and (ny > 1 or nx > 1):
        mean = _median_filter(mean, filter_boxes)
        std = _median_filter(std, filter_boxes)
    level, noise = median(mean), median(std)
    if noise_floor_adu is None:
        if np.issubdtype(img.dtype, np.integer):
            noise_floor_adu = 1.0 / math.sqrt(12.0)
        else:
            noise_floor_adu = 1e-6 * max(1.0, abs(float(level)))
    std = np.maximum(std, noise_floor_adu)
    return Background(
        level_adu=float(level),
        noise_adu=float(max(noise, noise_floor_adu)),
        mesh_level_adu=mean,
        mesh_noise_adu=std,
        box_y_px=by,
        box_x_px=bx,
        shape=(h, w),
    )


def apply_dark_flat(
    image: ArrayLike, *, dark: ArrayLike | None = None, flat: ArrayLike | None = None
) -> NDArray[np.float32]:
    """Dark-subtract and flat-field an image: ``(image - dark) / (flat / median(flat))``.

    Parameters
    ----------
    image : array_like, shape (H, W)
    dark : array_like, shape (H, W), optional
        Dark frame (bias + dark current) in the image's units and exposure.
    flat : array_like, shape (H, W), optional
        Flat field (any scale; normalised by its median).  Pixels where the
        flat is not positive and finite become NaN (masked downstream).

    Returns
    -------
    ndarray of float32
    """
    out = np.asarray(image, dtype=np.float32)
    if out.ndim != 2:
        raise FrameFormatError(f"image must be 2-D, got shape {out.shape}")
    if dark is not None:
        d = np.asarray(dark, dtype=np.float32)
        if d.shape != out.shape:
            raise ConfigError(f"dark frame shape {d.shape} does not match image {out.shape}")
        out = out - d
    if flat is not None:
        f = np.asarray(flat, dtype=np.float32)
        if f.shape != out.shape:
            raise ConfigError(f"flat field shape {f.shape} does not match image {out.shape}")
        good = np.isfinite(f) & (f > 0)
        if not good.any():
            raise ConfigError("flat field has no positive finite pixel")
        norm = np.where(good, f / np.median(f[good]), np.nan).astype(np.float32)
        out = out / norm
    return np.array(out, dtype=np.float32, copy=True) if out is image else out
