"""Compiled evaluation of JPL SPK type-2 segments (Chebyshev position series).

A type-2 segment (Acton 1996, SPICE "SPK Required Reading") holds, per
record of length ``intlen`` days starting at ``epoch``, Chebyshev
coefficients of x, y, z; the position at normalised time ``s in [-1, 1]``
is ``sum_k c_k T_k(s)`` and the velocity ``sum_k c_k T_k'(s) * 2 / intlen``.
jplephem reads the segments (``Segment.load_array``) and evaluates them with
one numpy operation per coefficient, ~40 small operations per segment and
call; for the renderer's one time per frame that Python overhead is most of
an ephemeris evaluation.  :func:`segment_posvel` does the same sums in one
compiled loop (equal to jplephem within 1e-9 km, tested).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["SegmentArrays", "segment_posvel"]

_DAY_S = 86400.0


class SegmentArrays:
    """The coefficient table of one SPK type-2 segment, ready for :func:`segment_posvel`.

    Parameters
    ----------
    segment : jplephem.spk.Segment
        A type-2 segment (DE4xx planets, Sun, Earth, Moon).
    """

    def __init__(self, segment) -> None:
        epoch_jd, intlen_days, coefficients = segment.load_array()
        # (3, records, coefficients) in natural order (c0 first), C-contiguous.
        self.coefficients = np.ascontiguousarray(coefficients, dtype=np.float64)
        self.epoch_jd = float(epoch_jd)
        self.intlen_days = float(intlen_days)


@numba.njit(cache=True, nogil=True)
def _posvel(coef, epoch_jd, intlen_days, jd1, jd2, pos, vel):
    ncomp, n, ncoef = coef.shape
    rate = 2.0 / (intlen_days * _DAY_S)  # ds/dt, 1/s
    for i in range(jd1.shape[0]):
        # Keep the whole days and the fraction apart until the record offset.
        days = (jd1[i] - epoch_jd) + jd2[i]
        k = math.floor(days / intlen_days)
        if k >= n:  # the segment's end point belongs to its last record
            k = n - 1
        s = 2.0 * ((days - k * intlen_days) / intlen_days) - 1.0
        for c in range(ncomp):
            t_prev, t_cur = 1.0, s
            d_prev, d_cur = 0.0, 1.0
            p = coef[c, k, 0] + coef[c, k, 1] * s
            v = coef[c, k, 1]
            for j in range(2, ncoef):
                t_next = 2.0 * s * t_cur - t_prev
                d_next = 2.0 * t_cur + 2.0 * s * d_cur - d_prev
                p += coef[c, k, j] * t_next
                v += coef[c, k, j] * d_next
                t_prev, t_cur = t_cur, t_next
                d_prev, d_cur = d_cur, d_next
            pos[i, c] = p
            vel[i, c] = v * rate


def segment_posvel(
    seg: SegmentArrays, jd1: NDArray[np.float64], jd2: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Position (km) and velocity (km/s) of a segment's target, shape (T, 3) each.

    ``jd1 + jd2`` are TDB Julian dates (1-D), inside the segment (checked by the caller).
    """
    jd1 = np.ascontiguousarray(jd1, dtype=np.float64)
    jd2 = np.ascontiguousarray(jd2, dtype=np.float64)
    pos = np.empty((jd1.shape[0], 3))
    vel = np.empty((jd1.shape[0], 3))
    _posvel(seg.coefficients, seg.epoch_jd, seg.intlen_days, jd1, jd2, pos, vel)
    return pos, vel
