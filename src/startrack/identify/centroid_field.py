"""Centroid input of identification: a table or array -> positions, sigmas, brightness order."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from startrack.errors import IdentificationError
from startrack.identify.numerics import stable_argsort

__all__ = ["CentroidField", "centroid_columns"]

_EMPTY = np.zeros(0)
_F64 = np.dtype(np.float64)


def _float_column(col) -> NDArray[np.float64]:
    """A column as a float64 array (a view when it is one already: no copy, no cast)."""
    arr = np.asarray(col)
    # np.asarray(col, dtype=float64) costs twice this on the per-frame path.
    return arr if arr.dtype is _F64 else arr.astype(np.float64)


@njit(cache=True, nogil=True)
def _clean_sort(x, y, sigma, flux, has_sigma, has_flux, default_sigma):
    """Finite rows, brightest first (stable), a default for missing or bad sigmas."""
    n = x.shape[0]
    idx = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        ok = np.isfinite(x[i]) and np.isfinite(y[i])
        if has_flux:
            ok = ok and np.isfinite(flux[i])
        if ok:
            idx[m] = i
            m += 1
    idx = idx[:m]
    if has_flux:
        # Brightest first: a stable sort keeps the input order among ties.
        neg = np.empty(m)
        for t in range(m):
            neg[t] = -flux[idx[t]]
        idx = idx[stable_argsort(neg)]
    xs = np.empty(m)
    ys = np.empty(m)
    ss = np.empty(m)
    fs = np.empty(m if has_flux else 0)
    for t in range(m):
        i = idx[t]
        xs[t] = x[i]
        ys[t] = y[i]
        s = sigma[i] if has_sigma else default_sigma
        ss[t] = s if (np.isfinite(s) and s > 0.0) else default_sigma
        if has_flux:
            fs[t] = flux[i]
    return idx, xs, ys, ss, fs


def _column_getter(cols):
    """``get(cols, name)`` of a mapping of columns (None for a missing name).

    A dict's own C lookup for a dict and for astropy's ``TableColumns`` (whose
    Python ``__getitem__`` only adds tuple keys: the same column, several
    microseconds per frame cheaper); the mapping's own ``in`` and ``[]``
    otherwise (a subclass may convert what it stores when it is read).
    """
    t = type(cols)
    if t is dict or (t.__name__ == "TableColumns" and t.__module__ == "astropy.table.table"):
        return dict.get
    return lambda c, k: c[k] if k in c else None  # noqa: SIM401 (its [] may convert)


def centroid_columns(centroids) -> tuple[NDArray, NDArray, NDArray | None, NDArray | None]:
    """``(x_px, y_px, sigma_px or None, flux or None)`` float64 arrays of identification's input.

    ``centroids`` is an astropy Table or mapping with columns ``x_px, y_px``
    (optionally ``sigma_px``, ``flux``) or an (N, 2) array of ``(x_px, y_px)``
    (an optional third column is flux).

    Raises
    ------
    IdentificationError
        For missing columns, a wrong shape or columns of different lengths.
    """
    flux = None
    sigma = None
    # An astropy Table's columns are a mapping: reading them there is much
    # faster than through Table.__getitem__ (this is the per-frame path).
    if type(centroids) is dict:
        cols = centroids
    else:
        cols = getattr(centroids, "columns", None)
        # A Table's columns are a dict subclass: the C check first, the ABC after.
        if not isinstance(cols, dict) and not isinstance(cols, Mapping):
            cols = centroids if isinstance(centroids, Mapping) else None
    if cols is not None:
        get = _column_getter(cols)
        x, y = get(cols, "x_px"), get(cols, "y_px")
        if x is None or y is None:
            raise IdentificationError(
                f"centroids need columns x_px and y_px; found {', '.join(map(str, cols))}"
            )
        x, y = _float_column(x), _float_column(y)
        sigma, flux = get(cols, "sigma_px"), get(cols, "flux")
        if sigma is not None:
            sigma = _float_column(sigma)
        if flux is not None:
            flux = _float_column(flux)
    else:
        arr = np.asarray(centroids, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] not in (2, 3):
            raise IdentificationError(
                "centroids must be a table with x_px, y_px or an (N, 2) array of "
                f"(x_px, y_px) (optionally a 3rd flux column), got shape {arr.shape}"
            )
        x, y = arr[:, 0].copy(), arr[:, 1].copy()
        if arr.shape[1] == 3:
            flux = arr[:, 2].copy()
    if x.shape != y.shape or x.ndim != 1:
        raise IdentificationError("x_px and y_px must be 1-D arrays of the same length")
    for name, col in (("sigma_px", sigma), ("flux", flux)):
        if col is not None and col.shape != x.shape:
            raise IdentificationError(f"{name} must have the length of x_px ({x.size})")
    return x, y, sigma, flux


@dataclass
class CentroidField:
    """Centroids of one image prepared for identification.

    Attributes
    ----------
    x_px, y_px, sigma_px : ndarray
        Positions and their uncertainty, px.
    flux : ndarray or None
        Brightness (any unit), used for the magnitude check.
    order : ndarray of int
        Input rows sorted brightest first (the input order when no flux is given).
    """

    x_px: NDArray[np.float64]
    y_px: NDArray[np.float64]
    sigma_px: NDArray[np.float64]
    flux: NDArray[np.float64] | None
    order: NDArray[np.int64]

    @classmethod
    def from_input(cls, centroids, *, default_sigma_px: float) -> CentroidField:
        """Accept an astropy Table / mapping with ``x_px, y_px`` or an (N, 2) array."""
        return cls.from_columns(*centroid_columns(centroids), default_sigma_px=default_sigma_px)

    @classmethod
    def from_columns(cls, x, y, sigma, flux, *, default_sigma_px: float) -> CentroidField:
        """The field of :func:`centroid_columns`' arrays (``sigma``, ``flux`` may be None)."""
        idx, xs, ys, ss, fs = _clean_sort(
            x, y, _EMPTY if sigma is None else sigma, _EMPTY if flux is None else flux,
            sigma is not None, flux is not None, float(default_sigma_px),
        )  # fmt: skip
        return cls(x_px=xs, y_px=ys, sigma_px=ss, flux=None if flux is None else fs, order=idx)

    @property
    def n(self) -> int:
        return int(self.x_px.shape[0])

    def brightest(self, n: int) -> CentroidField:
        """The ``n`` brightest centroids (the field is sorted brightest first)."""
        return CentroidField(
            x_px=self.x_px[:n],
            y_px=self.y_px[:n],
            sigma_px=self.sigma_px[:n],
            flux=None if self.flux is None else self.flux[:n],
            order=self.order[:n],
        )
