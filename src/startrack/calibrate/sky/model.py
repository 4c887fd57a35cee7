"""The night-sky calibration model: stars, projection, absorbed refraction, pixel phase.

Observations are measured centroids ``(x_px, y_px)`` with their 1-sigma
``sigma_px`` and, for each, the direction of its catalog star in the frame's
"world" axes (ICRS, apparent ICRS, or the observed East-North-Up of a ground
site: :mod:`startrack.calibrate.sky.directions`).  The model maps a world
direction ``u`` of frame ``k`` to a pixel::

    s = R_k u                      R_k = R(delta_k) R0_k: the frame's attitude
    t = (s_x, s_y) / s_z           tangent-plane coordinates on the camera axis
    t' = t - e_k (t . d_k) d_k     first-order differential refraction (absorbed)
    (x, y) = camera(t', 1)         startrack.camera.Camera.vector_to_pixel

``e_k, d_k = (cos phi_k, sin phi_k)`` is refraction's first-order effect when
it is not modelled: a compression by ``e_k`` along the image direction
``phi_k`` of the vertical.  Refraction ``R = A tan z`` shrinks a small field
by ``A`` horizontally and by ``A sec^2 z`` vertically, i.e. by ``A``
everywhere (which the focal length absorbs, as for any lens calibrated on
the ground) plus ``e = A tan^2 z`` along the vertical: two parameters a frame.

The measured centroids carry the centroider's pixel-phase ("S-curve") bias,
which for undersampled stars pulls every position toward its pixel centre:
``x_measured = x_true + a_x sin(2 pi x_true)`` to first order (the PSF is
symmetric, so the bias is odd in the sub-pixel phase and one harmonic holds
it: the second is below a millipixel on the ESA frames, whose stars have a
0.5 px Gaussian sigma).  ``a_x, a_y`` are fitted with the camera when asked.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.camera import Camera
from startrack.identified import IdentifiedStars, per_star

__all__ = [
    "CAMERA_PARAMETERS",
    "SkyStars",
    "compress_tangent",
    "pixel_phase_bias",
    "predict_pixels",
    "uncompress_tangent",
]

#: Camera parameters fitted by each ``--model``.
CAMERA_PARAMETERS = {
    "radial": ("f_mm", "x0_mm", "y0_mm", "k1_per_mm2", "k2_per_mm4"),
    "brown": ("f_mm", "x0_mm", "y0_mm", "k1_per_mm2", "k2_per_mm4", "p1", "p2"),
}


@dataclass(frozen=True, kw_only=True)
class SkyStars(IdentifiedStars):
    """Identified stars of several frames (flat arrays of length N).

    Attributes
    ----------
    frame : ndarray of int
        Frame position ``0 .. n_frames - 1`` of each star.
    x_px, y_px : ndarray
        Measured (distorted) centroid, px.
    sigma_px : ndarray
        Reported 1-sigma per axis, px.
    world : ndarray, shape (N, 3)
        Unit direction of the star in its frame's world axes.
    mag : ndarray
        Catalog magnitude, mag (NaN when unknown).
    hip : ndarray of int
        Catalog id (-1 when unknown).
    phase_x_px, phase_y_px : ndarray or None
        Where the pixel-phase bias is evaluated: the star's true (model)
        position; None: the measured one.  Evaluating the bias at the
        measured position would attenuate it by ``exp(-2 pi^2 sigma^2)``
        (0.8 at 0.1 px of noise), since noise scrambles the phase.

    The table type and its validation are
    :class:`startrack.identified.IdentifiedStars`'s.
    """

    world: NDArray[np.float64] = field(
        metadata=per_star("unit", columns=("ux_world", "uy_world", "uz_world"))
    )
    mag: NDArray[np.float64] = field(metadata=per_star("float"))
    phase_x_px: NDArray[np.float64] | None = field(default=None, metadata=per_star("float"))
    phase_y_px: NDArray[np.float64] | None = field(default=None, metadata=per_star("float"))

    what: ClassVar[str] = "sky stars"

    def phase_bias(self, amplitude_px: Sequence[float]) -> tuple[NDArray, NDArray]:
        """The pixel-phase bias of every star for amplitudes ``(a_x, a_y)``, px."""
        px = self.x_px if self.phase_x_px is None else self.phase_x_px
        py = self.y_px if self.phase_y_px is None else self.phase_y_px
        return pixel_phase_bias(px, py, amplitude_px)


def compress_tangent(s: NDArray, e: NDArray, phi: NDArray) -> NDArray:
    """Camera-frame directions ``(N, 3)`` with the tangent plane compressed by ``e`` along ``phi``.

    Returns ``(t', 1)`` (not normalised) with ``t' = t - e (t . d) d``.
    """
    t = s[:, :2] / s[:, 2:3]
    d = np.stack([np.cos(phi), np.sin(phi)], -1)
    along = np.sum(t * d, axis=1)
    t = t - (e * along)[:, None] * d
    return np.concatenate([t, np.ones((t.shape[0], 1))], axis=1)


def uncompress_tangent(s: NDArray, e: float, phi: float) -> NDArray:
    """The inverse of :func:`compress_tangent` for one frame: ``t = t' + e/(1-e) (t'.d) d``."""
    t = s[:, :2] / s[:, 2:3]
    d = np.array([math.cos(phi), math.sin(phi)])
    t = t + (e / (1.0 - e) * (t @ d))[:, None] * d
    return np.concatenate([t, np.ones((t.shape[0], 1))], axis=1)


def pixel_phase_bias(x_px: NDArray, y_px: NDArray, amplitude_px: Sequence[float]):
    """The centroider's pixel-phase bias ``(a_x sin(2 pi x), a_y sin(2 pi y))``, px."""
    ax, ay = amplitude_px
    return ax * np.sin(2.0 * math.pi * x_px), ay * np.sin(2.0 * math.pi * y_px)


def predict_pixels(
    stars: SkyStars,
    camera: Camera,
    attitudes: Rotation,
    *,
    refraction: NDArray | None = None,
) -> tuple[NDArray, NDArray]:
    """Model (true) pixel positions of ``stars``; NaN where the camera does not image them.

    Parameters
    ----------
    stars : SkyStars
    camera : Camera
    attitudes : Rotation
        ``R_cam_from_world`` of each frame (a stack).
    refraction : ndarray (n_frames, 2), optional
        Absorbed compression ``e`` and its direction ``phi`` (rad) per frame.
    """
    m = attitudes.as_matrix().reshape(-1, 3, 3)
    s = np.einsum("nij,nj->ni", m[stars.frame], stars.world)
    if refraction is not None and np.any(refraction[:, 0]):
        s = compress_tangent(s, refraction[stars.frame, 0], refraction[stars.frame, 1])
    x, y, _ = camera.vector_to_pixel(s)
    return x, y


class ParameterSpace:
    """Normalised parameter vector <-> camera, pixel phase, attitudes, refraction terms.

    Layout: the camera parameters of ``names``, then (with ``phase``) the
    pixel-phase amplitudes ``a_x, a_y``, then per frame a rotation vector
    (and with ``absorb`` the compression ``e`` and its direction ``phi``).
    Every entry is an offset from the start in a unit of order one for this
    problem (the focal length in 10 um, the principal point and the rotations
    in pixels, distortion as 1e-3 of the edge radius, the phase in 0.01 px,
    the compression in 1e-4 and its direction in 0.1 rad), so that the
    trust region and the finite-difference steps treat them alike.

    Parameters
    ----------
    camera : Camera
        The start (its other parameters stay fixed).
    attitudes : Rotation
        Start ``R_cam_from_world`` of each frame.
    names : sequence of str
        Fitted camera parameters.
    absorb : bool
        Fit the per-frame compression.
    phase : bool
        Fit the pixel-phase amplitudes.
    refraction0 : ndarray (n_frames, 2), optional
        Start ``(e, phi)`` per frame.
    phase0 : sequence of 2 float, optional
        Start ``(a_x, a_y)``, px.
    """

    def __init__(
        self,
        camera: Camera,
        attitudes: Rotation,
        names: Sequence[str],
        *,
        absorb: bool,
        phase: bool,
        refraction0: NDArray | None = None,
        phase0: Sequence[float] | None = None,
    ) -> None:
        self.camera0 = camera
        self.names = tuple(names)
        self.att0 = attitudes
        self.n_frames = len(attitudes)
        self.absorb = absorb
        self.phase = phase
        r_mm = 0.5 * math.hypot(camera.width_px, camera.height_px) * camera.pitch_mm
        unit = {
            "f_mm": 1e-2,
            "x0_mm": camera.pitch_mm,
            "y0_mm": camera.pitch_mm,
            "k1_per_mm2": 1e-3 / r_mm**2,
            "k2_per_mm4": 1e-3 / r_mm**4,
            "p1": 1e-3 / r_mm,
            "p2": 1e-3 / r_mm,
        }
        self.cam_unit = np.array([unit[n] for n in self.names])
        self.cam0 = np.array([getattr(camera, n) for n in self.names], float)
        self.phase0 = np.zeros(2) if phase0 is None else np.asarray(phase0, float)
        self.phase_unit = 0.01
        self.rot_unit = camera.pitch_mm / camera.f_mm
        self.ref0 = np.zeros((self.n_frames, 2)) if refraction0 is None else np.array(refraction0)
        self.ref_unit = np.array([1e-4, 0.1])
        self.n_cam = len(self.names)
        self.n_global = self.n_cam + (2 if phase else 0)
        self.per_frame = 3 + (2 if absorb else 0)
        self.size = self.n_global + self.per_frame * self.n_frames

    # ------------------------------------------------------------------ unpacking
    def camera(self, theta: NDArray) -> Camera:
        values = self.cam0 + theta[: self.n_cam] * self.cam_unit
        return self.camera0.replace(
            **{n: float(v) for n, v in zip(self.names, values, strict=True)}
        )

    def phase_px(self, theta: NDArray) -> NDArray:
        """Pixel-phase amplitudes ``(a_x, a_y)``, px."""
        if not self.phase:
            return self.phase0
        return self.phase0 + theta[self.n_cam : self.n_global] * self.phase_unit

    def frame_block(self, theta: NDArray) -> NDArray:
        return theta[self.n_global :].reshape(self.n_frames, self.per_frame)

    def attitudes(self, theta: NDArray) -> Rotation:
        rv = self.frame_block(theta)[:, :3] * self.rot_unit
        return Rotation.from_rotvec(rv) * self.att0

    def refraction(self, theta: NDArray) -> NDArray:
        """(n_frames, 2): compression ``e`` and direction ``phi`` (rad); zeros when not fitted."""
        if not self.absorb:
            return self.ref0
        return self.ref0 + self.frame_block(theta)[:, 3:] * self.ref_unit

    # ------------------------------------------------------------------ model
    def project(self, stars: SkyStars, theta: NDArray) -> tuple[NDArray, NDArray]:
        """Model true pixels of ``stars`` at ``theta`` (through the distortion's inverse)."""
        m = self.attitudes(theta).as_matrix().reshape(-1, 3, 3)
        s = np.einsum("nij,nj->ni", m[stars.frame], stars.world)
        x, y, _ = self.camera(theta).vector_to_pixel(self._compressed(stars, s, theta))
        return x, y

    def residuals_px(self, stars: SkyStars, theta: NDArray) -> tuple[NDArray, NDArray]:
        """Measured (phase-corrected) minus model position in the image, px (exact)."""
        x, y = self.project(stars, theta)
        bx, by = stars.phase_bias(self.phase_px(theta))
        return stars.x_px - bx - x, stars.y_px - by - y

    def fit_residuals_px(self, stars: SkyStars, theta: NDArray) -> tuple[NDArray, NDArray]:
        """The same in the undistorted focal plane (in pixels): what the fit minimises.

        Eq. (4) maps a measured point to its undistorted place explicitly,
        while the model's image point needs the Newton-solved inverse: the
        residual between the measured point's undistorted place and the
        model's pinhole image is the image residual times the distortion's
        local scale, within ``|k1| r^2`` (2e-3 at the ESA frames' corner) of
        one, a change of the weights that biases nothing and costs a fifth
        of the time.
        """
        cam = self.camera(theta)
        bx, by = stars.phase_bias(self.phase_px(theta))
        um, vm = cam.undistort(*cam.pixel_to_focal(stars.x_px - bx, stars.y_px - by))
        m = self.attitudes(theta).as_matrix().reshape(-1, 3, 3)
        s = np.einsum("nij,nj->ni", m[stars.frame], stars.world)
        s = self._compressed(stars, s, theta)
        pinhole = (
            cam
            if not cam.has_distortion
            else cam.replace(k1_per_mm2=0.0, k2_per_mm4=0.0, p1=0.0, p2=0.0)
        )
        u, v = pinhole.vector_to_focal(s)
        return (um - u) / cam.pitch_mm, (vm - v) / cam.pitch_mm

    def _compressed(self, stars: SkyStars, s: NDArray, theta: NDArray) -> NDArray:
        refr = self.refraction(theta)
        if not np.any(refr[:, 0]):
            return s
        return compress_tangent(s, refr[stars.frame, 0], refr[stars.frame, 1])

    # ------------------------------------------------------------------ layout
    def column_frame(self) -> NDArray[np.int64]:
        """Frame of each column (-1: a global parameter, touching every row)."""
        return np.concatenate(
            [np.full(self.n_global, -1), np.repeat(np.arange(self.n_frames), self.per_frame)]
        )

    def physical_scale(self) -> NDArray:
        """Normalised -> physical units of every column (rotations in rad, phase in px)."""
        per = [self.rot_unit] * 3 + (list(self.ref_unit) if self.absorb else [])
        glob = [*self.cam_unit, *([self.phase_unit] * (2 if self.phase else 0))]
        return np.concatenate([glob, np.tile(per, self.n_frames)])

    def refraction_columns(self) -> NDArray[np.int64]:
        """Columns of each frame's compression ``e`` (empty when not fitted)."""
        if not self.absorb:
            return np.zeros(0, np.int64)
        return self.n_global + 3 + self.per_frame * np.arange(self.n_frames)

    def phase_columns(self) -> NDArray[np.int64]:
        return np.arange(self.n_cam, self.n_global)


class TracelessSpace(ParameterSpace):
    """As :class:`ParameterSpace` with a traceless compression ``(u, v)`` (1e-4) per frame.

    ``t' = t - [[u, v], [v, -u]] t / 2`` is linear in ``(u, v)``, so a fit
    from zero has no false minima; its amplitude and axis start the physical
    ``e d d^T`` (``e = 2 |(u, v)|``, ``phi = atan2(v, u) / 2``), whose
    isotropic half the focal length takes meanwhile.
    """

    def __init__(self, camera: Camera, attitudes: Rotation, names: Sequence[str], **kw) -> None:
        super().__init__(camera, attitudes, names, absorb=True, **kw)

    def traceless(self, theta: NDArray) -> NDArray:
        return self.frame_block(theta)[:, 3:] * 1e-4

    def to_physical(self, theta: NDArray) -> NDArray:
        """``(e, phi)`` per frame equivalent to the traceless ``(u, v)``."""
        uv = self.traceless(theta)
        return np.column_stack(
            [2.0 * np.hypot(uv[:, 0], uv[:, 1]), 0.5 * np.arctan2(uv[:, 1], uv[:, 0])]
        )

    def _compressed(self, stars: SkyStars, s: NDArray, theta: NDArray) -> NDArray:
        t = s[:, :2] / s[:, 2:3]
        uv = self.traceless(theta)[stars.frame]
        tx = t[:, 0] - 0.5 * (uv[:, 0] * t[:, 0] + uv[:, 1] * t[:, 1])
        ty = t[:, 1] - 0.5 * (uv[:, 1] * t[:, 0] - uv[:, 0] * t[:, 1])
        return np.column_stack([tx, ty, np.ones_like(tx)])

    def project(self, stars: SkyStars, theta: NDArray) -> tuple[NDArray, NDArray]:
        m = self.attitudes(theta).as_matrix().reshape(-1, 3, 3)
        s = np.einsum("nij,nj->ni", m[stars.frame], stars.world)
        x, y, _ = self.camera(theta).vector_to_pixel(self._compressed(stars, s, theta))
        return x, y
