"""Medians of small float samples, compiled: ``numpy.median``'s values without its overhead.

One implementation below every stage (numpy and numba only, like
:mod:`startrack.pixel_gaussian`): the centroiders' mesh levels, noise ratios
and PSF widths and the identification kernels' residual and magnitude
medians call it, each imported from here.

``numpy.median`` of a few hundred numbers costs 60-190 us in numpy 2.4 (a
partition behind several Python layers), against a few microseconds for a
compiled sort; :func:`find_stars` takes seven of them per frame.  The value
is numpy's to the bit: the middle element, or the mean ``(a + b) / 2`` of
the two middle ones, NaN when the sample holds a NaN or is empty.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["median", "median_of", "median_of_9", "median_of_sorted", "row_medians"]


@numba.njit(cache=True, nogil=True, inline="always")
def _order(a, b):  # pragma: no cover - compiled
    return min(a, b), max(a, b)


@numba.njit(cache=True, nogil=True)
def median_of_9(p0, p1, p2, p3, p4, p5, p6, p7, p8):  # pragma: no cover - compiled
    """The median of nine finite values by a fixed network (Paeth, Graphics Gems,
    1990: 19 compare-exchanges, no branch to mispredict)."""
    p1, p2 = _order(p1, p2)
    p4, p5 = _order(p4, p5)
    p7, p8 = _order(p7, p8)
    p0, p1 = _order(p0, p1)
    p3, p4 = _order(p3, p4)
    p6, p7 = _order(p6, p7)
    p1, p2 = _order(p1, p2)
    p4, p5 = _order(p4, p5)
    p7, p8 = _order(p7, p8)
    p3 = max(p0, p3)
    p5 = min(p5, p8)
    p4, p7 = _order(p4, p7)
    p6 = max(p3, p6)
    p4 = max(p1, p4)
    p2 = min(p2, p5)
    p4 = min(p4, p7)
    p4, p2 = _order(p4, p2)
    p4 = max(p6, p4)
    return min(p4, p2)


@numba.njit(cache=True, nogil=True)
def median_of_sorted(srt):  # pragma: no cover - compiled
    """Median of an ascending 1-D sample (NaNs sort last: any NaN gives NaN; empty: NaN)."""
    n = srt.size
    if n == 0 or math.isnan(srt[n - 1]):
        return math.nan
    m = n // 2
    if n % 2:
        return srt[m]
    return (srt[m - 1] + srt[m]) / 2.0


@numba.njit(cache=True, nogil=True)
def median_of(values):  # pragma: no cover - compiled
    """Median of a 1-D float sample in any order (the input is not modified)."""
    return median_of_sorted(np.sort(values))


@numba.njit(cache=True, nogil=True)
def _row_medians(a, out):  # pragma: no cover - compiled
    for r in range(a.shape[0]):
        out[r] = median_of(a[r])


def row_medians(values: ArrayLike) -> NDArray[np.float64]:
    """``numpy.median(values, axis=-1)`` of float64 rows, shape ``values.shape[:-1]``."""
    a = np.asarray(values, dtype=np.float64)
    if a.shape[-1] == 0:
        return np.full(a.shape[:-1], np.nan)
    flat = np.ascontiguousarray(a.reshape(-1, a.shape[-1]))
    out = np.empty(flat.shape[0])
    _row_medians(flat, out)
    return out.reshape(a.shape[:-1])


def median(values: ArrayLike) -> float:
    """``numpy.median`` of a float64 sample (any shape, flattened); NaN if empty."""
    return float(row_medians(np.asarray(values, dtype=np.float64).reshape(1, -1))[0])
