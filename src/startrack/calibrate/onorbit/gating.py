"""Innovation gating against misidentified stars (chi-square with leave-one-star-out).

For a frame linearised at ``theta_lin`` with whitened information ``A``,
``b = Hw^T e`` and ``c = e^T e`` (see :mod:`.angles`), the innovation
chi-square given a prior covariance ``P`` of the parameters is

    chi2 = e^T (I + Hw P Hw^T)^-1 e = c - b^T (P^-1 + A)^-1 b

(Woodbury), chi-square distributed with ``2n - 3`` degrees of freedom when
the frame is clean.  A frame above the ``gate_probability`` quantile is
re-tested with each star left out in turn; the star whose removal gives the
smallest chi-square is dropped if the rest passes.  This repeats up to
``max_rejections`` stars; a frame that still fails is rejected whole.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2 as chi2_dist

from .angles import FrameGroup, Linearization, ParameterSpace, linearize

__all__ = ["GateResult", "gate_frames", "innovation_chi2"]


def innovation_chi2(
    lin: Linearization, p_inv: NDArray[np.float64], delta: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """Per-frame innovation chi-square ``c' - b'^T (P^-1 + A)^-1 b'``.

    ``delta`` (F, p) is ``theta_prior - theta_lin`` when the prior mean is
    not the linearisation point: ``b' = b - A delta``,
    ``c' = c - 2 b^T delta + delta^T A delta``.  ``p_inv`` is (p, p) or (F, p, p).
    """
    b, c = lin.b, lin.c
    if delta is not None:
        ad = np.einsum("fpq,fq->fp", lin.A, delta)
        c = c - 2.0 * np.einsum("fp,fp->f", b, delta) + np.einsum("fp,fp->f", delta, ad)
        b = b - ad
    s = lin.A + (p_inv if p_inv.ndim == 3 else p_inv[None])
    sol = np.linalg.solve(s, b[..., None])[..., 0]
    return c - np.einsum("fp,fp->f", b, sol)


@dataclass
class GateResult:
    lin: Linearization
    rejected_rows: NDArray[np.int64]
    rejected_positions: NDArray[np.int64]
    chi2: NDArray[np.float64]


def gate_frames(
    groups: Sequence[FrameGroup],
    theta_lin: NDArray[np.float64],
    space: ParameterSpace,
    p_inv: NDArray[np.float64],
    *,
    theta_prior: NDArray[np.float64] | None = None,
    gate_probability: float = 0.999,
    max_rejections: int = 2,
    min_stars: int = 4,
    known_failing: bool = False,
) -> GateResult:
    """Linearise ``groups`` with correlated weighting and gate each frame.

    Parameters
    ----------
    groups : sequence of FrameGroup
    theta_lin : ndarray, shape (p,) or (n_positions, p)
        Linearisation point(s), internal units (per position when 2-D).
    p_inv : ndarray, shape (p, p) or (n_positions, p, p)
        Inverse prior covariance of each frame.
    theta_prior : ndarray, shape (n_positions, p), optional
        Prior mean of each frame when it differs from ``theta_lin``.
    known_failing : bool
        The frames are already known to fail the gate: go straight to
        leave-one-out.

    Returns
    -------
    GateResult
        Linearisation of the accepted (possibly reduced) frames in position
        order; frames rejected whole carry zero information and ``dof = 0``.
    """

    def prior_of(pos):
        pi = p_inv if p_inv.ndim == 2 else p_inv[pos]
        if theta_prior is None:
            return pi, None
        lin_pt = theta_lin if theta_lin.ndim == 1 else theta_lin[pos]
        return pi, theta_prior[pos] - lin_pt

    parts: list[Linearization] = []
    rej_rows: list[NDArray] = []
    rej_pos: list[NDArray] = []
    chis: list[NDArray] = []
    for g in groups:
        lin = linearize([g], theta_lin, space)
        chi = innovation_chi2(lin, *prior_of(lin.position))
        chis.append(chi)
        fail = (
            np.ones(len(chi), bool)
            if known_failing
            else chi > chi2_dist.ppf(gate_probability, lin.dof)
        )
        if not np.any(fail):
            parts.append(lin)
            continue
        parts.append(_take(lin, ~fail))
        cur = g.take(np.nonzero(fail)[0])
        for _ in range(max_rejections):
            if cur.n - 1 < min_stars or len(cur.position) == 0:
                break
            loo = linearize([cur.leave_one_out()], theta_lin, space)
            chi_loo = innovation_chi2(loo, *prior_of(loo.position)).reshape(-1, cur.n)
            best = np.argmin(chi_loo, axis=1)
            rej_rows.append(cur.rows[np.arange(len(best)), best])
            cur = cur.drop_star(best)
            best_chi = chi_loo[np.arange(len(best)), best]
            ok = best_chi <= chi2_dist.ppf(gate_probability, 2 * cur.n - 3)
            if np.any(ok):
                parts.append(linearize([cur.take(np.nonzero(ok)[0])], theta_lin, space))
            cur = cur.take(np.nonzero(~ok)[0])
        if len(cur.position):
            # Still failing after the allowed rejections: the whole frame goes.
            rej_pos.append(cur.position)
            p = space.size
            nf = len(cur.position)
            parts.append(
                Linearization(
                    cur.position,
                    np.zeros((nf, p, p)),
                    np.zeros((nf, p)),
                    np.zeros(nf),
                    np.zeros(nf, np.int64),
                )
            )
    lin_all = Linearization.concatenate(parts)
    rows = np.concatenate(rej_rows) if rej_rows else np.zeros(0, np.int64)
    pos = np.concatenate(rej_pos) if rej_pos else np.zeros(0, np.int64)
    return GateResult(lin_all, rows, pos, np.concatenate(chis) if chis else np.zeros(0))


def _take(lin: Linearization, sel: NDArray[np.bool_]) -> Linearization:
    return Linearization(lin.position[sel], lin.A[sel], lin.b[sel], lin.c[sel], lin.dof[sel])
