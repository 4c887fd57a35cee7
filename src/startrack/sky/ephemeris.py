"""Sun, Moon, Earth and planets from JPL DE421, offline, vectorised over frame times.

The ephemeris is JPL DE421 (Folkner et al. 2008, IPN Progress Report 42-178;
1899-07-29 to 2053-10-09), the ``de421.bsp`` that the ``skyfield-data``
package installs, read with ``jplephem`` (the reader astropy uses for
``solar_system_ephemeris.set(path)``) and evaluated by a compiled Chebyshev
sum (:mod:`startrack.sky.chebyshev`).  Its path is found with
``importlib.resources`` inside ``skyfield_data`` (not
``skyfield_data.get_skyfield_data_path()``, which warns that the bundled
IERS file has expired).  Nothing is downloaded at run time.

Fallback: ``Ephemeris("builtin")`` uses astropy's built-in ephemeris (ERFA
``epv00`` for Earth and Sun, ``plan94`` for the planets, a Meeus-type lunar
series); it differs from DE421 by ~24 arcsec for Jupiter in 2027 and is good
to ~1.5 arcmin for the outer planets.  :meth:`Ephemeris.default` picks it, with
a warning, only when ``skyfield-data`` is not installed.

Positions of Mercury, Venus and Mars are their barycentres (DE421's
barycentre -> planet segments are zero); Jupiter to Neptune are system
barycentres, which differ from the planets' centres by < 300 km (< 0.1 arcsec
from Earth).

Directions are light-time corrected (the body where it was when the light
left it, the observer where it is at the frame time): with the body's state
``(p, v)`` at the frame time, ``tau`` solves ``c tau = |p - v tau + a tau^2/2 -
o|`` with ``a`` the Sun's gravitational acceleration, so one ephemeris
evaluation per body suffices (error < 10 m for Mercury, the worst case).
"Apparent" adds the Sun's light deflection and the observer's aberration
(:mod:`startrack.sky.apparent_place`), as astropy's ``get_body`` does.  All
vectors are in ICRS axes (equal to GCRS axes), km and km/s.
"""

from __future__ import annotations

import functools
import importlib.resources
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError
from startrack.sky.apparent_place import (
    AU_KM,
    C_KM_S,
    ObserverState,
    aberration,
    angle_between_rad,
    light_deflection,
)
from startrack.sky.chebyshev import SegmentArrays, SegmentTable, chain_posvel
from startrack.sky.timescale import tdb_jd

__all__ = [
    "BODY_NAMES",
    "GM_SUN_KM3_S2",
    "BodyState",
    "Ephemeris",
    "de421_path",
    "observer_state",
    "solar_system",
]

#: Bodies :func:`solar_system` returns by default (Earth needs an observer position).
BODY_NAMES = ("sun", "moon", "mercury", "venus", "mars", "jupiter", "saturn", "uranus", "neptune")
#: Heliocentric gravitational constant, km^3/s^2 (IAU 2009 / DE421 value).
GM_SUN_KM3_S2 = 1.32712440018e11
# DE421 segment chains (centre, target) from the barycentre to each body.
_DE421_CHAINS: dict[str, tuple[tuple[int, int], ...]] = {
    "sun": ((0, 10),),
    "earth": ((0, 3), (3, 399)),
    "moon": ((0, 3), (3, 301)),
    "mercury": ((0, 1),),
    "venus": ((0, 2),),
    "mars": ((0, 4),),
    "jupiter": ((0, 5),),
    "saturn": ((0, 6),),
    "uranus": ((0, 7),),
    "neptune": ((0, 8),),
}


def de421_path() -> Path | None:
    """Path of the ``de421.bsp`` installed by ``skyfield-data`` (None if absent)."""
    try:
        path = Path(str(importlib.resources.files("skyfield_data") / "data" / "de421.bsp"))
    except ModuleNotFoundError:
        return None
    return path if path.is_file() else None


class Ephemeris:
    """Barycentric positions and velocities of solar-system bodies.

    Parameters
    ----------
    source : str or path
        ``"de421"`` (default: the ``skyfield-data`` kernel), a path to another
        JPL ``.bsp`` kernel with the same segments (e.g. DE440s), or
        ``"builtin"`` for astropy's built-in ephemeris (the fallback).
    """

    def __init__(self, source: str | Path = "de421") -> None:
        self.name = str(source)
        self._kernel = None
        self._segments: dict[tuple[int, int], SegmentArrays] = {}
        self._packed: tuple[SegmentTable, dict[tuple[int, int], int]] | None = None
        self._chains: dict[tuple[str, ...], NDArray[np.int64]] = {}
        self._lock = threading.Lock()
        if self.name == "builtin":
            return
        path = de421_path() if self.name == "de421" else Path(source)
        if path is None or not path.is_file():
            raise ConfigError(
                f"ephemeris {self.name!r} not found"
                + (" (install skyfield-data, or use 'builtin')" if self.name == "de421" else "")
            )
        from jplephem.spk import SPK

        try:
            self._kernel = SPK.open(str(path))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"cannot read JPL kernel {path}: {exc}") from None
        pairs = {(s.center, s.target) for s in self._kernel.segments}
        missing = sorted({p for chain in _DE421_CHAINS.values() for p in chain} - pairs)
        if missing:
            raise ConfigError(f"kernel {path} lacks segments {missing}")
        self.path = path
        seg = self._kernel[0, 3]
        self.jd_range = (float(seg.start_jd), float(seg.end_jd))

    def __repr__(self) -> str:
        return f"Ephemeris({self.name!r})"

    def __del__(self) -> None:
        kernel = getattr(self, "_kernel", None)
        if kernel is not None:
            kernel.close()

    @staticmethod
    @functools.cache
    def default() -> Ephemeris:
        """DE421 from ``skyfield-data``; astropy's built-in one (with a warning) if absent."""
        if de421_path() is not None:
            return Ephemeris("de421")
        warnings.warn(
            "skyfield-data (de421.bsp) is not installed: using astropy's built-in "
            "ephemeris (planets good to ~1.5 arcmin)",
            stacklevel=2,
        )
        return Ephemeris("builtin")

    def posvel_km(self, body: str, jd1: NDArray, jd2: NDArray) -> tuple[NDArray, NDArray]:
        """Barycentric position (km) and velocity (km/s) of ``body``, shape (T, 3) each."""
        pos, vel = self.posvel_bodies_km((body,), jd1, jd2)
        return pos[0], vel[0]

    def posvel_bodies_km(
        self, bodies: tuple[str, ...], jd1: NDArray, jd2: NDArray
    ) -> tuple[NDArray, NDArray]:
        """:meth:`posvel_km` of several bodies in one compiled call, shape (B, T, 3) each."""
        for body in bodies:
            if body not in _DE421_CHAINS:
                raise ConfigError(f"unknown body {body!r}; known: {', '.join(_DE421_CHAINS)}")
        if self._kernel is None:
            pv = [_builtin_posvel_km(body, jd1, jd2) for body in bodies]
            return np.stack([x[0] for x in pv]), np.stack([x[1] for x in pv])
        self._check_range(jd1, jd2)
        table, index = self._table()
        key = tuple(bodies)
        chains = self._chains.get(key)
        if chains is None:  # the segment indices of each body's chain, -1 padded
            chains = np.full((len(bodies), 2), -1, dtype=np.int64)
            for b, body in enumerate(bodies):
                for m, pair in enumerate(_DE421_CHAINS[body]):
                    chains[b, m] = index[pair]
            self._chains[key] = chains
        return chain_posvel(table, chains, jd1, jd2)

    def _check_range(self, jd1: NDArray, jd2: NDArray) -> None:
        jd = jd1 + jd2
        lo, hi = self.jd_range
        if np.any(jd < lo) or np.any(jd > hi):
            raise ConfigError(
                f"time outside {self.name} (JD {lo}-{hi}, 1899-07-29 to 2053-10-09 for "
                "DE421); use Ephemeris('builtin') for other dates"
            )

    def _table(self) -> tuple[SegmentTable, dict[tuple[int, int], int]]:
        """Every segment of the chains packed for :func:`chain_posvel` (built once)."""
        if self._packed is None:
            pairs = sorted({pair for chain in _DE421_CHAINS.values() for pair in chain})
            table = SegmentTable([self._segment(pair) for pair in pairs])
            self._packed = (table, {pair: k for k, pair in enumerate(pairs)})
        return self._packed

    def _segment(self, pair: tuple[int, int]) -> SegmentArrays:
        """The coefficient table of segment ``pair`` (read once)."""
        seg = self._segments.get(pair)
        if seg is None:
            seg = SegmentArrays(self._kernel[pair])
            with self._lock:
                self._segments[pair] = seg
        return seg


def _builtin_posvel_km(body: str, jd1: NDArray, jd2: NDArray) -> tuple[NDArray, NDArray]:
    import astropy.units as u
    from astropy.coordinates import get_body_barycentric_posvel
    from astropy.time import Time

    t = Time(jd1, jd2, format="jd", scale="tdb")
    p, v = get_body_barycentric_posvel(body, t, ephemeris="builtin")
    return (
        p.get_xyz(xyz_axis=-1).to_value(u.km).reshape(-1, 3),
        v.get_xyz(xyz_axis=-1).to_value(u.km / u.s).reshape(-1, 3),
    )


@functools.lru_cache(maxsize=8)
def _ephemeris_named(source: str) -> Ephemeris:
    return Ephemeris(source)  # one open kernel per source, not one per call


def _resolve(ephemeris: Ephemeris | str | Path | None) -> Ephemeris:
    if ephemeris is None:
        return Ephemeris.default()
    return ephemeris if isinstance(ephemeris, Ephemeris) else _ephemeris_named(str(ephemeris))


def _offsets(value: ArrayLike | None, n: int, name: str) -> NDArray[np.float64]:
    if value is None:
        return np.zeros((n, 3))
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape == (3,):
        arr = np.broadcast_to(arr, (n, 3))
    if arr.shape != (n, 3) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be 3 finite numbers or shape ({n}, 3), got {arr.shape}")
    return arr


def _times(time: Any) -> tuple[NDArray, NDArray, bool]:
    jd1, jd2 = tdb_jd(time)
    return jd1.ravel(), jd2.ravel(), jd1.ndim == 0


def observer_state(
    time: Any,
    *,
    gcrs_position_km: ArrayLike | None = None,
    gcrs_velocity_km_s: ArrayLike | None = None,
    ephemeris: Ephemeris | str | Path | None = None,
) -> ObserverState:
    """The observer's barycentric state at ``time`` (for apparent star directions).

    Pass it to :func:`startrack.sky.apparent_place.apparent_place`.

    Parameters
    ----------
    time : astropy.time.Time, str, datetime, or (jd1, jd2) TDB Julian dates
        Frame time (mid-exposure), scalar or array; strings are UTC.
    gcrs_position_km : array_like, shape (3,) or (T, 3), optional
        Spacecraft position relative to Earth's centre, GCRS axes, km
        (default: Earth's centre).
    gcrs_velocity_km_s : array_like, shape (3,) or (T, 3), optional
        Spacecraft velocity relative to Earth's centre, GCRS axes, km/s
        (default: moving with Earth).  Added to Earth's barycentric velocity.
    ephemeris : Ephemeris, str or path, optional
        Default :meth:`Ephemeris.default` (DE421).

    Returns
    -------
    ObserverState
        Arrays of shape (3,) for a scalar time, (T, 3) for T times.
    """
    eph = _resolve(ephemeris)
    jd1, jd2, scalar = _times(time)
    n = len(jd1)
    pos = _offsets(gcrs_position_km, n, "gcrs_position_km")
    vel = _offsets(gcrs_velocity_km_s, n, "gcrs_velocity_km_s")
    p_all, v_all = eph.posvel_bodies_km(("earth", "sun"), jd1, jd2)  # one compiled call
    obs_p, obs_v, sun_p = p_all[0] + pos, v_all[0] + vel, p_all[1]
    state = ObserverState(
        position_bcrs_au=obs_p / AU_KM,
        velocity_bcrs_km_s=obs_v,
        heliocentric_position_au=(obs_p - sun_p) / AU_KM,
    )
    return state[0] if scalar else state


@dataclass(frozen=True)
class BodyState:
    """One body as seen by the observer at T frame times (arrays on a leading T axis).

    Attributes
    ----------
    name : str
        ``"sun"``, ``"moon"``, ``"earth"``, ``"mercury"`` ... ``"neptune"``.
    direction : ndarray, shape (T, 3)
        Apparent unit vector from the observer (light time, Sun's deflection,
        aberration), ICRS/GCRS axes.  Earth: geometric direction of its centre.
    astrometric_direction : ndarray, shape (T, 3)
        Light-time corrected geometric direction (JPL Horizons' "astrometric").
    position_km : ndarray, shape (T, 3)
        Observer -> body at light emission, km (its norm is :attr:`distance_km`).
    heliocentric_position_km : ndarray, shape (T, 3)
        Sun -> body at light emission, km.
    distance_km, light_time_s, phase_angle_rad : ndarray, shape (T,)
        Light-time corrected distance, one-way light time, and the
        Sun-body-observer angle (0 for the Sun).
    """

    name: str
    direction: NDArray[np.float64]
    astrometric_direction: NDArray[np.float64]
    position_km: NDArray[np.float64]
    heliocentric_position_km: NDArray[np.float64]
    distance_km: NDArray[np.float64]
    light_time_s: NDArray[np.float64]
    phase_angle_rad: NDArray[np.float64]

    @property
    def sun_distance_km(self) -> NDArray[np.float64]:
        """Body-Sun distance, km, shape (T,)."""
        return np.linalg.norm(self.heliocentric_position_km, axis=-1)

    def __getitem__(self, index: Any) -> BodyState:
        """The states at ``index`` of the time axis."""
        fields = {k: v[index] for k, v in self.__dict__.items() if k != "name"}
        return BodyState(name=self.name, **fields)


def _norm(v: NDArray) -> NDArray:
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def _unit(v: NDArray) -> NDArray:
    return v / _norm(v)[..., None]


def _light_time(p: NDArray, v: NDArray, a: NDArray, obs: NDArray) -> tuple[NDArray, NDArray]:
    """tau with c tau = |p - v tau + a tau^2/2 - obs|, and that emission position."""
    tau = _norm(p - obs) / C_KM_S
    for _ in range(2):  # contraction by |v|/c ~ 1e-4 per pass: 1e-12 relative after 2
        emitted = p - v * tau[..., None] + 0.5 * a * (tau**2)[..., None]
        tau = _norm(emitted - obs) / C_KM_S
    return tau, p - v * tau[..., None] + 0.5 * a * (tau**2)[..., None]


def solar_system(
    time: Any,
    *,
    bodies: tuple[str, ...] | list[str] = BODY_NAMES,
    gcrs_position_km: ArrayLike | None = None,
    gcrs_velocity_km_s: ArrayLike | None = None,
    ephemeris: Ephemeris | str | Path | None = None,
) -> dict[str, BodyState]:
    """Apparent directions and distances of solar-system bodies for an observer.

    Parameters
    ----------
    time : astropy.time.Time, str, datetime, or (jd1, jd2) TDB Julian dates
        Frame time(s); strings are UTC.  Vectorised: T times cost one
        ephemeris evaluation per body.
    bodies : sequence of str
        Any of :data:`BODY_NAMES` and ``"earth"`` (which needs
        ``gcrs_position_km``).
    gcrs_position_km, gcrs_velocity_km_s : array_like, optional
        Spacecraft position (km) and velocity (km/s) relative to Earth's
        centre, GCRS axes, shape (3,) or (T, 3).  Default: Earth's centre
        (geocentric apparent places).  From low orbit the Moon moves by up to
        ~1 deg (its horizontal parallax).
    ephemeris : Ephemeris, str or path, optional
        Default :meth:`Ephemeris.default` (DE421).

    Returns
    -------
    dict of str to BodyState
        Arrays on a leading T axis (T = 1 for a scalar time).
    """
    eph = _resolve(ephemeris)
    jd1, jd2, _ = _times(time)
    n = len(jd1)
    pos = _offsets(gcrs_position_km, n, "gcrs_position_km")
    vel = _offsets(gcrs_velocity_km_s, n, "gcrs_velocity_km_s")
    if "earth" in bodies and gcrs_position_km is None:
        raise ConfigError("body 'earth' needs gcrs_position_km (the observer is at its centre)")
    names = [name for name in bodies if name != "earth"]
    # Earth, the Sun and every body in one compiled evaluation (B, T, 3).
    p_all, v_all = eph.posvel_bodies_km(("earth", "sun", *names), jd1, jd2)
    obs_p, obs_v = p_all[0] + pos, v_all[0] + vel
    sun_p, sun_v = p_all[1], v_all[1]
    helio_obs = obs_p - sun_p
    em_au = _norm(helio_obs)[:, None] / AU_KM
    e = _unit(helio_obs)
    out: dict[str, BodyState] = {}
    if names:
        # All bodies at once, on a leading body axis (B, T, 3): one pass of numpy.
        p, v = p_all[2:], v_all[2:]
        # The Sun's pull for the planets; none for the Sun (r = 0) and the Moon
        # (tau = 1.3 s: |a| tau^2 / 2 < 1 m).
        point_like = np.array([name in ("sun", "moon") for name in names])
        r = p - sun_p
        r[point_like] = 1.0
        acc = -GM_SUN_KM3_S2 * r / _norm(r)[..., None] ** 3
        acc[point_like] = 0.0
        tau, emitted = _light_time(p, v, acc, obs_p)
        rel = emitted - obs_p
        astrometric = _unit(rel)
        helio = emitted - (sun_p - sun_v * tau[..., None])
        is_sun = np.array([name == "sun" for name in names])
        q = _unit(np.where(is_sun[:, None, None], rel, emitted - sun_p))
        natural = light_deflection(astrometric, q, e, em_au)
        natural[is_sun] = astrometric[is_sun]  # the Sun does not deflect its own light
        apparent = aberration(natural, obs_v, em_au)
        helio[is_sun] = 0.0
        finite = np.where(is_sun[:, None, None], rel, helio)  # no 0/0 for the Sun
        phase = np.where(is_sun[:, None], 0.0, angle_between_rad(-finite, -rel))
        dist = _norm(rel)
        for k, name in enumerate(names):
            out[name] = BodyState(
                name=name,
                direction=apparent[k],
                astrometric_direction=astrometric[k],
                position_km=rel[k],
                heliocentric_position_km=helio[k],
                distance_km=dist[k],
                light_time_s=tau[k],
                phase_angle_rad=phase[k],
            )
    if "earth" in bodies:
        out["earth"] = _earth_state(p_all[0], pos, sun_p)
    return {name: out[name] for name in bodies}


def _earth_state(earth_p: NDArray, pos: NDArray, sun_p: NDArray) -> BodyState:
    rel = -pos  # light time from Earth's centre (< 0.2 s) is irrelevant for the limb
    helio = earth_p - sun_p
    d = _norm(rel)
    return BodyState(
        name="earth",
        direction=_unit(rel),
        astrometric_direction=_unit(rel),
        position_km=rel,
        heliocentric_position_km=helio,
        distance_km=d,
        light_time_s=d / C_KM_S,
        phase_angle_rad=angle_between_rad(-helio, pos),
    )
