"""The pixel-integrated Gaussian, shared by the renderer and the centroiders.

A unit-flux 1-D Gaussian of centre ``c`` and width ``s`` puts the fraction

    E(u) = Phi((u + 1/2 - c) / s) - Phi((u - 1/2 - c) / s)

of its flux in the pixel of centre ``u`` (``Phi`` the normal CDF); a circular
2-D Gaussian star is the outer product ``E(v) E(u)``.  The renderer draws
stars with it, the centroiders weight and fit with it, and the Cramer-Rao
bound differentiates it: one implementation, here, below both stages (it
needs numpy and numba only, so the centroiders do not import the renderer).

Precision: one CDF evaluation per pixel edge, as the tail ``t(z) = Phi(-|z|)``;
a pixel right of the centre holds ``t(a) - t(b)``, left of it ``t(b) - t(a)``
and across it ``1 - t(a) - t(b)``.  Every difference is of small numbers, so
far-tail pixels keep full relative precision (an ``erf`` difference loses
them to cancellation beyond ~5 sigma).

The integral itself is the compiled kernels :func:`fill_fractions` and
:func:`fill_fractions_and_derivatives` (numba, one star's profile over
precomputed edges); the array functions below loop them over many centres.

The centroid iterations evaluate ~15 profiles per star, and the ``erfc`` of
each edge was most of their cost: they call :func:`fill_fractions_tabulated`
and :func:`fill_fractions_and_derivatives_tabulated` instead, the same
integral with the tail from a table (cubic Hermite interpolation between
exact values and slopes every 1/128 sigma up to 9 sigma, zero beyond; the
density of the derivatives is the interpolant's slope).  Its absolute error
is below 6e-12 of the flux (relative, 1e-8 within 6 sigma; 3e-9 on the density):
far below any noise or any iteration's tolerance, but not the full
relative precision of the far tails, which the renderer and the
Cramer-Rao bound keep.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.jit_options import NO_REFCOUNT

__all__ = [
    "centred_fractions",
    "derivatives_many",
    "edge_fractions_and_derivatives",
    "fill_fractions",
    "fill_fractions_and_derivatives",
    "fill_fractions_and_derivatives_tabulated",
    "fill_fractions_tabulated",
    "normal_tail",
    "pixel_edges",
    "pixel_fractions",
    "pixel_fractions_and_derivatives",
    "pixel_integrated_gaussian_1d",
    "tabulated_tail",
]

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_SQRT1_2 = math.sqrt(0.5)
# The centroid iterations' profiles allocate nothing: compiled without numba's
# reference counting, which costs more than the profile (some fifteen a star).
_PROFILE_JIT = {"cache": True, "nogil": True, **NO_REFCOUNT}


# ------------------------------------------------------------------ kernels
@numba.njit(cache=True, nogil=True)
def normal_tail(z: float) -> float:  # pragma: no cover - compiled
    """``Phi(-|z|)``, the normal tail beyond ``|z|`` (erf near 0, erfc beyond 1)."""
    x = abs(z) * _SQRT1_2
    if x < _SQRT1_2:
        return 0.5 - 0.5 * math.erf(x)
    return 0.5 * math.erfc(x)


@numba.njit(cache=True, nogil=True)
def _between(za: float, zb: float, ta: float, tb: float) -> float:  # pragma: no cover
    """Flux between standardised ends ``za <= zb`` with tails ``ta, tb``."""
    if za < 0.0 and zb > 0.0:
        return (1.0 - ta) - tb
    return abs(ta - tb)


@numba.njit(cache=True, nogil=True)
def fill_fractions(edges, centre, sigma, out):  # pragma: no cover - compiled
    """``out[k]`` = flux of a unit Gaussian (``centre``, ``sigma``) between
    ``edges[k]`` and ``edges[k + 1]`` (``out`` has ``edges.size - 1`` entries)."""
    za = (edges[0] - centre) / sigma
    ta = normal_tail(za)
    for k in range(out.size):
        zb = (edges[k + 1] - centre) / sigma
        tb = normal_tail(zb)
        out[k] = _between(za, zb, ta, tb)
        za, ta = zb, tb


@numba.njit(cache=True, nogil=True)
def fill_fractions_and_derivatives(edges, centre, sigma, e, de_dc, de_ds):  # pragma: no cover
    """:func:`fill_fractions` and its derivatives with respect to the centre and the width.

    ``dE/dc = -(phi(z_b) - phi(z_a)) / s``, ``dE/ds = -(z_b phi(z_b) - z_a phi(z_a)) / s``.
    """
    za = (edges[0] - centre) / sigma
    ta = normal_tail(za)
    pa = math.exp(-0.5 * za * za) * _INV_SQRT_2PI
    for k in range(e.size):
        zb = (edges[k + 1] - centre) / sigma
        tb = normal_tail(zb)
        pb = math.exp(-0.5 * zb * zb) * _INV_SQRT_2PI
        e[k] = _between(za, zb, ta, tb)
        de_dc[k] = -(pb - pa) / sigma
        de_ds[k] = -(zb * pb - za * pa) / sigma
        za, ta, pa = zb, tb, pb


#: Tail table: nodes every 1/_TAIL_PER_SIGMA sigma up to _TAIL_MAX_NODE / _TAIL_PER_SIGMA.
_TAIL_PER_SIGMA = 128.0
_TAIL_MAX_NODE = 9 * 128


def _tail_coefficients() -> NDArray[np.float64]:
    """Cubic Hermite coefficients of ``Phi(-z)`` per interval (in the interval's
    own coordinate ``0 <= s < 1``); the last row (beyond the table) is zero."""
    z = np.arange(_TAIL_MAX_NODE + 1) / _TAIL_PER_SIGMA
    f = np.array([0.5 * math.erfc(v * _SQRT1_2) for v in z])
    d = -np.exp(-0.5 * z * z) * _INV_SQRT_2PI / _TAIL_PER_SIGMA  # slope per interval
    f0, f1, d0, d1 = f[:-1], f[1:], d[:-1], d[1:]
    coef = np.zeros((_TAIL_MAX_NODE + 1, 4))
    coef[:-1, 0] = f0
    coef[:-1, 1] = d0
    coef[:-1, 2] = 3.0 * (f1 - f0) - 2.0 * d0 - d1
    coef[:-1, 3] = 2.0 * (f0 - f1) + d0 + d1
    return coef


_TAIL_COEF = _tail_coefficients()


@numba.njit(**_PROFILE_JIT)
def tabulated_tail(z: float) -> float:  # pragma: no cover - compiled
    """:func:`normal_tail` from the table (absolute error < 6e-12; 0 beyond 9 sigma)."""
    a = abs(z) * _TAIL_PER_SIGMA
    if not a < _TAIL_MAX_NODE:
        return 0.0 if a >= _TAIL_MAX_NODE else math.nan
    k = int(a)
    t = a - k
    return _TAIL_COEF[k, 0] + t * (
        _TAIL_COEF[k, 1] + t * (_TAIL_COEF[k, 2] + t * _TAIL_COEF[k, 3])
    )


@numba.njit(**_PROFILE_JIT)
def fill_fractions_tabulated(edges, centre, sigma, out):  # pragma: no cover - compiled
    """:func:`fill_fractions` with :func:`tabulated_tail` (the centroid iterations' profile)."""
    inv = 1.0 / sigma
    za = (edges[0] - centre) * inv
    ta = tabulated_tail(za)
    for k in range(out.size):
        zb = (edges[k + 1] - centre) * inv
        tb = tabulated_tail(zb)
        out[k] = _between(za, zb, ta, tb)
        za, ta = zb, tb


@numba.njit(**_PROFILE_JIT)
def _tabulated_tail_and_density(z):  # pragma: no cover - compiled
    """``Phi(-|z|)`` and the normal density ``phi(z)`` from the table (the density
    is the interpolant's slope: error < 3e-9; 0 beyond 9 sigma)."""
    a = abs(z) * _TAIL_PER_SIGMA
    if not a < _TAIL_MAX_NODE:
        return (0.0, 0.0) if a >= _TAIL_MAX_NODE else (math.nan, math.nan)
    k = int(a)
    t = a - k
    c1, c2, c3 = _TAIL_COEF[k, 1], _TAIL_COEF[k, 2], _TAIL_COEF[k, 3]
    tail = _TAIL_COEF[k, 0] + t * (c1 + t * (c2 + t * c3))
    return tail, -(c1 + t * (2.0 * c2 + 3.0 * t * c3)) * _TAIL_PER_SIGMA


@numba.njit(**_PROFILE_JIT)
def fill_fractions_and_derivatives_tabulated(
    edges, centre, sigma, e, de_dc, de_ds
):  # pragma: no cover - compiled
    """:func:`fill_fractions_and_derivatives` with the tail and the density from the table."""
    inv = 1.0 / sigma
    za = (edges[0] - centre) * inv
    ta, pa = _tabulated_tail_and_density(za)
    for k in range(e.size):
        zb = (edges[k + 1] - centre) * inv
        tb, pb = _tabulated_tail_and_density(zb)
        e[k] = _between(za, zb, ta, tb)
        de_dc[k] = -(pb - pa) * inv
        de_ds[k] = -(zb * pb - za * pa) * inv
        za, ta, pa = zb, tb, pb


@numba.njit(cache=True, nogil=True)
def _fractions_many(edges, centres, sigmas, out):  # pragma: no cover - compiled
    for i in range(centres.size):
        fill_fractions(edges, centres[i], sigmas[i], out[i])


@numba.njit(cache=True, nogil=True)
def derivatives_many(edges, centres, sigmas, e, de_dc, de_ds):  # pragma: no cover
    """:func:`fill_fractions_and_derivatives` of each centre (and width) into the rows
    of ``e``, ``de_dc``, ``de_ds`` (compiled loop; the array form is
    :func:`edge_fractions_and_derivatives`)."""
    for i in range(centres.size):
        fill_fractions_and_derivatives(edges, centres[i], sigmas[i], e[i], de_dc[i], de_ds[i])


@numba.njit(cache=True, nogil=True)
def _intervals(lo, hi, sigma, out):  # pragma: no cover - compiled
    for i in range(lo.size):
        za, zb = lo[i] / sigma[i], hi[i] / sigma[i]
        out[i] = _between(za, zb, normal_tail(za), normal_tail(zb))


# ------------------------------------------------------------------ array API
def pixel_edges(u_px: ArrayLike) -> NDArray[np.float64]:
    """Edges ``u - 1/2`` and the last ``u + 1/2`` of consecutive pixels of centres ``u_px``."""
    u = np.asarray(u_px, dtype=np.float64)
    edges = np.empty(u.size + 1)
    np.subtract(u, 0.5, out=edges[:-1])
    edges[-1] = u[-1] + 0.5
    return edges


def _flat_pair(centre_px: ArrayLike, sigma_px: ArrayLike):
    """Centres and widths broadcast together and flattened (contiguous float64)."""
    c, s = np.broadcast_arrays(
        np.asarray(centre_px, dtype=np.float64), np.asarray(sigma_px, dtype=np.float64)
    )
    return c.shape, np.ascontiguousarray(c).ravel(), np.ascontiguousarray(s).ravel()


def pixel_integrated_gaussian_1d(lo: ArrayLike, hi: ArrayLike, sigma: ArrayLike) -> NDArray:
    """Integral of a unit 1-D Gaussian (centre 0, width ``sigma``) from ``lo`` to ``hi``.

    Parameters
    ----------
    lo, hi : array_like
        Interval ends, same units as ``sigma`` (``lo <= hi``); broadcast together.
    sigma : array_like
        Gaussian standard deviation (> 0).

    Returns
    -------
    ndarray
        ``Phi(hi/sigma) - Phi(lo/sigma)``, with full relative precision in the tails.
    """
    a, b, s = np.broadcast_arrays(
        np.asarray(lo, np.float64), np.asarray(hi, np.float64), np.asarray(sigma, np.float64)
    )
    out = np.empty(a.shape)
    _intervals(
        np.ascontiguousarray(a).ravel(),
        np.ascontiguousarray(b).ravel(),
        np.ascontiguousarray(s).ravel(),
        out.reshape(-1),
    )
    return out[()] if out.ndim == 0 else out


def pixel_fractions(u_px: ArrayLike, centre_px: ArrayLike, sigma_px: ArrayLike) -> NDArray:
    """Fractions of unit 1-D Gaussians falling in the pixels of centres ``u_px``.

    Parameters
    ----------
    u_px : array_like, shape (S,)
        Consecutive pixel centres (spacing 1 px).
    centre_px : array_like, shape (...)
        Gaussian centres, same frame as ``u_px``.
    sigma_px : array_like, broadcastable to ``centre_px``
        Gaussian standard deviations (> 0).

    Returns
    -------
    ndarray, shape (..., S)
    """
    edges = pixel_edges(u_px)
    shape, c, s = _flat_pair(centre_px, sigma_px)
    out = np.empty((c.size, edges.size - 1))
    _fractions_many(edges, c, s, out)
    return out.reshape(*shape, edges.size - 1)


def pixel_fractions_and_derivatives(
    u_px: ArrayLike, centre_px: ArrayLike, sigma_px: ArrayLike
) -> tuple[NDArray, NDArray, NDArray]:
    """:func:`pixel_fractions` and their derivatives w.r.t. the centre and the width.

    ``dE/dc = -(phi(z_b) - phi(z_a)) / s`` and ``dE/ds = -(z_b phi(z_b) - z_a phi(z_a)) / s``
    (``phi`` the normal density at the standardised edges ``z_a < z_b``); the edge
    terms are shared by neighbouring pixels.

    Returns
    -------
    e, de_dcentre, de_dsigma : ndarray, shape (..., S)
    """
    return edge_fractions_and_derivatives(pixel_edges(u_px), centre_px, sigma_px)


def edge_fractions_and_derivatives(
    edges_px: NDArray[np.float64], centre_px: ArrayLike, sigma_px: ArrayLike
) -> tuple[NDArray, NDArray, NDArray]:
    """:func:`pixel_fractions_and_derivatives` over precomputed :func:`pixel_edges`."""
    edges = np.ascontiguousarray(edges_px, dtype=np.float64)
    shape, c, s = _flat_pair(centre_px, sigma_px)
    n_px = edges.size - 1
    e, de_dc, de_ds = (np.empty((c.size, n_px)) for _ in range(3))
    derivatives_many(edges, c, s, e, de_dc, de_ds)
    return tuple(a.reshape(*shape, n_px) for a in (e, de_dc, de_ds))


def centred_fractions(sigma_px: float, n_px: int) -> NDArray[np.float64]:
    """``E(0), E(1), ... E(n - 1)`` of a Gaussian centred on pixel 0 (symmetric profile)."""
    return pixel_fractions(np.arange(n_px, dtype=np.float64), 0.0, sigma_px)
