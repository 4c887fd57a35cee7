"""The observer: when a frame is taken and where the sensor is, for apparent directions.

Positions and velocities are of the spacecraft relative to Earth's centre in
GCRS (ICRS axes, geocentric origin), km and km/s, as an orbit propagator gives
them.  Every field is optional: without a time the observer is "the catalog":
no parallax, deflection or aberration is applied (today's behaviour).  With a
time and nothing else it is at Earth's centre moving with Earth.

Two observer types, one conversion: :class:`Observer` is what users and files
give (time, geocentric offsets); :class:`~startrack.sky.apparent_place.ObserverState`
is the barycentric state the physics needs.  :attr:`Observer.state` is the
only place where one becomes the other (one vectorised ephemeris call for all
the observer's frame times, cached on the observer).

In a frame's JSON sidecar an observer is the keys of
:data:`startrack.frames.sidecar.OBSERVER_KEYS` (plus the frame's
``timestamp``): :meth:`Observer.sidecar_record` writes them,
:meth:`Observer.from_sidecar` reads them back.
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from startrack.errors import ConfigError

__all__ = ["Observer"]


@contextlib.contextmanager
def _quiet_leap_seconds() -> Iterator[None]:
    """Silence ERFA's "dubious year" while parsing, formatting and shifting UTC times.

    A date after ~2028 is outside ERFA's leap-second table; the one warning a
    frame gets about it comes from :func:`startrack.sky.timescale.tdb_jd`
    when :attr:`Observer.state` is computed, not one per string operation.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*dubious year.*")
        yield


def _state(value: Any, name: str) -> NDArray[np.float64] | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=float)
    if arr.shape[-1:] != (3,) or arr.ndim > 2:
        raise ConfigError(f"{name} must have shape (3,) or (n_frames, 3), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ConfigError(f"{name} must be finite")
    arr = arr.copy()
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, kw_only=True, eq=False)
class Observer:
    """When and from where a star tracker observes.

    Parameters
    ----------
    time : astropy.time.Time or str, optional
        Frame time (mid-exposure): one time, or one per frame.  A string is
        read as ISO UTC (``"2027-03-21T00:00:00"``).
    gcrs_position_km : array_like, shape (3,) or (n_frames, 3), optional
        Spacecraft position relative to Earth's centre, GCRS axes, km.
    gcrs_velocity_km_s : array_like, shape (3,) or (n_frames, 3), optional
        Spacecraft velocity relative to Earth's centre, GCRS axes, km/s.

    Notes
    -----
    A position or velocity without a time is refused: Earth's own motion
    (30 km/s, most of the aberration) needs the time, so a spacecraft velocity
    alone would give a wrong apparent sky.
    """

    time: Any = None
    gcrs_position_km: NDArray[np.float64] | None = None
    gcrs_velocity_km_s: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "gcrs_position_km", _state(self.gcrs_position_km, "gcrs_position_km")
        )
        object.__setattr__(
            self, "gcrs_velocity_km_s", _state(self.gcrs_velocity_km_s, "gcrs_velocity_km_s")
        )
        if self.time is None:
            if self.gcrs_position_km is not None or self.gcrs_velocity_km_s is not None:
                raise ConfigError(
                    "an observer position or velocity needs a time (Earth's motion at that "
                    "time is most of the aberration); give time=..."
                )
        else:
            from astropy.time import Time

            time = self.time
            if isinstance(time, str):
                time = time.strip().removesuffix("Z")
            if not isinstance(time, Time):
                try:
                    with _quiet_leap_seconds():
                        time = Time(time, scale="utc")
                except (TypeError, ValueError) as exc:
                    raise ConfigError(
                        f"observer time must be an astropy Time or an ISO date, got {self.time!r}"
                    ) from exc
            object.__setattr__(self, "time", time)
        sizes = {n for n in (self._len_time(), *map(_rows, self._states())) if n is not None}
        if len(sizes) > 1:
            raise ConfigError(
                f"observer time, position and velocity give different frame counts {sorted(sizes)}"
            )

    def _states(self) -> tuple[NDArray | None, NDArray | None]:
        return self.gcrs_position_km, self.gcrs_velocity_km_s

    def _len_time(self) -> int | None:
        return None if self.time is None or self.time.isscalar else len(self.time)

    @functools.cached_property
    def n_frames(self) -> int | None:
        """Frames the observer describes one by one, or None when it is one state for all."""
        sizes = [n for n in (self._len_time(), *map(_rows, self._states())) if n is not None]
        return sizes[0] if sizes else None

    @property
    def has_time(self) -> bool:
        """True when a time is given (apparent directions then differ from the catalog's)."""
        return self.time is not None

    @functools.cached_property
    def epoch_jyear(self) -> float | None:
        """Mid-point of the observer's time(s) as a Julian year (None without a time; cached)."""
        if self.time is None:
            return None
        from startrack.sky.timescale import julian_year

        jyear = np.atleast_1d(julian_year(self.time))  # Time.jyear, without its format object
        return float(0.5 * (jyear.min() + jyear.max()))

    @functools.cached_property
    def iso_utc(self) -> str | None:
        """The (one) time as ISO 8601 UTC with a trailing ``Z``, the frames' timestamp form."""
        if self.time is None:
            return None
        from startrack.sky.timescale import utc_isot

        t = self.time if self.time.isscalar else self.time.ravel()
        if not t.isscalar:
            if len(t) != 1:
                raise ConfigError(f"this observer holds {len(t)} times; one frame needs one time")
            t = t[0]
        with _quiet_leap_seconds():
            return utc_isot(t) + "Z"

    def later(self, seconds: float) -> Observer:
        """The same spacecraft state ``seconds`` later (frame ``i`` of a sequence)."""
        if self.time is None:
            return self
        import astropy.units as u

        with _quiet_leap_seconds():
            time = self.time + float(seconds) * u.s
        return Observer(
            time=time,
            gcrs_position_km=self.gcrs_position_km,
            gcrs_velocity_km_s=self.gcrs_velocity_km_s,
        )

    def frame(self, index: int) -> Observer:
        """The observer of frame ``index`` alone (itself when it is one state for all)."""
        if self.n_frames is None:
            return self
        if not 0 <= int(index) < self.n_frames:
            raise ConfigError(f"frame {index} outside the observer's 0..{self.n_frames - 1}")
        i = int(index)

        def pick(arr: NDArray | None) -> NDArray | None:
            return arr[i] if arr is not None and arr.ndim == 2 else arr

        time = self.time if self.time.isscalar else self.time[i]
        return Observer(
            time=time,
            gcrs_position_km=pick(self.gcrs_position_km),
            gcrs_velocity_km_s=pick(self.gcrs_velocity_km_s),
        )

    @classmethod
    def stack(cls, observers: list[Observer]) -> Observer:
        """One observer with one state per frame from single-frame observers (all with a time).

        Positions and velocities not given count as zero (Earth's centre,
        moving with Earth), so frames with and without a spacecraft state mix.
        """
        from astropy.time import Time

        if not observers:
            raise ConfigError("no observers to stack")
        if not all(o.has_time and o.n_frames in (None, 1) for o in observers):
            raise ConfigError("stack observers of one frame each, every one with a time")
        scale = observers[0].time.scale
        with _quiet_leap_seconds():
            times = [
                o.time if o.time.scale == scale else getattr(o.time, scale) for o in observers
            ]
        jd1 = np.concatenate([np.ravel(t.jd1) for t in times])
        jd2 = np.concatenate([np.ravel(t.jd2) for t in times])
        time = Time(jd1, jd2, format="jd", scale=scale)

        def rows(name: str) -> NDArray | None:
            values = [getattr(o, name) for o in observers]
            if all(v is None for v in values):
                return None
            return np.stack([np.zeros(3) if v is None else np.ravel(v) for v in values])

        return cls(
            time=time,
            gcrs_position_km=rows("gcrs_position_km"),
            gcrs_velocity_km_s=rows("gcrs_velocity_km_s"),
        )

    @functools.cached_property
    def tdb_jd(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The observer's time(s) as two-part TDB Julian dates (the one UTC conversion, cached).

        Every ephemeris evaluation of this observer (its barycentric
        :attr:`state`, the solar-system bodies of its frames) starts from this,
        so a date past the leap-second table warns once, not once per use;
        arrays of the time's shape (0-d for one time).

        Raises
        ------
        ConfigError
            For an observer without a time.
        """
        if self.time is None:
            raise ConfigError("an observer without a time has no TDB time")
        from startrack.sky.timescale import tdb_jd

        return tdb_jd(self.time)

    @functools.cached_property
    def time_tdb(self):
        """The observer's time(s) as an astropy ``Time`` in the TDB scale (from :attr:`tdb_jd`)."""
        from astropy.time import Time

        jd1, jd2 = self.tdb_jd
        return Time(jd1, jd2, format="jd", scale="tdb")

    def frame_tdb_jd(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """:attr:`tdb_jd` as 1-D arrays of one date per frame (a single time repeated)."""
        jd1, jd2 = (np.atleast_1d(a).ravel() for a in self.tdb_jd)
        n = self.n_frames or 1
        if len(jd1) == 1 and n > 1:
            jd1, jd2 = np.repeat(jd1, n), np.repeat(jd2, n)
        return jd1, jd2

    @functools.cached_property
    def state(self):
        """Barycentric :class:`~startrack.sky.apparent_place.ObserverState` (the one conversion).

        Earth's barycentric position and velocity from the default ephemeris
        (DE421, offline) at every frame time in one vectorised call, plus the
        spacecraft's geocentric offsets.  Arrays of shape ``(3,)`` for one
        state, ``(n_frames, 3)`` for one per frame (a single time with
        per-frame positions or velocities is repeated).  Computed once per
        observer.

        Raises
        ------
        ConfigError
            For an observer without a time (it has no barycentric state).
        """
        if self.time is None:
            raise ConfigError("an observer without a time has no barycentric state")
        from startrack.sky.ephemeris import observer_state

        jd1, jd2 = self.tdb_jd
        if self.n_frames is not None:
            jd1, jd2 = self.frame_tdb_jd()
        return observer_state(
            (jd1, jd2),
            gcrs_position_km=self.gcrs_position_km,
            gcrs_velocity_km_s=self.gcrs_velocity_km_s,
        )

    def sidecar_record(self) -> dict[str, Any]:
        """The sidecar keys (``OBSERVER_KEYS`` of :mod:`startrack.frames.sidecar`) of a frame.

        ``aberration`` is True with a time; ``observer_bcrs_velocity_km_s`` is
        the total barycentric velocity the aberration used (Earth's plus the
        spacecraft's, ICRS axes, km/s); the GCRS position and velocity are the
        spacecraft's relative to Earth's centre (zeros when not given).  All
        but ``aberration`` are null without a time.
        """
        from startrack.frames.sidecar import OBSERVER_KEYS

        if not self.has_time:
            return dict.fromkeys(OBSERVER_KEYS) | {"aberration": False}
        zeros = np.zeros(3)

        def listed(value: NDArray | None) -> list:
            return (zeros if value is None else np.asarray(value)).tolist()

        return {
            "aberration": True,
            "observer_bcrs_velocity_km_s": listed(self.state.velocity_bcrs_km_s),
            "observer_gcrs_position_km": listed(self.gcrs_position_km),
            "observer_gcrs_velocity_km_s": listed(self.gcrs_velocity_km_s),
        }

    @classmethod
    def from_sidecar(cls, record: Mapping[str, Any], *, time: Any = None) -> Observer:
        """The observer a sidecar (or ``Frame.meta``) records; see :meth:`sidecar_record`.

        Parameters
        ----------
        record : mapping
            A sidecar dict or a frame's ``meta``: the observer keys, and
            ``timestamp`` unless ``time`` is given.
        time : astropy.time.Time or str, optional
            The frame time (default ``record["timestamp"]``).

        Returns
        -------
        Observer
            Without a time (no aberration) unless ``record["aberration"]`` is
            true: a frame's timestamp alone never switches aberration on.
        """
        if not record.get("aberration"):
            return cls()
        time = record.get("timestamp") if time is None else time
        if time is None:
            raise ConfigError("the frame says aberration: true but carries no timestamp")
        return cls(
            time=time,
            gcrs_position_km=record.get("observer_gcrs_position_km"),
            gcrs_velocity_km_s=record.get("observer_gcrs_velocity_km_s"),
        )


def _rows(arr: NDArray | None) -> int | None:
    return None if arr is None or arr.ndim == 1 else int(arr.shape[0])
