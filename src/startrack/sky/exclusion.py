"""Sun, Earth-limb and Moon exclusion of a star tracker.

The stray light that bright bodies add outside exclusion is in
:mod:`startrack.sky.stray_light`.

Exclusion
---------
A star tracker is *excluded* (blinded) when a bright body is closer to its
boresight than the sensor's half-angle for that body: the Sun and the Moon by
the angle between boresight and the body's centre, the Earth by the angle
between boresight and the nearest point of its limb (negative when the
boresight sees the Earth).  :class:`ExclusionAngles` holds the half-angles
(defaults: Sun 45 deg, Earth limb 25 deg, Moon 15 deg, typical of current
star trackers; set them per sensor).

"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError
from startrack.sky.apparent_place import angle_between_rad
from startrack.sky.bodies import earth_limb

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

    from startrack.sky.observer import Observer

__all__ = [
    "EXCLUDED_STATUS",
    "Exclusion",
    "ExclusionAngles",
    "excluded_bodies",
    "excluded_by",
    "exclusion",
    "off_axis_angle_rad",
    "unit_vectors",
]

#: The identification status of a frame judged inside an exclusion (the
#: pipeline reports it instead of trying to identify; see :func:`excluded_by`).
EXCLUDED_STATUS = "excluded"


def unit_vectors(v: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape[-1:] != (3,) or not np.isfinite(arr).all():
        raise ConfigError(f"{name} must be finite vectors of shape (..., 3), got {arr.shape}")
    n = np.linalg.norm(arr, axis=-1, keepdims=True)
    if (n == 0).any():
        raise ConfigError(f"{name} must not contain zero vectors")
    return arr / n


def off_axis_angle_rad(boresight: ArrayLike, direction: ArrayLike) -> NDArray[np.float64]:
    """Angle between boresights and body directions, rad, shape (...) (full precision)."""
    return angle_between_rad(
        unit_vectors(boresight, "boresight"), unit_vectors(direction, "direction")
    )


@dataclass(frozen=True, kw_only=True)
class ExclusionAngles:
    """Exclusion half-angles of a sensor (immutable).

    Parameters
    ----------
    sun_deg : float
        Half-angle around the Sun's centre, deg (default 45).
    earth_limb_deg : float
        Half-angle from the Earth's limb, deg (default 25).
    moon_deg : float
        Half-angle around the Moon's centre, deg (default 15).
    earth_limb_altitude_km : float
        Height of the limb above the Earth's equatorial radius, km (default
        100: the sunlit atmosphere).
    """

    sun_deg: float = 45.0
    earth_limb_deg: float = 25.0
    moon_deg: float = 15.0
    earth_limb_altitude_km: float = 100.0

    def __post_init__(self) -> None:
        for name in ("sun_deg", "earth_limb_deg", "moon_deg"):
            value = float(getattr(self, name))
            if not 0.0 <= value <= 180.0:
                raise ConfigError(f"{name} must be within [0, 180] deg, got {value!r}")
            object.__setattr__(self, name, value)
        alt = float(self.earth_limb_altitude_km)
        if not math.isfinite(alt) or alt < 0:
            raise ConfigError(f"earth_limb_altitude_km must be >= 0, got {alt!r}")
        object.__setattr__(self, "earth_limb_altitude_km", alt)


@dataclass(frozen=True)
class Exclusion:
    """Exclusion geometry of F frames.

    Attributes
    ----------
    sun_angle_rad, moon_angle_rad, earth_limb_angle_rad : ndarray, shape (F,)
        Boresight to Sun centre, to Moon centre, to the nearest Earth limb
        point (negative: boresight on the Earth); NaN where not given.
    excluded : tuple of tuple of str
        Per frame, the bodies whose half-angle is violated, in the order
        ``"sun"``, ``"earth"``, ``"moon"`` (the truth's ``"excluded"`` list).
    """

    sun_angle_rad: NDArray[np.float64]
    moon_angle_rad: NDArray[np.float64]
    earth_limb_angle_rad: NDArray[np.float64]
    excluded: tuple[tuple[str, ...], ...]


def exclusion(
    boresight: ArrayLike,
    *,
    sun_direction: ArrayLike | None = None,
    moon_direction: ArrayLike | None = None,
    observer_gcrs_position_km: ArrayLike | None = None,
    angles: ExclusionAngles | None = None,
) -> Exclusion:
    """Which bodies blind the sensor, frame by frame.

    Parameters
    ----------
    boresight : array_like, shape (F, 3) or (3,)
        Boresight unit vectors (ICRS axes).
    sun_direction, moon_direction : array_like, shape (F, 3) or (3,), optional
        Apparent directions (e.g. ``solar_system(...)["sun"].direction``).
    observer_gcrs_position_km : array_like, shape (F, 3) or (3,), optional
        Spacecraft position relative to Earth's centre (enables the Earth test).
    angles : ExclusionAngles, optional
        The sensor's half-angles (default :class:`ExclusionAngles`).

    Returns
    -------
    Exclusion
    """
    angles = ExclusionAngles() if angles is None else angles
    b = np.atleast_2d(unit_vectors(boresight, "boresight"))
    n = b.shape[0]
    nan = np.full(n, np.nan)

    def angle_to(direction: ArrayLike | None) -> NDArray:
        if direction is None:
            return nan
        return np.broadcast_to(off_axis_angle_rad(b, np.atleast_2d(direction)), (n,))

    sun = angle_to(sun_direction)
    moon = angle_to(moon_direction)
    earth = nan
    if observer_gcrs_position_km is not None:
        pos = np.broadcast_to(np.asarray(observer_gcrs_position_km, dtype=np.float64), (n, 3))
        earth = earth_limb(pos, b, limb_altitude_km=angles.earth_limb_altitude_km)[2]
    return Exclusion(
        sun_angle_rad=np.array(sun),
        moon_angle_rad=np.array(moon),
        earth_limb_angle_rad=np.array(earth),
        excluded=excluded_bodies(sun, earth, moon, angles=angles),
    )


def excluded_bodies(
    sun_angle_rad: ArrayLike,
    earth_limb_angle_rad: ArrayLike,
    moon_angle_rad: ArrayLike,
    *,
    angles: ExclusionAngles,
) -> tuple[tuple[str, ...], ...]:
    """The bodies whose half-angle each frame violates (the test :func:`exclusion` applies).

    Parameters
    ----------
    sun_angle_rad, earth_limb_angle_rad, moon_angle_rad : array_like, shape (F,)
        Boresight to the Sun's centre, to the nearest Earth limb point (with
        ``angles.earth_limb_altitude_km``) and to the Moon's centre, rad (NaN:
        not judged).
    angles : ExclusionAngles
        The sensor's half-angles.

    Returns
    -------
    tuple of tuple of str
        Per frame, ``"sun"``, ``"earth"``, ``"moon"`` in that order, those violated.
    """
    limits = [
        (name, np.atleast_1d(np.asarray(value, dtype=np.float64)).tolist(), math.radians(deg))
        for name, value, deg in (
            ("sun", sun_angle_rad, angles.sun_deg),
            ("earth", earth_limb_angle_rad, angles.earth_limb_deg),
            ("moon", moon_angle_rad, angles.moon_deg),
        )
    ]
    n = max(len(ang) for _, ang, _ in limits)
    return tuple(
        tuple(name for name, ang, lim in limits if ang[i if len(ang) > 1 else 0] < lim)
        for i in range(n)
    )


def excluded_by(
    attitude: Rotation | ArrayLike,
    observer: Observer | None,
    angles: ExclusionAngles | None = None,
    *,
    ephemeris: object = None,
) -> tuple[str, ...]:
    """The bodies whose exclusion the boresight of ``attitude`` is inside, for one frame.

    The pipeline's test before identifying a frame: with the prior attitude
    while tracking (or the true one in simulation), a non-empty result means
    the frame is reported with status :data:`EXCLUDED_STATUS` instead of
    being identified.

    Parameters
    ----------
    attitude : Rotation or (ra_deg, dec_deg, roll_deg)
        ``R_cam_from_icrs`` (its boresight, camera +z, is what is judged).
    observer : Observer or None
        The frame's time and spacecraft state (:class:`startrack.sky.Observer`);
        the Earth-limb test needs its GCRS position.  Without a time: ``()``
        (no ephemeris, nothing to judge).
    angles : ExclusionAngles, optional
        The sensor's half-angles (default :class:`ExclusionAngles`).
    ephemeris : optional
        As for :func:`startrack.sky.ephemeris.solar_system` (default DE421).

    Returns
    -------
    tuple of str
        ``"sun"``, ``"earth"``, ``"moon"`` in that order, those violated.
    """
    from scipy.spatial.transform import Rotation

    from startrack.sky.body_states import frame_bodies

    if observer is None or not observer.has_time:
        return ()
    if not isinstance(attitude, Rotation):
        from startrack.attitude import from_radec_roll

        values = np.asarray(attitude, dtype=float)
        if values.shape != (3,):
            raise ConfigError(
                f"attitude must be a Rotation or (ra_deg, dec_deg, roll_deg), got {values.shape}"
            )
        attitude = from_radec_roll(*values)
    if not attitude.single:
        raise ConfigError("excluded_by judges one frame: give a single attitude")
    bodies = frame_bodies(observer, ephemeris=ephemeris)
    result = exclusion(
        attitude.as_matrix()[2],  # the boresight in ICRS: R^T e_z
        sun_direction=bodies.direction("sun"),
        moon_direction=bodies.direction("moon"),
        observer_gcrs_position_km=bodies.observer_position_km,
        angles=angles,
    )
    return result.excluded[0]
