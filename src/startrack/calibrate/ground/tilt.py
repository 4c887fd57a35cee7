"""Detector tilt (seed paper section 3.2.3, methods i and ii).

A detector tilted by ``alpha`` about an in-plane axis at azimuth ``psi``
(through the principal point) is nearer the lens on one side.  A star at angle
``theta`` from the optical axis then images at the in-plane distance
``f sin(theta) / cos(theta +- alpha)`` instead of ``f tan(theta)`` (law of
sines in the plane of the tilt), so the image circle of a 360 deg rotation is
shifted, to first order in ``alpha``, by

    A = f sin(theta) [1/cos(theta + alpha) - 1/cos(theta - alpha)] / 2
      ~ f tan(theta)^2 sin(alpha)

toward azimuth ``psi - 90 deg`` (the side farther from the lens).  Its
ellipticity is only second order in ``alpha``.

* **Method i** (:func:`tilt_from_circle`): with the principal point known
  (method 1, or the zero-radius extrapolation of method 2), the distances of
  the circle's points from it vary as ``R + c . (cos phi, sin phi)``; the
  first harmonic ``c`` is the shift, whose size gives ``alpha`` and whose
  direction gives ``psi``.
* **Method ii** (:func:`tilt_from_star_pair`): a star near the principal point
  and one near the edge, the sensor turned 360 deg about its boresight; the
  measured inter-star angle (pinhole, no tilt) varies as
  ``theta0 + (c . u) cos(theta)^2 / f`` with ``u`` the edge star's image
  direction, which gives ``c`` again.

Azimuths are in the measured focal-plane frame (x toward +y); for a camera with
image rotation ``rotation_rad`` that is ``tilt_azimuth_rad - rotation_rad``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq
from scipy.spatial.transform import Rotation

from startrack.calibrate.ground.equipment import Measure, require_points
from startrack.calibrate.ground.principal_point import roll_positions
from startrack.camera import Camera
from startrack.errors import CalibrationError

__all__ = [
    "TiltResult",
    "tilt_from_circle",
    "tilt_from_shift",
    "tilt_from_star_pair",
]


@dataclass(frozen=True)
class TiltResult:
    """Estimated detector tilt.

    Attributes
    ----------
    tilt_rad : float
        Tilt magnitude (>= 0), rad.
    tilt_azimuth_rad : float
        Azimuth of the tilt axis in the measured focal plane, [0, 2 pi), rad.
    shift_mm : tuple of float
        First-harmonic shift ``c`` of the image circle, mm.
    shift_sigma_mm : float
        1-sigma uncertainty of each component of ``c``, mm.
    tilt_sigma_rad : float
        1-sigma uncertainty of ``tilt_rad`` (from ``shift_sigma_mm``).
    cone_angle_rad : float
        Angle of the edge star from the axis used.
    method : str
        ``"circle"`` (i) or ``"star-pair"`` (ii).
    phase_rad, signal : ndarray
        Per position: image azimuth and the fitted signal (radial deviation in
        mm for method i, inter-star angle deviation in rad for method ii).
    harmonic : tuple of float
        ``(p, q)`` of the fitted ``p cos(phase) + q sin(phase)``, signal units.
    """

    tilt_rad: float
    tilt_azimuth_rad: float
    shift_mm: tuple[float, float]
    shift_sigma_mm: float
    tilt_sigma_rad: float
    cone_angle_rad: float
    method: str
    phase_rad: NDArray[np.float64]
    signal: NDArray[np.float64]
    harmonic: tuple[float, float] = (0.0, 0.0)

    def to_dict(self) -> dict:
        return {
            "tilt_deg": math.degrees(self.tilt_rad),
            "tilt_azimuth_deg": math.degrees(self.tilt_azimuth_rad),
            "tilt_sigma_deg": math.degrees(self.tilt_sigma_rad),
            "shift_um": [1e3 * v for v in self.shift_mm],
            "method": self.method,
        }


def tilt_from_shift(
    shift_mm: tuple[float, float], *, cone_angle_rad: float, f_mm: float
) -> tuple[float, float]:
    """Tilt magnitude and axis azimuth (rad) from the image-circle shift (mm).

    Solves ``|c| = f sin(theta) [1/cos(theta + a) - 1/cos(theta - a)] / 2`` for
    ``a``; the axis azimuth is the shift direction + 90 deg.
    """
    c = math.hypot(*shift_mm)
    th = cone_angle_rad
    if c == 0.0:
        return 0.0, 0.0

    def a_of(alpha: float) -> float:
        return 0.5 * f_mm * math.sin(th) * (1 / math.cos(th + alpha) - 1 / math.cos(th - alpha))

    hi = min(math.radians(29.9), math.pi / 2 - th - 1e-6)
    if a_of(hi) < c:
        raise CalibrationError(
            f"circle shift {c * 1e3:.2f} um is too large for any tilt below 30 deg "
            f"at cone angle {math.degrees(th):.2f} deg"
        )
    alpha = brentq(lambda a: a_of(a) - c, 0.0, hi, xtol=1e-14)
    psi = (math.atan2(shift_mm[1], shift_mm[0]) + math.pi / 2) % (2 * math.pi)
    return alpha, psi


def _harmonic_fit(phase: NDArray, signal: NDArray) -> tuple[NDArray, NDArray, float]:
    """Fit ``signal = m + p cos(phase) + q sin(phase)``; returns coef, residuals, sigma(p)."""
    a = np.stack([np.ones_like(phase), np.cos(phase), np.sin(phase)], -1)
    coef, *_ = np.linalg.lstsq(a, signal, rcond=None)
    res = signal - a @ coef
    dof = max(len(signal) - 3, 1)
    cov = np.linalg.inv(a.T @ a) * float(res @ res) / dof
    return coef, res, float(math.sqrt(0.5 * (cov[1, 1] + cov[2, 2])))


def _sigma_alpha(shift: tuple[float, float], sigma_mm: float, th: float, f_mm: float) -> float:
    # d|c|/d alpha ~ f tan(theta)^2 cos(alpha) near small alpha.
    return sigma_mm / (f_mm * math.tan(th) ** 2)


def tilt_from_circle(
    x_px: NDArray,
    y_px: NDArray,
    *,
    principal_point_px: tuple[float, float],
    camera: Camera,
    principal_point_sigma_px: float = 0.0,
) -> TiltResult:
    """Method i: tilt from the radial residuals of an image circle about the principal point.

    Parameters
    ----------
    x_px, y_px : ndarray
        Images of one 360 deg rotation (one cone angle).
    principal_point_px : tuple of float
        The principal point found before (method 1, or the zero-radius
        extrapolation of method 2), px.
    camera : Camera
        The calibrated camera so far (pitch, f; distortion if known).
    principal_point_sigma_px : float
        1-sigma error of ``principal_point_px`` per axis; it enters the shift
        one to one, so it is added to the shift's uncertainty.
    """
    ok = require_points(np.asarray(x_px), np.asarray(y_px), minimum=4, what="tilt method i")
    x_mm, y_mm = camera.pixel_to_focal(np.asarray(x_px)[ok], np.asarray(y_px)[ok])
    px_mm, py_mm = camera.pixel_to_focal(*principal_point_px)
    dx, dy = x_mm - px_mm, y_mm - py_mm
    d = np.hypot(dx, dy)
    phase = np.arctan2(dy, dx)
    coef, _, sig = _harmonic_fit(phase, d)
    sig = math.hypot(sig, principal_point_sigma_px * camera.pitch_mm)
    radius_mm = float(coef[0])
    # The cone angle from the mean radius: undo radial distortion if it is known.
    r_u = radius_mm * (1 + camera.k1_per_mm2 * radius_mm**2 + camera.k2_per_mm4 * radius_mm**4)
    th = math.atan2(r_u, camera.f_mm)
    shift = (float(coef[1]), float(coef[2]))
    alpha, psi = tilt_from_shift(shift, cone_angle_rad=th, f_mm=camera.f_mm)
    return TiltResult(
        tilt_rad=alpha,
        tilt_azimuth_rad=psi,
        shift_mm=shift,
        shift_sigma_mm=sig,
        tilt_sigma_rad=_sigma_alpha(shift, sig, th, camera.f_mm),
        cone_angle_rad=th,
        method="circle",
        phase_rad=phase,
        signal=d - radius_mm,
        harmonic=shift,
    )


def tilt_from_star_pair(
    measure: Measure,
    *,
    camera: Camera,
    separation_deg: float = 9.0,
    n_positions: int = 36,
    n_frames: int = 10,
    misalignment_arcsec: float = 30.0,
    rng: np.random.Generator | int | None = None,
) -> TiltResult:
    """Method ii: inter-star angle of a central and an edge star over a 360 deg rotation.

    Simulates a tracking mount holding two stars (``separation_deg`` apart,
    the first on the mount's rotation axis, which is within
    ``misalignment_arcsec`` of the boresight) while the sensor is turned about
    its boresight through ``n_positions`` angles; both are imaged together in
    ``n_frames`` frames per position.

    Parameters
    ----------
    measure : Measure
        The sensor (truth camera inside).
    camera : Camera
        The calibrated camera so far (principal point, f; tilt is ignored).
    separation_deg : float
        Angle between the two stars, deg (the edge star should be near the edge).
    """
    rng = np.random.default_rng(rng)
    th = math.radians(separation_deg)
    tip = rng.normal(0.0, misalignment_arcsec / 206264.806, 2)
    axis_tilt = Rotation.from_rotvec([tip[0], tip[1], 0.0])
    base = np.array([[0.0, 0.0, 1.0], [math.sin(th), 0.0, math.cos(th)]])
    rolls = roll_positions(n_positions)
    s = []
    for phi in rolls:
        s.append(axis_tilt.apply(Rotation.from_euler("z", phi).apply(base)))
    s_all = np.concatenate(s, 0)
    x, y = measure(s_all, n_frames=n_frames, rng=rng, together=True)
    x, y = x.reshape(n_positions, 2), y.reshape(n_positions, 2)
    ok = np.isfinite(x).all(1) & np.isfinite(y).all(1)
    require_points(np.where(ok, 0.0, np.nan), np.zeros(n_positions), minimum=4, what="tilt ii")
    pinhole = camera.replace(tilt_rad=0.0)
    v1 = pinhole.pixel_to_vector(x[ok, 0], y[ok, 0])
    v2 = pinhole.pixel_to_vector(x[ok, 1], y[ok, 1])
    ang = np.arccos(np.clip(np.sum(v1 * v2, -1), -1, 1))
    xm, ym = pinhole.pixel_to_focal(x[ok, 1], y[ok, 1])
    phase = np.arctan2(ym - pinhole.y0_mm, xm - pinhole.x0_mm)
    coef, _, sig = _harmonic_fit(phase, ang)
    th_m = float(coef[0])
    scale = camera.f_mm / math.cos(th_m) ** 2
    shift = (float(coef[1]) * scale, float(coef[2]) * scale)
    alpha, psi = tilt_from_shift(shift, cone_angle_rad=th_m, f_mm=camera.f_mm)
    return TiltResult(
        tilt_rad=alpha,
        tilt_azimuth_rad=psi,
        shift_mm=shift,
        shift_sigma_mm=sig * scale,
        tilt_sigma_rad=_sigma_alpha(shift, sig * scale, th_m, camera.f_mm),
        cone_angle_rad=th_m,
        method="star-pair",
        phase_rad=phase,
        signal=ang - th_m,
        harmonic=(float(coef[1]), float(coef[2])),
    )
