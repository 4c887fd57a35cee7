"""Brightness and shape of the planets, the Moon and the Earth as a sensor sees them.

Planet magnitudes
-----------------
Mallama, A. & Hilton, J. L. (2018), "Computing apparent planetary magnitudes
for The Astronomical Almanac", Astronomy and Computing 25, 10-24
(arXiv:1808.01973), the formulae the Almanac and JPL Horizons use.  With
``r`` the Sun-planet and ``d`` the observer-planet distances (au) and ``a``
the phase angle (deg), ``V = 5 log10(r d) + H + f(a)``:

==========  ===========================================================================
Mercury     -0.613 + 6.3280e-2 a - 1.6336e-3 a^2 + 3.3644e-5 a^3 - 3.4265e-7 a^4
            + 1.6893e-9 a^5 - 3.0334e-12 a^6                                   (eq. 2)
Venus       a < 163.7: -4.384 - 1.044e-3 a + 3.687e-4 a^2 - 2.814e-6 a^3 + 8.938e-9 a^4;
            else 236.05828 - 2.81914 a + 8.39034e-3 a^2                        (eqs. 3, 4)
Earth       -3.99 - 1.060e-3 a + 2.054e-4 a^2                                  (eq. 5)
Mars        a <= 50: -1.601 + 2.267e-2 a - 1.302e-4 a^2;
            else -0.367 - 0.02573 a + 3.445e-4 a^2                             (eqs. 6, 7)
Jupiter     a <= 12: -9.395 - 3.7e-4 a + 6.16e-4 a^2;
            else -9.428 - 2.5 log10(1 - 1.507 x - 0.363 x^2 - 0.062 x^3 + 2.809 x^4
            - 1.876 x^5), x = a / 180                                          (eqs. 8, 9)
Saturn      a <= 6.5, ring opening B <= 27 deg (globe + rings):
            -8.914 - 1.825 sin B + 0.026 a - 0.378 sin B exp(-2.25 a);
            else (globe only) -8.94 + 2.446e-4 a + 2.672e-4 a^2 - 1.506e-6 a^3
            + 4.767e-9 a^4                                                     (eqs. 10, 12)
Uranus      -7.110 - 8.4e-4 phi' (+ 6.587e-3 a + 1.045e-4 a^2 for a > 3.1)     (eq. 14)
Neptune     -6.89 - 0.0054 (t - 1980) clipped to [-7.00, -6.89]
            (+ 7.944e-3 a + 9.617e-5 a^2 for a > 1.9)                          (eqs. 16, 17)
==========  ===========================================================================

``B`` is the square root of the product of the Saturnicentric latitudes of the
Sun and the observer (0 when they differ in sign), ``phi'`` the mean of the
absolute planetographic latitudes of the Sun and the observer on Uranus
(planetocentric used: the difference is < 0.01 mag), ``t`` the year.  Pole
directions: IAU WGCCRE 2015 (Archinal et al. 2018): Saturn (40.589, 83.537)
deg, Uranus (257.311, -15.175) deg (RA, Dec, ICRF).  Not modelled: Mars's
rotational and orbital corrections (+-0.06 mag) and Saturn's rings beyond the
geocentric phase limit (the globe alone is used there).

The Moon
--------
``V = 0.23 + 5 log10(r d) + 0.026 a + 4.0e-9 a^4`` (``a`` in deg; Allen,
Astrophysical Quantities, the relation JPL Horizons' lunar ``APmag``
follows); full Moon -12.7, first quarter -10.1.  Illuminated fraction ``k = (1 + cos a)/2``;
bright-limb position angle (Meeus, Astronomical Algorithms, 2nd ed., eq. 48.5),
counted from north through east, of the Sun's direction seen from the Moon's
apparent place.

All directions are unit vectors in ICRS/GCRS axes; radii in km.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError
from startrack.sky.apparent_place import AU_KM, angle_between_rad

if TYPE_CHECKING:
    from startrack.sky.ephemeris import BodyState

__all__ = [
    "EARTH_RADIUS_KM",
    "MOON_RADIUS_KM",
    "PLANET_NAMES",
    "SUN_RADIUS_KM",
    "SUN_V_MAG_AT_1AU",
    "angular_radius_rad",
    "body_magnitude",
    "bright_limb_position_angle_rad",
    "earth_limb",
    "illuminated_fraction",
    "moon_magnitude",
    "planet_magnitude",
    "raised_limb_angle_rad",
]

#: Earth's equatorial radius (WGS 84), km.
EARTH_RADIUS_KM = 6378.137
#: The Moon's mean radius (IAU), km.
MOON_RADIUS_KM = 1737.4
#: The Sun's nominal radius (IAU 2015 Resolution B3), km.
SUN_RADIUS_KM = 695_700.0
#: The Sun's apparent V magnitude at 1 au (Allen's Astrophysical Quantities).
SUN_V_MAG_AT_1AU = -26.74
PLANET_NAMES = ("mercury", "venus", "earth", "mars", "jupiter", "saturn", "uranus", "neptune")

_SATURN_POLE_RADEC_DEG = (40.589, 83.537)
_URANUS_POLE_RADEC_DEG = (257.311, -15.175)


def _pole(radec_deg: tuple[float, float]) -> NDArray[np.float64]:
    ra, dec = np.radians(radec_deg)
    return np.array([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])


def _latitude_deg(pole: NDArray, planet_to_x: NDArray) -> NDArray:
    """Planetocentric latitude (deg) of the point facing ``x`` on the planet."""
    unit = planet_to_x / np.linalg.norm(planet_to_x, axis=-1, keepdims=True)
    return np.degrees(np.arcsin(np.clip(unit @ pole, -1.0, 1.0)))


def _poly(a: NDArray, coeffs: tuple[float, ...]) -> NDArray:
    """``sum_k coeffs[k] a^k`` by Horner's rule (numpy's polyval costs 10x on small arrays)."""
    out = np.full(np.shape(a), coeffs[-1])
    for c in coeffs[-2::-1]:
        out = out * a + c
    return out


def planet_magnitude(
    name: str,
    *,
    sun_distance_au: ArrayLike,
    observer_distance_au: ArrayLike,
    phase_angle_deg: ArrayLike,
    planet_to_sun: ArrayLike | None = None,
    planet_to_observer: ArrayLike | None = None,
    year: ArrayLike = 2026.0,
) -> NDArray[np.float64]:
    """Apparent V magnitude of a planet (Mallama & Hilton 2018, module docstring).

    Parameters
    ----------
    name : str
        One of :data:`PLANET_NAMES`.
    sun_distance_au, observer_distance_au : array_like
        Sun-planet and observer-planet distances, au.
    phase_angle_deg : array_like
        Sun-planet-observer angle, deg.
    planet_to_sun, planet_to_observer : array_like, shape (..., 3), optional
        Vectors from the planet to the Sun and to the observer (any unit);
        needed for Saturn's ring opening and Uranus's sub-latitudes (taken as
        0 when absent).
    year : array_like
        Julian year (Neptune's secular brightening before 2000).

    Returns
    -------
    ndarray
        V magnitudes, mag.
    """
    r = np.asarray(sun_distance_au, dtype=np.float64)
    d = np.asarray(observer_distance_au, dtype=np.float64)
    a = np.asarray(phase_angle_deg, dtype=np.float64)
    if (r <= 0).any() or (d <= 0).any():
        raise ConfigError("planet distances must be > 0 au")
    dist = 5.0 * np.log10(r * d)
    if name == "mercury":
        f = _poly(
            a, (-0.613, 6.3280e-02, -1.6336e-03, 3.3644e-05, -3.4265e-07, 1.6893e-09, -3.0334e-12)
        )
    elif name == "venus":
        f = np.where(
            a < 163.7,
            _poly(a, (-4.384, -1.044e-03, 3.687e-04, -2.814e-06, 8.938e-09)),
            _poly(a, (236.05828, -2.81914, 8.39034e-03)),
        )
    elif name == "earth":
        f = _poly(a, (-3.99, -1.060e-03, 2.054e-04))
    elif name == "mars":
        f = np.where(
            a <= 50.0,
            _poly(a, (-1.601, 2.267e-02, -1.302e-04)),
            _poly(a, (-0.367, -0.02573, 3.445e-04)),
        )
    elif name == "jupiter":
        x = a / 180.0
        with np.errstate(invalid="ignore"):
            far = -9.428 - 2.5 * np.log10(_poly(x, (1.0, -1.507, -0.363, -0.062, 2.809, -1.876)))
        f = np.where(a <= 12.0, _poly(a, (-9.395, -3.7e-04, 6.16e-04)), far)
    elif name == "saturn":
        f = _saturn(a, planet_to_sun, planet_to_observer)
    elif name == "uranus":
        lat = 0.0
        if planet_to_sun is not None and planet_to_observer is not None:
            pole = _pole(_URANUS_POLE_RADEC_DEG)
            lat = 0.5 * (
                np.abs(_latitude_deg(pole, np.asarray(planet_to_sun, float)))
                + np.abs(_latitude_deg(pole, np.asarray(planet_to_observer, float)))
            )
        f = -7.110 - 8.4e-04 * lat + np.where(a > 3.1, 6.587e-3 * a + 1.045e-4 * a**2, 0.0)
    elif name == "neptune":
        h = np.clip(-6.89 - 0.0054 * (np.asarray(year, float) - 1980.0), -7.00, -6.89)
        f = h + np.where(a > 1.9, 7.944e-3 * a + 9.617e-5 * a**2, 0.0)
    else:
        raise ConfigError(f"unknown planet {name!r}; known: {', '.join(PLANET_NAMES)}")
    return dist + f


def _saturn(a: NDArray, to_sun: ArrayLike | None, to_obs: ArrayLike | None) -> NDArray:
    ring = np.zeros_like(a)
    if to_sun is not None and to_obs is not None:
        pole = _pole(_SATURN_POLE_RADEC_DEG)
        product = _latitude_deg(pole, np.asarray(to_sun, float)) * _latitude_deg(
            pole, np.asarray(to_obs, float)
        )
        ring = np.sqrt(np.maximum(product, 0.0))  # 0 when the signs differ
    sin_b = np.sin(np.radians(ring))
    rings = -8.914 - 1.825 * sin_b + 0.026 * a - 0.378 * sin_b * np.exp(-2.25 * a)
    globe = _poly(a, (-8.94, 2.446e-4, 2.672e-4, -1.506e-6, 4.767e-9))
    return np.where((a <= 6.5) & (ring <= 27.0), rings, globe)


def moon_magnitude(
    *, sun_distance_au: ArrayLike, observer_distance_au: ArrayLike, phase_angle_deg: ArrayLike
) -> NDArray[np.float64]:
    """Apparent V magnitude of the Moon (Allen's Astrophysical Quantities), mag.

    Parameters
    ----------
    sun_distance_au, observer_distance_au : array_like
        Sun-Moon and observer-Moon distances, au.
    phase_angle_deg : array_like
        Sun-Moon-observer angle, deg.
    """
    a = np.abs(np.asarray(phase_angle_deg, dtype=np.float64))
    r = np.asarray(sun_distance_au, dtype=np.float64)
    d = np.asarray(observer_distance_au, dtype=np.float64)
    return 0.23 + 5.0 * np.log10(r * d) + 0.026 * a + 4.0e-9 * a**4


def body_magnitude(state: BodyState, *, year: ArrayLike = 2026.0) -> NDArray[np.float64]:
    """V magnitude of a :class:`~startrack.sky.ephemeris.BodyState` (Moon or planet).

    Parameters
    ----------
    state : BodyState
        From :func:`startrack.sky.ephemeris.solar_system`.
    year : array_like
        Julian year (used for Neptune only).

    Returns
    -------
    ndarray, shape (T,)
        Magnitudes, mag.
    """
    r_au = state.sun_distance_km / AU_KM
    d_au = state.distance_km / AU_KM
    a_deg = np.degrees(state.phase_angle_rad)
    if state.name == "moon":
        return moon_magnitude(
            sun_distance_au=r_au, observer_distance_au=d_au, phase_angle_deg=a_deg
        )
    if state.name == "sun":
        return SUN_V_MAG_AT_1AU + 5.0 * np.log10(d_au)
    return planet_magnitude(
        state.name,
        sun_distance_au=r_au,
        observer_distance_au=d_au,
        phase_angle_deg=a_deg,
        planet_to_sun=-state.heliocentric_position_km,
        planet_to_observer=-state.position_km,
        year=year,
    )


def illuminated_fraction(phase_angle_rad: ArrayLike) -> NDArray[np.float64]:
    """Illuminated fraction of a sphere's disk, ``(1 + cos a) / 2``."""
    return 0.5 * (1.0 + np.cos(np.asarray(phase_angle_rad, dtype=np.float64)))


def angular_radius_rad(radius_km: ArrayLike, distance_km: ArrayLike) -> NDArray[np.float64]:
    """Apparent angular radius ``asin(R / d)`` of a sphere, rad (pi/2 inside it)."""
    ratio = np.asarray(radius_km, dtype=np.float64) / np.asarray(distance_km, dtype=np.float64)
    return np.arcsin(np.clip(ratio, 0.0, 1.0))


def _cross(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """``np.cross`` of vectors on the last axis, without its axis-moving overhead
    (a few microseconds instead of tens for one frame's vectors; the same products)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def bright_limb_position_angle_rad(body: ArrayLike, sun: ArrayLike) -> NDArray[np.float64]:
    """Position angle of the bright limb's midpoint, rad in [0, 2 pi), north through east.

    The direction of the Sun on the sky as seen at the body's place (Meeus
    eq. 48.5, in vector form): ``atan2(s . east, s . north)`` with the local
    east ``z x b`` and north ``b x east`` unit vectors at the body ``b``.

    Parameters
    ----------
    body, sun : array_like, shape (..., 3)
        Apparent directions of the body and of the Sun (ICRS axes).
    """
    b = np.asarray(body, dtype=np.float64)
    s = np.asarray(sun, dtype=np.float64)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    east = _cross(np.array([0.0, 0.0, 1.0]), b)
    east /= np.linalg.norm(east, axis=-1, keepdims=True)
    north = _cross(b, east)
    return np.arctan2(np.sum(s * east, -1), np.sum(s * north, -1)) % (2 * np.pi)


def earth_limb(
    observer_gcrs_position_km: ArrayLike,
    boresight: ArrayLike,
    *,
    radius_km: float = EARTH_RADIUS_KM,
    limb_altitude_km: float = 0.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Earth's angular radius and the limb point nearest a boresight, from a spacecraft.

    The Earth is a sphere of radius ``radius_km + limb_altitude_km`` (e.g.
    + 100 km to include the bright atmosphere).

    Parameters
    ----------
    observer_gcrs_position_km : array_like, shape (..., 3)
        Spacecraft position relative to Earth's centre, km (outside the sphere).
    boresight : array_like, shape (..., 3)
        Unit vectors (ICRS/GCRS axes) toward which the nearest limb is wanted.
    radius_km, limb_altitude_km : float
        Earth radius (default WGS 84 equatorial) and the altitude of the limb
        above it, km.

    Returns
    -------
    angular_radius_rad : ndarray, shape (...)
        Half-angle of the Earth's disk, ``asin(R / |r|)``.
    limb_direction : ndarray, shape (..., 3)
        Unit vector to the limb point in the plane of nadir and boresight,
        on the boresight's side (for a boresight along nadir: any limb point).
    limb_angle_rad : ndarray, shape (...)
        Angle from the boresight to that limb point: positive outside the
        disk, negative when the boresight sees the Earth.
    """
    r = np.asarray(observer_gcrs_position_km, dtype=np.float64)
    b = np.asarray(boresight, dtype=np.float64)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    dist, radius = _above_limb_sphere(r, radius_km + limb_altitude_km)
    rho = np.arcsin(radius / dist)
    nadir = -r / dist[..., None]
    cos_nb = np.clip(np.sum(nadir * b, -1), -1.0, 1.0)
    perp = b - cos_nb[..., None] * nadir
    norm = np.linalg.norm(perp, axis=-1, keepdims=True)
    perp = perp / np.maximum(norm, 1e-300)
    along = norm[..., 0] <= 1e-12
    if along.any():  # boresight along nadir (or anti-nadir): any perpendicular will do
        axis = np.where(np.abs(nadir[..., :1]) < 0.9, [1.0, 0, 0], [0, 1.0, 0])
        perp = np.where(along[..., None], _cross(nadir, axis), perp)
    perp /= np.linalg.norm(perp, axis=-1, keepdims=True)
    limb = np.cos(rho)[..., None] * nadir + np.sin(rho)[..., None] * perp
    return rho, limb, angle_between_rad(nadir, b) - rho


def raised_limb_angle_rad(
    observer_gcrs_position_km: ArrayLike,
    limb_angle_rad: ArrayLike,
    angular_radius_rad: ArrayLike,
    *,
    limb_altitude_km: float,
    radius_km: float = EARTH_RADIUS_KM,
) -> NDArray[np.float64]:
    """:func:`earth_limb`'s limb angle for a sphere ``limb_altitude_km`` higher.

    The boresight's angle from nadir is the same; only the disk grows, so the
    limb angle of the raised sphere follows from the surface one without a
    second geometry (e.g. the exclusion's limb 100 km up from the limb the
    stray light uses).

    Parameters
    ----------
    observer_gcrs_position_km : array_like, shape (..., 3)
        Spacecraft position relative to Earth's centre, km.
    limb_angle_rad, angular_radius_rad : array_like, shape (...)
        :func:`earth_limb`'s ``limb_angle_rad`` and ``angular_radius_rad`` for
        the sphere of ``radius_km``.
    limb_altitude_km : float
        Height of the raised limb above ``radius_km``, km.
    radius_km : float
        Earth radius of the surface angles (default WGS 84 equatorial), km.

    Returns
    -------
    ndarray, shape (...)
        Angle from the boresight to the raised limb, rad (negative inside its disk).
    """
    dist, radius = _above_limb_sphere(
        np.asarray(observer_gcrs_position_km, dtype=np.float64), radius_km + limb_altitude_km
    )
    return (
        np.asarray(limb_angle_rad, dtype=np.float64)
        + np.asarray(angular_radius_rad, dtype=np.float64)
        - np.arcsin(radius / dist)
    )


def _above_limb_sphere(r: NDArray, radius_km: float) -> tuple[NDArray, float]:
    """``(|r|, radius_km)``, or a ConfigError for an observer not above that sphere."""
    dist = np.linalg.norm(r, axis=-1)
    if (dist <= radius_km).any():
        raise ConfigError(
            f"observer must be above the Earth's limb sphere ({radius_km:.1f} km), "
            f"got |r| = {np.min(dist):.1f} km"
        )
    return dist, radius_km
