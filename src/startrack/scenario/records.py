"""What a scenario run measured per frame: parallel arrays, joined chunk by chunk.

A :class:`FrameRecords` holds, for every frame, the outcome (``cause``: a
valid attitude, or why not), the identification mode and its time, the star
counts and the attitude error.  The error of a frame is the rotation vector
of ``R_est R_true^T`` (``R_true``: the nominal-mount truth), in sensor axes:
components x and y are the cross-boresight errors about the sensor's x and
y axes, z the roll about the boresight (the sign of
:func:`startrack.attitude.attitude_error`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from startrack.columns import RowColumns
from startrack.identify.numerics import matrix_quat

__all__ = ["CAUSES", "MODE_NAMES", "FrameRecords", "attitude_errors_rad"]

#: ``cause`` codes: 0 a valid attitude; otherwise why none (the report's ``unavailable``).
CAUSES = ("valid", "excluded", "rate", "too_few_stars", "failed")
#: ``mode`` codes: 0 not identified (not attempted), 1 tracking, 2 lost-in-space.
MODE_NAMES = ("none", "tracking", "lost_in_space")


def attitude_errors_rad(q_est: NDArray, q_true: NDArray) -> NDArray[np.float64]:
    """Rotation vectors of ``R_est R_true^T`` (sensor axes), rad, (N, 3); NaN rows stay NaN."""
    from scipy.spatial.transform import Rotation

    q_est = np.asarray(q_est, dtype=np.float64).reshape(-1, 4)
    out = np.full((q_est.shape[0], 3), np.nan)
    ok = np.all(np.isfinite(q_est), axis=1)
    if np.any(ok):
        est = Rotation.from_quat(q_est[ok])
        true = Rotation.from_quat(np.asarray(q_true, dtype=np.float64).reshape(-1, 4)[ok])
        out[ok] = (est * true.inv()).as_rotvec().reshape(-1, 3)
    return out


@njit(cache=True, nogil=True)
def _rms_sigma_and_spread(x, y, sigma):
    """RMS of ``sigma`` and RMS distance of the points from their mean (px)."""
    n = x.shape[0]
    mx = 0.0
    my = 0.0
    ss = 0.0
    for t in range(n):
        mx += x[t]
        my += y[t]
        ss += sigma[t] * sigma[t]
    mx /= n
    my /= n
    d2 = 0.0
    for t in range(n):
        d2 += (x[t] - mx) ** 2 + (y[t] - my) ** 2
    return math.sqrt(ss / n), math.sqrt(d2 / n)


@njit(cache=True, nogil=True)
def _frame_stats(m, bounds, hip, truth, x, y, sigma):
    """Per frame ``k`` (rows ``bounds[k]:bounds[k+1]`` of the matches): quaternion, wrong
    HIPs (when ``truth`` is given), :func:`_rms_sigma_and_spread`."""
    k_n = m.shape[0]
    q = np.empty((k_n, 4))
    wrong = np.zeros(k_n, dtype=np.int64)
    rms = np.full(k_n, np.nan)
    spread = np.full(k_n, np.nan)
    for k in range(k_n):
        q[k] = matrix_quat(m[k])
        lo, hi = bounds[k], bounds[k + 1]
        if truth.shape[0]:
            for t in range(lo, hi):
                if truth[t] != hip[t]:
                    wrong[k] += 1
        if hi > lo:
            rms[k], spread[k] = _rms_sigma_and_spread(x[lo:hi], y[lo:hi], sigma[lo:hi])
    return q, wrong, rms, spread


@dataclass(frozen=True, eq=False)
class FrameRecords(RowColumns):
    """Per-frame outcome of a scenario run (arrays of length N, in frame order).

    ``len()``, row selection and joins: :class:`startrack.columns.RowColumns`.

    Attributes
    ----------
    index : ndarray of int64
    t_s : ndarray
    cause : ndarray of int8
        Index into :data:`CAUSES`.
    mode : ndarray of int8
        Index into :data:`MODE_NAMES`.
    n_stars : ndarray of int64
        Centroids the sensor delivered (point level: stars in the field
        brighter than ``mag_limit``; image level: stars found).
    n_matches : ndarray of int64
    n_wrong : ndarray of int64
        Matched stars whose HIP is not the truth star there.
    error_rad : ndarray, shape (N, 3)
        Attitude error (x, y cross-boresight, roll about the boresight), rad;
        NaN without an attitude.
    q_est : ndarray, shape (N, 4)
        The estimated ``R_cam_from_icrs`` (NaN without one).
    identify_ms : ndarray
        Wall time of the identification, ms (NaN when not attempted).
    sigma_px : ndarray
        RMS of the matched stars' centroid sigma, px (NaN without matches).
    spread_px : ndarray
        RMS distance of the matched stars from their mean position, px (the
        roll lever arm of the analytic NEA).
    """

    index: NDArray[np.int64]
    t_s: NDArray[np.float64]
    cause: NDArray[np.int8]
    mode: NDArray[np.int8]
    n_stars: NDArray[np.int64]
    n_matches: NDArray[np.int64]
    n_wrong: NDArray[np.int64]
    error_rad: NDArray[np.float64]
    q_est: NDArray[np.float64]
    identify_ms: NDArray[np.float64]
    sigma_px: NDArray[np.float64]
    spread_px: NDArray[np.float64]

    @classmethod
    def empty(cls, index: NDArray, t_s: NDArray) -> FrameRecords:
        n = len(index)
        return cls(
            index=np.asarray(index, np.int64).copy(),
            t_s=np.asarray(t_s, np.float64).copy(),
            cause=np.zeros(n, np.int8),
            mode=np.zeros(n, np.int8),
            n_stars=np.zeros(n, np.int64),
            n_matches=np.zeros(n, np.int64),
            n_wrong=np.zeros(n, np.int64),
            error_rad=np.full((n, 3), np.nan),
            q_est=np.full((n, 4), np.nan),
            identify_ms=np.full(n, np.nan),
            sigma_px=np.full(n, np.nan),
            spread_px=np.full(n, np.nan),
        )

    @classmethod
    def concat(cls, parts: list[FrameRecords]) -> FrameRecords:
        """Join chunks, sorted by frame index."""
        if not parts:
            return cls.empty(np.zeros(0, np.int64), np.zeros(0))
        joined = super().concat(parts)
        return joined[np.argsort(joined.index, kind="stable")]

    def set_cause(self, i: int, name: str) -> None:
        self.cause[i] = CAUSES.index(name)

    @property
    def valid(self) -> NDArray[np.bool_]:
        return self.cause == 0

    def cause_names(self) -> NDArray[np.str_]:
        return np.asarray(CAUSES)[self.cause]

    def mode_names(self) -> NDArray[np.str_]:
        return np.asarray(MODE_NAMES)[self.mode]

    def set_identified(self, frames: NDArray, idents: list, truth_hip: NDArray | None) -> None:
        """Record identified frames: matches, wrong stars, attitude, geometry (one compiled pass).

        ``idents[j]`` is frame ``frames[j]``'s :class:`~startrack.identify.Identification`;
        ``truth_hip`` (optional) the true HIP of every centroid of those
        frames, ``truth_hip[j]`` frame ``j``'s (indexed by ``centroid_index``).
        """
        if not idents:
            return
        frames = np.asarray(frames, dtype=np.int64)
        n = np.array([r.n_matches for r in idents], dtype=np.int64)
        bounds = np.concatenate([[0], np.cumsum(n)])
        cat = np.concatenate
        truth = cat([t[r.centroid_index] for t, r in zip(truth_hip, idents, strict=True)]) if (
            truth_hip is not None
        ) else np.zeros(0, np.int64)  # fmt: skip
        q, wrong, sigma, spread = _frame_stats(
            np.stack([r.attitude_matrix for r in idents]), bounds, cat([r.hip for r in idents]),
            truth, cat([r.x_px for r in idents]), cat([r.y_px for r in idents]),
            cat([r.sigma_px for r in idents]),
        )  # fmt: skip
        self.n_matches[frames] = n
        if truth_hip is not None:
            self.n_wrong[frames] = wrong
        self.q_est[frames] = q
        some = n > 0
        self.sigma_px[frames[some]] = sigma[some]
        self.spread_px[frames[some]] = spread[some]

    def finish_errors(self, q_true: NDArray) -> None:
        """Fill :attr:`error_rad` from :attr:`q_est` and the truth quaternions."""
        self.error_rad[...] = attitude_errors_rad(self.q_est, q_true)
