"""The solar-system bodies of an observer's frames, computed once per frame time.

:func:`frame_bodies` gives, for one frame of an :class:`~startrack.sky.Observer`
(a time, optionally the spacecraft's GCRS position and velocity), the Sun,
the Moon, the planets and (with a position) the Earth as seen from there:
the :class:`~startrack.sky.ephemeris.BodyState` of each, its V magnitude
(:func:`~startrack.sky.bodies.body_magnitude`) and the magnitudes the Moon's
earthshine needs.  Results are cached by (ephemeris, time, position,
velocity), so the renderer, the exclusion test and the truth of one frame
share one ephemeris evaluation; :func:`prepare_frames` evaluates the frames of
a whole sequence or dataset in one vectorised call (one compiled ephemeris and
geometry pass for all times: 9 bodies for 1000 times in ~10 ms, ~0.2 ms a
frame, against ~1 ms for a time alone) and fills the cache for the per-frame
calls that follow.
"""

from __future__ import annotations

import collections
import functools
import math
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from startrack.errors import ConfigError
from startrack.sky.apparent_place import AU_KM, angle_between_rad
from startrack.sky.bodies import SUN_V_MAG_AT_1AU, body_magnitude, moon_magnitude, planet_magnitude
from startrack.sky.ephemeris import BODY_NAMES, BodyState, solar_system
from startrack.sky.observer import Observer

__all__ = ["FrameBodies", "clear_cache", "frame_bodies", "prepare_frames"]

_CACHE_SIZE = 4096
_cache: collections.OrderedDict[tuple, FrameBodies] = collections.OrderedDict()
_lock = threading.Lock()


@dataclass(frozen=True)
class FrameBodies:
    """Solar-system bodies seen by the observer of one frame.

    Attributes
    ----------
    states : dict of str to BodyState
        ``sun``, ``moon``, ``mercury`` ... ``neptune`` and, with an observer
        position, ``earth``; each on a time axis of length 1.
    v_mag : dict of str to float
        V magnitude of each body but the Earth, mag.
    observer_position_km : ndarray, shape (3,), or None
        The spacecraft's GCRS position, km (None: at Earth's centre).
    year : float
        Julian year of the frame time.
    """

    states: dict[str, BodyState]
    v_mag: dict[str, float]
    observer_position_km: NDArray[np.float64] | None
    year: float

    def direction(self, name: str) -> NDArray[np.float64]:
        """Apparent unit vector of ``name``, shape (3,)."""
        return self.states[name].direction[0]

    @functools.cached_property
    def moon_full_v_mag(self) -> float:
        """The Moon's V magnitude at zero phase for the same distances (the
        scale of its earthshine), mag (computed when first asked: only a
        Moon drawn in the field needs it)."""
        return float(_earthshine(self.states, self.observer_position_km)[0][0])

    @functools.cached_property
    def earthshine_mag(self) -> float:
        """Earthshine relative to full sunlight on the Moon,
        ``V(Earth seen from the Moon) - V(Sun seen from the Moon)``, mag
        (~9.8 at new Moon, when the Earth is full)."""
        return float(_earthshine(self.states, self.observer_position_km)[1][0])


def clear_cache() -> None:
    """Forget every cached frame."""
    with _lock:
        _cache.clear()


def _frame_arrays(observer: Observer) -> tuple[Any, NDArray | None, NDArray | None, int]:
    if observer is None or not observer.has_time:
        raise ConfigError("solar-system bodies need an observer with a time")
    n = observer.n_frames or 1
    time = observer.frame_tdb_jd()  # converted once per observer (one leap-second warning)
    pos, vel = observer.gcrs_position_km, observer.gcrs_velocity_km_s
    return time, _per_frame(pos, n), _per_frame(vel, n), n


def _per_frame(value: NDArray | None, n: int) -> NDArray | None:
    """``value`` as (n, 3) rows (one frame: a reshaped view, cheaper than ``broadcast_to``)."""
    if value is None:
        return None
    return value.reshape(1, 3) if n == 1 and value.size == 3 else np.broadcast_to(value, (n, 3))


def _keys(time: tuple, pos: NDArray | None, vel: NDArray | None, eph: Any) -> list[tuple]:
    jd = np.round(time[0] + time[1], 9)  # TDB
    p = None if pos is None else np.round(pos, 6)
    v = None if vel is None else np.round(vel, 9)
    return [
        (
            str(eph),
            float(jd[i]),
            None if p is None else tuple(p[i]),
            None if v is None else tuple(v[i]),
        )
        for i in range(len(jd))
    ]


def prepare_frames(observer: Observer, *, ephemeris: Any = None) -> list[FrameBodies]:
    """The bodies of every frame of ``observer`` (vectorised over its times; cached).

    Parameters
    ----------
    observer : Observer
        With a time (one, or one per frame) and optional per-frame GCRS
        position and velocity.
    ephemeris : Ephemeris, str or path, optional
        Default DE421 (:meth:`startrack.sky.ephemeris.Ephemeris.default`).

    Returns
    -------
    list of FrameBodies
        One per frame.
    """
    time, pos, vel, _ = _frame_arrays(observer)
    keys = _keys(time, pos, vel, ephemeris)
    with _lock:
        found = [_cache.get(k) for k in keys]
    missing = [i for i, f in enumerate(found) if f is None]
    if missing:
        if len(missing) == len(keys):  # every frame new (one new frame time): no row selection
            computed = _compute(time, pos, vel, ephemeris)
        else:
            idx = np.asarray(missing)
            computed = _compute(
                (time[0][idx], time[1][idx]),
                None if pos is None else pos[idx],
                None if vel is None else vel[idx],
                ephemeris,
            )
        with _lock:
            for i, fb in zip(missing, computed, strict=True):
                found[i] = fb
                _cache[keys[i]] = fb
            while len(_cache) > _CACHE_SIZE:
                _cache.popitem(last=False)
    return found  # type: ignore[return-value]


def frame_bodies(observer: Observer, *, ephemeris: Any = None) -> FrameBodies:
    """The bodies of the one frame ``observer`` describes (cached by time and state)."""
    if (observer.n_frames or 1) != 1:
        raise ConfigError(
            f"the observer holds {observer.n_frames} frames; give one frame's observer "
            "(prepare_frames evaluates them all at once)"
        )
    return prepare_frames(observer, ephemeris=ephemeris)[0]


def _earthshine(states: dict[str, BodyState], pos: NDArray | None) -> tuple[NDArray, NDArray]:
    """The full Moon's V magnitude and the earthshine ratio (mag) of these states."""
    moon, sun = states["moon"], states["sun"]
    r_moon_au = moon.sun_distance_km / AU_KM
    d_moon_au = moon.distance_km / AU_KM
    full = moon_magnitude(
        sun_distance_au=r_moon_au, observer_distance_au=d_moon_au, phase_angle_deg=0.0
    )
    # Earthshine: the Earth seen from the Moon, lit by the Sun, against the Sun
    # seen from the Moon.  Earth -> Moon and Earth -> Sun from the observer's vectors.
    offset = np.zeros((len(r_moon_au), 3)) if pos is None else np.asarray(pos, float)
    earth_moon = moon.position_km + offset
    earth_sun = sun.position_km + offset
    earth_phase_deg = np.degrees(angle_between_rad(earth_sun, earth_moon))
    earth_from_moon = planet_magnitude(
        "earth",
        sun_distance_au=np.linalg.norm(earth_sun, axis=-1) / AU_KM,
        observer_distance_au=np.linalg.norm(earth_moon, axis=-1) / AU_KM,
        phase_angle_deg=earth_phase_deg,
    )
    sun_from_moon = SUN_V_MAG_AT_1AU + 5.0 * np.log10(r_moon_au)
    return full, earth_from_moon - sun_from_moon


_RINGED = ("saturn", "uranus")  # magnitudes that depend on the viewing direction
_MAG_CACHE: collections.OrderedDict[tuple, NDArray] = collections.OrderedDict()


def _magnitude(state: BodyState, year: NDArray) -> NDArray:
    """:func:`body_magnitude`, remembered for one frame's inputs rounded to 7 digits.

    A magnitude depends on distances, the phase angle and (Saturn, Uranus)
    directions that change by < 1e-7 relative per 0.1 s frame for the
    planets; rounding them to 7 significant digits (directions to 1e-7)
    changes the magnitude by < 1e-5 mag, so frames of a sequence share it.
    """
    if len(year) != 1:
        return body_magnitude(state, year=year)

    def sig(x: float) -> float:
        return float(f"{x:.7g}")

    name = state.name
    helio = state.heliocentric_position_km[0].tolist()
    key = (
        name,
        sig(state.distance_km.item(0)),
        sig(math.hypot(*helio)),
        round(state.phase_angle_rad.item(0), 7),
        tuple(round(v, 7) for v in state.direction[0].tolist()) if name in _RINGED else (),
        round(year.item(0), 3) if name == "neptune" else 0.0,
    )
    with _lock:
        found = _MAG_CACHE.get(key)
    if found is None:
        found = body_magnitude(state, year=year)
        with _lock:
            _MAG_CACHE[key] = found
            while len(_MAG_CACHE) > _CACHE_SIZE:
                _MAG_CACHE.popitem(last=False)
    return found


def _compute(time: tuple, pos: NDArray | None, vel: NDArray | None, eph: Any) -> list[FrameBodies]:
    """The bodies of frames at TDB dates ``time = (jd1, jd2)`` (1-D arrays)."""
    names = BODY_NAMES + (("earth",) if pos is not None else ())
    states = solar_system(
        time, bodies=names, gcrs_position_km=pos, gcrs_velocity_km_s=vel, ephemeris=eph
    )
    # Julian year of the TDB dates (ERFA epj, as Time.jyear), without another Time.
    year = 2000.0 + ((time[0] - 2451545.0) + time[1]) / 365.25
    mags = {k: _magnitude(states[k], year) for k in BODY_NAMES}
    out = []
    for i in range(len(year)):
        out.append(
            FrameBodies(
                # One frame: the states are already on a time axis of length 1.
                states=states if len(year) == 1 else {k: s[i : i + 1] for k, s in states.items()},
                v_mag={k: float(m[i]) for k, m in mags.items()},
                observer_position_km=None if pos is None else np.array(pos[i], float),
                year=float(year[i]),
            )
        )
    return out
