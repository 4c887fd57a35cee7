"""The centroid table: columns, final flags and SNR, and its assembly.

Every centroid table (from :func:`~startrack.centroid.core.find_stars` and
:func:`~startrack.centroid.measure.measure_stars`) has the columns
:data:`COLUMNS` followed by ``sigma_x_px, sigma_y_px, n_iter``.
"""

from __future__ import annotations

import math
from typing import Any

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
    """The centroid table of measured stars (image positions, brightest first if sorted)."""
    columns = {
        "x_px": stamps.x_px + res.dx_px,
        "y_px": stamps.y_px + res.dy_px,
        "flux": res.flux_adu,
        "background": res.background_adu,
        "width_px": res.width_px,
        "snr": snr,
        "sigma_px": res.sigma_px,
        "flags": np.asarray(flags, dtype=np.int64),
        "peak_adu": np.asarray(peak_adu, dtype=float),
        "area_px": np.asarray(area_px, dtype=np.int64),
        "sigma_x_px": res.sigma_x_px,
        "sigma_y_px": res.sigma_y_px,
        "n_iter": res.n_iter.astype(np.int64),
    }
    if sort_by_flux:
        order = np.argsort(-np.nan_to_num(res.flux_adu, nan=-np.inf), kind="stable")
        columns = {k: v[order] for k, v in columns.items()}
    else:
        columns = {k: np.array(v) for k, v in columns.items()}  # own copies
    return table_of_columns(columns, copy=False)
