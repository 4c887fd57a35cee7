"""Principal point on the turntable (seed paper section 3.2.1, methods 1 and 2).

Both methods turn the sensor 360 deg about its boresight (the turntable's roll
axis) while the single-star simulator shines at a fixed angle ``theta`` from it:
the star image runs round a circle centred on the principal point.

* **Method 1, shrinking circle** (:func:`principal_point_shrinking`): move the
  star (turntable azimuth and simulator elevation) until the circle collapses to
  a point.  The operator's step is a Newton step through a 2x2 Jacobian measured
  by two small jogs; the stopping rule ends when the circle's radius falls below
  ``stop_radius_px`` or stops shrinking (noise floor).  The estimate is the
  mean image of the final revolution.
* **Method 2, circle fit** (:func:`principal_point_circle`): fit a circle
  (Pratt algebraic start, geometric refinement) to the images of
  ``n_positions`` roll angles; its centre is the principal point.  With several
  cone angles the centres are extrapolated to zero radius,
  ``c(R) = c0 + b R^2``, which removes the shift a detector tilt causes
  (``|b| R^2 ~ R^2 sin(tilt) / f``, see :mod:`.tilt`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from startrack.calibrate.ground.circle import CircleFit, fit_circle
from startrack.calibrate.ground.equipment import LabObservation, LabSetup, require_points
from startrack.checks import check_finite
from startrack.errors import CalibrationError, ConfigError

__all__ = [
    "PrincipalPointResult",
    "ShrinkStep",
    "principal_point_circle",
    "principal_point_shrinking",
    "roll_positions",
]


def roll_positions(n_positions: int) -> NDArray[np.float64]:
    """``n_positions`` roll angles evenly spaced over 360 deg, rad."""
    if n_positions < 3:
        raise ConfigError(f"n_positions must be >= 3 (a circle needs 3 points), got {n_positions}")
    return np.arange(n_positions) * (2 * math.pi / n_positions)


@dataclass(frozen=True)
class ShrinkStep:
    """One revolution of the shrinking-circle method."""

    azimuth_rad: float
    elevation_rad: float
    centre_px: tuple[float, float]
    radius_px: float


@dataclass(frozen=True)
class PrincipalPointResult:
    """Estimated principal point.

    Attributes
    ----------
    x_px, y_px : float
        Principal point in pixel coordinates.
    x0_mm, y0_mm : float
        The same in focal-plane mm from the detector centre (Camera fields).
    sigma_px : tuple of float
        1-sigma uncertainty (x, y), px.
    method : str
        ``"circle"`` or ``"shrinking"``.
    circles : list of CircleFit
        Circle fits (method 2), one per cone angle.
    cone_angles_rad : tuple of float
        Cone angles of the circles.
    observations : list of LabObservation
        The measured revolutions.
    steps : list of ShrinkStep
        Iteration history (method 1).
    tilt_slope_per_px : tuple of float
        ``b`` of ``c(R) = c0 + b R^2`` (1/px), when several cone angles were used.
    n_images : int
        Star images taken (positions x frames, including jogs).
    """

    x_px: float
    y_px: float
    x0_mm: float
    y0_mm: float
    sigma_px: tuple[float, float]
    method: str
    circles: list[CircleFit] = field(default_factory=list)
    cone_angles_rad: tuple[float, ...] = ()
    observations: list[LabObservation] = field(default_factory=list)
    steps: list[ShrinkStep] = field(default_factory=list)
    tilt_slope_per_px: tuple[float, float] | None = None
    n_images: int = 0

    def to_dict(self) -> dict:
        out = {
            "x_px": self.x_px,
            "y_px": self.y_px,
            "x0_mm": self.x0_mm,
            "y0_mm": self.y0_mm,
            "sigma_x_px": self.sigma_px[0],
            "sigma_y_px": self.sigma_px[1],
            "method": self.method,
            "n_images": self.n_images,
        }
        if self.circles:
            out["radius_px"] = [c.radius_px for c in self.circles]
            out["circle_rms_px"] = [c.rms_px for c in self.circles]
        if self.steps:
            out["iterations"] = len(self.steps)
            out["final_radius_px"] = self.steps[-1].radius_px
        return out


def _to_mm(setup: LabSetup, x_px: float, y_px: float) -> tuple[float, float]:
    x_mm, y_mm = setup.camera.pixel_to_focal(x_px, y_px)
    return float(x_mm), float(y_mm)


def principal_point_circle(
    setup: LabSetup,
    *,
    cone_angles_deg: float | Sequence[float] = 5.0,
    n_positions: int = 36,
    n_frames: int = 10,
    rng: np.random.Generator | int | None = None,
) -> PrincipalPointResult:
    """Method 2: fit a circle to the images of a 360 deg rotation about the boresight.

    Parameters
    ----------
    setup : LabSetup
        The bench (sensor, turntable, star simulator).
    cone_angles_deg : float or sequence of float
        Angle(s) between the star simulator and the roll axis, deg.  With two
        or more, the circle centres are extrapolated to zero radius
        (``c(R) = c0 + b R^2``), which cancels a detector tilt's shift.
    n_positions : int
        Roll positions per revolution (evenly spaced).
    n_frames : int
        Frames per position; their centroids are averaged.
    rng : Generator, int or None
        Random source of the noise and turntable errors.

    Returns
    -------
    PrincipalPointResult
    """
    rng = np.random.default_rng(rng)
    angles = np.atleast_1d(np.asarray(cone_angles_deg, dtype=float))
    if np.any(angles <= 0) or np.any(angles >= 45):
        raise ConfigError(f"cone angles must be in (0, 45) deg, got {angles.tolist()}")
    rolls = roll_positions(n_positions)
    circles: list[CircleFit] = []
    observations: list[LabObservation] = []
    for theta in np.radians(angles):
        obs = setup.observe(theta, rolls, n_frames=n_frames, rng=rng)
        ok = require_points(obs.x_px, obs.y_px, minimum=3, what="circle fit")
        circles.append(fit_circle(obs.x_px[ok], obs.y_px[ok]))
        observations.append(obs)
    centres = np.array([[c.xc_px, c.yc_px] for c in circles])
    sig = np.array([c.centre_sigma_px for c in circles])
    slope = None
    if len(circles) == 1:
        xc, yc = centres[0]
        sx, sy = sig[0]
    else:
        r2 = np.array([c.radius_px for c in circles]) ** 2
        design = np.stack([np.ones_like(r2), r2], -1)
        est, sds = [], []
        for axis in range(2):
            w = 1.0 / np.maximum(sig[:, axis], 1e-9)
            coef, *_ = np.linalg.lstsq(design * w[:, None], centres[:, axis] * w, rcond=None)
            cov = np.linalg.inv((design * w[:, None]).T @ (design * w[:, None]))
            est.append(coef)
            sds.append(math.sqrt(cov[0, 0]))
        xc, yc = est[0][0], est[1][0]
        sx, sy = sds
        slope = (float(est[0][1]), float(est[1][1]))
    x0, y0 = _to_mm(setup, xc, yc)
    return PrincipalPointResult(
        x_px=float(xc),
        y_px=float(yc),
        x0_mm=x0,
        y0_mm=y0,
        sigma_px=(float(sx), float(sy)),
        method="circle",
        circles=circles,
        cone_angles_rad=tuple(float(v) for v in np.radians(angles)),
        observations=observations,
        tilt_slope_per_px=slope,
        n_images=len(angles) * n_positions * n_frames,
    )


def principal_point_shrinking(
    setup: LabSetup,
    *,
    start_angle_deg: float = 0.5,
    n_positions: int = 4,
    n_frames: int = 10,
    stop_radius_px: float = 0.1,
    min_shrink_ratio: float = 0.7,
    max_iterations: int = 12,
    jog_deg: float = 0.02,
    rng: np.random.Generator | int | None = None,
) -> PrincipalPointResult:
    """Method 1: move the star until the image circle of a 360 deg rotation shrinks to a point.

    Each iteration images ``n_positions`` roll angles; the circle's centre is
    the mean image and its radius the mean distance from it.  The star is
    moved (turntable azimuth, simulator elevation) by a Newton step that
    brings the roll-0 image onto the centre, through a Jacobian measured once
    by two jogs of ``jog_deg``.

    Stopping rule: stop when the radius is below ``stop_radius_px``, or when
    it shrank by less than ``min_shrink_ratio`` (the noise floor was reached),
    or after ``max_iterations``.  The estimate is the mean image of the final
    revolution (of the smallest circle seen).

    Parameters
    ----------
    setup : LabSetup
    start_angle_deg : float
        Initial angle between the star and the roll axis, deg.
    n_positions : int
        Roll positions per revolution.
    n_frames : int
        Frames averaged per position.
    stop_radius_px : float
        Circle radius below which the circle counts as a point, px.
    min_shrink_ratio : float
        A revolution whose radius is more than this fraction of the previous
        one ends the search (no further progress).
    max_iterations : int
        Largest number of revolutions.
    jog_deg : float
        Size of the two jogs that measure the Jacobian, deg.
    rng : Generator, int or None
    """
    rng = np.random.default_rng(rng)
    check_finite("stop_radius_px", stop_radius_px, low=0.0, strict=True)
    rolls = roll_positions(n_positions)
    az = math.radians(start_angle_deg)
    el = 0.0
    sim0 = setup.simulator
    jog = math.radians(jog_deg)
    steps: list[ShrinkStep] = []
    observations: list[LabObservation] = []
    n_images = 0
    jac_inv: NDArray | None = None

    def revolution(a: float, e: float) -> tuple[LabObservation, NDArray, float]:
        bench = setup.with_simulator(sim0.moved(d_elevation_rad=e))
        obs = bench.observe(a, rolls, n_frames=n_frames, rng=rng)
        ok = require_points(obs.x_px, obs.y_px, minimum=n_positions, what="shrinking circle")
        pts = np.stack([obs.x_px[ok], obs.y_px[ok]], -1)
        c = pts.mean(axis=0)
        return obs, c, float(np.mean(np.linalg.norm(pts - c, axis=1)))

    def roll0_image(a: float, e: float) -> NDArray:
        bench = setup.with_simulator(sim0.moved(d_elevation_rad=e))
        obs = bench.observe(a, 0.0, n_frames=n_frames, rng=rng)
        require_points(obs.x_px, obs.y_px, minimum=1, what="shrinking circle jog")
        return np.array([obs.x_px[0], obs.y_px[0]])

    best = None
    for _ in range(max_iterations):
        obs, centre, radius = revolution(az, el)
        n_images += n_positions * n_frames
        observations.append(obs)
        steps.append(ShrinkStep(az, el, (float(centre[0]), float(centre[1])), radius))
        previous = best
        if best is None or radius < best[1]:
            best = (centre, radius, obs)
        if radius < stop_radius_px:
            break
        if previous is not None and radius > min_shrink_ratio * previous[1]:
            break
        p0 = np.array([obs.x_px[0], obs.y_px[0]])
        if jac_inv is None:
            pa = roll0_image(az + jog, el)
            pe = roll0_image(az, el + jog)
            n_images += 2 * n_frames
            jac = np.stack([(pa - p0) / jog, (pe - p0) / jog], -1)
            if abs(np.linalg.det(jac)) < 1e-12:
                raise CalibrationError("shrinking circle: the jogs did not move the star image")
            jac_inv = np.linalg.inv(jac)
        delta = jac_inv @ (centre - p0)
        az += float(delta[0])
        el += float(delta[1])
    assert best is not None
    centre, radius, obs = best
    n = np.isfinite(obs.x_px).sum()
    # Spread of the final images about their mean gives the estimate's error.
    pts = np.stack([obs.x_px, obs.y_px], -1)[np.isfinite(obs.x_px)]
    spread = pts.std(axis=0, ddof=1) if n > 1 else np.array([np.nan, np.nan])
    sigma = np.hypot(spread / math.sqrt(n), 0.0)
    x0, y0 = _to_mm(setup, centre[0], centre[1])
    return PrincipalPointResult(
        x_px=float(centre[0]),
        y_px=float(centre[1]),
        x0_mm=x0,
        y0_mm=y0,
        sigma_px=(float(sigma[0]), float(sigma[1])),
        method="shrinking",
        observations=observations,
        steps=steps,
        n_images=n_images,
    )
