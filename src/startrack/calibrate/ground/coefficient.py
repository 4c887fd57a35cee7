"""The coefficient ("to-be-determined coefficients") method, seed paper eq. (2), section 3.1.

The turntable steps the single-star simulator over a grid of positions that
covers the field; at each the star is imaged ``K`` times and the centroids
are averaged.  The commanded angles give the star direction in the (nominal)
sensor frame, and the two polynomial surfaces of eq. (2) (order 2: 12
coefficients; any order ``N``) are fitted to them by linear least squares
(:meth:`startrack.camera.PolynomialCamera.fit`).  The unknown mounting
rotation is absorbed by the polynomial: the calibrated frame is the
turntable's.

Residuals are angles between the fitted and the reference directions,
expressed in pixels (angle x f / pitch), binned by the distance from the
detector centre as a fraction of the half-diagonal.  "Central half" means
``r <= 0.5`` of the half-diagonal.

Two surfaces are offered (:attr:`PolynomialCamera.surface`): ``"direction"``
(eq. 2 literally: ``s_x, s_y`` are polynomials of the measured point) and
``"tangent"`` (``s_x/s_z, s_y/s_z`` are; a pinhole is then exactly linear and
only distortion and tilt need the higher terms).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from startrack.calibrate.ground.equipment import LabObservation, LabSetup, Mounting
from startrack.camera import Camera, PolynomialCamera, polynomial_terms
from startrack.errors import CalibrationError, ConfigError

__all__ = [
    "CoefficientResult",
    "angle_px",
    "coefficient_grid",
    "fit_coefficients",
    "fit_eq2",
    "radius_fraction",
    "residual_profile",
]

DEFAULT_RADIUS_BINS = (0.0, 0.25, 0.5, 0.75, 1.0)


@dataclass(frozen=True)
class CoefficientResult:
    """A fitted eq. (2) model and its residuals.

    Attributes
    ----------
    model : PolynomialCamera
    order : int
    surface : str
    x_px, y_px : ndarray
        Measured calibration points.
    residual_px : ndarray
        Angle between fitted and reference direction at each point, px.
    radius_fraction : ndarray
        Distance of each point from the detector centre / half-diagonal.
    profile : list of dict
        RMS residual per radius bin (``r_lo, r_hi, rms_px, n``).
    rms_px, central_rms_px, edge_rms_px : float
        Overall, ``r <= 0.5`` and ``r > 0.75`` RMS residual, px.
    validation_rms_px : float
        RMS model error against the noise-free truth on a dense grid, px.
    validation_profile : list of dict
        Model error per radius bin on the dense grid.
    observation : LabObservation
        The measured positions (reuse them to compare orders on the same data).
    """

    model: object
    order: int
    surface: str
    x_px: NDArray[np.float64]
    y_px: NDArray[np.float64]
    residual_px: NDArray[np.float64]
    radius_fraction: NDArray[np.float64]
    profile: list[dict]
    rms_px: float
    central_rms_px: float
    edge_rms_px: float
    validation_rms_px: float
    validation_profile: list[dict]
    observation: LabObservation | None = None

    def to_dict(self) -> dict:
        return {
            "order": self.order,
            "surface": self.surface,
            "n_coefficients": 2 * len(polynomial_terms(self.order)),
            "n_points": int(self.x_px.size),
            "rms_px": self.rms_px,
            "central_rms_px": self.central_rms_px,
            "edge_rms_px": self.edge_rms_px,
            "validation_rms_px": self.validation_rms_px,
            "profile": self.profile,
            "validation_profile": self.validation_profile,
        }


def _nominal_to_commands(s: NDArray) -> tuple[NDArray, NDArray]:
    """Turntable (azimuth, roll) that put the star at nominal sensor direction ``s``.

    With the nominal mounting the star's camera-frame direction is
    ``(-sin A cos r, sin A sin r, cos A)`` (see :mod:`.equipment`).
    """
    s = s / np.linalg.norm(s, axis=-1, keepdims=True)
    az = np.arccos(np.clip(s[:, 2], -1, 1))
    roll = np.arctan2(s[:, 1], -s[:, 0])
    return az, roll


def coefficient_grid(
    camera: Camera, *, n_grid: int = 15, margin_px: float = 10.0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Commanded (azimuth, roll) of an ``n_grid x n_grid`` grid over the detector.

    The grid is laid out in pixels with ``camera`` (the nominal design camera)
    and converted to turntable angles.
    """
    if n_grid < 2:
        raise ConfigError(f"n_grid must be >= 2, got {n_grid}")
    gx = np.linspace(margin_px, camera.width_px - 1 - margin_px, n_grid)
    gy = np.linspace(margin_px, camera.height_px - 1 - margin_px, n_grid)
    x, y = np.meshgrid(gx, gy)
    s = camera.pixel_to_vector(x.ravel(), y.ravel())
    return _nominal_to_commands(s)


def radius_fraction(camera: Camera, x: NDArray, y: NDArray) -> NDArray:
    """Distance of pixels ``(x, y)`` from the detector centre over the half-diagonal."""
    cx, cy = camera.centre_px
    return np.hypot(x - cx, y - cy) / (0.5 * math.hypot(camera.width_px, camera.height_px))


def residual_profile(
    residual_px: NDArray, radius_fraction: NDArray, *, bins: Sequence[float] = DEFAULT_RADIUS_BINS
) -> list[dict]:
    """RMS residual per radius bin; ``bins`` are edges in fractions of the half-diagonal."""
    out = []
    for lo, hi in itertools.pairwise(bins):
        sel = (radius_fraction >= lo) & (
            radius_fraction <= hi if hi == bins[-1] else radius_fraction < hi
        )
        n = int(sel.sum())
        rms = float(np.sqrt(np.mean(residual_px[sel] ** 2))) if n else math.nan
        out.append({"r_lo": float(lo), "r_hi": float(hi), "rms_px": rms, "n": n})
    return out


def angle_px(camera: Camera, a: NDArray, b: NDArray) -> NDArray:
    """Angle between directions ``a`` and ``b`` (..., 3) in pixels of ``camera``'s focal length."""
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.sum(a * b, -1)
    return np.arctan2(cross, dot) * camera.f_mm / camera.pitch_mm


def fit_eq2(
    x_px: NDArray, y_px: NDArray, s_ref: NDArray, *, camera: Camera, order: int, surface: str
) -> PolynomialCamera:
    """The eq. (2) model of ``order`` fitted to (x, y) -> s_ref on ``camera``'s detector."""
    return PolynomialCamera.fit(
        x_px,
        y_px,
        s_ref,
        order=order,
        width_px=camera.width_px,
        height_px=camera.height_px,
        pitch_mm=camera.pitch_mm,
        surface=surface,
    )


def _rms(v: NDArray) -> float:
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v * v))) if v.size else math.nan


def fit_coefficients(
    setup: LabSetup,
    *,
    order: int = 2,
    n_grid: int = 15,
    n_frames: int = 10,
    nominal_camera: Camera | None = None,
    surface: str = "direction",
    observation: LabObservation | None = None,
    rng: np.random.Generator | int | None = None,
) -> CoefficientResult:
    """Calibrate eq. (2) on the turntable: grid of positions, K frames each, linear LSQ.

    Parameters
    ----------
    setup : LabSetup
        The bench (sensor, turntable, simulator, mounting).
    order : int
        Polynomial order N (2 is the paper's 12-coefficient model).
    n_grid : int
        Grid positions per axis (``n_grid^2`` in all).
    n_frames : int
        Frames averaged per position.
    nominal_camera : Camera, optional
        Design camera used to lay out the grid (default: the truth's geometry
        without distortion).
    surface : str
        ``"direction"`` (eq. 2 literally) or ``"tangent"``.
    observation : LabObservation, optional
        Reuse measured points (e.g. to compare orders on the same data).
    rng : Generator, int or None
    """
    if surface not in ("direction", "tangent"):
        raise ConfigError(f"unknown surface {surface!r}; allowed: direction, tangent")
    rng = np.random.default_rng(rng)
    truth = setup.camera
    nominal = nominal_camera or truth.replace(
        k1_per_mm2=0.0, k2_per_mm4=0.0, p1=0.0, p2=0.0, tilt_rad=0.0
    )
    if observation is None:
        az, roll = coefficient_grid(nominal, n_grid=n_grid)
        observation = setup.observe(az, roll, n_frames=n_frames, rng=rng)
    ok = np.isfinite(observation.x_px) & np.isfinite(observation.y_px)
    n_terms = len(polynomial_terms(order))
    if ok.sum() < n_terms + 1:
        raise CalibrationError(
            f"order {order} needs > {n_terms} measured positions, got {int(ok.sum())}"
        )
    x, y, s_ref = observation.x_px[ok], observation.y_px[ok], observation.s_nominal[ok]
    model = fit_eq2(x, y, s_ref, camera=truth, order=order, surface=surface)
    res = angle_px(truth, model.pixel_to_vector(x, y), s_ref)
    rf = radius_fraction(truth, x, y)
    # Model error on a dense noise-free grid (mounting known to the simulation only).
    az_v, roll_v = coefficient_grid(nominal, n_grid=41, margin_px=2.0)
    s_nom_v = setup.directions(az_v, roll_v, rng=None)
    s_true_v = setup.mounting.rotation.apply(Mounting.nominal().inv().apply(s_nom_v))
    xv, yv, inside = truth.vector_to_pixel(s_true_v)
    err_v = angle_px(truth, model.pixel_to_vector(xv[inside], yv[inside]), s_nom_v[inside])
    rf_v = radius_fraction(truth, xv[inside], yv[inside])
    return CoefficientResult(
        model=model,
        order=order,
        surface=surface,
        x_px=x,
        y_px=y,
        residual_px=res,
        radius_fraction=rf,
        profile=residual_profile(res, rf),
        rms_px=_rms(res),
        central_rms_px=_rms(res[rf <= 0.5]),
        edge_rms_px=_rms(res[rf > 0.75]),
        validation_rms_px=_rms(err_v),
        validation_profile=residual_profile(err_v, rf_v),
        observation=observation,
    )
