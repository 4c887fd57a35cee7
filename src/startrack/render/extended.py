"""Extended bodies in a rendered frame: the Moon and the Sun as lit disks, the Earth.

These are added to the expected-electron image before the detector model,
so they saturate (full well, ADC top) as a real sensor does, and the stars
and planets behind them are hidden (:func:`occulted`).

The Moon (and the Sun, fully lit) -- :class:`Disk`
    A sphere of apparent angular radius ``r`` (``asin(R / d)`` from the
    observer: from low orbit the Moon's direction moves by its ~1 deg
    parallax and its radius by ~2 %).  In the plane of the sky, with ``p``
    toward the bright limb (the Sun's direction, position angle
    :func:`startrack.sky.bodies.bright_limb_position_angle_rad`) and ``q``
    across, both in units of ``r``, a point of the disk is sunlit when
    ``p >= -cos(a) sqrt(1 - q^2)`` (``a`` the phase angle): the terminator
    is that ellipse, and the lit area is the illuminated fraction
    ``(1 + cos a)/2`` of the disk.  The lit part has a uniform surface
    brightness (the Moon shows almost no limb darkening: Lommel-Seeliger
    scattering), set so that its total equals the Moon's V magnitude
    (:func:`startrack.sky.bodies.moon_magnitude`); the dark part has the
    earthshine's (see :mod:`startrack.render.environment`).  Edges (limb and
    terminator) are antialiased by the distance to the edge in pixels, and
    the disk is then convolved with the PSF.
The Earth -- :class:`EarthView`
    From a spacecraft position, every pixel's ray is intersected with the
    Earth's sphere (WGS 84 equatorial radius); a ray that hits the day side
    sees a Lambertian surface of albedo ``A`` (default 0.3, the Bond albedo:
    clouds, oceans and land averaged), radiance ``A E_sun cos(i) / pi`` with
    ``i`` the solar incidence at the point; the night side is dark (airglow,
    ~20 mag/arcsec^2, and city lights are left out) but still hides the stars
    behind it.  The limb is the solid Earth's (the sunlit atmosphere above
    it, bright to ~100 km on the day side, is in the exclusion's limb
    altitude, not drawn).

Surface brightness becomes electrons per pixel through the pixel's solid
angle, ``(pitch / f)^2 cos^3(theta)`` at field angle ``theta`` (a pinhole's;
distortion changes it by < 1 % over a star tracker's field), so the sum of a
disk's electrons over the pixels is its magnitude's electrons
(:mod:`startrack.render.photometry`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

__all__ = ["Disk", "EarthView", "add_disk", "add_earth", "occulted"]


@dataclass(frozen=True)
class Disk:
    """A sunlit sphere seen from the observer, in the camera frame.

    Attributes
    ----------
    name : str
        ``"moon"`` or ``"sun"``.
    direction_cam : ndarray, shape (3,)
        Unit vector to its centre (apparent direction rotated into the camera frame).
    radius_rad : float
        Apparent angular radius, rad.
    bright_limb_cam : ndarray, shape (3,)
        Unit vector in the plane of the sky at the centre, toward the bright
        limb (the Sun's direction projected); any for a fully lit disk.
    phase_angle_rad : float
        Sun-body-observer angle (0: full).
    lit_e_per_sr : float
        Surface brightness of the sunlit part, electrons per steradian in the exposure.
    dark_e_per_sr : float
        Surface brightness of the unlit part (earthshine), e-/sr.
    """

    name: str
    direction_cam: NDArray[np.float64]
    radius_rad: float
    bright_limb_cam: NDArray[np.float64]
    phase_angle_rad: float
    lit_e_per_sr: float
    dark_e_per_sr: float = 0.0

    @property
    def solid_angle_sr(self) -> float:
        """Solid angle of the whole disk, ``2 pi (1 - cos r)``, sr."""
        return 2.0 * math.pi * (1.0 - math.cos(self.radius_rad))


@dataclass(frozen=True)
class EarthView:
    """The Earth seen from a spacecraft, in the camera frame.

    Attributes
    ----------
    position_cam_km : ndarray, shape (3,)
        Spacecraft position relative to Earth's centre, camera axes, km.
    sun_cam : ndarray, shape (3,)
        Unit vector to the Sun, camera axes.
    radius_km : float
        The Earth's radius, km.
    normal_e_per_sr : float
        Radiance of the day side under a Sun at the zenith, e-/sr in the
        exposure (``albedo E_sun / pi`` through the photometry).
    """

    position_cam_km: NDArray[np.float64]
    sun_cam: NDArray[np.float64]
    radius_km: float
    normal_e_per_sr: float

    @property
    def angular_radius_rad(self) -> float:
        return math.asin(min(1.0, self.radius_km / float(np.linalg.norm(self.position_cam_km))))

    @property
    def nadir_cam(self) -> NDArray[np.float64]:
        return -self.position_cam_km / np.linalg.norm(self.position_cam_km)


def _angle(v: NDArray, c: NDArray) -> NDArray:
    """Angle between the rows of ``v`` (unit) and ``c`` (unit), full precision."""
    cross = np.linalg.norm(np.cross(v, c), axis=-1)
    return np.arctan2(cross, v @ c)


def occulted(s_cam: NDArray, disks: list[Disk], earth: EarthView | None) -> NDArray[np.bool_]:
    """Whether each direction (camera frame, (N, 3)) is behind a disk or the Earth."""
    s = np.asarray(s_cam, float).reshape(-1, 3)
    s = s / np.linalg.norm(s, axis=1, keepdims=True)
    hidden = np.zeros(len(s), bool)
    for disk in disks:
        hidden |= _angle(s, disk.direction_cam) < disk.radius_rad
    if earth is not None:
        hidden |= _angle(s, earth.nadir_cam) < earth.angular_radius_rad
    return hidden


@functools.lru_cache(maxsize=2)
def _pixel_rays(camera) -> NDArray[np.float32]:
    """Unit camera-frame vectors of every pixel centre, (H, W, 3) float32 (cached per camera)."""
    h, w = camera.height_px, camera.width_px
    yy, xx = np.mgrid[0:h, 0:w]
    v = camera.pixel_to_vector(xx.ravel().astype(float), yy.ravel().astype(float))
    out = np.asarray(v, np.float32).reshape(h, w, 3)
    out.flags.writeable = False
    return out


def _box_rays(camera, x0: int, x1: int, y0: int, y1: int) -> NDArray[np.float64]:
    yy, xx = np.mgrid[y0:y1, x0:x1]
    v = camera.pixel_to_vector(xx.ravel().astype(float), yy.ravel().astype(float))
    return np.asarray(v, float).reshape(y1 - y0, x1 - x0, 3)


def _pixel_rad(camera) -> float:
    return float(camera.pitch_mm / camera.f_mm)


def _blur(box: NDArray, psf, field_angle_deg: float) -> NDArray:
    """``box`` convolved with the PSF at ``field_angle_deg`` (flux kept).

    The PSF's own pixel-integrated stamp is the kernel; a separable one (the
    Gaussian: rank 1 to 1e-9) is applied as two 1-D passes, ~10x faster than
    the FFT on a full frame.
    """
    from scipy.signal import fftconvolve

    radius = math.ceil(psf.radius_px(field_angle_deg))
    n = 2 * radius + 1
    kernel = psf.draw(
        np.array([float(radius)]),
        np.array([float(radius)]),
        x0_px=np.array([0]),
        y0_px=np.array([0]),
        nx=n,
        ny=n,
        field_angle_deg=np.array([field_angle_deg]),
    )[0]
    kernel /= kernel.sum()
    u, sv, vt = np.linalg.svd(kernel)
    if sv[1] <= 1e-9 * sv[0]:
        ky, kx = u[:, 0] * math.sqrt(sv[0]), vt[0] * math.sqrt(sv[0])
        out = ndimage.convolve1d(box, ky, axis=0, mode="constant")
        return ndimage.convolve1d(out, kx, axis=1, mode="constant")
    return fftconvolve(box, kernel, mode="same")


def _paste(canvas: NDArray[np.float32], box: NDArray, x0: int, y0: int) -> float:
    """Add ``box`` at ``(x0, y0)`` into ``canvas`` (clipped); the electrons added."""
    h, w = canvas.shape
    bh, bw = box.shape
    cx0, cy0 = max(x0, 0), max(y0, 0)
    cx1, cy1 = min(x0 + bw, w), min(y0 + bh, h)
    if cx1 <= cx0 or cy1 <= cy0:
        return 0.0
    part = box[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0]
    canvas[cy0:cy1, cx0:cx1] += part.astype(np.float32)
    return float(part.sum())


def add_disk(canvas: NDArray[np.float32], disk: Disk, camera, psf) -> float:
    """Draw a lit disk into ``canvas`` (expected electrons); returns the electrons on the detector.

    Nothing is drawn when the disk is behind the camera or off the detector
    grown by its PSF.
    """
    c = np.asarray(disk.direction_cam, float)
    if c[2] <= 0:
        return 0.0
    xc, yc, _ = camera.vector_to_pixel(c[None, :])
    xc, yc = float(xc[0]), float(yc[0])
    pix = _pixel_rad(camera)
    field_deg = math.degrees(math.acos(min(1.0, c[2])))
    pad = math.ceil(psf.radius_px(field_deg)) + 2
    # The local scale is at most 1/cos^2 larger than on axis: a safe half-size.
    half = math.ceil(math.tan(disk.radius_rad) / pix / c[2] ** 2) + pad
    h, w = camera.height_px, camera.width_px
    x0, y0 = math.floor(xc) - half, math.floor(yc) - half
    x1, y1 = x0 + 2 * half + 1, y0 + 2 * half + 1
    if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
        return 0.0
    v = _box_rays(camera, x0, x1, y0, y1).reshape(-1, 3)
    cos_t = v[:, 2]
    # The pixel's angular size (between its radial cos^2 and tangential cos scales).
    pix_local = pix * cos_t**1.5
    d = _angle(v, c)
    cover = np.clip((disk.radius_rad - d) / pix_local + 0.5, 0.0, 1.0)
    if disk.phase_angle_rad > 0:
        e_p = np.asarray(disk.bright_limb_cam, float)
        e_q = np.cross(c, e_p)
        w_t = v / (v @ c)[:, None]  # gnomonic projection on the tangent plane at c
        tr = math.tan(disk.radius_rad)
        p, q = (w_t @ e_p) / tr, np.clip((w_t @ e_q) / tr, -1.0, 1.0)
        edge = p + math.cos(disk.phase_angle_rad) * np.sqrt(1.0 - q * q)
        lit = np.clip(edge * disk.radius_rad / pix_local + 0.5, 0.0, 1.0)
    else:
        lit = 1.0
    omega = pix * pix * cos_t**3
    sb = lit * disk.lit_e_per_sr + (1.0 - lit) * disk.dark_e_per_sr
    box = (cover * sb * omega).reshape(y1 - y0, x1 - x0)
    return _paste(canvas, _blur(box, psf, field_deg), x0, y0)


def add_earth(canvas: NDArray[np.float32], earth: EarthView, camera, psf) -> float:
    """Draw the Earth into ``canvas``; the electrons on the detector (0 when out of view)."""
    rays = _pixel_rays(camera)
    h, w = canvas.shape
    n0, n1, n2 = (np.float32(c) for c in earth.nadir_cam)
    rho = earth.angular_radius_rad
    pix = _pixel_rad(camera)
    pad = math.ceil(psf.radius_px(0.0)) + 2
    cos_nadir = rays[..., 0] * n0 + rays[..., 1] * n1 + rays[..., 2] * n2
    near = cos_nadir > np.float32(math.cos(min(math.pi, rho + 3 * pad * pix)))
    if not near.any():
        return 0.0
    rows, cols = np.flatnonzero(near.any(axis=1)), np.flatnonzero(near.any(axis=0))
    y0, y1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, h)
    x0, x1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, w)
    v = rays[y0:y1, x0:x1].reshape(-1, 3)
    cos_n = cos_nadir[y0:y1, x0:x1].ravel()
    cos_t = v[:, 2]
    # float32 throughout: 1e-7 rad in angle, ~2 km at the limb's ray-sphere
    # intersection, far below a pixel and the Lambert shading's scale.
    scale = np.float32(pix) * cos_t * np.sqrt(cos_t)  # the pixel's angular size
    theta = np.arccos(np.clip(cos_n, -1.0, 1.0))
    cover = np.clip((np.float32(rho) - theta) / scale + np.float32(0.5), 0.0, 1.0)
    # Every pixel of the box at once (rays that miss have cover 0): cheaper than
    # gathering the hits when the Earth fills much of the frame.
    r = np.asarray(earth.position_cam_km, np.float32)
    sun = np.asarray(earth.sun_cam, np.float32)
    rd = v @ r
    disc = np.maximum(rd * rd - np.float32(float(r @ r) - earth.radius_km**2), 0.0)
    along = -rd - np.sqrt(disc)  # the near intersection (the limb point for grazing rays)
    cos_i = (np.float32(r @ sun) + along * (v @ sun)) / np.float32(earth.radius_km)
    radiance = np.float32(earth.normal_e_per_sr * pix * pix)
    box = cover * np.maximum(cos_i, 0.0) * (radiance * cos_t**3)
    if not box.any():
        return 0.0  # the night side: dark (it still hides the stars behind it)
    return _paste(canvas, _blur(box.reshape(y1 - y0, x1 - x0), psf, 0.0), x0, y0)
