"""Batch nonlinear least squares over all frames (correlated pair noise, robust loss).

Minimises ``sum_k |e_k(theta)|^2`` with ``e_k`` the whitened pair residual of
frame ``k`` (:mod:`.angles`: the least centroid displacement, in sigma units,
that explains the frame's pair residuals) by
:func:`scipy.optimize.least_squares` with an analytic Jacobian and a robust
loss (Huber, ``f_scale`` = 3 sigma, by default).  The weights are refreshed at
each evaluation (an iteratively re-weighted fit: they depend on theta only
through the small change of the centroid Jacobian).

Misidentified stars are removed first by the chi-square gate of
:mod:`.gating` at a preliminary solution, then the fit is repeated.  The
covariance is the inverse of the normal matrix at the solution, which is the
Cramer-Rao bound evaluated at the estimate.  ``k1``, ``k2`` may be estimated.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from scipy.optimize import least_squares

from startrack.camera import Camera
from startrack.errors import CalibrationError

from .angles import DEFAULT_PARAMETERS, FrameStack, ParameterSpace, linearize, prepare
from .ekf import default_p0
from .gating import gate_frames
from .matches import Matches
from .result import CalibrationResult

__all__ = ["batch", "noise_scale"]


def _solve(stack: FrameStack, space: ParameterSpace, theta0, loss: str, f_scale: float):
    cache: dict[bytes, tuple] = {}

    def evaluate(theta):
        key = np.asarray(theta).tobytes()
        if key not in cache:
            cache.clear()
            lin = linearize(stack.groups, theta, space, keep_whitened=True)
            e = np.concatenate([x.reshape(-1) for x in lin.e])
            hw = np.concatenate([x.reshape(-1, space.size) for x in lin.Hw])
            cache[key] = (e, -hw, lin)
        return cache[key]

    def fun(theta):
        return evaluate(theta)[0]

    sol = least_squares(
        fun,
        theta0,
        jac=lambda t: evaluate(t)[1],
        loss=loss,
        f_scale=f_scale,
        x_scale="jac",
        method="trf",
        # Started at the Gauss-Newton optimum; a relative change of 1e-8 in x
        # (4e-7 mm in f) is far below the statistical error (4e-5 mm), and
        # tighter tolerances only cost evaluations.
        xtol=1e-8,
        ftol=1e-8,
        gtol=1e-8,
        max_nfev=50,
    )
    key = np.asarray(sol.x).tobytes()
    lin = cache[key][2] if key in cache else linearize(stack.groups, sol.x, space)
    return sol, lin


def batch(
    matches: Matches,
    initial: Camera,
    *,
    names: Sequence[str] = DEFAULT_PARAMETERS,
    loss: str = "huber",
    f_scale: float = 3.0,
    gate_probability: float | None = 0.999,
    max_rejections: int = 2,
    min_stars: int = 3,
    max_gauss_newton: int = 3,
) -> CalibrationResult:
    """Batch least-squares calibration from all frames at once.

    Parameters
    ----------
    matches : Matches
    initial : Camera
        Starting point; parameters not in ``names`` stay fixed.
    names : sequence of str
        Estimated parameters (x0, y0, f, optionally k1, k2).
    loss : str
        :func:`scipy.optimize.least_squares` loss ("linear", "huber", "soft_l1", ...).
    f_scale : float
        Soft threshold of the robust loss, in sigma units of the whitened residual.
    gate_probability : float or None
        Chi-square gate quantile for rejecting misidentified stars (None: no gating).
    max_gauss_newton : int
        Gauss-Newton iterations (correlated weights, quadratic loss) that
        bring the initial guess to the optimum before gating and the robust fit.

    Returns
    -------
    CalibrationResult
        ``covariance`` is the inverse normal matrix at the solution.
    """
    t0 = time.perf_counter()
    matches, space, stack = prepare(matches, initial, names=names, min_stars=min_stars)
    # Gauss-Newton from the initial guess (quadratic convergence, a handful of
    # linearisations), so that gating and the robust fit start at the optimum.
    theta = space.vector()
    for _ in range(max_gauss_newton):
        lin = linearize(stack.groups, theta, space)
        step = np.linalg.solve(lin.A.sum(axis=0), lin.b.sum(axis=0))
        theta = theta + step
        if np.max(np.abs(step)) < 1e-5:
            break
    rejected_rows = np.zeros(0, np.int64)
    rejected_frames = stack.skipped_frames
    n_gated = 0
    if gate_probability is not None:
        # The prior of each frame's gate is the broad initial one, not the
        # (tight) batch solution: before gating that solution is pulled by the
        # misidentified stars, and every frame would look inconsistent with it.
        g = gate_frames(
            stack.groups,
            theta,
            space,
            np.linalg.inv(default_p0(space)),
            gate_probability=gate_probability,
            max_rejections=max_rejections,
            min_stars=max(min_stars, 4),
        )
        if g.rejected_rows.size or g.rejected_positions.size:
            n_gated = int(g.rejected_rows.size + g.rejected_positions.size)
            drop_frames = stack.frame_ids[g.rejected_positions]
            keep = np.ones(len(matches), bool)
            keep[g.rejected_rows] = False
            keep &= ~np.isin(matches.frame, drop_frames)
            rejected_rows = g.rejected_rows
            stack = FrameStack.build(matches[np.nonzero(keep)[0]], initial, min_stars=min_stars)
            rejected_frames = np.concatenate([drop_frames, stack.skipped_frames])
    sol, lin = _solve(stack, space, theta, loss, f_scale)
    if not sol.success:
        raise CalibrationError(f"batch least squares did not converge: {sol.message}")
    info_mat = lin.A.sum(axis=0)
    cov = np.linalg.inv(info_mat)
    theta = sol.x
    phys = space.to_physical(theta)
    n = stack.n_frames
    return CalibrationResult(
        method="batch",
        camera=space.camera_from(theta),
        names=space.names,
        estimate=phys,
        covariance=space.covariance_to_physical(cov),
        frame_ids=stack.frame_ids,
        history=np.tile(phys, (n, 1)),
        history_sigma=np.tile(np.sqrt(np.diag(space.covariance_to_physical(cov))), (n, 1)),
        rejected_rows=rejected_rows,
        rejected_frames=rejected_frames,
        seconds=time.perf_counter() - t0,
        info={
            "loss": loss,
            "f_scale": f_scale,
            "nfev": int(sol.nfev),
            "chi2_per_dof": float(lin.c.sum() / max(1, lin.dof.sum())),
            "gated": n_gated,
        },
    )


def noise_scale(
    matches: Matches,
    initial: Camera,
    *,
    names: Sequence[str] = DEFAULT_PARAMETERS,
    min_stars: int = 4,
    iterations: int = 3,
) -> float:
    """Factor by which the matches' ``sigma_px`` under- (> 1) or over-states the noise.

    A few Gauss-Newton iterations from ``initial``, then the median over frames
    of the whitened chi-square per degree of freedom, divided by the median of
    a chi-square variable with the same dof (the median ignores frames spoiled
    by misidentified stars).  ``sqrt`` of that ratio multiplies ``sigma_px``.
    """
    from scipy.stats import chi2 as chi2_dist

    matches, space, stack = prepare(matches, initial, names=names, min_stars=min_stars)
    theta = space.vector()
    use = None
    for _ in range(iterations + 2):
        lin = linearize(stack.groups, theta, space)
        if use is not None:
            # Frames far above the typical chi-square (misidentified stars)
            # must not bias the parameters the noise is measured around.
            red = lin.c / lin.dof
            use = red < 5.0 * np.median(red)
        else:
            use = np.ones(len(lin.c), bool)
        theta = theta + np.linalg.solve(lin.A[use].sum(axis=0), lin.b[use].sum(axis=0))
    lin = linearize(stack.groups, theta, space)
    ratio = np.median(lin.c / lin.dof) / np.median(chi2_dist.median(lin.dof) / lin.dof)
    return float(np.sqrt(ratio))
