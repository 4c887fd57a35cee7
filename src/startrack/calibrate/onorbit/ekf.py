"""Recursive estimators: the seed paper's EKF (eq. 8) and an improved filter.

State
-----
The paper's state is the correction ``dX = (dx0, dy0, df)`` to the initial
values, with no process noise (``X_k|k-1 = X_k-1|k-1``, ``P_k|k-1 =
P_k-1|k-1``), measurement ``R_k`` = the pair residuals ``d_ij - g_ij``
(eq. 10) and ``H_k = dg/d(x0, y0, f)`` (eqs. 9-10).  We read it as the
standard EKF: ``H_k`` and the residuals are evaluated at the current estimate,
so the innovation is ``R_k`` itself.  The update is done in information form,
``P^-1 <- P^-1 + H^T R^-1 H``, ``X <- X + P H^T R^-1 r``, which is algebraically
identical to the gain form of eq. (8) (matrix inversion lemma) and needs no
``m x m`` inverse.

Speed
-----
Re-linearising every frame in Python would cost a loop of numpy calls per
frame.  Instead frames are linearised in vectorised chunks at the estimate at
the start of the chunk (chunks of 1 frame for the first 8 frames, then
doubling to ``max_chunk``) and, inside a chunk, each frame's residual is
moved to the running estimate to first order, ``r(X) = r(X_lin) - H (X -
X_lin)``.  The only approximation is that ``H`` comes from the chunk start,
a second-order difference that vanishes as the filter converges
(``relinearize="frame"`` gives the exact per-frame EKF for checking).

Improved filter (:func:`ekf`)
-----------------------------
* pair-noise covariance propagated from the centroid covariance (pairs that
  share a star are correlated; see :mod:`.angles`);
* chi-square innovation gating with leave-one-star-out (see :mod:`.gating`);
* optional random-walk process noise ``Q = diag(q^2)`` per frame to follow
  slow drift (e.g. a thermal change of f);
* optional radial distortion states ``k1, k2``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2 as chi2_dist

from startrack.camera import Camera
from startrack.checks import check_finite
from startrack.errors import CalibrationError

from .angles import (
    DEFAULT_PARAMETERS,
    FrameStack,
    Linearization,
    ParameterSpace,
    linearize,
    prepare,
)
from .gating import gate_frames
from .matches import Matches
from .result import CalibrationResult

__all__ = [
    "DEFAULT_P0_SIGMA",
    "PAPER_R_NOISE",
    "default_p0",
    "ekf",
    "paper_ekf",
]

#: Default 1-sigma of the initial state (physical units): "P0 a little large".
DEFAULT_P0_SIGMA = {
    "x0_mm": 0.05,
    "y0_mm": 0.05,
    "f_mm": 3.0,
    "k1_per_mm2": 1e-4,
    "k2_per_mm4": 1e-6,
}
#: The paper's ``R_noise = r^2 I``: r is about the noise of a pair cosine for
#: 0.1 px centroids (3.5e-5 rad) at the median separation of the 20 deg field.
PAPER_R_NOISE = 1e-5


def default_p0(space: ParameterSpace, p0_sigma: dict[str, float] | None = None) -> NDArray:
    """Diagonal initial covariance in internal units."""
    sig = dict(DEFAULT_P0_SIGMA)
    sig.update(p0_sigma or {})
    phys = np.array([sig[n] for n in space.names])
    return np.diag((phys / space.scale[space.index]) ** 2)


def _schedule(n: int, max_chunk: int, relinearize: str) -> list[tuple[int, int]]:
    if relinearize == "frame":
        return [(k, k + 1) for k in range(n)]
    if relinearize != "chunk":
        raise CalibrationError(f"relinearize must be 'chunk' or 'frame', got {relinearize!r}")
    out, k, size = [], 0, 1
    while k < n:
        out.append((k, min(n, k + size)))
        k += size
        if k >= 8:
            size = min(max_chunk, size * 2)
    return out


def _run_filter(
    stack: FrameStack,
    space: ParameterSpace,
    theta0: NDArray,
    p0: NDArray,
    *,
    weighting: str,
    r_noise: float | None,
    q_int: NDArray | None,
    gate_probability: float | None,
    max_rejections: int,
    min_stars: int,
    max_chunk: int,
    relinearize: str,
    max_iterations: int,
    iteration_tol: float,
    progress: bool,
):
    n = stack.n_frames
    p = space.size
    theta = np.array(theta0, dtype=np.float64)
    pmat = np.array(p0, dtype=np.float64)
    hist = np.empty((n, p))
    hsig = np.empty((n, p))
    lin_point = np.empty((n, p))
    qd = np.zeros((p, p)) if q_int is None else np.diag(np.asarray(q_int) ** 2)
    rej_rows, rej_pos = [], []
    chunks = _schedule(n, max_chunk, relinearize)
    bar = _progress(len(chunks), progress)
    for lo, hi in chunks:
        groups = stack.select(lo, hi)
        theta_start, p_start = theta.copy(), pmat.copy()
        lin_point[lo:hi] = theta_start
        for it in range(max_iterations):
            lin = linearize(groups, lin_point, space, weighting=weighting, r_noise=r_noise)
            if gate_probability is None:
                theta, pmat, _ = _sequential(
                    lin, theta_start, p_start, lin_point, qd, hist, hsig, lo, None
                )
                rows_k, pos_k = np.zeros(0, np.int64), np.zeros(0, np.int64)
            else:
                thr = chi2_dist.ppf(gate_probability, np.maximum(lin.dof, 1))
                theta, pmat, prior = _sequential(
                    lin, theta_start, p_start, lin_point, qd, hist, hsig, lo, thr
                )
                fail = prior["fail"]
                rows_k, pos_k = np.zeros(0, np.int64), np.zeros(0, np.int64)
                if np.any(fail):
                    prior_th = np.zeros((n, p))
                    prior_pi = np.zeros((n, p, p))
                    prior_th[lo:hi] = prior["theta"]
                    prior_pi[lo:hi] = prior["p_inv"]
                    bad = [g.take(np.nonzero(fail[g.position - lo])[0]) for g in groups]
                    bad = [g for g in bad if len(g.position)]
                    rep = gate_frames(
                        bad,
                        lin_point,
                        space,
                        prior_pi,
                        theta_prior=prior_th,
                        gate_probability=gate_probability,
                        max_rejections=max_rejections,
                        min_stars=min_stars,
                        known_failing=True,
                    )
                    k = rep.lin.position - lo
                    lin.A[k], lin.b[k], lin.c[k], lin.dof[k] = (
                        rep.lin.A,
                        rep.lin.b,
                        rep.lin.c,
                        rep.lin.dof,
                    )
                    rows_k, pos_k = rep.rejected_rows, rep.rejected_positions
                    theta, pmat, _ = _sequential(
                        lin, theta_start, p_start, lin_point, qd, hist, hsig, lo, None
                    )
            # Iterated EKF: re-linearise at each frame's posterior while the
            # linearisation point moved by more than the tolerance.
            moved = np.max(np.abs(hist[lo:hi] - lin_point[lo:hi]))
            if moved <= iteration_tol or it == max_iterations - 1:
                break
            lin_point[lo:hi] = hist[lo:hi]
        rej_rows.append(rows_k)
        rej_pos.append(pos_k)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    rows = np.concatenate(rej_rows) if rej_rows else np.zeros(0, np.int64)
    pos = np.concatenate(rej_pos) if rej_pos else np.zeros(0, np.int64)
    return theta, pmat, hist, hsig, rows, pos


def _sequential(lin: Linearization, theta, pmat, lin_point, qd, hist, hsig, lo, threshold):
    """Frame-by-frame update inside one chunk (p x p algebra only).

    With a ``threshold`` (per frame) the innovation chi-square is tested
    against it and failing frames are skipped; their priors are returned.
    """
    positions = lin.position
    m = len(positions)
    if not np.array_equal(positions, np.arange(lo, lo + m)):
        raise CalibrationError("internal error: chunk linearisation lost frames")
    has_q = bool(np.any(qd))
    gate = threshold is not None
    if gate:
        prior = {
            "theta": np.empty((m, theta.size)),
            "p_inv": np.empty((m, theta.size, theta.size)),
            "fail": np.zeros(m, bool),
        }
    else:
        prior = {}
    for k in range(m):
        if has_q:
            pmat = pmat + qd
        if lin.dof[k] > 0:
            a = lin.A[k]
            delta = theta - lin_point[lo + k]
            ad = a @ delta
            bk = lin.b[k] - ad
            p_inv = np.linalg.inv(pmat)
            post = np.linalg.inv(p_inv + a)
            step = post @ bk
            if gate:
                prior["theta"][k] = theta
                prior["p_inv"][k] = p_inv
                chi = lin.c[k] - 2.0 * (lin.b[k] @ delta) + delta @ ad - bk @ step
                if chi > threshold[k]:
                    prior["fail"][k] = True
                    hist[lo + k] = theta
                    hsig[lo + k] = np.sqrt(np.diag(pmat))
                    continue
            pmat = 0.5 * (post + post.T)
            theta = theta + step
        hist[lo + k] = theta
        hsig[lo + k] = np.sqrt(np.diag(pmat))
    return theta, pmat, prior


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    import sys

    from tqdm import tqdm

    return tqdm(total=total, desc="calibrate", unit="chunk", disable=not sys.stderr.isatty())


def _finish(method, space, stack, theta, pmat, hist, hsig, rows, pos, t0, info):
    phys_hist = space.to_physical(hist)
    s = space.scale[space.index]
    return CalibrationResult(
        method=method,
        camera=space.camera_from(theta),
        names=space.names,
        estimate=space.to_physical(theta),
        covariance=space.covariance_to_physical(pmat),
        frame_ids=stack.frame_ids,
        history=phys_hist,
        history_sigma=hsig * s,
        rejected_rows=np.asarray(rows, np.int64),
        rejected_frames=np.concatenate([stack.frame_ids[pos], stack.skipped_frames]),
        seconds=time.perf_counter() - t0,
        info=info,
    )


def paper_ekf(
    matches: Matches,
    initial: Camera,
    *,
    names: Sequence[str] = DEFAULT_PARAMETERS,
    p0_sigma: dict[str, float] | None = None,
    r_noise: float = PAPER_R_NOISE,
    min_stars: int = 3,
    max_chunk: int = 256,
    relinearize: str = "chunk",
    progress: bool = False,
) -> CalibrationResult:
    """The seed paper's EKF (eq. 8) as written: all pairs, ``R_noise = r^2 I``, no Q.

    Parameters
    ----------
    matches : Matches
        Identified stars of every frame (processed in frame order).
    initial : Camera
        Initial camera (the paper: f 41 mm, principal point (45, 15) um).
    names : sequence of str
        Estimated parameters (the paper: x0, y0, f).
    p0_sigma : dict, optional
        1-sigma of the initial state per parameter (default
        :data:`DEFAULT_P0_SIGMA`: 0.05 mm, 0.05 mm, 3 mm).
    r_noise : float
        Standard deviation of one pair cosine in ``R_noise = r^2 I``
        (dimensionless, default 1e-5).
    relinearize : {"chunk", "frame"}
        Vectorised chunked linearisation (default) or exact per-frame EKF.
    """
    # The improved filter with the paper's choices: R = r^2 I, no gating, one
    # linearisation per chunk (no iterated EKF).
    result = ekf(
        matches,
        initial,
        names=names,
        p0_sigma=p0_sigma,
        r_noise=r_noise,
        gate_probability=None,
        min_stars=min_stars,
        max_chunk=max_chunk,
        relinearize=relinearize,
        max_iterations=1,
        iteration_tol=0.0,
        progress=progress,
    )
    info = {"r_noise": r_noise, "relinearize": relinearize}
    return dataclasses.replace(result, method="paper-ekf", info=info)


def ekf(
    matches: Matches,
    initial: Camera,
    *,
    names: Sequence[str] = DEFAULT_PARAMETERS,
    p0_sigma: dict[str, float] | None = None,
    r_noise: float | None = None,
    process_noise: dict[str, float] | None = None,
    gate_probability: float | None = 0.999,
    max_rejections: int = 2,
    min_stars: int = 3,
    max_chunk: int = 256,
    relinearize: str = "chunk",
    max_iterations: int = 5,
    iteration_tol: float = 1e-3,
    progress: bool = False,
) -> CalibrationResult:
    """Improved recursive estimator: correlated pair noise, gating, optional drift.

    Parameters
    ----------
    matches : Matches
        Identified stars of every frame (processed in frame order); their
        ``sigma_px`` sets the noise model.
    initial : Camera
        Initial camera; parameters not in ``names`` are held at its values.
    names : sequence of str
        Estimated parameters, from ``x0_mm, y0_mm, f_mm, k1_per_mm2, k2_per_mm4``.
    p0_sigma : dict, optional
        1-sigma of the initial state (default :data:`DEFAULT_P0_SIGMA`).
    r_noise : float, optional
        None (default): the pair noise is correlated and set by each star's
        ``sigma_px``.  A number: the paper's ``R_noise = r^2 I`` with this
        standard deviation of one pair cosine (dimensionless), as
        :func:`paper_ekf` uses.
    process_noise : dict, optional
        Random-walk 1-sigma per frame for each parameter (physical units,
        e.g. ``{"f_mm": 2e-5}``); none by default (a constant camera).
    gate_probability : float or None
        Chi-square gate quantile (default 0.999); None disables gating.
    max_rejections : int
        Stars a frame may lose to gating before it is rejected whole.
    relinearize : {"chunk", "frame"}
        See the module notes.
    max_iterations, iteration_tol : int, float
        Iterated-EKF re-linearisation of a chunk at the frames' posteriors
        while they moved by more than ``iteration_tol`` (internal units, mm
        for x0, y0, f): needed at the start, where the initial f is 5 % off
        and the first update is far from linear.
    """
    t0 = time.perf_counter()
    _, space, stack = prepare(matches, initial, names=names, min_stars=min_stars)
    q_int = None
    if process_noise:
        unknown = set(process_noise) - set(space.names)
        if unknown:
            raise CalibrationError(
                f"process_noise for parameter(s) not estimated: {', '.join(sorted(unknown))}"
            )
        q_phys = check_finite(
            "process_noise values",
            [float(process_noise.get(n, 0.0)) for n in space.names],
            low=0.0,
            array=True,
            error=CalibrationError,
        )
        q_int = q_phys / space.scale[space.index]
    if gate_probability is not None and not 0.5 < gate_probability < 1.0:
        raise CalibrationError(f"gate_probability must be in (0.5, 1), got {gate_probability}")
    theta, pmat, hist, hsig, rows, pos = _run_filter(
        stack,
        space,
        space.vector(),
        default_p0(space, p0_sigma),
        weighting="correlated" if r_noise is None else "diagonal",
        r_noise=r_noise,
        q_int=q_int,
        gate_probability=gate_probability,
        max_rejections=max_rejections,
        min_stars=max(min_stars, 4) if gate_probability is not None else min_stars,
        max_chunk=max_chunk,
        relinearize=relinearize,
        max_iterations=max_iterations,
        iteration_tol=iteration_tol,
        progress=progress,
    )
    info = {
        "gate_probability": gate_probability if gate_probability is not None else float("nan"),
        "relinearize": relinearize,
    }
    if r_noise is not None:
        info["r_noise"] = r_noise
    return _finish("ekf", space, stack, theta, pmat, hist, hsig, rows, pos, t0, info)
