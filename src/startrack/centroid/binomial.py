"""The 3 x 3 binomial filter ``[1, 2, 1] / 4`` (separably), the detection's matched filter.

Close to a Gaussian of sigma 0.71 px, and cheap: two additions and a
doubling per axis.  One implementation, the compiled row kernels
:func:`vertical_sums` and :func:`horizontal_sums`, serves the full-frame
detection pass (one row at a time, fused with the threshold), the noise
ratio of the filtered image (on a sub-grid of pixels), the saddle points of
blends (:func:`binomial16_at`, single pixels), the residual stamps of the
deblending (:func:`binomial_at`, single pixels in the array's type);
:func:`binomial_sum` is the array form.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import DTypeLike, NDArray

__all__ = [
    "WHITE_NOISE_RATIO",
    "binomial16_at",
    "binomial_at",
    "binomial_filter",
    "binomial_sum",
    "horizontal_sums",
    "vertical_sums",
]

#: Noise of the normalised filter over white noise: sqrt(sum of squared taps) = 6/16.
WHITE_NOISE_RATIO = 0.375


@numba.njit(cache=True, nogil=True)
def vertical_sums(a, r, c0, step, out):  # pragma: no cover - compiled
    """``out[j] = a[r-1, c] + a[r+1, c] + 2 a[r, c]`` at columns ``c = c0 + j * step``,
    in ``out``'s type (each value cast before the additions)."""
    t = out.dtype.type
    two = t(2)
    above, mid, below = a[r - 1], a[r], a[r + 1]
    if step == 1:  # unit stride: the loop vectorises
        above, mid, below = above[c0:], mid[c0:], below[c0:]
        for j in range(out.size):
            out[j] = (t(above[j]) + t(below[j])) + two * t(mid[j])
        return
    for j in range(out.size):
        c = c0 + j * step
        out[j] = (t(above[c]) + t(below[c])) + two * t(mid[c])


@numba.njit(cache=True, nogil=True)
def horizontal_sums(v, step, out):  # pragma: no cover - compiled
    """``out[j] = v[i - 1] + v[i + 1] + 2 v[i]`` at ``i = 1 + j * step``."""
    two = v.dtype.type(2)
    if step == 1:  # unit stride: the loop vectorises
        for j in range(out.size):
            out[j] = (v[j] + v[j + 2]) + two * v[j + 1]
        return
    for j in range(out.size):
        i = 1 + j * step
        out[j] = (v[i - 1] + v[i + 1]) + two * v[i]


@numba.njit(cache=True, nogil=True)
def binomial_at(a, r, c):  # pragma: no cover - compiled
    """The 16x binomial sum of ``a`` at pixel ``(r, c)`` (not on the border), in
    ``a``'s type and in the order of :func:`vertical_sums` then :func:`horizontal_sums`."""
    v0 = (a[r - 1, c - 1] + a[r + 1, c - 1]) + 2.0 * a[r, c - 1]
    v1 = (a[r - 1, c] + a[r + 1, c]) + 2.0 * a[r, c]
    v2 = (a[r - 1, c + 1] + a[r + 1, c + 1]) + 2.0 * a[r, c + 1]
    return (v0 + v2) + 2.0 * v1


@numba.njit(cache=True, nogil=True)
def binomial16_at(a, r, c):  # pragma: no cover - compiled
    """The float32 16x binomial sum at pixel ``(r, c)`` (not on the border)."""
    v = np.empty(3, np.float32)
    vertical_sums(a, r, c - 1, 1, v)
    m = v[1]
    return (v[0] + v[2]) + m + m


@numba.njit(cache=True, nogil=True)
def _binomial_stack(a, step, out, v):  # pragma: no cover - compiled
    """16x sums of a stack ``a`` (N, H, W) at ``(1 + i step, 1 + j step)`` into ``out``,
    in the arithmetic of the scratch row ``v`` (W,) (which must hold the sums).

    On a sub-grid the sums of a whole row are taken in ``v``'s type (unit
    stride vectorises; 16-bit lanes for 16-bit sums), then every ``step``-th
    kept: 2x faster than the strided sums.
    """
    row = np.empty(a.shape[2] - 2, v.dtype)
    for k in range(a.shape[0]):
        for i in range(out.shape[1]):
            vertical_sums(a[k], 1 + i * step, 0, 1, v)
            if step == 1:
                horizontal_sums(v, 1, out[k, i])
                continue
            horizontal_sums(v, 1, row)
            dst = out[k, i]
            for j in range(dst.size):
                dst[j] = row[j * step]


def binomial_sum(
    a: NDArray,
    *,
    step: int = 1,
    out: NDArray | None = None,
    dtype: DTypeLike | None = None,
) -> NDArray:
    """Unnormalised 3 x 3 binomial sum (16x the filter) over the last two axes.

    Parameters
    ----------
    a : ndarray, shape (..., H, W)
    step : int
        Evaluate at every ``step``-th pixel of each axis only (a sub-grid).
    out : ndarray, optional
        Where to write the result (e.g. the inside of a frame-sized array).
    dtype : dtype, optional
        Arithmetic type; the inputs are cast to it before every addition.
        Default: ``a``'s float type (float32 for integer images).

    Returns
    -------
    ndarray, shape (..., ceil((H - 2) / step), ceil((W - 2) / step))
        Centred on the pixels ``(1 + i * step, 1 + j * step)`` (valid mode: the
        outermost rows and columns have no full neighbourhood).
    """
    a = np.asarray(a)
    dt = np.result_type(a.dtype, np.float32) if dtype is None else np.dtype(dtype)
    h, w = a.shape[-2:]
    shape = (*a.shape[:-2], -(-(h - 2) // step), -(-(w - 2) // step))
    res = np.empty(shape, dt)
    stack = np.ascontiguousarray(a).reshape(-1, h, w)
    _binomial_stack(stack, int(step), res.reshape(-1, *shape[-2:]), np.empty(w, dt))
    if out is None:
        return res
    out[...] = res
    return out


def binomial_filter(image: NDArray) -> NDArray[np.float32]:
    """3 x 3 binomial smoothing (``[1,2,1]/4`` separably), float32; border pixels are NaN."""
    a = np.asarray(image)
    out = np.full(a.shape, np.nan, dtype=np.float32)
    if a.shape[0] < 3 or a.shape[1] < 3:
        return out
    inner = out[1:-1, 1:-1]
    binomial_sum(a, out=inner, dtype=np.float32)
    inner *= np.float32(1.0 / 16.0)
    return out
