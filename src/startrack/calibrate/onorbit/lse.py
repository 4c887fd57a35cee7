"""Per-frame nonlinear least squares: the seed paper's LSE baseline.

Each frame on its own: minimise ``sum_ij (d_ij - g_ij(x0, y0, f))^2`` over
its pairs (eq. 6), unweighted as in the paper (``weighting="correlated"``
uses the propagated pair covariance instead).  All frames are solved at once
by a vectorised Gauss-Newton iteration; :func:`lse_frame` solves one frame
with :func:`scipy.optimize.least_squares` through
:meth:`startrack.camera.Camera.pixel_to_vector` and is the reference the
tests compare the vectorised solver with.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from startrack.camera import Camera
from startrack.errors import CalibrationError

from .angles import DEFAULT_PARAMETERS, linearize, prepare
from .matches import Matches
from .result import CalibrationResult

__all__ = ["lse", "lse_frame"]


def lse_frame(
    x_px: ArrayLike,
    y_px: ArrayLike,
    u_icrs: ArrayLike,
    initial: Camera,
    *,
    names: Sequence[str] = DEFAULT_PARAMETERS,
) -> NDArray[np.float64]:
    """One frame's least-squares (x0, y0, f) by :func:`scipy.optimize.least_squares`.

    Parameters
    ----------
    x_px, y_px : array_like, shape (n,)
        Measured centroids, px.
    u_icrs : array_like, shape (n, 3)
        Catalog unit vectors.
    initial : Camera
        Starting point; parameters not in ``names`` stay fixed.

    Returns
    -------
    ndarray, shape (p,)
        Estimated parameters, physical units (mm ...), in ``names`` order.
    """
    u = np.asarray(u_icrs, dtype=np.float64)
    iu, ju = np.triu_indices(len(u), 1)
    d_obs = np.sum(u[iu] * u[ju], axis=1)
    names = tuple(names)

    def residual(p):
        cam = initial.replace(**dict(zip(names, p, strict=True)))
        v = cam.pixel_to_vector(x_px, y_px)
        return d_obs - np.sum(v[iu] * v[ju], axis=1)

    p0 = np.array([getattr(initial, n) for n in names])
    sol = least_squares(residual, p0, x_scale=np.maximum(np.abs(p0), 1e-3), xtol=1e-14)
    return sol.x


def lse(
    matches: Matches,
    initial: Camera,
    *,
    names: Sequence[str] = DEFAULT_PARAMETERS,
    weighting: str = "diagonal",
    min_stars: int = 4,
    max_iterations: int = 30,
    tol: float = 1e-10,
) -> CalibrationResult:
    """Per-frame least squares for every frame (vectorised Gauss-Newton).

    Parameters
    ----------
    matches : Matches
    initial : Camera
        Starting point of every frame's fit.
    weighting : {"diagonal", "correlated"}
        Unit weights on every pair (the paper) or the correlated pair covariance.
    min_stars : int
        Frames with fewer stars are skipped (3 stars give 3 pairs for 3
        unknowns: no redundancy).

    Returns
    -------
    CalibrationResult
        ``history`` holds every frame's estimate (NaN where the fit failed or
        diverged); ``estimate`` is their median and ``covariance`` the robust
        (MAD) scatter divided by the number of frames.
    """
    t0 = time.perf_counter()
    matches, space, stack = prepare(matches, initial, names=names, min_stars=min_stars)
    n, p = stack.n_frames, space.size
    theta = np.tile(space.vector(), (n, 1))
    active = np.ones(n, bool)
    r_noise = 1.0 if weighting == "diagonal" else None
    for _ in range(max_iterations):
        groups = [g.take(np.nonzero(active[g.position])[0]) for g in stack.groups]
        groups = [g for g in groups if len(g.position)]
        if not groups:
            break
        lin = linearize(groups, theta, space, weighting=weighting, r_noise=r_noise)
        # Column-equilibrated solve: x0, y0 are far less determined than f.
        d = np.sqrt(np.maximum(np.einsum("fii->fi", lin.A), 1e-300))
        an = lin.A / (d[:, :, None] * d[:, None, :])
        with np.errstate(all="ignore"):
            cond_ok = np.linalg.cond(an) < 1e12
            step = (
                np.linalg.solve(
                    np.where(cond_ok[:, None, None], an, np.eye(p)), (lin.b / d)[..., None]
                )[..., 0]
                / d
            )
        step[~cond_ok] = np.nan
        theta[lin.position] += step
        done = ~np.all(np.abs(step) < tol * np.maximum(1.0, np.abs(theta[lin.position])), axis=1)
        active[lin.position] = done & np.all(np.isfinite(step), axis=1)
    phys = space.to_physical(theta)
    # A fit that wandered off (f <= 0 or principal point off the detector) failed.
    f_col = list(space.names).index("f_mm") if "f_mm" in space.names else None
    bad = ~np.all(np.isfinite(phys), axis=1)
    if f_col is not None:
        bad |= ~(phys[:, f_col] > 0)
    half_mm = 0.5 * initial.width_px * initial.pitch_mm
    for name in ("x0_mm", "y0_mm"):
        if name in space.names:
            bad |= np.abs(phys[:, list(space.names).index(name)]) > half_mm
    phys[bad] = np.nan
    good = phys[~bad]
    if good.size == 0:
        raise CalibrationError("per-frame least squares failed in every frame")
    med = np.median(good, axis=0)
    mad = 1.4826 * np.median(np.abs(good - med), axis=0)
    cov = np.diag(mad**2 / len(good))
    return CalibrationResult(
        method="lse",
        camera=initial.replace(**dict(zip(space.names, med.tolist(), strict=True))),
        names=space.names,
        estimate=med,
        covariance=cov,
        frame_ids=stack.frame_ids,
        history=phys,
        history_sigma=np.full_like(phys, np.nan),
        rejected_frames=np.concatenate([stack.frame_ids[bad], stack.skipped_frames]),
        seconds=time.perf_counter() - t0,
        info={"weighting": weighting, "frames_failed": int(bad.sum())},
    )
