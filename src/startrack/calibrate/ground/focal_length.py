"""Focal length from night-sky star pairs near the principal point (section 3.2.2, eq. 6).

For a pair of measured stars the pinhole model (eq. 3) predicts

    cos d_ij = [(x_i - x0)(x_j - x0) + (y_i - y0)(y_j - y0) + f^2]
               / (sqrt((x_i - x0)^2 + (y_i - y0)^2 + f^2) sqrt(...j...))      (6)

which must equal the catalog's ``v_i . v_j``.  The angle residuals
``arccos(model) - arccos(catalog)`` of many pairs from many pointings are
minimised over ``f`` (and optionally ``x0, y0``) with
:func:`scipy.optimize.least_squares`.  The model is evaluated through
:meth:`Camera.pixel_to_vector`, which is eq. (6) (with eq. 4 when the camera
already carries distortion).  Only pairs near the principal point are used,
where distortion and tilt matter least (the paper's advice).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from startrack.calibrate.ground.equipment import ARCSEC_PER_RAD
from startrack.calibrate.ground.sky import SkyObservations, lsq_sigmas, star_pairs
from startrack.camera import Camera
from startrack.errors import CalibrationError

__all__ = ["FocalLengthResult", "fit_focal_length", "fit_pair_angles", "pair_angle_residuals"]


@dataclass(frozen=True)
class FocalLengthResult:
    """Estimated focal length (and principal point).

    Attributes
    ----------
    camera : Camera
        The input camera with the fitted parameters replaced.
    f_mm, x0_mm, y0_mm : float
        Fitted values (x0, y0 unchanged unless fitted).
    sigma : dict
        1-sigma uncertainties of the fitted parameters (same keys).
    n_pairs : int
        Pairs used.
    rms_arcsec : float
        RMS angle residual after the fit.
    """

    camera: Camera
    f_mm: float
    x0_mm: float
    y0_mm: float
    sigma: dict[str, float]
    n_pairs: int
    rms_arcsec: float

    def to_dict(self) -> dict:
        return {
            "f_mm": self.f_mm,
            "x0_mm": self.x0_mm,
            "y0_mm": self.y0_mm,
            **{f"sigma_{k}": v for k, v in self.sigma.items()},
            "n_pairs": self.n_pairs,
            "rms_arcsec": self.rms_arcsec,
        }


def pair_angle_residuals(
    camera: Camera, obs: SkyObservations, i: NDArray[np.int64], j: NDArray[np.int64]
) -> NDArray[np.float64]:
    """Measured minus catalog inter-star angle of each pair, rad."""
    v = camera.pixel_to_vector(obs.x_px, obs.y_px)
    cos_m = np.clip(np.sum(v[i] * v[j], -1), -1.0, 1.0)
    cos_c = np.clip(np.sum(obs.vectors_icrs[i] * obs.vectors_icrs[j], -1), -1.0, 1.0)
    return np.arccos(cos_m) - np.arccos(cos_c)


def radius_from_principal_point(camera: Camera, obs: SkyObservations) -> NDArray[np.float64]:
    """Distance of each star image from the camera's principal point, px."""
    px, py = camera.principal_point_px
    return np.hypot(obs.x_px - px, obs.y_px - py)


def fit_focal_length(
    obs: SkyObservations,
    *,
    camera: Camera,
    max_radius_px: float = 150.0,
    fit_principal_point: bool = False,
) -> FocalLengthResult:
    """Least-squares focal length (and optionally principal point) from star pairs, eq. (6).

    Parameters
    ----------
    obs : SkyObservations
        Averaged night-sky centroids with catalog vectors.
    camera : Camera
        Starting camera (principal point from section 3.2.1; initial f).
    max_radius_px : float
        Use only pairs with both stars within this distance of the principal point, px.
    fit_principal_point : bool
        Fit ``x0, y0`` jointly with ``f`` (the paper's option); they are weakly
        determined from a small central region.

    Returns
    -------
    FocalLengthResult
    """
    i, j = star_pairs(
        obs, radius_px=radius_from_principal_point(camera, obs), max_radius_px=max_radius_px
    )
    names = ["f_mm"] + (["x0_mm", "y0_mm"] if fit_principal_point else [])
    if i.size < len(names) + 2:
        raise CalibrationError(
            f"focal length: only {i.size} star pairs within {max_radius_px:g} px of the "
            "principal point; use more pointings, a fainter mag limit or a larger radius"
        )
    x_scale = np.array([1.0] + [0.01] * (len(names) - 1))
    best, sig, rms = fit_pair_angles(obs, camera, i, j, names, x_scale=x_scale, tol=1e-12)
    return FocalLengthResult(
        camera=best,
        f_mm=best.f_mm,
        x0_mm=best.x0_mm,
        y0_mm=best.y0_mm,
        sigma=sig,
        n_pairs=int(i.size),
        rms_arcsec=rms,
    )


def fit_pair_angles(
    obs: SkyObservations,
    camera: Camera,
    i: NDArray[np.int64],
    j: NDArray[np.int64],
    names: list[str],
    *,
    x_scale: NDArray,
    tol: float,
) -> tuple[Camera, dict[str, float], float]:
    """The camera parameters ``names`` that minimise the pair angle residuals of eq. (6).

    Parameters
    ----------
    obs : SkyObservations
    camera : Camera
        Start; the parameters not in ``names`` stay as given.
    i, j : ndarray of int
        Star pairs.
    names : list of str
        Fitted camera fields.
    x_scale : ndarray
        Typical change of each parameter (:func:`scipy.optimize.least_squares`).
    tol : float
        ``xtol`` and ``ftol``.

    Returns
    -------
    camera : Camera
        The fitted camera.
    sigma : dict
        1-sigma of each fitted parameter (:func:`lsq_sigmas`).
    rms_arcsec : float
        RMS angle residual after the fit.
    """
    p0 = np.array([getattr(camera, n) for n in names])

    def resid(p: NDArray) -> NDArray:
        cam = camera.replace(**dict(zip(names, p, strict=True)))
        return pair_angle_residuals(cam, obs, i, j) * ARCSEC_PER_RAD

    sol = least_squares(resid, p0, x_scale=x_scale, method="lm", xtol=tol, ftol=tol)
    res = sol.fun
    best = camera.replace(**dict(zip(names, (float(v) for v in sol.x), strict=True)))
    return best, lsq_sigmas(sol, names), float(np.sqrt(np.mean(res * res)))
