"""Radial distortion from night-sky star pairs (seed paper section 3.2.4, eq. 7).

One star of each pair is near the principal point, the other toward the edge.
The paper's procedure is linear: with the measured (distorted) image radius
``r_m`` of the edge star and the radius ``r_c`` its catalog angle to the
central star predicts, eq. (4) gives

    r_c - r_m = k1 r_m^3 + k2 r_m^5                                       (7)

(the paper writes it with the opposite sign convention for ``k``), solved for
``k1, k2`` by linear least squares: :func:`fit_distortion_eq7`.  ``r_c`` is
found on the edge star's radial line (radial distortion does not move a point
off it) where the pinhole direction makes the catalog angle with the central
star's direction; the central star need not sit on the principal point, and
its own (small) distortion is removed by a second pass with the first pass's
coefficients.

:func:`fit_distortion` is the general form: the angle residuals of eq. (6)
with the measured points corrected by eq. (4) (through
:meth:`Camera.pixel_to_vector`, so tilt and tangential terms are honoured)
are minimised over ``k1, k2`` (and optionally ``f``) by nonlinear least
squares.  Both estimate the same coefficients; eq. (7) ignores tilt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from startrack.calibrate.ground.equipment import ARCSEC_PER_RAD
from startrack.calibrate.ground.focal_length import fit_pair_angles, radius_from_principal_point
from startrack.calibrate.ground.sky import SkyObservations, star_pairs
from startrack.camera import Camera
from startrack.errors import CalibrationError

__all__ = [
    "DistortionResult",
    "corner_distortion_px",
    "distortion_map",
    "eq7_design",
    "fit_distortion",
    "fit_distortion_eq7",
]


@dataclass(frozen=True)
class DistortionResult:
    """Estimated radial distortion.

    Attributes
    ----------
    camera : Camera
        The input camera with ``k1_per_mm2, k2_per_mm4`` (and ``f_mm`` if fitted) replaced.
    k1_per_mm2, k2_per_mm4 : float
    sigma : dict
        1-sigma uncertainties.
    n_pairs : int
    rms_arcsec : float
        RMS angle residual after the fit.
    corner_distortion_px : float
        Size of the fitted correction at the farthest detector corner, px.
    """

    camera: Camera
    k1_per_mm2: float
    k2_per_mm4: float
    sigma: dict[str, float]
    n_pairs: int
    rms_arcsec: float
    corner_distortion_px: float

    def to_dict(self) -> dict:
        return {
            "k1_per_mm2": self.k1_per_mm2,
            "k2_per_mm4": self.k2_per_mm4,
            **{f"sigma_{k}": v for k, v in self.sigma.items()},
            "n_pairs": self.n_pairs,
            "rms_arcsec": self.rms_arcsec,
            "corner_distortion_px": self.corner_distortion_px,
        }


def corner_distortion_px(camera: Camera) -> float:
    """Eq. (4) correction ``|x_u - x_d|`` at the corner farthest from the principal point, px."""
    cx = np.array([-0.5, camera.width_px - 0.5])
    cy = np.array([-0.5, camera.height_px - 0.5])
    xm, ym = camera.pixel_to_focal(*np.meshgrid(cx, cy))
    xu, yu = camera.undistort(xm, ym)
    return float(np.max(np.hypot(xu - xm, yu - ym)) / camera.pitch_mm)


def eq7_design(r_m_mm: NDArray, *, fit_k2: bool = True) -> NDArray[np.float64]:
    """Columns ``r^3, r^5`` of the linear eq. (7) system ``r_c - r_m = k1 r^3 + k2 r^5``."""
    r = np.asarray(r_m_mm, dtype=float)
    cols = [r**3] + ([r**5] if fit_k2 else [])
    return np.stack(cols, -1)


def _catalog_radius_mm(
    s_central: NDArray, u_edge: NDArray, cos_d: NDArray, r_m: NDArray, f_mm: float
) -> NDArray[np.float64]:
    """Radius ``rho`` along unit focal-plane directions ``u_edge`` whose pinhole ray
    ``(-rho u, f) / |.|`` makes the angle ``arccos(cos_d)`` with ``s_central``.

    ``(g rho + h)^2 = cos_d^2 (rho^2 + f^2)`` with ``g = -u . s_xy``,
    ``h = f s_z``; of its two roots the one with ``g rho + h > 0`` nearest to
    the measured radius ``r_m`` is the edge star.
    """
    g = -np.sum(u_edge * s_central[:, :2], axis=1)
    h = f_mm * s_central[:, 2]
    c2 = cos_d * cos_d
    qa, qb, qc = g * g - c2, 2.0 * g * h, h * h - c2 * f_mm * f_mm
    disc = np.sqrt(np.maximum(qb * qb - 4.0 * qa * qc, 0.0))
    roots = np.stack([(-qb + disc) / (2.0 * qa), (-qb - disc) / (2.0 * qa)], -1)
    valid = (g[:, None] * roots + h[:, None] > 0) & (roots > 0)
    cost = np.where(valid, np.abs(roots - r_m[:, None]), np.inf)
    return roots[np.arange(roots.shape[0]), np.argmin(cost, axis=1)]


def _pinhole_vectors(dx_mm: NDArray, dy_mm: NDArray, f_mm: float) -> NDArray[np.float64]:
    """Eq. (3): unit vectors of undistorted offsets from the principal point."""
    v = np.stack([-dx_mm, -dy_mm, np.full_like(dx_mm, f_mm)], -1)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _central_pairs(
    obs: SkyObservations, camera: Camera, *, central_radius_px: float, n_params: int, what: str
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Star pairs ``(i, j)`` whose star ``i`` is within ``central_radius_px`` of the principal
    point; enough of them to fit ``n_params`` parameters, else a :class:`CalibrationError`."""
    radius = radius_from_principal_point(camera, obs)
    i, j = star_pairs(obs, radius_px=radius, central_radius_px=central_radius_px)
    if i.size < n_params + 2:
        raise CalibrationError(
            f"{what}: only {i.size} pairs with a star within {central_radius_px:g} px of "
            "the principal point; use more pointings or a larger central radius"
        )
    return i, j


def _result(
    best: Camera, *, sigma: dict[str, float], n_pairs: int, rms_arcsec: float
) -> DistortionResult:
    """The :class:`DistortionResult` of the fitted camera ``best``."""
    return DistortionResult(
        camera=best,
        k1_per_mm2=best.k1_per_mm2,
        k2_per_mm4=best.k2_per_mm4,
        sigma=sigma,
        n_pairs=n_pairs,
        rms_arcsec=rms_arcsec,
        corner_distortion_px=corner_distortion_px(best),
    )


def fit_distortion_eq7(
    obs: SkyObservations,
    *,
    camera: Camera,
    central_radius_px: float = 120.0,
    fit_k2: bool = True,
) -> DistortionResult:
    """The paper's linear eq. (7) fit of ``k1`` (and ``k2``) from central/edge star pairs.

    Parameters
    ----------
    obs : SkyObservations
    camera : Camera
        Principal point and focal length from the earlier steps (its tilt,
        image rotation and tangential terms are ignored, as in the paper).
    central_radius_px : float
        The "central" star of a pair is within this distance of the principal point, px.
    fit_k2 : bool
        Fit ``k2`` as well as ``k1``.

    Returns
    -------
    DistortionResult
        ``sigma`` is the cluster-robust (sandwich) standard error grouped by
        pointing, since the pairs of one central star share its error;
        ``rms_arcsec`` is the RMS of the eq. (7) residuals expressed as angles.
    """
    names = ["k1_per_mm2"] + (["k2_per_mm4"] if fit_k2 else [])
    i, j = _central_pairs(
        obs,
        camera,
        central_radius_px=central_radius_px,
        n_params=len(names),
        what="distortion (eq. 7)",
    )
    xm, ym = camera.pixel_to_focal(obs.x_px, obs.y_px)
    dx, dy = xm - camera.x0_mm, ym - camera.y0_mm
    r_m = np.hypot(dx[j], dy[j])
    u_edge = np.stack([dx[j], dy[j]], -1) / r_m[:, None]
    cos_d = np.clip(np.sum(obs.vectors_icrs[i] * obs.vectors_icrs[j], -1), -1.0, 1.0)
    a = eq7_design(r_m, fit_k2=fit_k2)
    coef = np.zeros(len(names))
    for _ in range(2):  # pass 2 removes the central star's distortion found by pass 1
        r2 = dx[i] ** 2 + dy[i] ** 2
        g = 1.0 + coef[0] * r2 + (coef[1] * r2 * r2 if fit_k2 else 0.0)
        s_central = _pinhole_vectors(dx[i] * g, dy[i] * g, camera.f_mm)
        b = _catalog_radius_mm(s_central, u_edge, cos_d, r_m, camera.f_mm) - r_m
        coef, *_ = np.linalg.lstsq(a, b, rcond=None)
    resid = b - a @ coef
    # Sandwich covariance, clustered by pointing, with the usual small-sample factor.
    bread = np.linalg.inv(a.T @ a)
    groups = obs.frame[i]
    meat = np.zeros((len(names), len(names)))
    for k in np.unique(groups):
        score = a[groups == k].T @ resid[groups == k]
        meat += np.outer(score, score)
    n_groups, n_rows = np.unique(groups).size, resid.size
    scale = n_groups / max(n_groups - 1, 1) * (n_rows - 1) / max(n_rows - len(names), 1)
    cov = bread @ meat @ bread * scale
    sigma = {n: float(math.sqrt(cov[k, k])) for k, n in enumerate(names)}
    values = dict(zip(names, (float(v) for v in coef), strict=True))
    best = camera.replace(**values)
    # Radial error at the edge star -> angle, for a residual comparable with fit_distortion's.
    rms_arcsec = float(np.sqrt(np.mean((resid / camera.f_mm) ** 2)) * ARCSEC_PER_RAD)
    return _result(best, sigma=sigma, n_pairs=int(i.size), rms_arcsec=rms_arcsec)


def fit_distortion(
    obs: SkyObservations,
    *,
    camera: Camera,
    central_radius_px: float = 120.0,
    fit_k2: bool = True,
    fit_focal_length: bool = False,
) -> DistortionResult:
    """Least-squares ``k1`` (and ``k2``) from pairs with one star near the principal point.

    Parameters
    ----------
    obs : SkyObservations
    camera : Camera
        Principal point and focal length from the earlier steps.
    central_radius_px : float
        The "central" star of a pair is within this distance of the principal point, px.
    fit_k2 : bool
        Fit ``k2`` as well as ``k1``.
    fit_focal_length : bool
        Refine ``f`` jointly (decorrelates the scale and ``k1`` for wide pairs).
    """
    names = ["k1_per_mm2"] + (["k2_per_mm4"] if fit_k2 else [])
    names += ["f_mm"] if fit_focal_length else []
    i, j = _central_pairs(
        obs, camera, central_radius_px=central_radius_px, n_params=len(names), what="distortion"
    )
    # Scale each parameter by the value that moves the corner by ~1 px.
    r_max = 0.5 * math.hypot(camera.width_px, camera.height_px) * camera.pitch_mm
    scales = {
        "k1_per_mm2": camera.pitch_mm / r_max**3,
        "k2_per_mm4": camera.pitch_mm / r_max**5,
        "f_mm": 0.01,
    }
    x_scale = np.array([scales[n] for n in names])
    best, sig, rms = fit_pair_angles(obs, camera, i, j, names, x_scale=x_scale, tol=1e-14)
    return _result(best, sigma=sig, n_pairs=int(i.size), rms_arcsec=rms)


def distortion_map(
    camera: Camera, *, n_grid: int = 15
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Grid of measured points and their eq. (4) corrections ``(x, y, dx, dy)``, px."""
    gx = np.linspace(0, camera.width_px - 1, n_grid)
    gy = np.linspace(0, camera.height_px - 1, n_grid)
    x, y = np.meshgrid(gx, gy)
    xm, ym = camera.pixel_to_focal(x, y)
    xu, yu = camera.undistort(xm, ym)
    return x, y, (xu - xm) / camera.pitch_mm, (yu - ym) / camera.pitch_mm
