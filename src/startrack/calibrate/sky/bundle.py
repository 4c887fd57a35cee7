"""Bundle adjustment of one camera and every frame's attitude from identified stars.

:func:`bundle_adjust` fits the model of :mod:`startrack.calibrate.sky.model`
(camera, per-frame attitude, optionally each frame's absorbed refraction and
the centroider's pixel phase) by :func:`scipy.optimize.least_squares` on
residuals in pixels divided by each star's sigma, with a robust loss.  Stars
beyond a chi-square gate are rejected and the fit is repeated until the set
of stars no longer changes.

The sigmas are the reported ``sigma_px`` scaled and floored by a variance
component estimate, ``sigma^2 = (s sigma_px)^2 + sigma_model^2`` with ``s``
and ``sigma_model`` fitted (non-negative least squares) to the squared
residuals, so the weights and the parameter covariance follow the scatter the
frames show, not only what the centroider claims.  The covariance is the
pseudo-inverse of the normal matrix at the solution; at the truth, with the
true sigmas, the same matrix is the Cramer-Rao bound (:func:`bundle_crb`).

The Jacobian is by forward differences grouped by frame: a frame's
parameters touch only its own rows, so one perturbation moves the same
parameter of every frame (twelve model evaluations a step for eight frames).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares, nnls
from scipy.spatial.transform import Rotation

from startrack.calibrate.sky.model import (
    CAMERA_PARAMETERS,
    ParameterSpace,
    SkyStars,
    TracelessSpace,
)
from startrack.camera import Camera
from startrack.checks import check_choice
from startrack.errors import CalibrationError

__all__ = ["GATE_PROBABILITY", "BundleResult", "bundle_adjust", "bundle_crb"]

#: A star is rejected when its normalised radial residual is this unlikely (2-dof chi-square).
GATE_PROBABILITY = 1e-4
_GATE_CHI2 = -2.0 * math.log(GATE_PROBABILITY)
# Soft threshold of the robust loss, normalised residual units.
_F_SCALE = 2.5
_MAX_OUTER = 8
# Forward-difference step in the normalised parameters (all of order one).
_STEP = 1e-6
# Floor of the variance components, px (keeps the weights finite).
_MIN_SIGMA_PX = 1e-3
# Sigma of a star that reports none, px.
_DEFAULT_SIGMA_PX = 0.1


@dataclass(frozen=True, kw_only=True, eq=False)
class BundleResult:
    """A fitted camera, per-frame attitudes and refraction terms, with uncertainties.

    Attributes
    ----------
    camera : Camera
    names : tuple of str
        Fitted camera parameters (the order of :attr:`camera_covariance`).
    camera_covariance : ndarray (p, p)
        Covariance of the fitted camera parameters, physical units.
    attitudes : Rotation
        ``R_cam_from_world`` of each frame (a stack of ``n_frames``).
    refraction_scale, refraction_scale_sigma : ndarray
        Absorbed compression ``e_k`` of each frame and its 1-sigma (0 when not fitted).
    refraction_angle_rad : ndarray
        Its image direction ``phi_k`` in ``[0, pi)`` (from +x toward +y), rad.
    pixel_phase_px, pixel_phase_sigma_px : ndarray (2,)
        Pixel-phase amplitudes ``(a_x, a_y)`` and their 1-sigma, px (0 when not fitted).
    inlier : ndarray of bool
        Stars kept by the gate.
    dx_px, dy_px : ndarray
        Measured (phase-corrected) minus model position of every star, px.
    stars : SkyStars
        The stars fitted, with ``phase_x_px, phase_y_px`` where the pixel
        phase was evaluated (their model positions) when it was fitted.
    sigma_scale : float
        Factor on the reported ``sigma_px`` (variance component).
    model_sigma_px : float
        Per-axis scatter added in quadrature (variance component), px.
    nfev : int
        Model evaluations of the last fit.
    """

    camera: Camera
    names: tuple[str, ...]
    camera_covariance: NDArray[np.float64]
    attitudes: Rotation
    refraction_scale: NDArray[np.float64]
    refraction_scale_sigma: NDArray[np.float64]
    refraction_angle_rad: NDArray[np.float64]
    pixel_phase_px: NDArray[np.float64]
    pixel_phase_sigma_px: NDArray[np.float64]
    inlier: NDArray[np.bool_]
    dx_px: NDArray[np.float64]
    dy_px: NDArray[np.float64]
    stars: SkyStars
    sigma_scale: float
    model_sigma_px: float
    nfev: int = 0
    info: dict = field(default_factory=dict)

    @property
    def camera_sigma(self) -> dict[str, float]:
        """1-sigma of each fitted camera parameter, by name."""
        sig = np.sqrt(np.clip(np.diag(self.camera_covariance), 0.0, None))
        return {n: float(s) for n, s in zip(self.names, sig, strict=True)}

    @property
    def camera_correlation(self) -> NDArray[np.float64]:
        """Correlation matrix of the fitted camera parameters."""
        d = np.sqrt(np.clip(np.diag(self.camera_covariance), 1e-300, None))
        return self.camera_covariance / np.outer(d, d)

    @property
    def n_frames(self) -> int:
        return len(self.attitudes)

    def sigma_px(self, reported_px: NDArray) -> NDArray[np.float64]:
        """The per-axis sigma the fit used for stars reporting ``reported_px``."""
        return np.sqrt((self.sigma_scale * _reported(reported_px)) ** 2 + self.model_sigma_px**2)


def _reported(sigma_px: NDArray) -> NDArray:
    s = np.asarray(sigma_px, float)
    return np.where(np.isfinite(s) & (s > 0), s, _DEFAULT_SIGMA_PX)


class _Problem:
    """Weighted residuals of ``stars`` and their grouped forward-difference Jacobian."""

    def __init__(self, stars: SkyStars, space: ParameterSpace, weight: NDArray) -> None:
        self.stars = stars
        self.space = space
        self.weight = np.asarray(weight, float)
        self.col_frame = space.column_frame()
        self.row_frame = np.repeat(stars.frame, 2)
        # Columns of different frames never share a row: perturb them together.
        self.groups = [np.array([j]) for j in range(space.n_global)]
        for k in range(space.per_frame):
            self.groups.append(space.n_global + k + space.per_frame * np.arange(space.n_frames))

    def fun(self, theta: NDArray) -> NDArray:
        dx, dy = self.space.fit_residuals_px(self.stars, theta)
        r = np.column_stack([dx, dy]) * self.weight[:, None]
        # A star the camera cannot image (a fold of the distortion) weighs as a
        # large residual rather than stopping the fit.
        return np.nan_to_num(r, nan=1e3).ravel()

    def jac(self, theta: NDArray) -> NDArray:
        f0 = self.fun(theta)
        jac = np.zeros((f0.size, theta.size))
        for cols in self.groups:
            t = theta.copy()
            t[cols] += _STEP
            diff = (self.fun(t) - f0) / _STEP
            for j in cols:
                k = self.col_frame[j]
                jac[:, j] = diff if k < 0 else np.where(self.row_frame == k, diff, 0.0)
        return jac

    def solve(self, theta0: NDArray, *, loss: str, max_nfev: int = 200):
        return least_squares(
            self.fun,
            theta0,
            jac=self.jac,
            loss=loss,
            f_scale=_F_SCALE,
            method="trf",
            x_scale=1.0,
            # Parameters are in units of order their scatter: a step of 1e-6 of
            # one, or a relative cost change of 1e-8, is far below any
            # uncertainty (f moves by 1e-9 mm beyond it) and spares evaluations.
            xtol=1e-6,
            ftol=1e-8,
            gtol=1e-10,
            max_nfev=max_nfev,
        )

    def normal_pinv(self, theta: NDArray) -> NDArray:
        """Pseudo-inverse of the normal matrix ``(J^T J)^+`` (normalised units).

        The pseudo-inverse keeps an unobservable direction (the compression
        axis of a frame whose compression is zero) out of the others.
        """
        jac = self.jac(theta)
        return np.linalg.pinv(jac.T @ jac, rcond=1e-12, hermitian=True)


def variance_components(
    dx_px: NDArray,
    dy_px: NDArray,
    sigma_px: NDArray,
    *,
    n_params: int = 0,
    start: tuple[float, float] = (1.0, 0.05),
) -> tuple[float, float]:
    """``(s, sigma_model_px)`` with ``E[(dx^2 + dy^2) / 2] = (s sigma)^2 + sigma_model^2``.

    Weighted non-negative least squares of the squared residuals on
    ``[sigma^2, 1]`` (each squared residual scatters as its own expectation),
    after scaling them up for the degrees of freedom the fit used.  Stars
    beyond 5 sigma of the current estimate (starting at ``start``) are left
    out, so that misidentified stars not yet rejected do not inflate it.
    """
    n = dx_px.size
    dof_factor = 2 * n / max(2 * n - n_params, 1)
    r2 = 0.5 * (dx_px**2 + dy_px**2) * dof_factor
    a = np.column_stack([sigma_px**2, np.ones(n)])
    coef = np.array([start[0] ** 2, max(start[1], _MIN_SIGMA_PX) ** 2])
    for _ in range(4):  # re-weight with, and trim at, the current expectation
        expect = np.maximum(a @ coef, 1e-12)
        use = r2 <= 12.5 * expect  # |residual| <= 5 sigma (radial, two axes)
        w = 1.0 / expect[use]
        coef, _ = nnls(a[use] * w[:, None], r2[use] * w)
        # A trimmed Gaussian's mean square is short of its variance: 5 sigma
        # (chi-square 2 dof at 25) keeps all but 4e-6 of it; no correction.
    s, sm = math.sqrt(max(coef[0], 0.0)), math.sqrt(max(coef[1], 0.0))
    if s == 0.0:
        sm = max(sm, _MIN_SIGMA_PX)
    return s, sm


def bundle_adjust(
    stars: SkyStars,
    initial: Camera,
    attitudes: Rotation,
    *,
    model: str = "radial",
    absorb_refraction: bool = True,
    pixel_phase: bool = True,
    refraction0: NDArray | None = None,
    phase0: Sequence[float] | None = None,
    sigma_scale: float | None = None,
    model_sigma_px: float | None = None,
    gate: bool = True,
    loss: str = "soft_l1",
) -> BundleResult:
    """Fit one camera and every frame's attitude (and refraction, pixel phase) to ``stars``.

    Parameters
    ----------
    stars : SkyStars
    initial : Camera
        Start of the camera (parameters not fitted by ``model`` stay as given).
    attitudes : Rotation
        Start ``R_cam_from_world`` of each frame (a stack).
    model : {"radial", "brown"}
        Camera parameters fitted (:data:`startrack.calibrate.sky.model.CAMERA_PARAMETERS`).
    absorb_refraction : bool
        Fit each frame's compression ``e_k`` along ``phi_k``.
    pixel_phase : bool
        Fit the centroider's pixel-phase amplitudes.
    refraction0 : ndarray (n_frames, 2), optional
        Start ``(e_k, phi_k)``; default from a first fit with a traceless
        compression (:class:`~startrack.calibrate.sky.model.TracelessSpace`).
    phase0 : sequence of 2 float, optional
        Start pixel-phase amplitudes, px.
    sigma_scale, model_sigma_px : float, optional
        Fix the variance components instead of estimating them (e.g. ``1``
        and ``0`` when the sigmas are known to be true).
    gate : bool
        Reject stars beyond the chi-square gate (:data:`GATE_PROBABILITY`) and refit.
    loss : str
        :func:`scipy.optimize.least_squares` loss.

    Returns
    -------
    BundleResult

    Raises
    ------
    CalibrationError
        A frame has fewer stars than its parameters, or the fit fails.
    """
    check_choice("camera model", model, CAMERA_PARAMETERS)
    n_frames = len(attitudes)
    if n_frames < 1 or len(stars) == 0:
        raise CalibrationError("bundle adjustment needs at least one frame with stars")
    per_frame = 3 + (2 if absorb_refraction else 0)
    counts = np.bincount(stars.frame, minlength=n_frames)
    if np.any(counts < per_frame):
        bad = int(np.flatnonzero(counts < per_frame)[0])
        raise CalibrationError(
            f"frame {bad} has {counts[bad]} identified stars; the bundle needs at least "
            f"{per_frame} a frame"
        )
    names = CAMERA_PARAMETERS[model]
    sigma_rep = _reported(stars.sigma_px)
    fixed = sigma_scale is not None and model_sigma_px is not None
    s_scale = 1.0 if sigma_scale is None else float(sigma_scale)
    s_model = 0.05 if model_sigma_px is None else float(model_sigma_px)
    if absorb_refraction and refraction0 is None:
        sigma = np.hypot(s_scale * sigma_rep, s_model)
        trace = TracelessSpace(initial, attitudes, names, phase=pixel_phase, phase0=phase0)
        sol = _Problem(stars, trace, 1.0 / sigma).solve(np.zeros(trace.size), loss=loss)
        refraction0 = trace.to_physical(sol.x)
        initial, attitudes = trace.camera(sol.x), trace.attitudes(sol.x)
        phase0 = trace.phase_px(sol.x)
    space = ParameterSpace(
        initial,
        attitudes,
        names,
        absorb=absorb_refraction,
        phase=pixel_phase,
        refraction0=refraction0,
        phase0=phase0,
    )
    inlier = np.ones(len(stars), bool)
    theta = np.zeros(space.size)
    sol = None
    phase_prev = np.full(2, np.inf)
    for _ in range(_MAX_OUTER):
        sigma = np.hypot(s_scale * sigma_rep, s_model)
        sol = _Problem(stars[inlier], space, 1.0 / sigma[inlier]).solve(theta, loss=loss)
        theta = sol.x
        dx, dy = space.residuals_px(stars, theta)
        phase_now = np.asarray(space.phase_px(theta), float)
        # The phase is settled when a re-anchored fit moves it by < 0.1 mpx.
        phase_settled = not pixel_phase or np.max(np.abs(phase_now - phase_prev)) < 1e-4
        phase_prev = phase_now
        if pixel_phase:
            # Evaluate the bias at the model position from now on (module doc).
            bx, by = stars.phase_bias(space.phase_px(theta))
            good = np.isfinite(dx) & np.isfinite(dy)
            stars = dataclasses.replace(
                stars,
                phase_x_px=np.where(good, stars.x_px - bx - dx, stars.x_px),
                phase_y_px=np.where(good, stars.y_px - by - dy, stars.y_px),
            )
        settled = True
        if not fixed:
            prev = (s_scale, s_model)
            s_scale, s_model = variance_components(
                dx[inlier], dy[inlier], sigma_rep[inlier], n_params=space.size, start=prev
            )
            # The weights are settled when the sigmas move by < 2 %.
            old_sig = np.hypot(prev[0] * sigma_rep, prev[1])
            new_sig = np.hypot(s_scale * sigma_rep, s_model)
            settled = bool(np.max(np.abs(new_sig / old_sig - 1.0)) < 0.02)
        sigma = np.hypot(s_scale * sigma_rep, s_model)
        chi2 = (dx**2 + dy**2) / sigma**2
        new = np.isfinite(chi2) & ((chi2 <= _GATE_CHI2) if gate else True)
        if np.count_nonzero(new) <= space.size:
            raise CalibrationError(
                f"bundle adjustment: only {np.count_nonzero(new)} stars pass the gate for "
                f"{space.size} parameters"
            )
        if np.array_equal(new, inlier) and phase_settled and settled:
            break
        inlier = new
    sigma = np.hypot(s_scale * sigma_rep, s_model)
    cov = _physical_covariance(stars[inlier], space, theta, 1.0 / sigma[inlier])
    nc = space.n_cam
    refr = space.refraction(theta)
    ref_cols = space.refraction_columns()
    ph_cols = space.phase_columns()
    dx, dy = space.residuals_px(stars, theta)
    return BundleResult(
        camera=space.camera(theta),
        names=names,
        camera_covariance=cov[:nc, :nc],
        attitudes=space.attitudes(theta),
        refraction_scale=refr[:, 0].copy() if absorb_refraction else np.zeros(n_frames),
        refraction_scale_sigma=np.sqrt(np.clip(np.diag(cov)[ref_cols], 0.0, None))
        if absorb_refraction
        else np.zeros(n_frames),
        refraction_angle_rad=np.mod(refr[:, 1], math.pi),
        pixel_phase_px=np.asarray(space.phase_px(theta), float),
        pixel_phase_sigma_px=np.sqrt(np.clip(np.diag(cov)[ph_cols], 0.0, None))
        if pixel_phase
        else np.zeros(2),
        inlier=inlier,
        dx_px=dx,
        dy_px=dy,
        stars=stars,
        sigma_scale=float(s_scale),
        model_sigma_px=float(s_model),
        nfev=int(sol.nfev) if sol is not None else 0,
        info={"cost": float(sol.cost) if sol is not None else math.nan, "n_params": space.size},
    )


def _physical_covariance(
    stars: SkyStars, space: ParameterSpace, theta: NDArray, weight: NDArray
) -> NDArray:
    cov_n = _Problem(stars, space, weight).normal_pinv(theta)
    scale = space.physical_scale()
    return cov_n * np.outer(scale, scale)


def bundle_crb(
    stars: SkyStars,
    camera: Camera,
    attitudes: Rotation,
    *,
    sigma_px: NDArray,
    model: str = "radial",
    refraction: NDArray | None = None,
    pixel_phase: bool = False,
) -> tuple[tuple[str, ...], NDArray[np.float64]]:
    """Cramer-Rao bound of the camera parameters: the inverse Fisher matrix at given values.

    With ``camera``, ``attitudes`` (and ``refraction``, which selects the
    absorbed model) at the truth and ``sigma_px`` the true per-axis centroid
    sigmas, this is the least covariance an unbiased estimator of the model
    can reach (the nuisance parameters, attitudes and refraction terms,
    marginalised).

    Returns
    -------
    names : tuple of str
    covariance : ndarray (p, p)
        Physical units.
    """
    names = CAMERA_PARAMETERS[model]
    space = ParameterSpace(
        camera,
        attitudes,
        names,
        absorb=refraction is not None,
        phase=pixel_phase,
        refraction0=refraction,
    )
    cov = _physical_covariance(stars, space, np.zeros(space.size), 1.0 / np.asarray(sigma_px))
    return names, cov[: space.n_cam, : space.n_cam]
