"""Row and column read-out patterns: found on the background, removed when significant.

CMOS and CCD read-outs add an offset per row (temporal row noise) and per
column (column amplifiers, a fixed pattern).  Both are lines one pixel wide
of correlated noise: the matched filter sums them over 3 pixels along the
line, and the threshold, set for independent pixels, lets their peaks
through as "stars".

:func:`row_column_pattern` measures both in one compiled pass over the
frame: each pixel minus the (bilinearly interpolated) background mesh,
clipped at 3 sigma of the local noise (stars drop out), averaged per row and
per column.  Pure white noise leaves a scatter of ``sigma / sqrt(n)`` in those
means; a pattern is removed only when their variance exceeds that by more
than 5 standard deviations of the chi-square statistic, so a frame without a
pattern is left exactly as it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from startrack.centroid.background import Background, axis_geometry

__all__ = ["ReadoutPattern", "remove_pattern", "row_column_pattern"]

#: Significance (standard deviations of the chi-square statistic) to remove a pattern.
_SIGNIFICANCE = 5.0
_CLIP_SIGMA = 3.0


@dataclass(frozen=True)
class ReadoutPattern:
    """Offsets of every row and column (image units; None where not significant)."""

    row_adu: NDArray[np.float32] | None
    column_adu: NDArray[np.float32] | None

    @property
    def found(self) -> bool:
        return self.row_adu is not None or self.column_adu is not None

    def rms_adu(self) -> tuple[float, float]:
        """RMS of the row and column offsets (0 where not removed)."""
        return tuple(
            0.0 if a is None else float(np.sqrt(np.mean(a**2)))
            for a in (self.row_adu, self.column_adu)
        )


@numba.njit(cache=True, nogil=True)
def _mesh_along_columns(level, noise, cx0, cx1, tx, clip, levx, cutx):  # pragma: no cover
    """Each mesh row's level interpolated along the columns and the clip (the
    nearest box's noise times ``clip``), in float64 and stored as float32.

    Column by column in runs of one pair of boxes (``cx0``, ``cx1`` constant):
    in a run the two boxes' values are constants and the loop vectorises.
    """
    w = tx.size
    c = 0
    while c < w:
        i0, i1 = cx0[c], cx1[c]
        e = c + 1
        while e < w and cx0[e] == i0 and cx1[e] == i1:
            e += 1
        for j in range(level.shape[0]):
            a, b = level[j, i0], level[j, i1]
            na, nb = clip * noise[j, i0], clip * noise[j, i1]
            lev, cut = levx[j], cutx[j]
            for k in range(c, e):
                t = tx[k]
                lev[k] = (1.0 - t) * a + t * b
                cut[k] = na if t < 0.5 else nb
        c = e


@numba.njit(cache=True, nogil=True, fastmath=True)
def _line_sums(
    image, levx, cutx, ry0, ry1, ty, row_sum, row_n, col_sum, col_n
):  # pragma: no cover
    """Clipped sums and counts of (pixel - background) per row and per column.

    ``levx``, ``cutx`` (ny, W) float32: each mesh row's level interpolated
    along the columns, and the clip (nearest box); the level is interpolated
    between mesh rows here.  float32 and branch-free, so the inner loop
    vectorises (the pixels are finite: fastmath is safe).
    """
    h, w = image.shape
    one = np.float32(1.0)
    for r in range(h):
        t = ty[r]
        la, lb = levx[ry0[r]], levx[ry1[r]]
        cut = cutx[ry0[r]] if t < 0.5 else cutx[ry1[r]]
        row = image[r]
        s = np.float32(0.0)
        m = np.float32(0.0)
        for c in range(w):
            d = np.float32(row[c]) - ((one - t) * la[c] + t * lb[c])
            k = np.float32(abs(d) <= cut[c])
            s += d * k
            m += k
            col_sum[c] += d * k
            col_n[c] += k
        row_sum[r] = s
        row_n[r] = m


# error_model="numpy": a zero-noise box gives inf/NaN (then the exact test), not an exception.
@numba.njit(cache=True, nogil=True, error_model="numpy")
def _chi2_excess(sums, noise2_mesh, line_box, axis, significance):  # pragma: no cover
    """How far the lines' chi-square is from white noise's limit (positive: above it).

    The statistic of :func:`_significant` in a plain loop (one call, no
    temporaries), to spare it for the frames without a pattern: the sums
    round differently from numpy's, so a frame is decided here only when it
    is clearly below the limit.  ``axis``: the mesh axis a line crosses.
    """
    n_line = sums.shape[1]
    nb = noise2_mesh.shape[axis]
    box_var = np.empty(noise2_mesh.shape[1 - axis])
    for j in range(box_var.size):
        acc = 0.0
        for i in range(nb):
            acc += noise2_mesh[j, i] if axis == 1 else noise2_mesh[i, j]
        box_var[j] = acc / nb
    count = 0
    total = 0.0
    for r in range(n_line):
        if sums[1, r] > 8:
            count += 1
            total += float(sums[0, r]) / float(sums[1, r])
    if count < 8:
        return -1.0
    mean = total / count
    chi2 = 0.0
    for r in range(n_line):
        n = float(sums[1, r])
        if n > 8:
            d = float(sums[0, r]) / n - mean
            chi2 += d * d * n / box_var[line_box[r]]
    dof = count - 1
    return chi2 - (dof + significance * math.sqrt(2.0 * dof))


def _significant(sums: NDArray, noise2_adu2: NDArray) -> NDArray[np.float32] | None:
    """Offsets of the lines (mean removed) if their scatter exceeds white noise.

    ``noise2_adu2``: the mean noise variance of the pixels of each line.
    """
    n = sums[1]
    ok = n > 8
    if ok.sum() < 8:
        return None
    mean = np.where(ok, sums[0] / np.maximum(n, 1.0), 0.0)
    mean[ok] -= np.mean(mean[ok])
    # Variance of a clipped mean of white noise: sigma^2 / n (the clip's own
    # loss of variance, 0.9865^2, is neglected: it only makes the test stricter).
    expected = noise2_adu2[ok] / n[ok]
    # A noiseless frame (expected 0): any offset is infinitely significant,
    # and 0 / 0 lines (NaN) remove nothing; neither is worth a warning.
    with np.errstate(divide="ignore", invalid="ignore"):
        chi2 = float(np.sum(mean[ok] ** 2 / expected))
    dof = int(ok.sum()) - 1
    if chi2 <= dof + _SIGNIFICANCE * math.sqrt(2.0 * dof):
        return None
    return mean.astype(np.float32)


def _line_offsets(
    sums: NDArray, noise: NDArray, line_box: NDArray, axis: int
) -> NDArray[np.float32] | None:
    """:func:`_significant` of one direction's lines (``axis``: the mesh axis they cross)."""
    var = noise**2
    # Clearly below the limit (by far more than rounding): no pattern.
    if _chi2_excess(sums, var, line_box, axis, _SIGNIFICANCE) < -1e-5 * sums.shape[1]:
        return None
    sums = sums.astype(np.float64)
    return _significant(sums, var.mean(axis=axis)[line_box])


def row_column_pattern(image: NDArray, background: Background) -> ReadoutPattern:
    """Row and column offsets of ``image`` over its background (see the module docstring).

    Parameters
    ----------
    image : ndarray, shape (H, W)
        Finite pixels.
    background : Background
        The image's background (level mesh and local noise).

    Returns
    -------
    ReadoutPattern
        Each of the row and column offsets, or None when it is not significant.
    """
    h, w = image.shape
    level = np.ascontiguousarray(background.mesh_level_adu, dtype=np.float64)
    noise = np.ascontiguousarray(background.mesh_noise_adu, dtype=np.float64)
    ny, nx = level.shape
    ry0, ry1, _, ty32, row_box = axis_geometry(h, background.box_y_px, ny)
    cx0, cx1, tx, _, col_box = axis_geometry(w, background.box_x_px, nx)
    rows = np.zeros((2, h), np.float32)
    cols = np.zeros((2, w), np.float32)
    levx = np.empty((ny, w), np.float32)
    cutx = np.empty((ny, w), np.float32)
    _mesh_along_columns(level, noise, cx0, cx1, tx, _CLIP_SIGMA, levx, cutx)
    _line_sums(
        np.ascontiguousarray(image), levx, cutx, ry0, ry1, ty32, rows[0], rows[1], cols[0], cols[1]
    )
    # The noise variance along each line, from the mesh boxes it crosses.
    return ReadoutPattern(
        _line_offsets(rows, noise, row_box, 1), _line_offsets(cols, noise, col_box, 0)
    )


def remove_pattern(image: NDArray, pattern: ReadoutPattern) -> NDArray[np.float32]:
    """``image`` minus the row and column offsets (float32 copy)."""
    out = np.array(image, dtype=np.float32)  # one frame-sized copy, even from integers
    if pattern.row_adu is not None:
        out -= pattern.row_adu[:, None]
    if pattern.column_adu is not None:
        out -= pattern.column_adu[None, :]
    return out
