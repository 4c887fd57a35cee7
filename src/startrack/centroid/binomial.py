"""The 3 x 3 binomial filter ``[1, 2, 1] / 4`` (separably), the detection's matched filter.

Close to a Gaussian of sigma 0.71 px, and cheap: two additions and a
doubling per axis, as array slices (``scipy.ndimage`` filters cost 15-40 ms
per 1024 x 1024 frame here).  One implementation, :func:`binomial_sum`, serves
the full-frame detection (in cache-sized row bands), the noise ratio of the
filtered image (on a sub-grid of pixels) and the residual stamps of the
deblending (over a stack of stamps).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import DTypeLike, NDArray

__all__ = ["WHITE_NOISE_RATIO", "binomial_filter", "binomial_sum"]

#: Noise of the normalised filter over white noise: sqrt(sum of squared taps) = 6/16.
WHITE_NOISE_RATIO = 0.375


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
    dt = np.result_type(a.dtype, np.float32) if dtype is None else np.dtype(dtype)
    if step == 1:
        a = a.astype(dt, copy=False)  # one conversion; a sub-grid converts only its rows
    h, w = a.shape[-2:]
    rows = np.add(a[..., 0 : h - 2 : step, :], a[..., 2:h:step, :], dtype=dt)
    mid = a[..., 1 : h - 1 : step, :].astype(dt, copy=False)
    rows += mid
    rows += mid
    mid = rows[..., 1 : w - 1 : step]
    if out is None:
        out = np.empty(mid.shape, dtype=dt)
    np.add(rows[..., 0 : w - 2 : step], rows[..., 2:w:step], out=out)
    out += mid
    out += mid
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
