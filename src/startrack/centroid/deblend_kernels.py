"""Compiled kernels of the deblending (numba): neighbours' models and residual peaks.

* :func:`subtract_models` -- pixel-integrated Gaussian stars drawn on other
  stars' stamps and subtracted (one pair at a time, in order);
* :func:`bare_passes` -- the intermediate passes of the iterative
  deblending with the bare IWCoG fixed point;
* :func:`residual_peaks` -- per stamp, the most significant peak of the
  filtered residual (stamp minus every model) away from the star itself;
* :func:`neighbour_pairs` -- the close pairs whose models matter to each other;
* :func:`quantile_linear` -- numpy's default (linear) quantile of a sample;
* :func:`pairs_within` -- the stamps close enough to reach each other (bins
  along x: a few hundred stars cost less than building a k-d tree);
* :func:`measured_and_unsure` -- the per-star tests that start the deblending.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from startrack.centroid.binomial import binomial_at
from startrack.centroid.iwcog import _fixed_point, _matched_flux, _start
from startrack.pixel_gaussian import fill_fractions_tabulated

__all__ = [
    "CONVERGED_PX",
    "bare_passes",
    "distinct_candidates",
    "dropped_neighbours",
    "kept_pairs",
    "measured_and_unsure",
    "neighbour_pairs",
    "off_centre_peaks",
    "pairs_within",
    "quantile_linear",
    "residual_peaks",
    "round_members",
    "subtract_models",
]

#: Deblending has converged when 90 % of the re-measured stars moved less than this (px).
CONVERGED_PX = 2e-3

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@numba.njit(**_JIT)
def _add_model(out, edges, cx, cy, flux, sigma, sign, valid, ex, ey):  # pragma: no cover
    """``out += sign * flux * E(v - cy) E(u - cx)`` (only where ``valid``)."""
    fill_fractions_tabulated(edges, cx, sigma, ex)
    fill_fractions_tabulated(edges, cy, sigma, ey)
    s = ex.size
    for i in range(s):
        fy = sign * flux * ey[i]
        for j in range(s):
            if valid[i, j]:
                out[i, j] += fy * ex[j]


@numba.njit(**_JIT)
def _add_model_everywhere(out, edges, cx, cy, flux, sigma, ex, ey):  # pragma: no cover
    """``out += flux * E(v - cy) E(u - cx)`` on every pixel (:func:`_add_model`
    without the mask: the loop vectorises)."""
    fill_fractions_tabulated(edges, cx, sigma, ex)
    fill_fractions_tabulated(edges, cy, sigma, ey)
    s = ex.size
    for i in range(s):
        fy = flux * ey[i]
        row = out[i]
        for j in range(s):
            row[j] += fy * ex[j]


@numba.njit(**_JIT)
def subtract_models(
    data, slot, valid, a, x_img, y_img, x_b, y_b, flux_b, sigma_px
):  # pragma: no cover
    """Subtract star ``k``'s model (image position ``x_b[k], y_b[k]``, ``flux_b[k]``)
    from ``data[slot[k]]``, the stamp of star ``a[k]`` centred on ``(x_img, y_img)[a[k]]``.

    Only the stamp's valid pixels change.
    """
    s = data.shape[1]
    h = s // 2
    edges = np.arange(-h, h + 2).astype(np.float64) - 0.5
    ex = np.empty(s)
    ey = np.empty(s)
    for k in range(a.size):
        i = a[k]
        _add_model(
            data[slot[k]],
            edges,
            x_b[k] - x_img[i],
            y_b[k] - y_img[i],
            flux_b[k],
            sigma_px[k],
            -1.0,
            valid[i],
            ex,
            ey,
        )


@numba.njit(**_JIT)
def _any(mask):  # pragma: no cover - compiled
    """``mask.any()`` of a 2-D boolean array, without branches (it vectorises)."""
    hit = False
    for i in range(mask.shape[0]):
        for j in range(mask.shape[1]):
            hit |= mask[i, j]
    return hit


@numba.njit(**_JIT)
def _partners(pairs, n):  # pragma: no cover - compiled
    """The close pairs (K, 2) of each of ``n`` stars: ``other[start[k]:start[k + 1]]``,
    those where ``k`` is first, then those where it is second (each in pair order)."""
    start = np.zeros(n + 1, np.int64)
    for m in range(pairs.shape[0]):
        start[pairs[m, 0] + 1] += 1
        start[pairs[m, 1] + 1] += 1
    for k in range(n):
        start[k + 1] += start[k]
    fill = start[:n].copy()
    other = np.empty(start[n], np.int64)
    for side in range(2):
        for m in range(pairs.shape[0]):
            i, j = pairs[m, side], pairs[m, 1 - side]
            other[fill[i]] = j
            fill[i] += 1
    return start, other


@numba.njit(**_JIT)
def residual_peaks(
    data, valid, saturated, noise, x_img, y_img, dx, dy, flux, width, psf, pairs, gain, z_min, out
):  # pragma: no cover - compiled
    """The most significant residual peak of each stamp: ``out`` (2, N) = (z, flat index).

    The models of every measured star (finite position ``x_img + dx``,
    ``y_img + dy``, positive ``flux``; its own ``width`` where finite and
    above 0.3 px, else ``psf``) are summed on its own stamp and on those of
    its close ``pairs`` (both ways); the residual and the model are
    binomial-filtered over the stamp's inside, and ``z = r_f / (6 sqrt(var))``
    with ``var = n^2 + model / g``.  Only where the model is well inside the
    stamp, away from the star's own centre (closer than 1.5 px is
    unresolved), and clearly above the model's own imperfections (10 % of
    the local model); ``-inf`` (index -1) for stars without a measurement,
    with a saturated pixel or without a peak above ``z_min`` (``z_min >= 0``:
    where the peak is below ``z_min``, ``out`` may hold a lower one or none).
    Indices are flat over the ``(S - 2)^2`` inside.
    """
    n, s = data.shape[0], data.shape[1]
    h = s // 2
    edges = np.arange(-h, h + 2).astype(np.float64) - 0.5
    ex = np.empty(s)
    ey = np.empty(s)
    ok = np.empty(n, np.bool_)
    for k in range(n):
        ok[k] = math.isfinite(x_img[k] + dx[k]) and math.isfinite(y_img[k] + dy[k])
        ok[k] = ok[k] and flux[k] > 0
    start, other = _partners(pairs, n)
    # Per stamp: the models (its own star's, then its pairs', in the order of
    # :func:`_partners`), the residual, and the squared offsets from the star
    # once per column.  The binomial sum of the residual is taken only at the
    # pixels that can still be a peak (off the centre, valid), that of the
    # model only where the residual's is above half of ``z_min``'s least
    # value (``var >= n^2``): the peaks above ``z_min`` are the same bits.
    mk = np.empty((s, s))
    resid = np.empty((s, s))
    ax = np.empty(s - 2)
    for k in range(n):
        out[0, k] = -np.inf
        out[1, k] = -1.0
        if not ok[k] or _any(saturated[k]):
            continue
        mk[:] = 0.0
        for q in range(start[k] - 1, start[k + 1]):
            j = k if q < start[k] else other[q]
            if not ok[j]:
                continue
            w = width[j] if math.isfinite(width[j]) and width[j] > 0.3 else psf
            cx = (x_img[j] + dx[j]) - x_img[k]
            cy = (y_img[j] + dy[j]) - y_img[k]
            _add_model_everywhere(mk, edges, cx, cy, flux[j], w, ex, ey)
        vk, dk = valid[k], data[k]
        for i in range(s):
            d_row, m_row, v_row, r_row = dk[i], mk[i], vk[i], resid[i]
            for j in range(s):
                r_row[j] = d_row[j] - m_row[j] if v_row[j] else 0.0
        for j in range(s - 2):
            ax[j] = (j + 1 - h - dx[k]) ** 2
        n2 = noise[k] ** 2
        rf_min = 0.5 * 6.0 * z_min * abs(noise[k])
        for i in range(s - 2):
            ay = (i + 1 - h - dy[k]) ** 2
            for j in range(s - 2):
                if not (ax[j] + ay > 2.25 and vk[i + 1, j + 1]):
                    continue
                rf = binomial_at(resid, i + 1, j + 1)
                if not (rf > rf_min and rf > 0.1 * binomial_at(mk, i + 1, j + 1)):
                    continue
                var = n2 + max(mk[i + 1, j + 1], 0.0) / gain
                z = rf / (6.0 * math.sqrt(var))
                if z > out[0, k]:
                    out[0, k] = z
                    out[1, k] = i * (s - 2) + j
    return ok


@numba.njit(**_JIT)
def neighbour_pairs(
    pairs, x_img, y_img, dx, dy, flux, noise, half, se, is_new, second_round, a, b
):  # pragma: no cover - compiled
    """The directed pairs ``(a[k], b[k])`` of :func:`~startrack.centroid.deblend.close_pairs`
    ``pairs`` whose star ``b`` matters to stamp ``a``; returns how many.

    Star ``b`` (at ``x_img + dx``, ``y_img + dy`` with ``flux``; at its
    stamp centre without a position) matters when its model's peak inside
    stamp ``a`` (half-size ``half``, effective PSF sigma ``se``) exceeds half
    the pixel noise (a faint star 7 px away changes nothing), or when either
    star ``is_new``; with ``second_round``, only pairs with a new star.
    The pairs ``(i, j)`` come first, then ``(j, i)``.
    """
    m = 0
    norm = 2.0 * math.pi * se**2
    for side in range(2):
        for p in range(pairs.shape[0]):
            i, j = pairs[p, side], pairs[p, 1 - side]
            new = is_new[i] or is_new[j]
            if second_round and not new:
                continue
            fb = max(flux[j], 0.0) if math.isfinite(flux[j]) else 0.0
            xj, yj = x_img[j] + dx[j], y_img[j] + dy[j]
            xb = (xj if math.isfinite(xj) else float(x_img[j])) - x_img[i]
            yb = (yj if math.isfinite(yj) else float(y_img[j])) - y_img[i]
            gap2 = max(abs(xb) - half, 0.0) ** 2 + max(abs(yb) - half, 0.0) ** 2
            if new or fb / norm * math.exp(-0.5 * gap2 / se**2) > 0.5 * noise[i]:
                a[m], b[m] = i, j
                m += 1
    return m


@numba.njit(**_JIT)
def quantile_linear(x, q):  # pragma: no cover - compiled
    """``numpy.quantile(x, q)`` (method "linear") of a non-empty 1-D sample."""
    srt = np.sort(x)
    pos = q * (srt.size - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, srt.size - 1)
    t = pos - lo
    a, b = srt[lo], srt[hi]
    if t >= 0.5:
        return b - (b - a) * (1.0 - t)
    return a + (b - a) * t


@numba.njit(**_JIT)
def bare_passes(
    data,
    valid,
    x_img,
    y_img,
    noise2,
    psf,
    gain,
    a,
    b,
    targets,
    slot,
    dx,
    dy,
    flux,
    unsure,
    n_pass,
    out,
):  # pragma: no cover - compiled
    """The intermediate passes of :func:`~startrack.centroid.deblend.deblend_neighbours`.

    Each pass subtracts the models of the stars ``b`` (current ``dx, dy, flux``
    from their stamp centres ``x_img, y_img``) from copies of the stamps of
    ``a`` (``out[slot]``, one per target), then re-measures the targets with
    the bare IWCoG fixed point (from the central 3 x 3 CoG, at most 5
    iterations: enough to place a neighbour's model) and updates ``dx, dy,
    flux`` (a failed re-measurement keeps an earlier position).  Stars in
    ``unsure`` are not subtracted in the first pass.

    Returns the index of the final pass, with ``out`` holding the targets'
    neighbour-subtracted stamps for it: the pass limit, or the first pass
    after 90 % of the targets moved less than :data:`CONVERGED_PX`.
    """
    s = data.shape[1]
    h = s // 2
    u = np.arange(-h, h + 1).astype(np.float64)
    edges = np.arange(-h, h + 2).astype(np.float64) - 0.5
    ex = np.empty(s)
    ey = np.empty(s)
    vf = np.empty((s, s))
    nt = targets.size
    new = np.empty((3, nt))
    moved = np.empty(nt)
    change = np.inf
    for k in range(n_pass):
        for t in range(nt):
            out[t] = data[targets[t]]
        for m in range(a.size):
            j, i = b[m], a[m]
            xb, yb = x_img[j] + dx[j], y_img[j] + dy[j]
            fb = 0.0 if k == 0 and unsure[j] else flux[j]
            if math.isfinite(xb) and math.isfinite(yb) and fb > 0:
                _add_model(
                    out[slot[m]],
                    edges,
                    xb - x_img[i],
                    yb - y_img[i],
                    fb,
                    psf,
                    -1.0,
                    valid[i],
                    ex,
                    ey,
                )
        if k == n_pass - 1 or (k > 0 and change < CONVERGED_PX):
            return k
        c = 0
        for t in range(nt):
            i = targets[t]
            d = out[t]
            for p in range(s):
                for q in range(s):
                    vf[p, q] = 1.0 if valid[i, p, q] else 0.0
            x0, y0 = _start(d, h)
            f0 = _matched_flux(d, valid[i], edges, x0, y0, psf, ex, ey)
            x, y, f, _, _, failed = _fixed_point(
                d,
                vf,
                edges,
                u,
                x0,
                y0,
                psf,
                noise2[i],
                1.0 / gain,
                True,
                5,
                1e-4,
                h - 0.5,
                f0,
                ex,
                ey,
                True,
            )
            bad = failed or not f > 0
            new[0, t] = np.nan if bad else x
            new[1, t] = np.nan if bad else y
            new[2, t] = f
            dist = math.hypot(new[0, t] - dx[i], new[1, t] - dy[i])
            if math.isfinite(dist):
                moved[c] = dist
                c += 1
        change = quantile_linear(moved[:c], 0.9) if c else 0.0
        for t in range(nt):
            i = targets[t]
            if math.isfinite(new[0, t]) or not math.isfinite(dx[i]):
                dx[i], dy[i], flux[i] = new[0, t], new[1, t], new[2, t]
    return n_pass - 1


@numba.njit(**_JIT)
def off_centre_peaks(
    peaks, threshold, x_img, y_img, half, pairs, rows, cols, out, z
):  # pragma: no cover - compiled
    """The residual peaks (``peaks`` of :func:`residual_peaks`, stamps of half-size
    ``half`` centred on the integer pixels ``x_img, y_img``) above ``threshold``
    and not on a stamp's centre pixel; returns how many.

    Per such peak, in stamp order: ``out`` (3, N) the stamp, the image column
    and row of the peak pixel; ``z`` its significance.  The pixel, clipped into
    the inside of the ``rows x cols`` image as the candidate will be, lies
    within ``(half - 1) sqrt 2`` of its stamp's centre, less than the reach of
    :func:`pairs_within`: a stamp centred on it is that stamp or one of its
    close ``pairs``.
    """
    start, other = _partners(pairs, x_img.size)
    inner = 2 * half - 1  # the inside of a stamp: (S - 2)^2 pixels
    c = 0
    for k in range(x_img.size):
        if not peaks[0, k] > threshold:
            continue
        flat = int(peaks[1, k])
        nx = x_img[k] + flat % inner + 1 - half
        ny = y_img[k] + flat // inner + 1 - half
        kx = min(max(nx, 1), cols - 2)
        ky = min(max(ny, 1), rows - 2)
        free = not (x_img[k] == kx and y_img[k] == ky)
        for q in range(start[k], start[k + 1]):
            o = other[q]
            if x_img[o] == kx and y_img[o] == ky:
                free = False
                break
        if free:
            out[0, c], out[1, c], out[2, c] = k, nx, ny
            z[c] = peaks[0, k]
            c += 1
    return c


@numba.njit(**_JIT)
def distinct_candidates(nx, ny, x_img, y_img, dx, dy, ok):  # pragma: no cover - compiled
    """Indices of the candidates (integer pixels, most significant first) kept:
    none within 1.5 px of a measured star (``ok``: at ``x_img + dx, y_img + dy``),
    none within 1 px (each axis) of a kept one."""
    keep = np.empty(nx.size, np.int64)
    n_keep = 0
    for j in range(nx.size):
        near = False
        for m in range(x_img.size):
            if not ok[m]:
                continue
            if (nx[j] - (x_img[m] + dx[m])) ** 2 + (ny[j] - (y_img[m] + dy[m])) ** 2 < 2.25:
                near = True
                break
        for t in range(n_keep):
            q = keep[t]
            if abs(nx[j] - nx[q]) <= 1 and abs(ny[j] - ny[q]) <= 1:
                near = True
                break
        if not near:
            keep[n_keep] = j
            n_keep += 1
    return keep[:n_keep]


@numba.njit(cache=True, nogil=True)
def pairs_within(x, y, reach, out):  # pragma: no cover - compiled
    """Pairs ``(i, j)``, ``i < j``, of points closer than ``reach`` (``d <= reach``),
    sorted by ``i`` then ``j``.

    The points are binned along x in bins wider than ``reach`` (a few hundred
    stars cost less than a k-d tree or a sort), and each point is compared
    with the later points of its bin and the two next to it.  Writes up to
    ``out.shape[0]`` pairs into ``out`` and returns how many there are (call
    again with room for all).
    """
    n = x.size
    if n == 0:
        return 0
    r2 = reach * reach
    lo = x.min()
    width = reach + 1.0  # a margin over the rounding of the bin positions
    n_bins = int((x.max() - lo) / width) + 1
    b = np.empty(n, np.int64)
    start = np.zeros(n_bins + 2, np.int64)
    for i in range(n):
        b[i] = int((x[i] - lo) / width)
        start[b[i] + 2] += 1
    for k in range(n_bins):
        start[k + 2] += start[k + 1]
    members = np.empty(n, np.int64)  # by bin, ascending within a bin
    for i in range(n):
        members[start[b[i] + 1]] = i
        start[b[i] + 1] += 1
    # start[k] is now where bin k begins, start[k + 1] where it ends.
    near = np.empty(n, np.int64)
    k = 0
    for i in range(n):
        m = 0
        for bb in range(max(b[i] - 1, 0), min(b[i] + 2, n_bins)):
            for q in range(start[bb], start[bb + 1]):
                j = members[q]
                if j <= i:
                    continue
                dx = float(x[j] - x[i])
                dy = float(y[j] - y[i])
                if dx * dx + dy * dy <= r2:
                    # Insertion into the sorted neighbours of i.
                    p = m
                    while p > 0 and near[p - 1] > j:
                        near[p] = near[p - 1]
                        p -= 1
                    near[p] = j
                    m += 1
        for p in range(m):
            if k < out.shape[0]:
                out[k, 0], out[k, 1] = i, near[p]
            k += 1
    return k


@numba.njit(cache=True, nogil=True)
def round_members(pairs, n_old, x_img, y_img, dx, dy, flux, local):  # pragma: no cover
    """The stars of a residual round (new stars numbered from ``n_old`` on in the
    sorted close ``pairs``): returns ``(old, n, outside)``.

    ``old``: the earlier stars paired with a new one (ascending); ``local[:n]``
    the pairs with a new star, re-numbered as those stars followed by the new
    ones (the order kept); ``outside``: how many of the other earlier stars
    are measured (the test of :func:`measured_and_unsure`).
    """
    member = np.zeros(n_old, np.bool_)
    for m in range(pairs.shape[0]):
        if pairs[m, 1] >= n_old and pairs[m, 0] < n_old:
            member[pairs[m, 0]] = True
    rank = np.empty(n_old, np.int64)
    k = 0
    outside = 0
    for i in range(n_old):
        rank[i] = k
        if member[i]:
            k += 1
        elif math.isfinite(x_img[i] + dx[i]) and math.isfinite(y_img[i] + dy[i]):
            outside += flux[i] > 0
    old = np.empty(k, np.int64)
    for i in range(n_old):
        if member[i]:
            old[rank[i]] = i
    n = 0
    for m in range(pairs.shape[0]):
        i, j = pairs[m, 0], pairs[m, 1]
        if j >= n_old:
            local[n, 0] = rank[i] if i < n_old else i - n_old + k
            local[n, 1] = j - n_old + k
            n += 1
    return old, n, outside


@numba.njit(cache=True, nogil=True)
def dropped_neighbours(pairs, fresh, drop, hit):  # pragma: no cover - compiled
    """``hit``: the stars not in ``drop`` with a close pair (``pairs``) in it; returns
    whether one of them is ``fresh`` or paired with a kept fresh star."""
    n = fresh.size
    near_new = np.zeros(n, np.bool_)
    hit[:] = False
    for m in range(pairs.shape[0]):
        i, j = pairs[m, 0], pairs[m, 1]
        hit[i] |= drop[j]
        hit[j] |= drop[i]
        near_new[i] |= fresh[j] and not drop[j]
        near_new[j] |= fresh[i] and not drop[i]
    again = False
    for k in range(n):
        hit[k] = hit[k] and not drop[k]
        again |= hit[k] and (near_new[k] or fresh[k])
    return again


@numba.njit(cache=True, nogil=True)
def kept_pairs(pairs, keep):  # pragma: no cover - compiled
    """The ``pairs`` (K, 2) of stars both in ``keep`` (a mask), re-numbered among
    the stars kept (the order kept)."""
    index = np.empty(keep.size, np.int64)
    c = 0
    for i in range(keep.size):
        index[i] = c
        c += keep[i]
    out = np.empty((pairs.shape[0], 2), np.int64)
    n = 0
    for m in range(pairs.shape[0]):
        i, j = pairs[m, 0], pairs[m, 1]
        if keep[i] and keep[j]:
            out[n, 0], out[n, 1] = index[i], index[j]
            n += 1
    return out[:n]


@numba.njit(cache=True, nogil=True)
def measured_and_unsure(x_img, y_img, dx, dy, flux, fresh, unsure):  # pragma: no cover
    """How many stars have a measurement (finite position ``x_img + dx``,
    ``y_img + dy`` and a positive ``flux``); ``unsure``: the stars more than
    1.5 px from their stamp centre, or ``fresh``, which the first pass of the
    deblending does not subtract from their neighbours."""
    n_ok = 0
    for k in range(dx.size):
        ok = math.isfinite(x_img[k] + dx[k]) and math.isfinite(y_img[k] + dy[k])
        n_ok += ok and flux[k] > 0
        unsure[k] = math.hypot(dx[k], dy[k]) > 1.5 or fresh[k]
    return n_ok
