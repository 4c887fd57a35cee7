"""The centroid table: columns, final flags and SNR, and its assembly.

Every centroid table (from :func:`~startrack.centroid.core.find_stars` and
:func:`~startrack.centroid.measure.measure_stars`) has the columns
:data:`COLUMNS` followed by ``sigma_x_px, sigma_y_px, n_iter``.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np
from astropy.table import Table
from numpy.typing import NDArray

from startrack.centroid.flags import FLAG_LOW_SNR
from startrack.centroid.stamps import PIXEL_VAR, MethodResult, Stamps
from startrack.columns import table_of_columns

__all__ = ["COLUMNS", "MIN_SNR", "empty_table", "final_flags_and_snr", "optimal_snr", "star_table"]

#: Columns of every centroid table, in order (extra diagnostic columns follow).
COLUMNS = (
    "x_px",
    "y_px",
    "flux",
    "background",
    "width_px",
    "snr",
    "sigma_px",
    "flags",
    "peak_adu",
    "area_px",
)
_EXTRA = ("sigma_x_px", "sigma_y_px", "n_iter")
_INTEGER = ("flags", "area_px", "n_iter")

#: Stars below this SNR are flagged ``FLAG_LOW_SNR``.
MIN_SNR = 3.0


def empty_table(reason: str = "", **meta: Any) -> Table:
    """A centroid table with no rows (``meta['reason']`` says why)."""
    t = table_of_columns(
        {
            name: np.zeros(0, dtype=np.int64 if name in _INTEGER else float)
            for name in COLUMNS + _EXTRA
        },
        copy=False,
    )
    t.meta.update(meta)
    t.meta["reason"] = reason
    return t


def optimal_snr(flux: NDArray, width_px: NDArray, noise: NDArray, gain: float) -> NDArray:
    """Optimal (PSF-weighted) SNR ``F / sqrt(F/g + 4 pi s_e^2 n^2)`` of Gaussian stars."""
    se2 = width_px**2 + PIXEL_VAR
    with np.errstate(invalid="ignore", divide="ignore"):
        return flux / np.sqrt(np.maximum(flux, 0.0) / gain + 4.0 * math.pi * se2 * noise**2)


def final_flags_and_snr(
    res: MethodResult,
    stamps: Stamps,
    extra_flags: NDArray | int,
    psf_sigma_px: float,
    gain: float,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Each star's flags (the method's, ``extra_flags`` and ``FLAG_LOW_SNR``) and SNR.

    The SNR uses the star's measured width where it has one, else the PSF's.
    """
    width = np.where(np.isfinite(res.width_px), res.width_px, psf_sigma_px)
    s = optimal_snr(res.flux_adu, width, stamps.noise_adu, gain)
    flags = (res.flags | extra_flags).astype(np.int64)
    flags[~(s >= MIN_SNR)] |= FLAG_LOW_SNR
    return flags, s


@numba.njit(cache=True, nogil=True)
def _table_rows(x_img, y_img, floats, ints, sort_by_flux, out_f, out_i):  # pragma: no cover
    """The table's columns in their final order, in one pass.

    ``floats`` (10, N): dx, dy, then the float columns after ``y_px``
    (:data:`_FLOAT_ROWS`, flux first); ``ints`` (3, N): :data:`_INT_ROWS`.
    ``out_f`` (10, N) gets ``x_img + dx``, ``y_img + dy`` and the other float
    rows, ``out_i`` the integer rows; with ``sort_by_flux`` brightest first,
    NaN last, ties in their order (numpy's
    ``argsort(-nan_to_num(flux, nan=-inf), kind="stable")``).
    """
    n = x_img.size
    if sort_by_flux:
        key = np.empty(n)
        big = np.finfo(np.float64).max
        for k in range(n):
            f = floats[2, k]
            if math.isnan(f):
                f = -math.inf
            elif f == math.inf:
                f = big
            elif f == -math.inf:
                f = -big
            key[k] = -f
        order = np.argsort(key, kind="mergesort")  # stable
    else:
        order = np.arange(n)
    for r in range(n):
        k = order[r]
        out_f[0, r] = x_img[k] + floats[0, k]
        out_f[1, r] = y_img[k] + floats[1, k]
        for q in range(2, floats.shape[0]):
            out_f[q, r] = floats[q, k]
        for q in range(ints.shape[0]):
            out_i[q, r] = ints[q, k]


# The float columns after x and y, and the integer ones, as rows of the table's
# two blocks (``_table_rows``), and the order of every column.
_FLOAT_ROWS = ("flux", "background", "width_px", "snr", "sigma_px", "peak_adu",
               "sigma_x_px", "sigma_y_px")  # fmt: skip
_INT_ROWS = ("flags", "area_px", "n_iter")


def star_table(
    res: MethodResult,
    stamps: Stamps,
    *,
    flags: NDArray,
    snr: NDArray,
    peak_adu: NDArray,
    area_px: NDArray,
    sort_by_flux: bool,
) -> Table:
    """The centroid table of measured stars (image positions, brightest first if sorted).

    The columns are fresh rows of two blocks (floats and integers) filled in
    one compiled pass: no per-column conversions, sorts or copies.
    """
    n = len(stamps)
    floats = np.empty((10, n))
    for q, value in enumerate(
        (res.dx_px, res.dy_px, res.flux_adu, res.background_adu, res.width_px, snr,
         res.sigma_px, peak_adu, res.sigma_x_px, res.sigma_y_px)
    ):  # fmt: skip
        floats[q] = value
    ints = np.empty((3, n), np.int64)
    ints[0], ints[1], ints[2] = flags, area_px, res.n_iter
    out_f = np.empty((10, n))
    out_i = np.empty((3, n), np.int64)
    _table_rows(
        np.asarray(stamps.x_px, dtype=np.int64),
        np.asarray(stamps.y_px, dtype=np.int64),
        floats,
        ints,
        bool(sort_by_flux),
        out_f,
        out_i,
    )
    rows = dict(zip(("x_px", "y_px", *_FLOAT_ROWS), out_f, strict=True))
    rows.update(zip(_INT_ROWS, out_i, strict=True))
    return table_of_columns({name: rows[name] for name in COLUMNS + _EXTRA}, copy=False)
