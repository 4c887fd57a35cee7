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
import math
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError
from startrack.sky.apparent_place import (
    AU_KM,
    C_KM_S,
    SCHWARZSCHILD_RADIUS_SUN_AU,
    ObserverState,
    aberrate,
    deflect,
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
        if (jd < lo).any() or (jd > hi).any():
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
    if arr.shape == (3,):  # one row: a view, cheaper than broadcast_to
        arr = arr[None] if n == 1 else np.broadcast_to(arr, (n, 3))
    if arr.shape != (n, 3) or not np.isfinite(arr).all():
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
    if scalar:  # the one time's row, built (and validated) once
        obs_p, obs_v, sun_p = obs_p[0], obs_v[0], sun_p[0]
    return ObserverState(
        position_bcrs_au=obs_p / AU_KM,
        velocity_bcrs_km_s=obs_v,
        heliocentric_position_au=(obs_p - sun_p) / AU_KM,
    )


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


@numba.njit(cache=True, nogil=True, inline="always")
def _dot(a0, a1, a2, b0, b1, b2):  # pragma: no cover
    """``a . b`` summed in the order numpy's ``einsum`` pairs three terms (bit-equal results)."""
    return (a0 * b0 + a2 * b2) + a1 * b1


@numba.njit(cache=True, nogil=True)
def _bodies_kernel(
    p_all, v_all, obs_p, obs_v, point_like, is_sun,
    apparent, astrometric, rel, helio, dist, tau, phase,
):  # pragma: no cover  # fmt: skip
    """Light time, directions, deflection, aberration and phase of the bodies ``p_all[2:]``.

    ``p_all``, ``v_all``: (2 + B, T, 3) barycentric states (row 0 the Earth,
    row 1 the Sun); ``obs_p``, ``obs_v``: (T, 3) the observer's; outputs
    (B, T, 3) and (B, T).  Deflection and aberration are the stars' own
    compiled :func:`~startrack.sky.apparent_place.deflect` (``q`` from the Sun
    to the body at light emission) and
    :func:`~startrack.sky.apparent_place.aberrate`.
    """
    for t in range(obs_p.shape[0]):
        o0, o1, o2 = obs_p[t, 0], obs_p[t, 1], obs_p[t, 2]
        s0, s1, s2 = p_all[1, t, 0], p_all[1, t, 1], p_all[1, t, 2]
        h0, h1, h2 = o0 - s0, o1 - s1, o2 - s2
        h = math.sqrt(_dot(h0, h1, h2, h0, h1, h2))
        e0, e1, e2 = h0 / h, h1 / h, h2 / h
        srs_em = SCHWARZSCHILD_RADIUS_SUN_AU / (h / AU_KM)
        b0, b1, b2 = obs_v[t, 0] / C_KM_S, obs_v[t, 1] / C_KM_S, obs_v[t, 2] / C_KM_S
        for k in range(apparent.shape[0]):
            x0, x1, x2 = p_all[k + 2, t, 0], p_all[k + 2, t, 1], p_all[k + 2, t, 2]
            w0, w1, w2 = v_all[k + 2, t, 0], v_all[k + 2, t, 1], v_all[k + 2, t, 2]
            a0 = a1 = a2 = 0.0
            if not point_like[k]:  # half the Sun's acceleration, -GM r / |r|^3 / 2
                r0, r1, r2 = x0 - s0, x1 - s1, x2 - s2
                r3 = math.sqrt(_dot(r0, r1, r2, r0, r1, r2)) ** 3.0
                a0 = 0.5 * (-GM_SUN_KM3_S2 * r0 / r3)
                a1 = 0.5 * (-GM_SUN_KM3_S2 * r1 / r3)
                a2 = 0.5 * (-GM_SUN_KM3_S2 * r2 / r3)
            # c tau = |p - v tau + a tau^2 / 2 - o|: two passes (contraction by |v|/c
            # ~ 1e-4 each: 1e-12 relative), then the emission point at that tau.
            d0, d1, d2 = x0 - o0, x1 - o1, x2 - o2
            lt = math.sqrt(_dot(d0, d1, d2, d0, d1, d2)) / C_KM_S
            for n in range(3):
                q0 = x0 - w0 * lt + a0 * (lt * lt)
                q1 = x1 - w1 * lt + a1 * (lt * lt)
                q2 = x2 - w2 * lt + a2 * (lt * lt)
                d0, d1, d2 = q0 - o0, q1 - o1, q2 - o2
                if n < 2:
                    lt = math.sqrt(_dot(d0, d1, d2, d0, d1, d2)) / C_KM_S
            tau[k, t] = lt
            rel[k, t, 0], rel[k, t, 1], rel[k, t, 2] = d0, d1, d2
            dk = math.sqrt(_dot(d0, d1, d2, d0, d1, d2))
            dist[k, t] = dk
            u0, u1, u2 = d0 / dk, d1 / dk, d2 / dk
            astrometric[k, t, 0], astrometric[k, t, 1], astrometric[k, t, 2] = u0, u1, u2
            if is_sun[k]:  # the Sun does not deflect its own light; no phase
                helio[k, t, 0] = helio[k, t, 1] = helio[k, t, 2] = 0.0
                phase[k, t] = 0.0
            else:
                f0 = q0 - (s0 - v_all[1, t, 0] * lt)
                f1 = q1 - (s1 - v_all[1, t, 1] * lt)
                f2 = q2 - (s2 - v_all[1, t, 2] * lt)
                helio[k, t, 0], helio[k, t, 1], helio[k, t, 2] = f0, f1, f2
                # Deflection, p x (e x q) = e (p.q) - q (p.e), q = Sun -> emitted body.
                c0, c1, c2 = q0 - s0, q1 - s1, q2 - s2
                c = math.sqrt(_dot(c0, c1, c2, c0, c1, c2))
                c0, c1, c2 = c0 / c, c1 / c, c2 / c
                u0, u1, u2 = deflect(u0, u1, u2, c0, c1, c2, e0, e1, e2, srs_em)
                # Phase: the angle between body -> Sun and body -> observer.
                f = math.sqrt(_dot(f0, f1, f2, f0, f1, f2))
                m0, m1, m2 = -f0 / f - (-d0 / dk), -f1 / f - (-d1 / dk), -f2 / f - (-d2 / dk)
                n0, n1, n2 = -f0 / f + (-d0 / dk), -f1 / f + (-d1 / dk), -f2 / f + (-d2 / dk)
                sm = math.sqrt(_dot(m0, m1, m2, m0, m1, m2))
                phase[k, t] = 2.0 * math.atan2(sm, math.sqrt(_dot(n0, n1, n2, n0, n1, n2)))
            # Aberration (Klioner 2003, ERFA eraAb): the stars' formula.
            apparent[k, t, 0], apparent[k, t, 1], apparent[k, t, 2] = aberrate(
                u0, u1, u2, b0, b1, b2, srs_em
            )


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
    sun_p = p_all[1]
    out: dict[str, BodyState] = {}
    if names:
        # All bodies at once (B, T): one compiled pass.  The Sun's pull for the
        # planets; none for the Sun (r = 0) and the Moon (tau = 1.3 s:
        # |a| tau^2 / 2 < 1 m).
        shape = p_all[2:].shape
        apparent, astrometric, rel, helio = (np.empty(shape) for _ in range(4))
        dist, tau, phase = (np.empty(shape[:2]) for _ in range(3))
        _bodies_kernel(
            np.ascontiguousarray(p_all), np.ascontiguousarray(v_all),
            np.ascontiguousarray(obs_p), np.ascontiguousarray(obs_v),
            np.array([name in ("sun", "moon") for name in names]),
            np.array([name == "sun" for name in names]),
            apparent, astrometric, rel, helio, dist, tau, phase,
        )  # fmt: skip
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
    n = rel.shape[0]
    d, phase, direction = np.empty(n), np.empty(n), np.empty((n, 3))
    _earth_kernel(np.ascontiguousarray(rel), np.ascontiguousarray(helio), d, direction, phase)
    return BodyState(
        name="earth",
        direction=direction,
        astrometric_direction=direction.copy(),
        position_km=rel,
        heliocentric_position_km=helio,
        distance_km=d,
        light_time_s=d / C_KM_S,
        phase_angle_rad=phase,
    )


@numba.njit(cache=True, nogil=True)
def _earth_kernel(rel, helio, dist, direction, phase):  # pragma: no cover
    """The Earth's distance, direction and phase (Sun-Earth-observer) from the observer.

    ``rel`` the observer -> Earth's centre and ``helio`` the Sun -> Earth vectors
    (T, 3), km; the phase is ``angle_between_rad(-helio, -rel)`` in numpy's
    rounding order (as :func:`_bodies_kernel`).
    """
    for t in range(rel.shape[0]):
        d0, d1, d2 = rel[t, 0], rel[t, 1], rel[t, 2]
        f0, f1, f2 = helio[t, 0], helio[t, 1], helio[t, 2]
        d = math.sqrt(_dot(d0, d1, d2, d0, d1, d2))
        dist[t] = d
        direction[t, 0], direction[t, 1], direction[t, 2] = d0 / d, d1 / d, d2 / d
        f = math.sqrt(_dot(f0, f1, f2, f0, f1, f2))
        # -rel is the observer's position from Earth's centre.
        u0, u1, u2 = -f0 / f, -f1 / f, -f2 / f
        p0, p1, p2 = -d0, -d1, -d2
        p = math.sqrt(_dot(p0, p1, p2, p0, p1, p2))
        w0, w1, w2 = p0 / p, p1 / p, p2 / p
        m0, m1, m2 = u0 - w0, u1 - w1, u2 - w2
        n0, n1, n2 = u0 + w0, u1 + w1, u2 + w2
        sm = math.sqrt(_dot(m0, m1, m2, m0, m1, m2))
        phase[t] = 2.0 * math.atan2(sm, math.sqrt(_dot(n0, n1, n2, n0, n1, n2)))
