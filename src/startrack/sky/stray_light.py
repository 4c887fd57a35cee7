"""The stray light that bright bodies add to a star tracker outside exclusion.

Outside exclusion a body adds a uniform background through the baffle's
point-source transmittance ``PST(theta)`` = irradiance at the detector /
irradiance on the entrance aperture normal to the source, at off-axis angle
``theta``:

    background [e-/px/s] = sum over bodies of PST(theta) * E * A_px * QE

with ``E`` the body's photon irradiance in the sensor band,
``E = F0 10^(-0.4 m)`` (``F0`` = 1.9e10 photons/s/m^2, the project's zero
point, ``m`` the body's V magnitude: Sun -26.74 at 1 au, Moon and planets from
:mod:`startrack.sky.bodies`), ``A_px`` the pixel area and ``QE`` the
band-averaged quantum efficiency.  The Earth is extended (up to ~70 deg in
radius from low orbit), so its contribution integrates ``PST`` over the disk,
``E_det = sum_k PST(theta_k) L_k dOmega_k``, with a Lambertian sunlit
surface of albedo 0.3, ``L = 0.3 E_sun cos(i) / pi`` (``i`` the solar
incidence; night side dark), on a 20 x 40 polar grid in the disk.

:class:`PointSourceTransmittance` is a table interpolated linearly in
``log10 PST`` against the off-axis angle.  Its default is a generic two-stage
baffle: 1e-3 at 10 deg falling a decade per 5 deg to 1e-8 at 35 deg, 1e-9 from
45 deg and 1e-10 at 90 deg; the order of magnitude that published star
sensor baffles reach (attenuation ~1e-9 beyond the exclusion angle:
Haghshenas & Johari 2014, SPIE 9264 92641R; Donati 1990, SPIE 1165;
Marciniak et al. 2013, SSC13-III-8).  Beyond 90 deg the source is behind the
entrance aperture's plane and reaches the baffle only by scattering off the
spacecraft: the default falls to 1e-12 at 120 deg and holds (a Sun behind
the sensor then adds 0.1 e-/px/s, against 40 of zodiacal light).  Replace it
with the sensor's measured curve.  :func:`stray_light_gradient` gives the
linear gradient across the frame in the detector's ``sky_gradient`` convention.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.checks import check_table
from startrack.errors import ConfigError
from startrack.sky.apparent_place import angle_between_rad
from startrack.sky.bodies import EARTH_RADIUS_KM, SUN_V_MAG_AT_1AU
from startrack.sky.exclusion import unit_vectors

if TYPE_CHECKING:
    from startrack.camera import Camera

__all__ = [
    "EARTH_ALBEDO",
    "PointSourceTransmittance",
    "earth_stray_light_e_per_px_s",
    "photon_irradiance",
    "stray_light_e_per_px_s",
    "stray_light_gradient",
]

#: Earth's Lambertian albedo for the stray-light integral (Bond albedo ~0.3).
EARTH_ALBEDO = 0.3
_ZERO_POINT = 1.9e10  # photons s^-1 m^-2 for mag 0 (docs/conventions.md)


_DEFAULT_PST_DEG = (10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 60.0, 90.0, 120.0, 180.0)
_DEFAULT_PST = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 3e-9, 1e-9, 5e-10, 1e-10, 1e-12, 1e-12)


@dataclass(frozen=True)
class PointSourceTransmittance:
    """Baffle point-source transmittance against off-axis angle (immutable table).

    Parameters
    ----------
    off_axis_deg : tuple of float
        Increasing off-axis angles, deg (the first is the smallest angle the
        table covers: nearer bodies are in or near the field and get its PST).
    pst : tuple of float
        PST at those angles, > 0 (irradiance at the detector / irradiance on
        the aperture).  Interpolated linearly in log10, constant beyond the ends.
    """

    off_axis_deg: tuple[float, ...] = field(default=_DEFAULT_PST_DEG)
    pst: tuple[float, ...] = field(default=_DEFAULT_PST)

    def __post_init__(self) -> None:
        deg, pst = check_table(
            "off_axis_deg",
            self.off_axis_deg,
            "pst",
            self.pst,
            x_low=0.0,
            x_high=180.0,
            unit=" deg",
        )
        if not all(math.isfinite(p) and p > 0 for p in pst):
            raise ConfigError(f"pst values must be finite and > 0, got {pst}")
        object.__setattr__(self, "off_axis_deg", deg)
        object.__setattr__(self, "pst", pst)

    def __call__(self, off_axis_rad: ArrayLike) -> NDArray[np.float64]:
        """PST at off-axis angles (rad)."""
        deg = np.degrees(np.asarray(off_axis_rad, dtype=np.float64))
        return 10.0 ** np.interp(deg, *_pst_table(self))

    def log_slope_per_rad(self, off_axis_rad: ArrayLike) -> NDArray[np.float64]:
        """d ln(PST) / d(theta) of the interpolated table, 1/rad."""
        deg = np.degrees(np.asarray(off_axis_rad, dtype=np.float64))
        x, slopes = _pst_slopes(self)
        i = np.clip(np.searchsorted(x, deg, side="right") - 1, 0, len(slopes) - 1)
        inside = (deg >= x[0]) & (deg <= x[-1])
        return np.where(inside, slopes[i], 0.0)


@functools.lru_cache(maxsize=16)
def _pst_table(pst: PointSourceTransmittance) -> tuple[NDArray, NDArray]:
    """The table's angles (deg) and log10 PST as arrays (made once per table)."""
    deg = np.asarray(pst.off_axis_deg, dtype=np.float64)
    log10 = np.log10(np.asarray(pst.pst, dtype=np.float64))
    deg.flags.writeable = log10.flags.writeable = False
    return deg, log10


@functools.lru_cache(maxsize=16)
def _pst_slopes(pst: PointSourceTransmittance) -> tuple[NDArray, NDArray]:
    """The table's angles (deg) and the slope of ln(PST) per radian in each interval."""
    x = np.asarray(pst.off_axis_deg, dtype=np.float64)
    return x, np.diff(np.log(pst.pst)) / np.radians(np.diff(x))


def photon_irradiance(mag: ArrayLike) -> NDArray[np.float64]:
    """Photon irradiance of a source of magnitude ``mag``, photons s^-1 m^-2."""
    return _ZERO_POINT * 10.0 ** (-0.4 * np.asarray(mag, dtype=np.float64))


def stray_light_e_per_px_s(
    off_axis_rad: ArrayLike,
    mag: ArrayLike,
    *,
    pixel_pitch_mm: float,
    quantum_efficiency: float = 0.6,
    pst: PointSourceTransmittance | None = None,
) -> NDArray[np.float64]:
    """Background from point-like bodies (Sun, Moon, planets), e-/px/s.

    Parameters
    ----------
    off_axis_rad : array_like, shape (...)
        Boresight-body angles, rad.
    mag : array_like, shape (...)
        The bodies' V magnitudes (the Sun: :data:`SUN_V_MAG_AT_1AU` + 5 log10(r / 1 au)).
    pixel_pitch_mm : float
        Pixel pitch, mm.
    quantum_efficiency : float
        Band-averaged QE (default 0.6, the renderer's default).
    pst : PointSourceTransmittance, optional
        Default :class:`PointSourceTransmittance` (generic baffle).

    Returns
    -------
    ndarray, shape (...)
        Electrons per pixel per second (sum over a bodies axis yourself).
    """
    pst = PointSourceTransmittance() if pst is None else pst
    area_m2 = (pixel_pitch_mm * 1e-3) ** 2
    return pst(off_axis_rad) * photon_irradiance(mag) * area_m2 * quantum_efficiency


def earth_stray_light_e_per_px_s(
    boresight: ArrayLike,
    observer_gcrs_position_km: ArrayLike,
    sun_direction: ArrayLike,
    *,
    pixel_pitch_mm: float,
    quantum_efficiency: float = 0.6,
    pst: PointSourceTransmittance | None = None,
    sun_distance_au: ArrayLike = 1.0,
    albedo: float = EARTH_ALBEDO,
    n_radial: int = 20,
    n_azimuth: int = 40,
) -> NDArray[np.float64]:
    """Background from the sunlit Earth (extended, Lambertian), e-/px/s, shape (F,).

    Parameters
    ----------
    boresight, observer_gcrs_position_km, sun_direction : array_like, shape (F, 3) or (3,)
        Boresight unit vectors, spacecraft position (km, from Earth's centre)
        and the Sun's direction.
    pixel_pitch_mm, quantum_efficiency, pst
        As for :func:`stray_light_e_per_px_s`.
    sun_distance_au : array_like
        Earth-Sun distance, au (scales the solar irradiance).
    albedo : float
        Lambertian albedo of the day side (default 0.3).
    n_radial, n_azimuth : int
        Quadrature grid in the disk (midpoints in azimuth and in ``w``, with
        ``t = rho (1 - w^2)`` the angle from nadir); the default resolves the
        PST's decade per 5 deg (0.1 % for a uniform PST).
    """
    pst = PointSourceTransmittance() if pst is None else pst
    b = np.atleast_2d(unit_vectors(boresight, "boresight"))
    r = np.atleast_2d(np.asarray(observer_gcrs_position_km, dtype=np.float64))
    s = np.atleast_2d(unit_vectors(sun_direction, "sun_direction"))
    n = max(len(b), len(r), len(s))
    b, r, s = (np.broadcast_to(x, (n, 3)) for x in (b, r, s))
    dist = np.linalg.norm(r, axis=-1)
    if (dist <= EARTH_RADIUS_KM).any():
        raise ConfigError("observer must be above the Earth's surface")
    # Grid in azimuth phi and w, with the angle from nadir t = rho (1 - w^2): the
    # surface point moves as sqrt(rho - t) near the limb, smooth in w.
    # dOmega = sin t dt dphi with dt = 2 rho w dw; midpoints in w and phi.
    table_deg, table_log10 = _pst_table(pst)
    weighted = np.empty(n)
    _earth_pst_integral(
        np.ascontiguousarray(b), np.ascontiguousarray(r), np.ascontiguousarray(s),
        table_deg, table_log10, int(n_radial), int(n_azimuth), EARTH_RADIUS_KM, weighted,
    )  # fmt: skip
    e_sun = photon_irradiance(SUN_V_MAG_AT_1AU) / np.asarray(sun_distance_au, float) ** 2
    e_det = albedo / np.pi * e_sun * weighted  # photons s^-1 m^-2 at the detector
    return e_det * (pixel_pitch_mm * 1e-3) ** 2 * quantum_efficiency


@numba.njit(cache=True, nogil=True, inline="always")
def _interp(x, xp, fp):  # pragma: no cover
    """``np.interp(x, xp, fp)`` of one float, as numba computes it, without its arrays.

    The same cases and arithmetic as numba's ``np.interp`` for a scalar (NaN in,
    NaN out; ``fp[0]`` / ``fp[-1]`` outside; the table's value on a node; else
    ``slope (x - xp[j]) + fp[j]``), for a strictly increasing ``xp``.
    """
    n = xp.shape[0]
    if math.isnan(x):
        return x
    if x < xp[0]:
        return fp[0]
    if x > xp[n - 1]:
        return fp[n - 1]
    j = 0
    while j < n - 1 and xp[j + 1] <= x:
        j += 1
    if j == n - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    out = slope * (x - xp[j]) + fp[j]
    if math.isnan(out):
        out = slope * (x - xp[j + 1]) + fp[j + 1]
        if math.isnan(out) and fp[j] == fp[j + 1]:
            out = fp[j]
    return out


@numba.njit(cache=True, nogil=True)
def _earth_pst_integral(b, r, s, table_deg, table_log10, n_radial, n_azimuth, radius, out):
    """``sum PST(theta) max(n . s, 0) dOmega`` over the Earth's disk, per frame (module grid).

    A direction at angle ``t`` from nadir and azimuth ``phi`` (in the
    orthonormal frame nadir, ``x = nadir x h / |.|``, ``y = nadir x x`` with
    ``h`` the x axis, or the y axis for a nadir within 26 deg of x) hits the
    sphere at its near point ``r + along * dir``; ``n . s`` is the Sun's
    incidence there (Lambert) and ``theta`` the direction's angle from the
    boresight (``2 atan2(|d - b|, |d + b|)``, as ``angle_between_rad``).
    """
    x = np.empty(3)
    y = np.empty(3)
    # The azimuths' cosines and sines once (the same phi as in the loop below).
    cos_phi = np.empty(n_azimuth)
    sin_phi = np.empty(n_azimuth)
    for j in range(n_azimuth):
        phi = (j + 0.5) / n_azimuth * 2.0 * math.pi
        cos_phi[j], sin_phi[j] = math.cos(phi), math.sin(phi)
    for f in range(r.shape[0]):
        r0, r1, r2 = r[f, 0], r[f, 1], r[f, 2]
        dist2 = r0 * r0 + r1 * r1 + r2 * r2
        dist = math.sqrt(dist2)
        rho = math.asin(radius / dist)
        n0, n1, n2 = -r0 / dist, -r1 / dist, -r2 / dist
        if abs(n0) < 0.9:  # x = nadir x (1, 0, 0)
            x0, x1, x2 = 0.0, n2, -n1
        else:  # x = nadir x (0, 1, 0)
            x0, x1, x2 = -n2, 0.0, n0
        xn = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        x[0], x[1], x[2] = x0 / xn, x1 / xn, x2 / xn
        y[0] = n1 * x[2] - n2 * x[1]
        y[1] = n2 * x[0] - n0 * x[2]
        y[2] = n0 * x[1] - n1 * x[0]
        total = 0.0
        for i in range(n_radial):
            w = (i + 0.5) / n_radial
            t = rho * (1.0 - w * w)
            st, ct = math.sin(t), math.cos(t)
            d_omega = st * (2.0 * rho * w / n_radial) * (2.0 * math.pi / n_azimuth)
            for j in range(n_azimuth):
                a, c = st * cos_phi[j], st * sin_phi[j]
                d0 = ct * n0 + a * x[0] + c * y[0]
                d1 = ct * n1 + a * x[1] + c * y[1]
                d2 = ct * n2 + a * x[2] + c * y[2]
                rd = r0 * d0 + r1 * d1 + r2 * d2
                along = -rd - math.sqrt(max(rd * rd - (dist2 - radius * radius), 0.0))
                cos_inc = (
                    (r0 + along * d0) * s[f, 0]
                    + (r1 + along * d1) * s[f, 1]
                    + (r2 + along * d2) * s[f, 2]
                ) / radius
                if cos_inc <= 0.0:
                    continue
                m0, m1, m2 = d0 - b[f, 0], d1 - b[f, 1], d2 - b[f, 2]
                p0, p1, p2 = d0 + b[f, 0], d1 + b[f, 1], d2 + b[f, 2]
                theta = 2.0 * math.atan2(
                    math.sqrt(m0 * m0 + m1 * m1 + m2 * m2), math.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
                )
                pst = 10.0 ** _interp(math.degrees(theta), table_deg, table_log10)
                total += pst * cos_inc * d_omega
        out[f] = total


def stray_light_gradient(
    body_direction_cam: ArrayLike,
    *,
    camera: Camera,
    pst: PointSourceTransmittance | None = None,
) -> NDArray[np.float64]:
    """Linear stray-light gradient across the frame, ``(gx, gy)`` per body.

    Each pixel sees the body at its own off-axis angle; to first order the
    background varies as ``PST(theta(x, y))``, so across the full width the
    fractional change is ``gx = d ln PST/d theta * (theta(right) - theta(left))``
    (and ``gy`` over the height), the convention of ``Detector.sky_gradient``:
    ``sky * (1 + gx (x - cx)/W + gy (y - cy)/H)``.  Clipped to [-2, 2] so the
    background stays >= 0.

    Parameters
    ----------
    body_direction_cam : array_like, shape (..., 3)
        Body directions in the camera frame (``R_cam_from_icrs @ s_icrs``).
    camera : startrack.camera.Camera
        Its size and pixel-to-vector model set the angles across the frame.
    pst : PointSourceTransmittance, optional
        Default :class:`PointSourceTransmittance`.

    Returns
    -------
    ndarray, shape (..., 2)
        Fractional gradients across the full width and height.
    """
    pst = PointSourceTransmittance() if pst is None else pst
    d = unit_vectors(body_direction_cam, "body_direction_cam")
    # Centre, left, right, top, bottom edges: one angle evaluation for all bodies.
    probes = _edge_probes(camera)  # (5, 3)
    theta = angle_between_rad(probes[(slice(None),) + (None,) * (d.ndim - 1)], d[None])
    slope = pst.log_slope_per_rad(theta[0])
    gx = slope * (theta[2] - theta[1])
    gy = slope * (theta[4] - theta[3])
    return np.clip(np.stack([gx, gy], axis=-1), -2.0, 2.0)


def _edge_probes(camera: Camera) -> NDArray[np.float64]:
    """Unit vectors of the frame's centre and its left, right, top and bottom edge midpoints."""
    try:
        return _edge_probes_cached(camera)
    except TypeError:  # an unhashable camera model
        return _edge_probes_uncached(camera)


@functools.lru_cache(maxsize=16)
def _edge_probes_cached(camera: Camera) -> NDArray[np.float64]:
    return _edge_probes_uncached(camera)


def _edge_probes_uncached(camera: Camera) -> NDArray[np.float64]:
    w, h = camera.width_px, camera.height_px
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    x = np.array([cx, -0.5, w - 0.5, cx, cx])
    y = np.array([cy, cy, cy, -0.5, h - 0.5])
    v = np.asarray(camera.pixel_to_vector(x, y), dtype=np.float64)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    v.flags.writeable = False
    return v
