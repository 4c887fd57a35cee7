"""Spatial indexes for compiled code: a sky grid for cone queries, a plane grid for points.

Sky grid
--------
Declination bands of equal height ``h``; band ``b`` holds
``max(1, floor(360 cos(d_b) / h))`` right-ascension cells, with ``d_b`` the
band edge nearest the equator (so no cell is narrower than ``h`` there).  The
stars of each cell are stored contiguously (CSR arrays).  A cone of radius
``r`` about ``(a, d)`` touches the bands of ``[d - r, d + r]`` and, in each,
the cells of ``a +- asin(sin r / cos d)`` (all cells when the cone contains a
pole); a dot-product test keeps the stars really inside.

Plane grid
----------
Square cells of a given size over the bounding box of 2-D points (centroids in
ideal pixels), CSR arrays; the nearest point within a radius is found by
scanning the cells within the radius.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["build_plane_grid", "build_sky_grid", "cone_query", "nearest_in_plane"]


def build_sky_grid(vectors: np.ndarray, *, cell_deg: float) -> tuple:
    """Sky grid of unit vectors (N, 3): ``(cell_start, cell_star, band_offset, band_nra, params)``.

    ``params = [h_rad, n_bands]``.  Pass the tuple to :func:`cone_query`.
    """
    v = np.ascontiguousarray(vectors, dtype=np.float64)
    h = math.radians(cell_deg)
    n_bands = max(1, math.ceil(math.pi / h))
    h = math.pi / n_bands
    edges = -0.5 * math.pi + h * np.arange(n_bands + 1)
    near_eq = np.minimum(np.abs(edges[:-1]), np.abs(edges[1:]))
    near_eq[(edges[:-1] < 0) & (edges[1:] > 0)] = 0.0
    band_nra = np.maximum(1, np.floor(2 * math.pi * np.cos(near_eq) / h)).astype(np.int64)
    band_offset = np.concatenate([[0], np.cumsum(band_nra)]).astype(np.int64)
    dec = np.arcsin(np.clip(v[:, 2], -1.0, 1.0))
    ra = np.mod(np.arctan2(v[:, 1], v[:, 0]), 2 * math.pi)
    band = np.clip(((dec + 0.5 * math.pi) / h).astype(np.int64), 0, n_bands - 1)
    nra = band_nra[band]
    cell_in_band = np.minimum((ra / (2 * math.pi) * nra).astype(np.int64), nra - 1)
    cell = band_offset[band] + cell_in_band
    order = np.argsort(cell, kind="stable").astype(np.int32)
    counts = np.bincount(cell, minlength=int(band_offset[-1]))
    cell_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    params = np.array([h, float(n_bands)])
    return cell_start, order, band_offset, band_nra, params


@njit(cache=True, nogil=True)
def cone_query(grid, vectors, c0, c1, c2, radius_rad, out) -> int:
    """Indices of ``vectors`` within ``radius_rad`` of the unit vector ``c``; written to ``out``.

    Returns the count (at most ``out.size``; further stars are dropped).
    """
    cell_start, cell_star, band_offset, band_nra, params = grid
    h = params[0]
    n_bands = int(params[1])
    r = min(radius_rad, math.pi)
    cos_r = math.cos(r)
    dec = math.asin(max(-1.0, min(1.0, c2)))
    ra = math.atan2(c1, c0)
    if ra < 0.0:
        ra += 2.0 * math.pi
    b_lo = int((dec - r + 0.5 * math.pi) / h)
    b_hi = int((dec + r + 0.5 * math.pi) / h)
    b_lo = max(0, b_lo)
    b_hi = min(n_bands - 1, b_hi)
    all_ra = abs(dec) + r >= 0.5 * math.pi - 1e-12
    half = 0.0
    if not all_ra:
        s = math.sin(r) / math.cos(dec)
        if s >= 1.0:
            all_ra = True
        else:
            half = math.asin(s)
    n = 0
    cap = out.shape[0]
    for b in range(b_lo, b_hi + 1):
        nra = band_nra[b]
        off = band_offset[b]
        if all_ra or 2.0 * half >= 2.0 * math.pi * (nra - 1) / nra:
            j_lo = 0
            j_hi = nra - 1
        else:
            w = 2.0 * math.pi / nra
            j_lo = math.floor((ra - half) / w)
            j_hi = math.floor((ra + half) / w)
        for jj in range(j_lo, j_hi + 1):
            j = jj % nra
            cell = off + j
            for t in range(cell_start[cell], cell_start[cell + 1]):
                s_idx = cell_star[t]
                d = vectors[s_idx, 0] * c0 + vectors[s_idx, 1] * c1 + vectors[s_idx, 2] * c2
                if d >= cos_r and n < cap:
                    out[n] = s_idx
                    n += 1
    return n


@njit(cache=True, nogil=True)
def build_plane_grid(xy: np.ndarray, cell: float):
    """Plane grid of points (N, 2) with square cells of ``cell`` (for :func:`nearest_in_plane`)."""
    n = xy.shape[0]
    if n == 0:
        return (
            np.zeros(4),
            np.zeros(2, dtype=np.int64),
            np.zeros(2, dtype=np.int64),
            np.zeros(0, dtype=np.int64),
        )
    x_lo = xy[0, 0]
    x_hi = xy[0, 0]
    y_lo = xy[0, 1]
    y_hi = xy[0, 1]
    for i in range(1, n):
        x_lo = min(x_lo, xy[i, 0])
        x_hi = max(x_hi, xy[i, 0])
        y_lo = min(y_lo, xy[i, 1])
        y_hi = max(y_hi, xy[i, 1])
    # Never more than ~4 cells per point: a sparse field gets larger cells.
    span = max(x_hi - x_lo, y_hi - y_lo, 1.0)
    cell = max(cell, span / math.sqrt(4.0 * n + 1.0))
    nx = int((x_hi - x_lo) / cell) + 1
    ny = int((y_hi - y_lo) / cell) + 1
    counts = np.zeros(nx * ny + 1, dtype=np.int64)
    which = np.empty(n, dtype=np.int64)
    for i in range(n):
        cx = int((xy[i, 0] - x_lo) / cell)
        cy = int((xy[i, 1] - y_lo) / cell)
        which[i] = cy * nx + cx
        counts[which[i] + 1] += 1
    for c in range(nx * ny):
        counts[c + 1] += counts[c]
    fill = counts[:-1].copy()
    idx = np.empty(n, dtype=np.int64)
    for i in range(n):
        idx[fill[which[i]]] = i
        fill[which[i]] += 1
    geom = np.array([x_lo, y_lo, cell, 0.0])
    dims = np.array([nx, ny], dtype=np.int64)
    return geom, dims, counts, idx


@njit(cache=True, nogil=True)
def nearest_in_plane(grid, xy, x, y, radius):
    """(index, distance) of the point nearest ``(x, y)`` within ``radius``; (-1, inf) if none."""
    geom, dims, start, idx = grid
    if idx.shape[0] == 0:
        return -1, np.inf
    x_lo, y_lo, cell = geom[0], geom[1], geom[2]
    nx, ny = dims[0], dims[1]
    cx0 = math.floor((x - radius - x_lo) / cell)
    cx1 = math.floor((x + radius - x_lo) / cell)
    cy0 = math.floor((y - radius - y_lo) / cell)
    cy1 = math.floor((y + radius - y_lo) / cell)
    cx0 = max(cx0, 0)
    cy0 = max(cy0, 0)
    cx1 = min(cx1, nx - 1)
    cy1 = min(cy1, ny - 1)
    best = -1
    best_d2 = radius * radius
    for cy in range(cy0, cy1 + 1):
        for cx in range(cx0, cx1 + 1):
            c = cy * nx + cx
            for t in range(start[c], start[c + 1]):
                i = idx[t]
                dx = xy[i, 0] - x
                dy = xy[i, 1] - y
                d2 = dx * dx + dy * dy
                if d2 < best_d2 or (d2 == best_d2 and (best < 0 or i < best)):
                    best = i
                    best_d2 = d2
    if best < 0:
        return -1, np.inf
    return best, math.sqrt(best_d2)
