"""The pixel-integrated Gaussian, shared by the renderer and the centroiders.

A unit-flux 1-D Gaussian of centre ``c`` and width ``s`` puts the fraction

    E(u) = Phi((u + 1/2 - c) / s) - Phi((u - 1/2 - c) / s)

of its flux in the pixel of centre ``u`` (``Phi`` the normal CDF); a circular
2-D Gaussian star is the outer product ``E(v) E(u)``.  The renderer draws
stars with it, the centroiders weight and fit with it, and the Cramer-Rao
bound differentiates it: one implementation, here, below both stages (it
needs numpy and scipy only, so the centroiders do not import the renderer).

Precision: one CDF evaluation per pixel edge, as the tail ``t(z) = Phi(-|z|)``;
a pixel right of the centre holds ``t(a) - t(b)``, left of it ``t(b) - t(a)``
and across it ``1 - t(a) - t(b)``.  Every difference is of small numbers, so
far-tail pixels keep full relative precision (an ``erf`` difference loses
them to cancellation beyond ~5 sigma).

:func:`pixel_fractions_f32` is the float32 form of the same integral for
iteration kernels (weights only need float32's ~1e-7).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import erf, ndtr

__all__ = [
    "centred_fractions",
    "edge_fractions_and_derivatives",
    "pixel_edges",
    "pixel_fractions",
    "pixel_fractions_and_derivatives",
    "pixel_fractions_f32",
    "pixel_integrated_gaussian_1d",
]

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def pixel_edges(u_px: ArrayLike) -> NDArray[np.float64]:
    """Edges ``u - 1/2`` and the last ``u + 1/2`` of consecutive pixels of centres ``u_px``."""
    u = np.asarray(u_px, dtype=np.float64)
    edges = np.empty(u.size + 1)
    np.subtract(u, 0.5, out=edges[:-1])
    edges[-1] = u[-1] + 0.5
    return edges


def _between(za: NDArray, zb: NDArray, ta: NDArray, tb: NDArray) -> NDArray:
    """Flux between standardised ends ``za <= zb`` (same shape) with tails ``t = Phi(-|z|)``.

    Right of the centre ``t(a) - t(b)``, left of it ``t(b) - t(a)``: both are
    ``|t(a) - t(b)|``; an interval across the centre holds ``1 - t(a) - t(b)``.
    """
    e = np.abs(ta - tb)
    cross = (za < 0) & (zb > 0)
    if e.ndim == 0:
        return (1.0 - ta) - tb if cross else e
    e[cross] = (1.0 - ta[cross]) - tb[cross]
    return e


def _fractions(z: NDArray) -> NDArray:
    """Flux between consecutive standardised edges ``z`` (last axis)."""
    t = ndtr(-np.abs(z))
    return _between(z[..., :-1], z[..., 1:], t[..., :-1], t[..., 1:])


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
    a, b = np.broadcast_arrays(np.asarray(lo, float) / sigma, np.asarray(hi, float) / sigma)
    return _between(a, b, ndtr(-np.abs(a)), ndtr(-np.abs(b)))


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
    centre = np.asarray(centre_px, dtype=np.float64)
    sigma = np.asarray(sigma_px, dtype=np.float64)
    z = (edges - centre[..., None]) / sigma[..., None]
    return _fractions(z)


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
    """:func:`pixel_fractions_and_derivatives` over precomputed :func:`pixel_edges`.

    For inner loops (a per-star fit evaluates it at every step).
    """
    centre = np.asarray(centre_px, dtype=np.float64)
    sigma = np.asarray(sigma_px, dtype=np.float64)[..., None]
    z = (edges_px - centre[..., None]) / sigma
    e = _fractions(z)
    phi = np.exp(-0.5 * z * z) * _INV_SQRT_2PI
    zphi = z * phi
    de_dc = -(phi[..., 1:] - phi[..., :-1]) / sigma
    de_ds = -(zphi[..., 1:] - zphi[..., :-1]) / sigma
    return e, de_dc, de_ds


def pixel_fractions_f32(
    edges_px: NDArray[np.float32], centre_px: NDArray, inv_sqrt2_sigma: NDArray[np.float32]
) -> NDArray[np.float32]:
    """Float32 :func:`pixel_fractions` for iteration kernels, over precomputed edges.

    ``(erf((edges - c) / (sqrt(2) s)))`` differenced along the last axis: about
    1e-7 absolute (float32), without the tail precision of the float64 form.

    Parameters
    ----------
    edges_px : ndarray of float32, shape (S + 1,)
    centre_px : ndarray, shape (...)
        Cast to float32.
    inv_sqrt2_sigma : ndarray of float32, broadcastable to ``(..., 1)``
        ``1 / (sqrt(2) sigma)``.

    Returns
    -------
    ndarray of float32, shape (..., S)
    """
    c = erf((edges_px - centre_px[..., None].astype(np.float32)) * inv_sqrt2_sigma)
    return 0.5 * (c[..., 1:] - c[..., :-1])


def centred_fractions(sigma_px: float, n_px: int) -> NDArray[np.float64]:
    """``E(0), E(1), ... E(n - 1)`` of a Gaussian centred on pixel 0 (symmetric profile)."""
    return pixel_fractions(np.arange(n_px, dtype=np.float64), 0.0, sigma_px)
