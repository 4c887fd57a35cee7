"""Frame times for the sky physics: UTC at the edges, TDB for the ephemeris, offline.

Every time conversion of :mod:`startrack.sky` goes through :func:`tdb_jd`, the
one place where astropy's IERS configuration is touched:

* The sky physics needs no Earth orientation (UT1, polar motion): everything
  is in GCRS/BCRS axes, and UTC, TAI, TCG, TCB reach TT with the leap-second
  table alone.  Only a time given in UT1 would consult the IERS tables; that
  conversion runs inside :func:`offline_iers`, which sets
  ``iers.conf.auto_download = False`` (and ``iers_degraded_accuracy`` to
  ``"warn"``) with astropy's own ``set_temp`` for its duration only, so the
  caller's setting is restored.  Nothing is ever downloaded.
* UTC -> TAI needs the leap-second table.  ERFA flags dates more than five
  years after its release (after 2028 for ERFA 2.0.1) as "dubious year"; the
  answer is still exact unless a new leap second is announced (none has been
  since 2017).  The ERFA warnings are replaced by one
  :class:`FutureLeapSecondWarning` per call; a 1 s error moves the Moon by
  0.5 arcsec and a star's aberration by 0.1 mas.

TDB is TT plus the periodic ``TDB - TT = 0.001657 sin g + 0.000014 sin 2g`` s,
``g = 357.53 deg + 0.98560028 deg/day (JD_TT - 2451545)`` (USNO Circular 179,
Kaplan 2005, eq. 2.6): within 35 us of ERFA's 787-term ``dtdb`` series over 1900-2050
(the Moon moves 4 cm in that time) at 1/100 of its cost (70 ms for 1000 times).
Times already in the TDB scale are used as they are.

Checked with astropy 8.0: a 2030-06-01 UTC time converts to TDB with no
network access and only these warnings (``tests/sky/test_ephemeris.py``).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import math
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from startrack.errors import ConfigError

__all__ = [
    "FutureLeapSecondWarning",
    "as_time",
    "julian_year",
    "offline_iers",
    "tdb_jd",
    "utc_isot",
]


class FutureLeapSecondWarning(UserWarning):
    """A UTC date is outside ERFA's leap-second table (no new leap second assumed)."""


def as_time(value: Any):
    """An astropy ``Time`` from a ``Time``, an ISO 8601 UTC string or a ``datetime``.

    Parameters
    ----------
    value : astropy.time.Time, str or datetime.datetime
        A time (scalar or array).  Strings and naive datetimes are UTC.

    Returns
    -------
    astropy.time.Time
    """
    with _leap_second_warning():
        return _as_time(value)


def _as_time(value: Any):
    from astropy.time import Time

    if isinstance(value, Time):
        return value
    if isinstance(value, str | _dt.datetime):
        try:
            return Time(value, scale="utc")
        except ValueError as exc:
            raise ConfigError(
                f"time must be an ISO 8601 UTC string such as 2027-03-21T00:00:00, "
                f"got {value!r} ({exc})"
            ) from None
    raise ConfigError(
        f"time must be an astropy Time, an ISO 8601 UTC string or a datetime, got {value!r}"
    )


@contextlib.contextmanager
def offline_iers() -> Iterator[None]:
    """Run astropy time conversions with IERS downloads off (restored on exit)."""
    from astropy.utils import iers

    with (
        iers.conf.set_temp("auto_download", False),
        iers.conf.set_temp("iers_degraded_accuracy", "warn"),
    ):
        yield


def tdb_jd(time: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two-part TDB Julian dates of ``time`` (1-D arrays), offline.

    Parameters
    ----------
    time : astropy.time.Time, str, datetime, or (jd1, jd2)
        Frame time(s); see :func:`as_time`.  A pair of arrays is taken as
        two-part TDB Julian dates already (returned as float arrays).

    Returns
    -------
    jd1, jd2 : ndarray
        TDB Julian date split in two parts (``jd1 + jd2``), days; the shape of
        ``time`` (0-d for a scalar time).
    """
    if isinstance(time, tuple) and len(time) == 2:
        return np.asarray(time[0], dtype=np.float64), np.asarray(time[1], dtype=np.float64)
    with _leap_second_warning() as dubious:
        t = _as_time(time)
        if t.scale == "tdb":
            return np.asarray(t.jd1, dtype=np.float64), np.asarray(t.jd2, dtype=np.float64)
        tt = _utc_to_tt(t, dubious) if t.scale == "utc" else None
        if tt is None:
            # UTC, TAI, TCG and TCB reach TT without Earth-orientation data; only
            # a UT1 input would consult the IERS tables.
            with offline_iers() if t.scale == "ut1" else contextlib.nullcontext():
                t_tt = t.tt
            tt = (np.asarray(t_tt.jd1, dtype=np.float64), np.asarray(t_tt.jd2, dtype=np.float64))
        jd1, jd2 = tt
    g = np.radians(357.53 + 0.98560028 * ((jd1 - 2451545.0) + jd2))
    tdb_minus_tt_s = 0.001657 * np.sin(g) + 0.000014 * np.sin(2.0 * g)
    return jd1, jd2 + tdb_minus_tt_s / 86400.0


def julian_year(time: Any) -> NDArray[np.float64]:
    """Julian epoch of ``time`` in its own scale, as ``Time.jyear`` (ERFA ``epj``), years.

    Straight from the two-part Julian date: no astropy format object per call.
    """
    import erfa

    return erfa.epj(time.jd1, time.jd2)


def utc_isot(time: Any) -> str:
    """One time as ISO 8601 UTC, ``YYYY-MM-DDTHH:MM:SS.fff`` (astropy's ``isot`` string).

    ERFA ``d2dtf`` at the time's ``precision`` on its UTC Julian date, the
    call astropy's ``isot`` makes, formatted as astropy does, without the
    format machinery (~10 us instead of ~170 us a frame).  Years outside
    1-9999 go through astropy.

    Parameters
    ----------
    time : astropy.time.Time
        A scalar time in any scale (converted to UTC first).

    Notes
    -----
    ERFA's "dubious year" warning for a date past its leap-second table
    passes through, as from astropy's ``isot``:
    :attr:`startrack.sky.Observer.iso_utc` silences it (a frame's one warning
    comes from :func:`tdb_jd`).
    """
    import erfa

    t = time if time.scale == "utc" else time.utc
    iy, im, iday, ihmsf = erfa.d2dtf(b"UTC", t.precision, t.jd1, t.jd2)
    year, precision = int(iy), t.precision
    if not 1 <= year <= 9999:
        return str(t.isot)
    hour, minute, sec, frac = (int(v) for v in np.ravel(ihmsf)[0].item())
    text = f"{year:d}-{int(im):02d}-{int(iday):02d}T{hour:02d}:{minute:02d}:{sec:02d}"
    return text + (f".{frac:0{precision}d}" if precision > 0 else "")


# TT - UTC (days) of each UTC calendar day (MJD) without a leap second, and
# whether ERFA called that date dubious.  Constant within such a day, so one
# astropy conversion per day serves every frame time in it.
_TT_MINUS_UTC: dict[int, tuple[float, bool]] = {}
_MJD0 = 2400000.5


def _utc_to_tt(t: Any, dubious: list[bool]) -> tuple[NDArray, NDArray] | None:
    """TT two-part JD of UTC times through the cached TT - UTC of their days.

    None when a day holds a leap second (ERFA stretches such a day's
    fraction; astropy converts those times itself).
    """
    from astropy.time import Time

    jd1 = np.asarray(t.jd1, dtype=np.float64)
    jd2 = np.asarray(t.jd2, dtype=np.float64)
    if jd1.ndim == 0:  # one frame time: a dict look-up, no array bookkeeping
        entry = _TT_MINUS_UTC.get(math.floor((float(jd1) - _MJD0) + float(jd2)))
        if entry is not None:
            dubious[0] = dubious[0] or entry[1]
            return jd1, jd2 + entry[0]
    mjd = np.floor((jd1 - _MJD0) + jd2).astype(np.int64)
    days = np.unique(mjd)
    new = [int(d) for d in days if int(d) not in _TT_MINUS_UTC]
    if new:
        start = np.asarray(new, dtype=np.float64)
        from erfa import ErfaWarning

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ErfaWarning)
            edges = Time(np.concatenate([start, start + 1.0]) + _MJD0, format="jd", scale="utc")
            tt = edges.tt
        is_dubious = any("dubious year" in str(w.message) for w in caught)
        offset = (tt.jd1 - edges.jd1) + (tt.jd2 - edges.jd2)
        for k, d in enumerate(new):
            if abs(offset[k] - offset[k + len(new)]) < 1e-12:  # no leap second that day
                _TT_MINUS_UTC[d] = (float(offset[k]), is_dubious)
    entries = [_TT_MINUS_UTC.get(int(d)) for d in days]
    if any(e is None for e in entries):
        return None
    dubious[0] = dubious[0] or any(e[1] for e in entries)  # type: ignore[index]
    table = np.array([e[0] for e in entries])  # type: ignore[index]
    return jd1, jd2 + table[np.searchsorted(days, mjd)]


@contextlib.contextmanager
def _leap_second_warning() -> Iterator[list[bool]]:
    """Replace ERFA's "dubious year" warnings inside the block by one of ours.

    Yields a one-element list; setting it True also warns (a cached date).
    """
    from erfa import ErfaWarning

    flag = [False]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ErfaWarning)
        yield flag
    dubious = flag[0]
    for w in caught:
        if issubclass(w.category, ErfaWarning) and "dubious year" in str(w.message):
            dubious = True
        else:  # anything else (e.g. IERS degraded accuracy) goes through unchanged
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if dubious:
        warnings.warn(
            "UTC time(s) outside ERFA's leap-second table (after ~2028 or before 1960): "
            "TAI - UTC taken from the table's last entry (no new leap second); "
            "positions change < 1 arcsec per second of error",
            FutureLeapSecondWarning,
            stacklevel=4,
        )
