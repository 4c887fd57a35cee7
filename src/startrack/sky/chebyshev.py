"""Compiled evaluation of JPL SPK type-2 segments (Chebyshev position series).

A type-2 segment (Acton 1996, SPICE "SPK Required Reading") holds, per
record of length ``intlen`` days starting at ``epoch``, Chebyshev
coefficients of x, y, z; the position at normalised time ``s in [-1, 1]``
is ``sum_k c_k T_k(s)`` and the velocity ``sum_k c_k T_k'(s) * 2 / intlen``.
jplephem reads the segments (``Segment.load_array``) and evaluates them with
one numpy operation per coefficient, ~40 small operations per segment and
call; for the renderer's one time per frame that Python overhead is most of
an ephemeris evaluation.  :func:`segment_posvel` does the same sums in one
compiled loop (equal to jplephem within 1e-9 km, tested);
:class:`SegmentTable` and :func:`chain_posvel` evaluate the segment chains
of several bodies (barycentre -> Earth-Moon barycentre -> Moon, ...) in one
compiled call, with the same sums in the same order.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["SegmentArrays", "SegmentTable", "chain_posvel", "segment_posvel"]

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


@numba.njit(cache=True, nogil=True, inline="always")
def _record_posvel(coef, epoch_jd, intlen_days, jd1, jd2, c):
    """Position and velocity (per second) of component ``c`` at TDB ``jd1 + jd2``."""
    n, ncoef = coef.shape[1], coef.shape[2]
    # Keep the whole days and the fraction apart until the record offset.
    days = (jd1 - epoch_jd) + jd2
    k = math.floor(days / intlen_days)
    if k >= n:  # the segment's end point belongs to its last record
        k = n - 1
    s = 2.0 * ((days - k * intlen_days) / intlen_days) - 1.0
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
    return p, v * (2.0 / (intlen_days * _DAY_S))  # ds/dt, 1/s


@numba.njit(cache=True, nogil=True)
def _posvel(coef, epoch_jd, intlen_days, jd1, jd2, pos, vel):
    for i in range(jd1.shape[0]):
        for c in range(coef.shape[0]):
            pos[i, c], vel[i, c] = _record_posvel(coef, epoch_jd, intlen_days, jd1[i], jd2[i], c)


@numba.njit(cache=True, nogil=True)
def _chain_posvel(flat, start, shape, epoch_jd, intlen_days, chains, jd1, jd2, pos, vel):
    for b in range(chains.shape[0]):
        for i in range(jd1.shape[0]):
            for c in range(3):
                p_sum, v_sum = 0.0, 0.0
                for m in range(chains.shape[1]):
                    g = chains[b, m]
                    if g < 0:  # shorter chain, padded
                        break
                    nrec, ncoef = shape[g, 0], shape[g, 1]
                    coef = flat[start[g] : start[g] + 3 * nrec * ncoef].reshape((3, nrec, ncoef))
                    p, v = _record_posvel(coef, epoch_jd[g], intlen_days[g], jd1[i], jd2[i], c)
                    p_sum += p
                    v_sum += v
                pos[b, i, c] = p_sum
                vel[b, i, c] = v_sum


class SegmentTable:
    """Segments packed into one array for :func:`chain_posvel`.

    Parameters
    ----------
    segments : sequence of SegmentArrays
        The segments; :func:`chain_posvel` names them by their index here.
    """

    def __init__(self, segments) -> None:
        segments = list(segments)
        self.flat = np.concatenate([seg.coefficients.ravel() for seg in segments])
        sizes = [seg.coefficients.size for seg in segments]
        self.start = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.shape = np.array([seg.coefficients.shape[1:] for seg in segments], dtype=np.int64)
        self.epoch_jd = np.array([seg.epoch_jd for seg in segments])
        self.intlen_days = np.array([seg.intlen_days for seg in segments])


def chain_posvel(
    table: SegmentTable,
    chains: NDArray[np.int64],
    jd1: NDArray[np.float64],
    jd2: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Sums of segment chains: position (km) and velocity (km/s), shape (B, T, 3) each.

    ``chains[b]`` lists the indices (into ``table``) of the segments whose
    sum is body ``b``'s state, padded with -1; each sum is taken in that
    order from 0, as :meth:`~startrack.sky.ephemeris.Ephemeris.posvel_km`
    adds its segments.  ``jd1 + jd2`` are TDB Julian dates (1-D), inside
    every segment (checked by the caller).
    """
    jd1 = np.ascontiguousarray(jd1, dtype=np.float64)
    jd2 = np.ascontiguousarray(jd2, dtype=np.float64)
    shape = (chains.shape[0], jd1.shape[0], 3)
    pos, vel = np.empty(shape), np.empty(shape)
    _chain_posvel(
        table.flat, table.start, table.shape, table.epoch_jd, table.intlen_days,
        chains, jd1, jd2, pos, vel,
    )  # fmt: skip
    return pos, vel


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
