"""Laboratory equipment of the seed paper's ground calibration (sections 3.1, 3.2).

The bench is a two-axis turntable with the star sensor on its inner frame and a
single-star simulator (collimator) fixed in the laboratory.

Frames
------
* Lab frame ``L``: the collimator sits along lab ``+X`` (the direction *toward*
  the simulated star), lab ``+Z`` is up.
* Turntable: the outer axis is lab ``Z`` (azimuth ``A``); the inner axis is the
  *roll axis*, which points along lab ``+X`` at ``A = 0``.  The inner frame
  ``I`` is ``R_lab_from_inner = Rz(A) Rx(roll)`` (active rotations).
* Sensor: mounted with its boresight along the roll axis (``z_cam = X_I``,
  ``x_cam = Y_I``, ``y_cam = Z_I``) up to an unknown mounting rotation
  ``R_cam_from_inner = M_err M0``.

So ``A`` is the angle between the star and the roll axis and ``roll`` turns the
sensor about (nearly) its boresight: the star image runs round a circle whose
centre is the image of the roll axis, i.e. the principal point when the roll
axis is the optical axis (the paper's assumption; a residual misalignment
``e`` moves it by ``f tan e``).

Measurement
-----------
Every procedure takes a :class:`Measure`: ``measure(s_cam, n_frames=K, rng=...)
-> (x_px, y_px)``, the centroids of the star images of the camera-frame
directions ``s_cam`` averaged over ``K`` frames (NaN where not detected).
:class:`PointMeasure` projects with the truth camera and adds Gaussian centroid
noise per frame (:func:`startrack.sky.noisy_centroids`); :class:`ImageMeasure`
renders a frame and centroids it.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from startrack.camera import Camera
from startrack.checks import check_finite
from startrack.errors import CalibrationError, ConfigError
from startrack.sky import noisy_centroids

__all__ = [
    "ARCSEC_PER_RAD",
    "ImageMeasure",
    "LabObservation",
    "LabSetup",
    "Measure",
    "Mounting",
    "PointMeasure",
    "StarSimulator",
    "Turntable",
    "seed_truth_camera",
]

ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0

# Nominal mounting: camera z along the roll axis (inner X), x along inner Y,
# y along inner Z; rows of the matrix are the camera axes in the inner frame.
_M0 = Rotation.from_matrix(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]))


def seed_truth_camera(*, corner_distortion_px: float = 2.0) -> Camera:
    """The seed camera with radial distortion ``k1`` reaching a given size at the corner.

    ``k1`` is chosen so that at the detector corner farthest from the principal
    point the eq. (4) correction ``|x_u - x_d|`` is ``corner_distortion_px``
    (positive ``k1``: barrel distortion).  This is the default simulated sensor
    of ``startrack calibrate ground``.
    """
    cam = Camera.seed_default()
    corners_x = np.array([-0.5, cam.width_px - 0.5])
    corners_y = np.array([-0.5, cam.height_px - 0.5])
    xm, ym = cam.pixel_to_focal(*np.meshgrid(corners_x, corners_y))
    r_mm = float(np.max(np.hypot(xm - cam.x0_mm, ym - cam.y0_mm)))
    k1 = corner_distortion_px * cam.pitch_mm / r_mm**3
    return cam.replace(k1_per_mm2=k1)


class Measure(ABC):
    """What a procedure needs from the sensor: averaged centroids of star images.

    A sensor model holds ``camera`` (the truth) and implements
    :meth:`_centroids`; calling it validates the request once for all models.
    """

    camera: Camera

    def __call__(
        self,
        s_cam: NDArray[np.float64],
        *,
        n_frames: int,
        rng: np.random.Generator,
        together: bool = False,
        magnitudes_mag: ArrayLike | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Centroids (px) of the directions ``s_cam`` (N, 3), averaged over ``n_frames``.

        ``together=False`` images each direction in its own exposure (the lab's
        single-star simulator); ``together=True`` puts all in one frame (sky).
        ``magnitudes_mag`` (scalar or N) are the stars' magnitudes where the
        sensor model uses them (image level).  NaN where a star was not measured.
        """
        s = np.atleast_2d(np.asarray(s_cam, dtype=float))
        return self._centroids(s, _check_frames(n_frames), rng, together, magnitudes_mag)

    @abstractmethod
    def _centroids(self, s, n_frames, rng, together, magnitudes_mag):
        """The model's centroids of the (N, 3) directions ``s`` (validated)."""


@dataclass(frozen=True, kw_only=True)
class PointMeasure(Measure):
    """Point-level sensor: truth projection plus Gaussian centroid noise per frame.

    Parameters
    ----------
    camera : Camera
        The true sensor.
    sigma_px : float
        Per-frame, per-axis centroid noise, px (the seed paper uses 0.1 px).
    """

    camera: Camera
    sigma_px: float = 0.1

    def __post_init__(self) -> None:
        check_finite("sigma_px", self.sigma_px, low=0.0)

    def _centroids(self, s, n_frames, rng, together, magnitudes_mag):
        x, y, inside = self.camera.vector_to_pixel(s)
        # Average K independent frames, as the paper does (kept literal: the
        # draws are cheap and the same rng stream serves image-level runs).
        xm, ym = noisy_centroids(x, y, sigma_px=self.sigma_px, n_frames=n_frames, rng=rng)
        return np.where(inside, xm, np.nan), np.where(inside, ym, np.nan)


@dataclass(frozen=True, kw_only=True)
class ImageMeasure(Measure):
    """Image-level sensor: render a frame with ``startrack.render``, centroid it.

    Each frame is rendered from the truth camera with the star(s) at the given
    directions, centroided with :func:`startrack.centroid.find_stars`, and the
    detection nearest each true position (within ``match_radius_px``) is kept;
    the centroids of the ``n_frames`` frames are averaged.

    Parameters
    ----------
    camera : Camera
        The true sensor.
    magnitude_mag : float
        Star magnitude used when the caller gives none, mag.
    exposure_s : float
        Exposure time, s.
    match_radius_px : float
        Largest distance between a detection and the true image, px.
    render_options : dict
        Extra keyword arguments for the renderer.
    """

    camera: Camera
    magnitude_mag: float = 4.0
    exposure_s: float = 0.1
    match_radius_px: float = 3.0
    render_options: dict = field(default_factory=dict)

    def _centroids(self, s, n_frames, rng, together, magnitudes_mag):
        from startrack.calibrate.ground._image import measure_image

        return measure_image(
            self, s, n_frames=n_frames, rng=rng, together=together, magnitudes_mag=magnitudes_mag
        )


def _check_frames(n_frames: int) -> int:
    if isinstance(n_frames, bool) or int(n_frames) != n_frames or n_frames < 1:
        raise ConfigError(f"n_frames must be a positive integer, got {n_frames!r}")
    return int(n_frames)


@dataclass(frozen=True, kw_only=True)
class Turntable:
    """A two-axis turntable: outer azimuth axis (lab Z) and inner roll axis.

    Parameters
    ----------
    angle_error_arcsec : float
        1-sigma random positioning error of each axis per commanded position, arcsec.
    wobble_arcsec : float
        1-sigma random tilt of the roll axis per position (bearing wobble), arcsec.
    """

    angle_error_arcsec: float = 1.0
    wobble_arcsec: float = 0.5

    def rotation(
        self,
        azimuth_rad: ArrayLike,
        roll_rad: ArrayLike,
        *,
        rng: np.random.Generator | None = None,
    ) -> Rotation:
        """``R_lab_from_inner`` for commanded angles; with ``rng``, the actual one (errors)."""
        a = np.atleast_1d(np.asarray(azimuth_rad, dtype=float))
        r = np.atleast_1d(np.asarray(roll_rad, dtype=float))
        a, r = np.broadcast_arrays(a, r)
        zeros = np.zeros_like(a)
        wobble = Rotation.from_rotvec(np.stack([zeros, zeros, zeros], -1))
        if rng is not None:
            e = self.angle_error_arcsec / ARCSEC_PER_RAD
            a = a + rng.normal(0.0, e, a.shape)
            r = r + rng.normal(0.0, e, r.shape)
            w = rng.normal(0.0, self.wobble_arcsec / ARCSEC_PER_RAD, (a.size, 2))
            wobble = Rotation.from_rotvec(np.stack([zeros, w[:, 0], w[:, 1]], -1))
        outer = Rotation.from_euler("z", a[:, None])
        inner = Rotation.from_euler("x", r[:, None])
        return outer * wobble * inner


@dataclass(frozen=True, kw_only=True)
class StarSimulator:
    """A single-star simulator (collimator) fixed in the lab.

    Parameters
    ----------
    magnitude_mag : float
        Simulated star magnitude.
    azimuth_rad, elevation_rad : float
        Direction toward the simulator in the lab frame (from lab +X, about lab
        Z, and up toward +Z).
    """

    magnitude_mag: float = 4.0
    azimuth_rad: float = 0.0
    elevation_rad: float = 0.0

    @property
    def direction_lab(self) -> NDArray[np.float64]:
        ca, sa = math.cos(self.azimuth_rad), math.sin(self.azimuth_rad)
        ce, se = math.cos(self.elevation_rad), math.sin(self.elevation_rad)
        return np.array([ce * ca, ce * sa, se])

    def moved(self, *, d_azimuth_rad: float = 0.0, d_elevation_rad: float = 0.0) -> StarSimulator:
        """A copy pointed by the given offsets."""
        return dataclasses.replace(
            self,
            azimuth_rad=self.azimuth_rad + d_azimuth_rad,
            elevation_rad=self.elevation_rad + d_elevation_rad,
        )


@dataclass(frozen=True, kw_only=True)
class Mounting:
    """How the sensor sits on the inner frame: ``R_cam_from_inner = M_err * M0``.

    Parameters
    ----------
    error : Rotation
        The unknown mounting rotation ``M_err`` (in the camera frame).
    """

    error: Rotation = field(default_factory=Rotation.identity)

    @classmethod
    def random(
        cls,
        *,
        misalignment_arcsec: float = 1.0,
        roll_sigma_deg: float | None = 0.5,
        rng: np.random.Generator | int | None = None,
    ) -> Mounting:
        """A random mounting: boresight off the roll axis by ``misalignment_arcsec``
        (1 sigma per axis) and a roll about it of ``roll_sigma_deg`` (1 sigma; the
        operator has aligned the sensor's axes with the turntable's by eye), or
        uniform over 360 deg when ``roll_sigma_deg`` is None."""
        rng = np.random.default_rng(rng)
        if roll_sigma_deg is None:
            roll = rng.uniform(0, 2 * math.pi)
        else:
            roll = rng.normal(0.0, math.radians(roll_sigma_deg))
        tip = rng.normal(0.0, misalignment_arcsec / ARCSEC_PER_RAD, 2)
        err = Rotation.from_rotvec([tip[0], tip[1], 0.0]) * Rotation.from_euler("z", roll)
        return cls(error=err)

    @property
    def rotation(self) -> Rotation:
        """``R_cam_from_inner``."""
        return self.error * _M0

    @staticmethod
    def nominal() -> Rotation:
        """The nominal ``R_cam_from_inner`` (no error) that the operator assumes."""
        return _M0


@dataclass(frozen=True)
class LabObservation:
    """Centroids of one set of commanded turntable positions.

    Attributes
    ----------
    azimuth_rad, roll_rad : ndarray
        Commanded angles.
    x_px, y_px : ndarray
        Centroids averaged over the frames of each position (NaN: not detected).
    s_nominal : ndarray, shape (N, 3)
        Star direction in the nominal sensor frame computed from the commanded
        angles (what the operator knows).
    s_true : ndarray, shape (N, 3)
        True star direction in the camera frame (for checks only).
    """

    azimuth_rad: NDArray[np.float64]
    roll_rad: NDArray[np.float64]
    x_px: NDArray[np.float64]
    y_px: NDArray[np.float64]
    s_nominal: NDArray[np.float64]
    s_true: NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class LabSetup:
    """Turntable + star simulator + mounted sensor.

    Parameters
    ----------
    measure : Measure
        The sensor (point- or image-level); ``measure.camera`` is the truth.
    turntable : Turntable
    simulator : StarSimulator
    mounting : Mounting
    """

    measure: Measure
    turntable: Turntable = field(default_factory=Turntable)
    simulator: StarSimulator = field(default_factory=StarSimulator)
    mounting: Mounting = field(default_factory=Mounting)

    @property
    def camera(self) -> Camera:
        return self.measure.camera

    def with_simulator(self, simulator: StarSimulator) -> LabSetup:
        return dataclasses.replace(self, simulator=simulator)

    def directions(
        self,
        azimuth_rad: ArrayLike,
        roll_rad: ArrayLike,
        *,
        rng: np.random.Generator | None,
    ) -> NDArray[np.float64]:
        """Star directions in the camera frame (true with ``rng``, nominal with None)."""
        table = self.turntable.rotation(azimuth_rad, roll_rad, rng=rng)
        d_inner = table.inv().apply(self.simulator.direction_lab)
        mount = self.mounting.rotation if rng is not None else Mounting.nominal()
        return np.atleast_2d(mount.apply(d_inner))

    def observe(
        self,
        azimuth_rad: ArrayLike,
        roll_rad: ArrayLike,
        *,
        n_frames: int,
        rng: np.random.Generator | int | None,
    ) -> LabObservation:
        """Set each commanded position, image it ``n_frames`` times, average the centroids."""
        rng = np.random.default_rng(rng)
        a = np.atleast_1d(np.asarray(azimuth_rad, dtype=float))
        r = np.atleast_1d(np.asarray(roll_rad, dtype=float))
        a, r = np.broadcast_arrays(a, r)
        s_true = self.directions(a, r, rng=rng)
        s_nom = self.directions(a, r, rng=None)
        x, y = self.measure(
            s_true,
            n_frames=n_frames,
            rng=rng,
            together=False,
            magnitudes_mag=self.simulator.magnitude_mag,
        )
        return LabObservation(
            azimuth_rad=a.copy(),
            roll_rad=r.copy(),
            x_px=np.asarray(x, dtype=float),
            y_px=np.asarray(y, dtype=float),
            s_nominal=s_nom,
            s_true=s_true,
        )


def require_points(x: NDArray, y: NDArray, *, minimum: int, what: str) -> NDArray[np.bool_]:
    """Mask of finite points; raise :class:`CalibrationError` when fewer than ``minimum``."""
    ok = np.isfinite(x) & np.isfinite(y)
    if int(ok.sum()) < minimum:
        raise CalibrationError(
            f"{what}: only {int(ok.sum())} star images were measured, need >= {minimum} "
            "(star outside the field or not detected)"
        )
    return ok


def as_sequence(values: float | Sequence[float]) -> tuple[float, ...]:
    """A float or a sequence of floats as a tuple."""
    if np.ndim(values) == 0:
        return (float(values),)  # type: ignore[arg-type]
    return tuple(float(v) for v in values)  # type: ignore[union-attr]
