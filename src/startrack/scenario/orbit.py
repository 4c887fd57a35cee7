"""Orbits: Keplerian two-body with J2 secular drift, and TLEs propagated with ``sgp4``.

Both give the spacecraft's position (km) and velocity (km/s) relative to
Earth's centre in GCRS axes (the observer of ``docs/conventions.md``),
vectorised over frame times.

Keplerian (:class:`KeplerianOrbit`)
-----------------------------------
The elements are *mean* elements in GCRS axes (equator and equinox of J2000,
to the 20 mas frame bias).  Two-body motion with the secular J2 drift of the
node, perigee and mean anomaly (Vallado, *Fundamentals of Astrodynamics and
Applications*, 4th ed., eqs. 9-41; Kozai 1959), ``p = a (1 - e^2)``::

    dRAAN/dt = -3/2 n J2 (R/p)^2 cos i
    domega/dt = 3/4 n J2 (R/p)^2 (5 cos^2 i - 1)
    dM/dt    = n [1 + 3/4 J2 (R/p)^2 sqrt(1 - e^2) (3 cos^2 i - 1)]

with ``n = sqrt(mu / a^3)``, ``mu = 398600.4418 km^3/s^2``, ``R = 6378.137 km``
and ``J2 = 1.08262668e-3`` (EGM96/WGS 84).  The short-period J2 terms
(~10 km in position) are not modelled: the secular model is what sets the
sun-synchronous drift and the orbit geometry a star tracker sees.  The
velocity is the exact time derivative of that position (the drifting node
and perigee included), so the nadir frame and the aberration agree with it.
``j2 = False`` gives pure two-body motion.

TLE (:class:`TleOrbit`)
-----------------------
``sgp4`` (Vallado's SGP4/SDP4, WGS 72 constants as the TLE format requires)
gives TEME states.  TEME's x axis is where the IAU 1982 Greenwich mean
sidereal time (GMST82) is counted from along the true equator, so
``r_TOD = R3(-(GAST - GMST82)) r_TEME`` (``GAST`` the IAU 2006/2000A
apparent sidereal time, ``erfa.gst06a``) and ``r_GCRS = NPB^T r_TOD``
(``erfa.pnm06a``, bias-precession-nutation); astropy's ``TEME`` frame uses
the same definition (through ITRS).  The angle is a difference of two
sidereal times, so UTC stands in for UT1 (their difference changes it by
< 1e-9 rad).  The frame's rotation rate (precession, 1e-11 rad/s) is
neglected in the velocity (< 1e-7 km/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError

__all__ = [
    "EARTH_MU_KM3_S2",
    "EARTH_RADIUS_KM",
    "J2",
    "KEPLERIAN_ELEMENTS",
    "KeplerianOrbit",
    "OrbitState",
    "TleOrbit",
    "sun_synchronous_inclination_deg",
]

#: Earth's gravitational parameter (WGS 84 / EGM96), km^3/s^2.
EARTH_MU_KM3_S2 = 398600.4418
#: Earth's equatorial radius (WGS 84), km.
EARTH_RADIUS_KM = 6378.137
#: Earth's second zonal harmonic (EGM96, unnormalised).
J2 = 1.08262668e-3
_DAY_S = 86400.0


@dataclass(frozen=True, eq=False)
class OrbitState:
    """Spacecraft states at T times (GCRS axes, relative to Earth's centre).

    Attributes
    ----------
    position_km : ndarray, shape (T, 3)
    velocity_km_s : ndarray, shape (T, 3)
    argument_of_latitude_deg : ndarray, shape (T,)
        Angle from the ascending node along the orbit (orbit phase), deg in [0, 360).
    """

    position_km: NDArray[np.float64]
    velocity_km_s: NDArray[np.float64]
    argument_of_latitude_deg: NDArray[np.float64]


def _frame_r3(angle: NDArray) -> NDArray:
    """Frame rotations about z, shape (T, 3, 3) (``[[c, s, 0], [-s, c, 0], [0, 0, 1]]``)."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros((*np.shape(angle), 3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, s, -s, c
    out[..., 2, 2] = 1.0
    return out


def _argument_of_latitude_deg(r: NDArray, v: NDArray) -> NDArray:
    """Orbit phase from the ascending node, from states (deg in [0, 360))."""
    h = np.cross(r, v)
    node = np.cross([0.0, 0.0, 1.0], h)
    norm = np.linalg.norm(node, axis=-1, keepdims=True)
    # An equatorial orbit has no node: measure from the x axis.
    node = np.where(norm > 1e-9 * np.linalg.norm(h, axis=-1, keepdims=True), node, [1.0, 0, 0])
    node = node / np.linalg.norm(node, axis=-1, keepdims=True)
    hh = h / np.linalg.norm(h, axis=-1, keepdims=True)
    u = np.arctan2(np.einsum("ti,ti->t", np.cross(node, r), hh), np.einsum("ti,ti->t", node, r))
    return np.degrees(u) % 360.0


@dataclass(frozen=True, kw_only=True)
class KeplerianOrbit:
    """Mean Keplerian elements at an epoch, propagated with J2 secular drift.

    Parameters
    ----------
    semi_major_axis_km : float
        Mean semi-major axis, km (``altitude_km + 6378.137`` in scenario files).
    eccentricity : float
        In [0, 1).
    inclination_deg, raan_deg, arg_perigee_deg, true_anomaly_deg : float
        Angles at the epoch, deg (GCRS equator and equinox).
    j2 : bool
        Apply the J2 secular drift (default True); False: two-body motion.
    """

    semi_major_axis_km: float
    eccentricity: float = 0.0
    inclination_deg: float = 0.0
    raan_deg: float = 0.0
    arg_perigee_deg: float = 0.0
    true_anomaly_deg: float = 0.0
    j2: bool = True

    def __post_init__(self) -> None:
        for name in KEPLERIAN_ELEMENTS:
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ConfigError(f"orbit {name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        if not 0.0 <= self.eccentricity < 1.0:
            raise ConfigError(f"orbit eccentricity must be in [0, 1), got {self.eccentricity}")
        if not 0.0 <= self.inclination_deg <= 180.0:
            raise ConfigError(
                f"orbit inclination_deg must be in [0, 180], got {self.inclination_deg}"
            )
        perigee = self.semi_major_axis_km * (1.0 - self.eccentricity)
        if perigee <= EARTH_RADIUS_KM:
            raise ConfigError(
                f"orbit perigee {perigee - EARTH_RADIUS_KM:.1f} km is below the Earth's "
                "surface; raise altitude_km (semi-major axis) or lower the eccentricity"
            )
        object.__setattr__(self, "j2", bool(self.j2))

    # ------------------------------------------------------------------ rates
    @property
    def mean_motion_rad_s(self) -> float:
        """Two-body mean motion ``sqrt(mu / a^3)``, rad/s."""
        return math.sqrt(EARTH_MU_KM3_S2 / self.semi_major_axis_km**3)

    def secular_rates_rad_s(self) -> tuple[float, float, float]:
        """``(dRAAN/dt, domega/dt, dM/dt)`` of the model, rad/s (J2 terms zero without J2)."""
        n = self.mean_motion_rad_s
        if not self.j2:
            return 0.0, 0.0, n
        e = self.eccentricity
        p = self.semi_major_axis_km * (1.0 - e * e)
        k = J2 * (EARTH_RADIUS_KM / p) ** 2
        ci = math.cos(math.radians(self.inclination_deg))
        raan_dot = -1.5 * n * k * ci
        argp_dot = 0.75 * n * k * (5.0 * ci * ci - 1.0)
        m_dot = n * (1.0 + 0.75 * k * math.sqrt(1.0 - e * e) * (3.0 * ci * ci - 1.0))
        return raan_dot, argp_dot, m_dot

    @property
    def period_s(self) -> float:
        """Orbital period: two-body ``2 pi / n``; with J2 the nodal (draconic) period, s."""
        _, argp_dot, m_dot = self.secular_rates_rad_s()
        return 2.0 * math.pi / (m_dot + argp_dot)

    def _mean_anomaly0(self) -> float:
        e = self.eccentricity
        nu = math.radians(self.true_anomaly_deg)
        ecc_anom = 2.0 * math.atan2(
            math.sqrt(1.0 - e) * math.sin(nu / 2.0), math.sqrt(1.0 + e) * math.cos(nu / 2.0)
        )
        return ecc_anom - e * math.sin(ecc_anom)

    # ------------------------------------------------------------------ states
    def state(self, t_s: ArrayLike) -> OrbitState:
        """Position and velocity at ``t_s`` seconds after the epoch (GCRS, km and km/s).

        Parameters
        ----------
        t_s : array_like, shape (T,)
            Seconds after the elements' epoch (may be negative).
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        e = self.eccentricity
        a = self.semi_major_axis_km
        raan_dot, argp_dot, m_dot = self.secular_rates_rad_s()
        mean = self._mean_anomaly0() + m_dot * t
        raan = math.radians(self.raan_deg) + raan_dot * t
        argp = math.radians(self.arg_perigee_deg) + argp_dot * t
        ecc_anom = _solve_kepler(mean, e)
        cos_e, sin_e = np.cos(ecc_anom), np.sin(ecc_anom)
        root = math.sqrt(1.0 - e * e)
        # Perifocal position and its derivative with respect to the mean anomaly.
        x_pf = a * (cos_e - e)
        y_pf = a * root * sin_e
        de_dm = 1.0 / (1.0 - e * cos_e)
        dx_pf = -a * sin_e * de_dm * m_dot
        dy_pf = a * root * cos_e * de_dm * m_dot
        i = math.radians(self.inclination_deg)
        ci, si = math.cos(i), math.sin(i)
        cw, sw = np.cos(argp), np.sin(argp)
        co, so = np.cos(raan), np.sin(raan)
        # Columns of R3(-RAAN) R1(-i) R3(-argp): perigee direction P, Q, normal W.
        p_vec = np.stack([co * cw - so * sw * ci, so * cw + co * sw * ci, sw * si], axis=-1)
        q_vec = np.stack([-co * sw - so * cw * ci, -so * sw + co * cw * ci, cw * si], axis=-1)
        r = x_pf[:, None] * p_vec + y_pf[:, None] * q_vec
        v = dx_pf[:, None] * p_vec + dy_pf[:, None] * q_vec
        if raan_dot or argp_dot:
            w_vec = np.stack([so * si, -co * si, np.full_like(co, ci)], axis=-1)
            # The perigee turns about the orbit normal, the node about the pole.
            v = v + argp_dot * np.cross(w_vec, r) + raan_dot * np.cross([0.0, 0.0, 1.0], r)
        return OrbitState(r, v, _argument_of_latitude_deg(r, v))


#: The six elements of a :class:`KeplerianOrbit` (its float fields), in order.
KEPLERIAN_ELEMENTS = tuple(f.name for f in fields(KeplerianOrbit) if f.type == "float")


def _solve_kepler(mean: NDArray, e: float) -> NDArray:
    """Eccentric anomaly from mean anomaly (Newton, to 1e-14 rad)."""
    m = np.mod(mean, 2.0 * np.pi)
    ecc = m + e * np.sin(m) if e < 0.8 else np.full_like(m, np.pi)
    for _ in range(50):
        step = (ecc - e * np.sin(ecc) - m) / (1.0 - e * np.cos(ecc))
        ecc = ecc - step
        if np.max(np.abs(step), initial=0.0) < 1e-14:
            break
    return ecc + (mean - m)


def sun_synchronous_inclination_deg(altitude_km: float, eccentricity: float = 0.0) -> float:
    """Inclination whose J2 node drift follows the mean Sun (0.98565 deg/day), deg."""
    a = EARTH_RADIUS_KM + float(altitude_km)
    n = math.sqrt(EARTH_MU_KM3_S2 / a**3)
    p = a * (1.0 - eccentricity**2)
    rate = 2.0 * math.pi / (365.2422 * _DAY_S)
    cos_i = -rate / (1.5 * n * J2 * (EARTH_RADIUS_KM / p) ** 2)
    if not -1.0 <= cos_i <= 1.0:
        raise ConfigError(f"no sun-synchronous orbit at altitude {altitude_km} km")
    return math.degrees(math.acos(cos_i))


class TleOrbit:
    """A two-line element set propagated with ``sgp4`` (TEME), rotated to GCRS.

    Parameters
    ----------
    line1, line2 : str
        The two TLE lines.
    """

    def __init__(self, line1: str, line2: str) -> None:
        from sgp4.api import WGS72, Satrec

        self.lines = (str(line1).rstrip(), str(line2).rstrip())
        try:
            self._sat = Satrec.twoline2rv(*self.lines, WGS72)
        except (ValueError, IndexError) as exc:
            raise ConfigError(f"orbit tle: not a valid two-line element set ({exc})") from None
        if self._sat.error:
            raise ConfigError(
                f"orbit tle: not a valid two-line element set (sgp4 error {self._sat.error})"
            )

    def __repr__(self) -> str:
        return f"TleOrbit({self.lines[0]!r}, {self.lines[1]!r})"

    def __reduce__(self) -> tuple[Any, ...]:  # Satrec objects do not pickle
        return (TleOrbit, self.lines)

    @property
    def epoch_jd_utc(self) -> tuple[float, float]:
        """The elements' epoch, two-part UTC Julian date (day, fraction)."""
        return float(self._sat.jdsatepoch), float(self._sat.jdsatepochF)

    @property
    def period_s(self) -> float:
        """Period from the mean motion ``no_kozai``, s."""
        return 2.0 * math.pi / self._sat.no_kozai * 60.0

    def teme_state(
        self, jd1_utc: ArrayLike, jd2_utc: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """SGP4 position (km) and velocity (km/s) in TEME at UTC Julian dates ``jd1 + jd2``.

        Raises
        ------
        ConfigError
            When sgp4 reports an error (decayed orbit, eccentricity out of range).
        """
        jd1 = np.atleast_1d(np.asarray(jd1_utc, dtype=np.float64))
        jd2 = np.atleast_1d(np.asarray(jd2_utc, dtype=np.float64))
        err, r, v = self._sat.sgp4_array(jd1, jd2)
        if np.any(err):
            code = int(err[np.flatnonzero(err)[0]])
            raise ConfigError(
                f"orbit tle: sgp4 error {code} at some frame times (e.g. a decayed orbit or "
                "elements propagated too far from their epoch)"
            )
        return np.asarray(r, np.float64), np.asarray(v, np.float64)

    def state_at(
        self, jd1_utc: ArrayLike, jd2_utc: ArrayLike, jd1_tt: ArrayLike, jd2_tt: ArrayLike
    ) -> OrbitState:
        """GCRS states at the given times (UTC for sgp4, TT for the rotation)."""
        r_teme, v_teme = self.teme_state(jd1_utc, jd2_utc)
        rot = teme_to_gcrs_matrix(jd1_utc, jd2_utc, jd1_tt, jd2_tt)
        r = np.einsum("tij,tj->ti", rot, r_teme)
        v = np.einsum("tij,tj->ti", rot, v_teme)
        return OrbitState(r, v, _argument_of_latitude_deg(r, v))


def teme_to_gcrs_matrix(
    jd1_utc: ArrayLike, jd2_utc: ArrayLike, jd1_tt: ArrayLike, jd2_tt: ArrayLike
) -> NDArray[np.float64]:
    """Rotation matrices TEME -> GCRS at the given times, shape (T, 3, 3).

    ``M = NPB^T R3(-(GAST06 - GMST82))`` (module notes); UTC Julian dates
    stand in for UT1.
    """
    import erfa

    u1, u2, t1, t2 = (
        np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (jd1_utc, jd2_utc, jd1_tt, jd2_tt)
    )
    npb = erfa.pnm06a(t1, t2)
    angle = erfa.gst06a(u1, u2, t1, t2) - erfa.gmst82(u1, u2)
    return np.einsum("tji,tjk->tik", npb, _frame_r3(-angle))
