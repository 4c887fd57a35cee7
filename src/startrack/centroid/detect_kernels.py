"""Compiled kernels of the detection (numba): the frame pass, the regions, the blends.

* :func:`column_thresholds` -- the threshold of every column per mesh row, in
  the type of the pass's arithmetic.
* :func:`filter_threshold_maxima` -- the one pass over the frame: per row,
  the 3 x 3 binomial sum (:mod:`startrack.centroid.binomial`) into a ring of
  three rows (exact integer sums of integer pixels, else float32), the
  threshold flags, and the 3 x 3 local-maximum test of every pixel above it
  (8-pixel words without one are skipped at once).  Only the detected pixels
  leave the kernel (no frame-sized output).
* :func:`label_regions` -- 8-connected regions of the 2 x 2-binned detected
  pixels by union-find over the occupied cells only.
* :func:`region_maxima` and :func:`brightest_first` -- the candidates:
  selection and orders (stable sorts, as numpy's ``lexsort``, ``argsort``).
* :func:`raw_peaks` -- the brightest raw pixel next to each maximum.
* :func:`candidates` -- all of these and :func:`split_blends` in one call, the
  candidates' fields out.
* :func:`split_blends` -- which maxima of a region are separate stars (the
  saddle on the straight path to every brighter kept maximum).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from startrack.centroid.binomial import binomial16_at, horizontal_sums, vertical_sums

__all__ = [
    "brightest_first",
    "candidates",
    "column_thresholds",
    "filter_threshold_maxima",
    "label_regions",
    "raw_peaks",
    "region_maxima",
    "split_blends",
]


@numba.njit(cache=True, nogil=True)
def column_thresholds(thr_mesh, col_box, lo, hi, out):  # pragma: no cover - compiled
    """Each mesh row's threshold at every column (``col_box``: the column's box),
    rounded to float32, into ``out`` (ny, W): as float32, or, for an integer
    ``out``, its floor clipped to ``lo..hi`` (NaN: ``hi``, never exceeded)."""
    t = out.dtype.type
    integer = t(0.5) == t(0)
    ny, nx = thr_mesh.shape
    cell = np.empty(nx, out.dtype)
    for j in range(ny):
        for i in range(nx):  # per box, then spread over its columns
            x = np.float32(thr_mesh[j, i])
            if not integer:
                cell[i] = x
            elif math.isnan(x):
                cell[i] = t(hi)
            else:
                cell[i] = t(min(max(math.floor(float(x)), lo), hi))
        row = out[j]
        for c in range(out.shape[1]):
            row[c] = cell[col_box[c]]


@numba.njit(cache=True, nogil=True)
def _filtered_row(image, r, t, v, out, above):  # pragma: no cover - compiled
    """Row ``r`` of the 16x binomial sum into ``out`` (border columns stay at their
    sentinel) and ``above`` (1 where it exceeds the threshold row ``t``)."""
    w = image.shape[1]
    vertical_sums(image, r, 0, 1, v)
    horizontal_sums(v, 1, out[1 : w - 1])
    for j in range(w):  # apart from the sums: both loops vectorise
        above[j] = out[j] > t[j]


@numba.njit(cache=True, nogil=True)
def filter_threshold_maxima(
    image, thr_rows, lowest, row_box, idx, val, is_max
):  # pragma: no cover - compiled
    """Pixels whose 16x binomial sum exceeds the threshold, and which are 3 x 3 maxima.

    Parameters
    ----------
    image : (H, W) array, H, W >= 3
    thr_rows : (ny, W) float32, int32 or uint16
        Threshold of every column, per mesh row, in the type of the arithmetic
        (each pixel cast to it before the additions): float32, or the floor of
        the threshold in an integer type that holds the sums exactly.
    lowest : scalar of ``thr_rows``' type
        The border's value: below every threshold (``-inf`` for floats).
    row_box : (H,) int
        Mesh row of each image row.
    idx, val, is_max : (capacity,) int64, float32, bool
        Filled with the flat index, filtered value and local-maximum flag of
        the pixels above threshold, in raster order.

    Returns
    -------
    int
        Number of pixels above threshold (only the first ``capacity`` are stored).

    The outermost rows and columns are never detected and count as ``lowest``.
    A maximum is strict against earlier neighbours and non-strict against
    later ones: one maximum per plateau (saturated tops are flat).
    """
    h, w = image.shape
    neg = thr_rows.dtype.type(lowest)
    prev = np.full(w, neg, thr_rows.dtype)
    cur = np.full(w, neg, thr_rows.dtype)
    nxt = np.full(w, neg, thr_rows.dtype)
    v = np.empty(w, thr_rows.dtype)
    # Above-threshold flags of the current and next rows, 8 columns to a word
    # (padded), so a word of 8 quiet pixels is skipped at once.
    words = (w + 7) // 8
    above = np.zeros(8 * words, np.uint8)
    above_next = np.zeros(8 * words, np.uint8)
    hot = np.empty(8, np.int64)
    _filtered_row(image, 1, thr_rows[row_box[1]], v, cur, above)
    n = 0
    for r in range(1, h - 1):
        if r + 1 < h - 1:
            _filtered_row(image, r + 1, thr_rows[row_box[r + 1]], v, nxt, above_next)
        else:
            nxt[:] = neg
        packed = above.view(np.uint64)
        for q in range(words):
            if packed[q] == 0:
                continue
            # The word's columns above threshold gathered without a branch
            # (which the noise would mispredict), then tested one by one.
            m = 0
            for c in range(8 * q, 8 * q + 8):
                hot[m] = c
                m += above[c]
            for k in range(m):
                c = hot[k]
                f = cur[c]
                if n < idx.size:
                    idx[n] = r * w + c
                    val[n] = np.float32(f)
                    is_max[n] = (
                        (f > prev[c - 1])
                        & (f > prev[c])
                        & (f > prev[c + 1])
                        & (f > cur[c - 1])
                        & (f >= cur[c + 1])
                        & (f >= nxt[c - 1])
                        & (f >= nxt[c])
                        & (f >= nxt[c + 1])
                    )
                n += 1
        prev, cur, nxt = cur, nxt, prev
        above, above_next = above_next, above
    return n


@numba.njit(cache=True, nogil=True)
def _find(parent, i):  # pragma: no cover - compiled
    root = i
    while parent[root] != root:
        root = parent[root]
    while parent[i] != root:  # path compression
        parent[i], i = root, parent[i]
    return root


@numba.njit(cache=True, nogil=True, inline="always")
def _join(parent, ra, other):  # pragma: no cover - compiled
    """The tree of root ``ra`` joined with node ``other - 1``'s (none if ``other``
    is 0), under the smaller root; returns that root."""
    if other == 0:
        return ra
    rb = _find(parent, other - 1)
    if rb < ra:
        parent[ra] = rb
        return rb
    parent[rb] = ra
    return ra


@numba.njit(cache=True, nogil=True)
def label_regions(idx, h, w):  # pragma: no cover - compiled
    """Region label of each detected pixel (flat indices ``idx``) and the areas.

    Connected components (8-connectivity) of the 2 x 2-binned mask: 4x fewer
    cells, and fine 8-connectivity implies coarse 8-connectivity, so a
    coarse region is a union of fine ones (neighbours closer than ~2 px share
    a region and are split later by their local maxima).  Union-find over
    the occupied cells only; labels 1, 2, ... in raster order of each
    region's first cell (as an image labelling would number them).

    Returns
    -------
    lab : (N,) int64
    area : (K + 1,) int64
        Detected pixels per label (``area[0] = 0``).
    """
    cw = (w + 1) // 2
    n = idx.size
    pixel_node = np.empty(n, np.int64)
    cell = np.empty(n, np.int64)  # coarse flat index of each node (occupied cell)
    parent = np.empty(n, np.int64)
    # Node id + 1 of the cells of the current and the previous coarse row, one
    # column of padding each side (the pixels come in raster order, so one
    # coarse row at a time: no frame-sized array).
    cur = np.zeros(cw + 2, np.int64)
    prev = np.zeros(cw + 2, np.int64)
    prev_row, prev_first, prev_last = -2, 0, 0
    m = k = 0
    # The pixels' rows followed in raster order: no integer division per pixel.
    r = idx[0] // w if n else 0
    while k < n:
        while idx[k] >= (r + 1) * w:
            r += 1
        row = r >> 1
        first = m
        while k < n:
            while idx[k] >= (r + 1) * w:
                r += 1
            if r >> 1 != row:
                break
            cx = ((idx[k] - r * w) >> 1) + 1
            # A new cell or not is a coin toss: no branch; the next node's
            # entries are written either way and kept only for a new cell
            # (m <= k: within the arrays).
            node = cur[cx]
            cell[m] = row * cw + cx - 1
            parent[m] = m
            m += node == 0
            node = node if node else m
            cur[cx] = node
            pixel_node[k] = node - 1
            k += 1
        if row != prev_row + 1:  # the previous row is not a neighbour: forget it
            for q in range(prev_first, prev_last):
                prev[cell[q] - prev_row * cw + 1] = 0
            prev_first = prev_last
        for q in range(first, m):
            cx = cell[q] - row * cw + 1
            # West, and north (whose own west and east neighbours are joined
            # to it already), else north-west (unless joined through the west
            # neighbour) and north-east.
            west, north = cur[cx - 1], prev[cx]
            ra = _join(parent, _find(parent, q), west)
            if north:
                _join(parent, ra, north)
            else:
                if west == 0:
                    ra = _join(parent, ra, prev[cx - 1])
                _join(parent, ra, prev[cx + 1])
        for q in range(prev_first, prev_last):
            prev[cell[q] - prev_row * cw + 1] = 0
        prev, cur = cur, prev
        prev_row, prev_first, prev_last = row, first, m
    # Every parent is at most its node (the smaller root wins, compression
    # points at roots): one forward pass finds the roots.
    root = np.empty(m, np.int64)
    first_cell = np.empty(m, np.int64)
    n_roots = 0
    for q in range(m):
        p = parent[q]
        if p == q:
            root[q] = q
            first_cell[q] = cell[q]
            n_roots += 1
        else:
            root[q] = root[p]
            first_cell[root[q]] = min(first_cell[root[q]], cell[q])
    order = np.empty(n_roots, np.int64)
    keys = np.empty(n_roots, np.int64)
    t = 0
    for q in range(m):
        if root[q] == q:
            order[t], keys[t] = q, first_cell[q]
            t += 1
    # The roots in node order come row by row (a region's smallest node is in
    # its first row): sorted by their first cell with few moves (insertion).
    for t in range(1, n_roots):
        kt, rt = keys[t], order[t]
        p = t
        while p > 0 and keys[p - 1] > kt:
            keys[p], order[p] = keys[p - 1], order[p - 1]
            p -= 1
        keys[p], order[p] = kt, rt
    label_of_root = np.zeros(m, np.int64)
    for i in range(n_roots):
        label_of_root[order[i]] = i + 1
    lab = np.empty(n, np.int64)
    area = np.zeros(n_roots + 1, np.int64)
    for k in range(n):
        lab[k] = label_of_root[root[pixel_node[k]]]
        area[lab[k]] += 1
    return lab, area


@numba.njit(cache=True, nogil=True)
def region_maxima(idx, val, is_max, lab, area, min_area, max_area):  # pragma: no cover
    """The local maxima in regions of ``min_area``..``max_area`` pixels (no upper
    limit if ``max_area < 0``), sorted by region, brightest first in each
    (raster order on a tie): flat index, region label and filtered value.

    The order of numpy's stable ``lexsort``: the maxima (in raster order)
    counted into their regions, then each region's few sorted by value
    (insertion; a stable merge sort for a region of many).
    """
    n = 0
    count = np.zeros(area.size + 1, np.int64)
    for k in range(idx.size):
        if is_max[k]:
            a = area[lab[k]]
            if (a >= min_area) & ((max_area < 0) | (a <= max_area)):
                count[lab[k] + 1] += 1
                n += 1
    for q in range(1, count.size):
        count[q] += count[q - 1]
    mi = np.empty(n, np.int64)
    ml = np.empty(n, np.int64)
    mv = np.empty(n, val.dtype)
    for k in range(idx.size):
        if is_max[k]:
            a = area[lab[k]]
            if (a >= min_area) & ((max_area < 0) | (a <= max_area)):
                m = count[lab[k]]
                mi[m], ml[m], mv[m] = idx[k], lab[k], val[k]
                count[lab[k]] += 1
    s = 0
    while s < n:
        e = s + 1
        while e < n and ml[e] == ml[s]:
            e += 1
        if e - s > 32:
            order = s + np.argsort(-mv[s:e], kind="mergesort")
            mi[s:e], mv[s:e] = mi[order], mv[order]
        else:
            for k in range(s + 1, e):
                ik, vk = mi[k], mv[k]
                q = k
                while q > s and mv[q - 1] < vk:
                    mi[q], mv[q] = mi[q - 1], mv[q - 1]
                    q -= 1
                mi[q], mv[q] = ik, vk
        s = e
    return mi, ml, mv


@numba.njit(cache=True, nogil=True)
def brightest_first(mi, ml, mv, blended, keep, max_regions):  # pragma: no cover - compiled
    """The kept maxima, brightest first (stable), at most ``max_regions``.

    Sorted on unique integer keys (the value's order-preserving bits, then
    the position: numpy's stable ``argsort(-mv)``).  The values must be
    finite float32 (detection's own filtered values): a float64 value is
    ordered by its float32 rounding.
    """
    sel = np.flatnonzero(keep)
    bits = (mv[sel].astype(np.float32) + np.float32(0.0)).view(np.int32)  # -0 is +0
    keys = np.empty(sel.size, np.int64)
    for k in range(sel.size):
        i = np.int64(bits[k])
        u = i if i >= 0 else i ^ 0x7FFFFFFF  # ascending with the value
        keys[k] = -u * 4294967296 + k
    order = sel[np.sort(keys)[:max_regions] & 0xFFFFFFFF]
    return mi[order], ml[order], mv[order], blended[order]


@numba.njit(cache=True, nogil=True)
def raw_peaks(image, mi, pi, peak):  # pragma: no cover - compiled
    """Flat index ``pi`` and value ``peak`` (float64) of the brightest pixel in the
    3 x 3 around each flat index ``mi`` (not on the border); the first in raster
    order on a tie."""
    w = image.shape[1]
    flat = image.reshape(-1)
    for k in range(mi.size):
        best = mi[k] - w - 1
        val = float(flat[best])
        for dy in range(-1, 2):
            for dx in range(-1, 2):
                q = mi[k] + dy * w + dx
                if float(flat[q]) > val:
                    best, val = q, float(flat[q])
        pi[k] = best
        peak[k] = val


@numba.njit(cache=True, nogil=True)
def _prominent(image, w, mi, mv, min_drop, keep):  # pragma: no cover - compiled
    """Which maxima of one region (sorted brightest first) stand out of the others.

    A maximum is kept when it rises ``min_drop`` above the lowest filtered
    value of the straight (rounded) path to every brighter kept maximum.
    """
    keep[0] = True
    for k in range(1, mi.size):
        ok = True
        ry, rx = divmod(mi[k], w)
        for m in range(k):
            if not keep[m]:
                continue
            my, mx = divmod(mi[m], w)
            n = max(abs(ry - my), abs(rx - mx)) + 1
            step = 1.0 / n
            saddle = np.float32(np.inf)
            for i in range(n + 1):
                t = 1.0 if i == n else i * step
                py = int(np.rint(ry + t * (my - ry)))
                px = int(np.rint(rx + t * (mx - rx)))
                saddle = min(saddle, binomial16_at(image, py, px))
            if mv[k] - saddle < min_drop:
                ok = False
                break
        keep[k] = ok


@numba.njit(cache=True, nogil=True)
def split_blends(
    image, mi, ml, mv, level_mesh, noise_mesh, box_y, box_x, deblend_sigma, gain, keep, blended
):  # pragma: no cover - compiled
    """Which maxima (sorted by region, brightest first in each) are separate stars.

    Fills ``keep`` and ``blended`` (kept maxima of regions holding several).
    The shot noise of a bright star's wings adds bumps: the required drop
    grows with the filtered signal (a 16x sum ``v`` of a smooth signal has
    shot variance ``36 (v / 16) / g``), and is at least 5 % of the fainter peak.
    """
    w = image.shape[1]
    ny, nx = level_mesh.shape
    s = 0
    while s < mi.size:
        e = s + 1
        while e < mi.size and ml[e] == ml[s]:
            e += 1
        keep[s] = True
        if e - s > 1:
            my, mx = divmod(mi[s], w)
            jy = min(my // box_y, ny - 1)
            jx = min(mx // box_x, nx - 1)
            noise = noise_mesh[jy, jx]
            signal = max(mv[s + 1] - level_mesh[jy, jx], 0.0)
            drop = max(deblend_sigma * math.sqrt(noise**2 + 2.25 * signal / gain), 0.05 * signal)
            _prominent(image, w, mi[s:e], mv[s:e], drop, keep[s:e])
            if keep[s:e].sum() > 1:
                blended[s:e] = keep[s:e]
        s = e


# error_model="numpy": a zero-noise mesh gives an infinite SNR, not an exception.
@numba.njit(cache=True, nogil=True, error_model="numpy")
def candidates(
    image,
    idx,
    val,
    is_max,
    lab,
    area,
    min_area,
    max_area,
    level_mesh,
    noise_mesh,
    box_y,
    box_x,
    deblend_sigma,
    gain,
    max_regions,
):  # pragma: no cover - compiled
    """The candidate stars of the detected pixels, brightest first, in one call:
    :func:`region_maxima`, :func:`split_blends`, :func:`brightest_first` and
    :func:`raw_peaks`, with the filtered SNR over the (16x) filtered mesh.

    Returns
    -------
    n_maxima : int
        Local maxima in regions of acceptable area (before the blend split).
    x, y, peak_x, peak_y, area, region : (N,) int64
    blended : (N,) bool
    peak, filtered_snr : (N,) float64
    """
    mi, ml, mv = region_maxima(idx, val, is_max, lab, area, min_area, max_area)
    n_maxima = mi.size
    keep = np.zeros(n_maxima, np.bool_)
    blended = np.zeros(n_maxima, np.bool_)
    split_blends(
        image, mi, ml, mv, level_mesh, noise_mesh, box_y, box_x, deblend_sigma, gain, keep, blended
    )
    mi, ml, mv, blended = brightest_first(mi, ml, mv, blended, keep, max_regions)
    n = mi.size
    pi = np.empty(n, np.int64)
    peak = np.empty(n, np.float64)
    raw_peaks(image, mi, pi, peak)
    w = image.shape[1]
    ny, nx = level_mesh.shape
    x, y = np.empty(n, np.int64), np.empty(n, np.int64)
    peak_x, peak_y = np.empty(n, np.int64), np.empty(n, np.int64)
    region_area = np.empty(n, np.int64)
    fsnr = np.empty(n, np.float64)
    for k in range(n):
        y[k], x[k] = mi[k] // w, mi[k] % w
        peak_y[k], peak_x[k] = pi[k] // w, pi[k] % w
        region_area[k] = area[ml[k]]
        jy = min(y[k] // box_y, ny - 1)
        jx = min(x[k] // box_x, nx - 1)
        fsnr[k] = (np.float64(mv[k]) - level_mesh[jy, jx]) / noise_mesh[jy, jx]
    return n_maxima, x, y, peak_x, peak_y, region_area, ml, blended, peak, fsnr
