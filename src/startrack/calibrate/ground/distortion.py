"""Radial distortion from night-sky star pairs (seed paper section 3.2.4, eq. 7).

One star of each pair is near the principal point, the other toward the edge.
With the central star on the principal point, eq. (4) gives for the edge star

    r_c - r_m = k1 r_m^3 + k2 r_m^5                                       (7)

(``r_m`` the measured image radius, ``r_c = f tan(d)`` the radius the catalog
angle ``d`` predicts; the paper writes the same relation with the opposite sign
convention for ``k``).  Because the central star is never exactly on the
principal point, the fit here uses the general form: the angle residuals of
eq. (6) with the measured points corrected by eq. (4) (through
:meth:`Camera.pixel_to_vector`) are minimised over ``k1, k2`` by least
squares; it reduces to eq. (7) when the central star sits on the principal
point.  :func:`eq7_design` gives the literal linear eq. (7) system.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from startrack.calibrate.ground.equipment import ARCSEC_PER_RAD
from startrack.calibrate.ground.focal_length import (
    pair_angle_residuals,
    radius_from_principal_point,
)
from startrack.calibrate.ground.sky import SkyObservations, lsq_sigmas, star_pairs
from startrack.camera import Camera
from startrack.errors import CalibrationError

__all__ = [
    "DistortionResult",
    "corner_distortion_px",
    "distortion_map",
    "eq7_design",
    "fit_distortion",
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
    radius = radius_from_principal_point(camera, obs)
    i, j = star_pairs(obs, radius_px=radius, central_radius_px=central_radius_px)
    names = ["k1_per_mm2"] + (["k2_per_mm4"] if fit_k2 else [])
    names += ["f_mm"] if fit_focal_length else []
    if i.size < len(names) + 2:
        raise CalibrationError(
            f"distortion: only {i.size} pairs with a star within {central_radius_px:g} px of "
            "the principal point; use more pointings or a larger central radius"
        )
    # Scale each parameter by the value that moves the corner by ~1 px.
    r_max = 0.5 * math.hypot(camera.width_px, camera.height_px) * camera.pitch_mm
    scales = {
        "k1_per_mm2": camera.pitch_mm / r_max**3,
        "k2_per_mm4": camera.pitch_mm / r_max**5,
        "f_mm": 0.01,
    }
    x_scale = np.array([scales[n] for n in names])
    p0 = np.array([getattr(camera, n) for n in names])

    def resid(p: NDArray) -> NDArray:
        cam = camera.replace(**dict(zip(names, p, strict=True)))
        return pair_angle_residuals(cam, obs, i, j) * ARCSEC_PER_RAD

    sol = least_squares(resid, p0, x_scale=x_scale, method="lm", xtol=1e-14, ftol=1e-14)
    res = sol.fun
    sig = lsq_sigmas(sol, names)
    best = camera.replace(**dict(zip(names, (float(v) for v in sol.x), strict=True)))
    return DistortionResult(
        camera=best,
        k1_per_mm2=best.k1_per_mm2,
        k2_per_mm4=best.k2_per_mm4,
        sigma=sig,
        n_pairs=int(i.size),
        rms_arcsec=float(np.sqrt(np.mean(res * res))),
        corner_distortion_px=corner_distortion_px(best),
    )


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
