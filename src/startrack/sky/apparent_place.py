"""Catalog (ICRS, at the epoch) <-> apparent directions for a moving observer.

The apparent ("proper") direction of a star for an observer at barycentric
position ``b`` moving with barycentric velocity ``v`` is built in three steps,
the same as ERFA's ``eraAtciqz`` (and astropy's ICRS -> GCRS transformation
with ``obsgeoloc``/``obsgeovel``), evaluated here with the closed forms on
``(..., 3)`` arrays:

1. **Parallax** (annual, plus the geocentric part from the spacecraft's offset
   from Earth's centre): the star at distance ``d = 1 au / pi`` seen from
   ``b`` has direction ``p = normalize(u - pi b)`` with ``pi`` the parallax in
   radians and ``b`` in au.  Stars with no parallax (NaN, <= 0) stay at ``u``.
2. **Light deflection by the Sun** (IERS Conventions 2010 eq. 7.67, ERFA
   ``eraLd``): ``p' = p + (R_s / e_m) / (1 + q.e) * p x (e x q)`` with ``R_s``
   the Sun's Schwarzschild radius (1.974e-8 au), ``e`` the unit vector from the
   Sun to the observer, ``e_m`` their distance (au), ``q`` the unit vector from
   the Sun to the star; the denominator is floored at 1e-6 as astropy does.
   Up to 1.75 arcsec at the Sun's limb, 4 mas at 90 deg.
3. **Relativistic aberration** (ERFA ``eraAb``, Klioner 2003):
   ``p'' = normalize(g p' + (1 + p'.b/(1 + g)) b + (R_s/e_m)(b - (p'.b) p'))``
   with ``b = v / c`` and ``g = sqrt(1 - |b|^2)``; up to 20.5 arcsec for Earth's
   30 km/s plus 5 arcsec for a low orbit's 7.5 km/s.

Not included (each below 1 mas for a star tracker): deflection by Earth
(0.6 mas at a ground observer's limb, less in orbit) and the planets (Jupiter:
16 mas at its limb, < 1 mas beyond 90 arcsec of it).

Steps 2 and 3 are written once each, as the compiled :func:`deflect` and
:func:`aberrate`: the stars' kernel here, the solar-system bodies' kernel
(:mod:`startrack.sky.ephemeris`) and the array functions
:func:`light_deflection` and :func:`aberration` all call them.

The inverse :func:`catalog_place` (apparent -> catalog, to correct measured
directions) iterates the forward transform to full double precision.

An :class:`ObserverState` holds what the three steps need; build one with
:func:`startrack.sky.ephemeris.observer_state` from a frame time and the
spacecraft's GCRS position and velocity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError

__all__ = [
    "AU_KM",
    "C_KM_S",
    "SCHWARZSCHILD_RADIUS_SUN_AU",
    "ObserverState",
    "aberrate",
    "aberration",
    "angle_between_rad",
    "apparent_place",
    "catalog_place",
    "deflect",
    "light_deflection",
    "parallax_shift",
]

#: Astronomical unit, km (IAU 2012 Resolution B2).
AU_KM = 149_597_870.7
#: Speed of light, km/s.
C_KM_S = 299_792.458
#: Schwarzschild radius of the Sun 2 GM/c^2, au (ERFA ``ERFA_SRS``).
SCHWARZSCHILD_RADIUS_SUN_AU = 1.97412574336e-8
_MAS_TO_RAD = np.pi / (180.0 * 3600.0 * 1000.0)
# Floor of 1 + q.e (astropy's atciqz): keeps deflection finite behind the Sun.
_DEFLECTION_FLOOR = 1e-6


def _vec3(value: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape[-1:] != (3,):
        raise ConfigError(f"{name} must have shape (..., 3), got {arr.shape}")
    if not np.isfinite(arr).all():  # the method: no wrapper per call
        raise ConfigError(f"{name} must be finite")
    return arr


def _dot(a: NDArray, b: NDArray) -> NDArray:
    return np.einsum("...i,...i->...", a, b)[..., None]


def _normalize(v: NDArray) -> NDArray:
    return v / np.sqrt(_dot(v, v))


def angle_between_rad(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Angle between vectors (any norm), rad, shape (...).

    ``2 atan2(|a' - b'|, |a' + b'|)`` of the unit vectors: full precision at
    all angles (``arccos`` of a dot product loses half the digits near 0).
    """
    ua = _normalize(np.asarray(a, dtype=np.float64))
    ub = _normalize(np.asarray(b, dtype=np.float64))
    d, s = ua - ub, ua + ub
    return 2.0 * np.arctan2(np.sqrt(_dot(d, d)[..., 0]), np.sqrt(_dot(s, s)[..., 0]))


@dataclass(frozen=True)
class ObserverState:
    """Barycentric state of the observer at one time (or several, on a leading axis).

    Parameters
    ----------
    position_bcrs_au : array_like, shape (..., 3)
        Observer's position relative to the solar-system barycentre, ICRS
        axes, au.
    velocity_bcrs_km_s : array_like, shape (..., 3)
        Observer's barycentric velocity (Earth's plus the spacecraft's
        geocentric velocity), ICRS axes, km/s.
    heliocentric_position_au : array_like, shape (..., 3)
        Observer's position relative to the Sun's centre, au.

    Notes
    -----
    With states for T times (shape ``(T, 3)``) and N stars, pass directions
    of shape ``(N, 3)`` and index the state as ``state[:, None]`` so that
    everything broadcasts to ``(T, N, 3)``; ``state[i]`` is time ``i``.
    """

    position_bcrs_au: NDArray[np.float64]
    velocity_bcrs_km_s: NDArray[np.float64]
    heliocentric_position_au: NDArray[np.float64]

    def __post_init__(self) -> None:
        for name in ("position_bcrs_au", "velocity_bcrs_km_s", "heliocentric_position_au"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        speed = np.linalg.norm(self.velocity_bcrs_km_s, axis=-1)
        if (speed >= C_KM_S).any():
            raise ConfigError(f"observer speed must be < c, got {np.max(speed)} km/s")
        if (np.linalg.norm(self.heliocentric_position_au, axis=-1) <= 0).any():
            raise ConfigError("observer must not sit at the Sun's centre")

    @property
    def beta(self) -> NDArray[np.float64]:
        """Velocity in units of c, shape (..., 3)."""
        return self.velocity_bcrs_km_s / C_KM_S

    @property
    def sun_distance_au(self) -> NDArray[np.float64]:
        """Sun-observer distance, au, shape (..., 1)."""
        return np.sqrt(_dot(self.heliocentric_position_au, self.heliocentric_position_au))

    def __getitem__(self, index: Any) -> ObserverState:
        """The states at ``index`` of the leading axes (e.g. ``state[:, None]``)."""
        return ObserverState(
            position_bcrs_au=self.position_bcrs_au[index],
            velocity_bcrs_km_s=self.velocity_bcrs_km_s[index],
            heliocentric_position_au=self.heliocentric_position_au[index],
        )


def parallax_shift(
    u: ArrayLike, parallax_mas: ArrayLike, position_bcrs_au: ArrayLike
) -> NDArray[np.float64]:
    """Directions seen from ``position_bcrs_au`` of stars at catalog directions ``u``.

    Parameters
    ----------
    u : array_like, shape (..., 3)
        Barycentric (catalog) unit vectors.
    parallax_mas : array_like, shape (...)
        Parallaxes, mas; NaN or <= 0 means no parallax (infinitely far).
    position_bcrs_au : array_like, shape (..., 3)
        Observer's barycentric position, au.

    Returns
    -------
    ndarray, shape (..., 3)
        Unit vectors from the observer to the stars.
    """
    u = np.asarray(u, dtype=np.float64)
    plx = np.asarray(parallax_mas, dtype=np.float64)
    plx_rad = np.where(np.isfinite(plx) & (plx > 0), plx, 0.0) * _MAS_TO_RAD
    return _normalize(u - plx_rad[..., None] * np.asarray(position_bcrs_au, dtype=np.float64))


def light_deflection(
    p: ArrayLike, q: ArrayLike, e: ArrayLike, sun_distance_au: ArrayLike
) -> NDArray[np.float64]:
    """Gravitational deflection of light by the Sun (ERFA ``eraLd`` with ``bm = 1``).

    Parameters
    ----------
    p : array_like, shape (..., 3)
        Unit vector from the observer to the source (before deflection).
    q : array_like, shape (..., 3)
        Unit vector from the Sun to the source (``q = p`` for a star).
    e : array_like, shape (..., 3)
        Unit vector from the Sun to the observer.
    sun_distance_au : array_like, shape (..., 1) or (...)
        Sun-observer distance, au.

    Returns
    -------
    ndarray, shape (..., 3)
        Deflected unit vectors (the "natural" direction).
    """
    p, q, e = (np.asarray(a, dtype=np.float64) for a in (p, q, e))
    return _rows(_deflection_rows, (p, q, e), sun_distance_au)


def _rows(kernel, vectors, sun_distance_au):
    """``kernel`` over broadcast ``(..., 3)`` vectors and ``R_s / e_m`` of ``sun_distance_au``."""
    em = np.asarray(sun_distance_au, dtype=np.float64)
    if em.ndim == 0 or em.shape[-1:] != (1,):
        em = em[..., None]
    shape = np.broadcast_shapes(*(v.shape for v in vectors), (*em.shape[:-1], 3))
    flat = [np.ascontiguousarray(np.broadcast_to(v, shape).reshape(-1, 3)) for v in vectors]
    srs_em = np.ascontiguousarray(
        np.broadcast_to(SCHWARZSCHILD_RADIUS_SUN_AU / em, (*shape[:-1], 1)).reshape(-1)
    )
    out = np.empty_like(flat[0])
    kernel(*flat, srs_em, out)
    return out.reshape(shape)


@numba.njit(cache=True, nogil=True)
def deflect(p0, p1, p2, q0, q1, q2, e0, e1, e2, srs_em):  # pragma: no cover - compiled
    """The Sun's deflection of one direction: the formula of :func:`light_deflection`, compiled.

    ``p`` the unit direction to the source, ``q`` the unit vector from the
    Sun to the source, ``e`` from the Sun to the observer, ``srs_em = R_s /
    e_m``; returns the deflected unit direction's three components.  The one
    implementation: the stars' kernel, the bodies' kernel
    (:mod:`startrack.sky.ephemeris`) and :func:`light_deflection` call it.
    """
    w = srs_em / max(1.0 + (q0 * e0 + q1 * e1 + q2 * e2), _DEFLECTION_FLOOR)
    # p x (e x q) = e (p.q) - q (p.e): no cross products.
    pq = p0 * q0 + p1 * q1 + p2 * q2
    pe = p0 * e0 + p1 * e1 + p2 * e2
    r0 = p0 + w * (e0 * pq - q0 * pe)
    r1 = p1 + w * (e1 * pq - q1 * pe)
    r2 = p2 + w * (e2 * pq - q2 * pe)
    n = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    return r0 / n, r1 / n, r2 / n


@numba.njit(cache=True, nogil=True)
def _deflection_rows(p, q, e, srs_em, out):  # pragma: no cover - compiled
    for i in range(p.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = deflect(
            p[i, 0], p[i, 1], p[i, 2], q[i, 0], q[i, 1], q[i, 2], e[i, 0], e[i, 1], e[i, 2],
            srs_em[i],
        )  # fmt: skip


def aberration(
    p: ArrayLike, velocity_km_s: ArrayLike, sun_distance_au: ArrayLike
) -> NDArray[np.float64]:
    """Relativistic stellar aberration for an observer moving at ``velocity_km_s``.

    The closed form of ERFA ``eraAb`` (Klioner 2003), including its small
    gravitational time-dilation term ``R_s / e_m``: :func:`aberrate` on each
    element, the same code as the apparent places of stars and bodies.

    Parameters
    ----------
    p : array_like, shape (..., 3)
        Natural direction (after light deflection), unit vectors.
    velocity_km_s : array_like, shape (..., 3)
        Observer's barycentric velocity, km/s.
    sun_distance_au : array_like, shape (..., 1) or (...)
        Sun-observer distance, au.

    Returns
    -------
    ndarray, shape (..., 3)
        Proper (apparent) unit vectors.
    """
    p = np.asarray(p, dtype=np.float64)
    b = np.asarray(velocity_km_s, dtype=np.float64) / C_KM_S
    return _rows(_aberration_rows, (p, b), sun_distance_au)


@numba.njit(cache=True, nogil=True)
def aberrate(p0, p1, p2, b0, b1, b2, srs_em):  # pragma: no cover - compiled
    """The aberration of one direction: the closed form of :func:`aberration`, compiled.

    ``p`` the natural unit direction, ``b = v / c``, ``srs_em = R_s / e_m``;
    returns the proper unit direction's three components.  The one
    implementation of the formula: the stars' kernel, the solar-system
    bodies' kernel (:mod:`startrack.sky.ephemeris`) and :func:`aberration`
    all call it.
    """
    g = math.sqrt(1.0 - (b0 * b0 + b1 * b1 + b2 * b2))
    pdv = p0 * b0 + p1 * b1 + p2 * b2
    w1 = 1.0 + pdv / (1.0 + g)
    r0 = g * p0 + w1 * b0 + srs_em * (b0 - pdv * p0)
    r1 = g * p1 + w1 * b1 + srs_em * (b1 - pdv * p1)
    r2 = g * p2 + w1 * b2 + srs_em * (b2 - pdv * p2)
    n = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    return r0 / n, r1 / n, r2 / n


@numba.njit(cache=True, nogil=True)
def _aberration_rows(p, b, srs_em, out):  # pragma: no cover - compiled
    for i in range(p.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = aberrate(
            p[i, 0], p[i, 1], p[i, 2], b[i, 0], b[i, 1], b[i, 2], srs_em[i]
        )


@numba.njit(cache=True, nogil=True)
def _apparent_kernel(u, plx_rad, eb, e, beta, em, rows, deflection, out):  # pragma: no cover
    """The three steps of the module docstring, one star at a time (compiled).

    ``u``, ``out``: (M, 3); ``plx_rad``: (M,); the state arrays ``eb``, ``e``
    (unit), ``beta`` (v/c): (K, 3) and ``em``: (K,); element ``i`` is seen
    from state ``rows[i]`` (``rows`` empty: state 0, K = 1).
    """
    per_element = rows.shape[0] > 0
    for i in range(u.shape[0]):
        j = rows[i] if per_element else 0
        s = plx_rad[i]
        # 1. parallax
        p0 = u[i, 0] - s * eb[j, 0]
        p1 = u[i, 1] - s * eb[j, 1]
        p2 = u[i, 2] - s * eb[j, 2]
        inv = 1.0 / math.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
        p0, p1, p2 = p0 * inv, p1 * inv, p2 * inv
        e0, e1, e2 = e[j, 0], e[j, 1], e[j, 2]
        srs_em = SCHWARZSCHILD_RADIUS_SUN_AU / em[j]
        # 2. light deflection, q from the Sun to the star
        if deflection:
            k = s * em[j]
            q0, q1, q2 = p0 + k * e0, p1 + k * e1, p2 + k * e2
            inv = 1.0 / math.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
            p0, p1, p2 = deflect(p0, p1, p2, q0 * inv, q1 * inv, q2 * inv, e0, e1, e2, srs_em)
        # 3. aberration
        out[i, 0], out[i, 1], out[i, 2] = aberrate(
            p0, p1, p2, beta[j, 0], beta[j, 1], beta[j, 2], srs_em
        )


_NO_ROWS = np.zeros(0, dtype=np.intp)


def _forward(
    u: NDArray, plx_rad: NDArray, observer: ObserverState, *, deflection: bool
) -> NDArray:
    """Broadcast directions and states, then run the compiled kernel."""
    shape = np.broadcast_shapes(u.shape, observer.position_bcrs_au.shape)
    em = observer.sun_distance_au
    lead = observer.position_bcrs_au.shape[:-1]
    # The K distinct states once, and each element's row among them (a state
    # per frame and many stars per frame: no copy of the states per star).
    eb, e, beta, em_k = (
        np.ascontiguousarray(a.reshape(-1, a.shape[-1]))
        for a in (observer.position_bcrs_au, observer.heliocentric_position_au / em,
                  observer.beta, em)
    )  # fmt: skip
    if lead:
        rows = np.arange(eb.shape[0]).reshape(lead)
        rows = np.ascontiguousarray(np.broadcast_to(rows, shape[:-1]).reshape(-1))
    else:
        rows = _NO_ROWS
    flat_u = np.ascontiguousarray(np.broadcast_to(u, shape).reshape(-1, 3))
    flat_plx = np.ascontiguousarray(np.broadcast_to(plx_rad, shape[:-1]).reshape(-1))
    out = np.empty_like(flat_u)
    _apparent_kernel(flat_u, flat_plx, eb, e, beta, em_k[:, 0].copy(), rows, deflection, out)
    return out.reshape(shape)


def _parallax_rad(parallax_mas: ArrayLike | None, shape: tuple[int, ...]) -> NDArray:
    if parallax_mas is None:
        return np.zeros(shape)
    plx = np.asarray(parallax_mas, dtype=np.float64)
    try:
        plx = np.broadcast_to(plx, shape)
    except ValueError:
        raise ConfigError(
            f"parallax_mas must broadcast to the directions' shape {shape}, got {plx.shape}"
        ) from None
    return np.where(np.isfinite(plx) & (plx > 0), plx, 0.0) * _MAS_TO_RAD


def apparent_place(
    u_catalog: ArrayLike,
    *,
    observer: ObserverState,
    parallax_mas: ArrayLike | None = None,
    deflection: bool = True,
) -> NDArray[np.float64]:
    """Apparent directions of stars for an observer: parallax, deflection, aberration.

    Parameters
    ----------
    u_catalog : array_like, shape (..., 3)
        Catalog (ICRS, barycentric) unit vectors at the observation epoch
        (proper motion already applied).
    observer : ObserverState
        The observer's barycentric state; its arrays broadcast with
        ``u_catalog`` (e.g. ``(N, 3)`` directions with a single-time state, or
        ``state[:, None]`` for T times giving ``(T, N, 3)``).
    parallax_mas : array_like, shape (...), optional
        Parallaxes, mas (NaN or <= 0: none).  Default: no parallax.
    deflection : bool
        Apply the Sun's light deflection (default True).

    Returns
    -------
    ndarray, shape broadcast of (..., 3)
        Apparent unit vectors, ICRS axes (GCRS for a geocentric observer).
    """
    u = _vec3(u_catalog, "u_catalog")
    plx = _parallax_rad(parallax_mas, u.shape[:-1])
    return _forward(u, plx, observer, deflection=deflection)


def catalog_place(
    u_apparent: ArrayLike,
    *,
    observer: ObserverState,
    parallax_mas: ArrayLike | None = None,
    deflection: bool = True,
    max_iterations: int = 8,
) -> NDArray[np.float64]:
    """Invert :func:`apparent_place`: catalog directions of apparent directions.

    Fixed-point iteration ``u <- normalize(u + (target - F(u)))``: the
    transform is the identity plus terms of order 1e-4 rad, so each pass
    gains about four digits (near the Sun, where deflection grows, a few
    more passes); it stops when the residual is below 1e-15 rad.

    Parameters
    ----------
    u_apparent : array_like, shape (..., 3)
        Apparent unit vectors (e.g. measured star directions in ICRS axes).
    observer, parallax_mas, deflection
        As for :func:`apparent_place`.
    max_iterations : int
        Upper bound on the passes (default 8).

    Returns
    -------
    ndarray, shape broadcast of (..., 3)
        Catalog (barycentric ICRS) unit vectors.
    """
    target = _normalize(_vec3(u_apparent, "u_apparent"))
    shape = np.broadcast_shapes(target.shape, observer.position_bcrs_au.shape)[:-1]
    plx = np.broadcast_to(_parallax_rad(parallax_mas, target.shape[:-1]), shape)
    target = np.broadcast_to(target, (*shape, 3))
    # (the kernel normalizes the parallax-shifted vector, so u need not be unit)
    u = target.copy()
    for _ in range(max_iterations):
        residual = target - _forward(u, plx, observer, deflection=deflection)
        u = _normalize(u + residual)
        if np.max(np.abs(residual), initial=0.0) < 1e-15:
            break
    return u
