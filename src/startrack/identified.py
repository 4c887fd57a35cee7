"""The identified-star table: measured pixels paired with catalog stars, one row a star.

Every calibrator consumes the same thing: for each identified star of each
frame, the measured (distorted) centroid ``(x_px, y_px)``, its 1-sigma noise
``sigma_px``, the catalog id ``hip`` and one or more unit directions of the
star (catalog ICRS, apparent ICRS, a ground site's East-North-Up ...).
:class:`IdentifiedStars` is that table once: a frozen dataclass of per-star
arrays with one validation (lengths, dtypes, finite positions, sigmas, unit
rows), indexing, concatenation, :meth:`~IdentifiedStars.from_arrays` and the
conversion to and from an astropy Table.  The calibrators' own tables
(``calibrate.onorbit.Matches``, ``calibrate.sky.SkyStars``,
``calibrate.ground.SkyObservations``, ``calibrate.ground.FieldObservation``)
are subclasses that add their columns with :func:`per_star`.

A field whose metadata is :func:`per_star` is a per-star array of one ``kind``:

``"int"``       int64 (``frame``, ``hip``);
``"position"``  float64, finite (a failed centroid is dropped, not stored);
``"sigma"``     float64, a scalar broadcast to every star; > 0 where the
                table is used as weights, else >= 0 or NaN (unknown);
``"float"``     float64, anything (NaN allowed: an unknown magnitude);
``"unit"``      float64 (N, 3) rows of norm 1 within 1e-6, renormalised;
                in a table, three columns named by ``columns``.

Other fields (a site, an epoch, a count) are per table: indexing keeps them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.checks import check_finite
from startrack.columns import RowColumns
from startrack.errors import CalibrationError

__all__ = ["ICRS_COLUMNS", "IdentifiedStars", "per_star"]

#: Table columns of catalog (ICRS) unit vectors, as the "matches" contract names them.
ICRS_COLUMNS = ("ux_icrs", "uy_icrs", "uz_icrs")

_KINDS = ("int", "position", "sigma", "float", "unit")
_NO_DEFAULT = dataclasses.MISSING


def per_star(kind: str, *, columns: tuple[str, str, str] | None = None) -> dict[str, Any]:
    """The metadata that makes a dataclass field a per-star column of ``kind``.

    ``field(metadata=per_star("unit", columns=("ux_icrs", "uy_icrs", "uz_icrs")))``;
    ``columns`` names the three table columns of a ``"unit"`` field.  A
    field default makes the column optional (None: absent, a scalar: broadcast).
    """
    if kind not in _KINDS:
        raise ValueError(f"unknown column kind {kind!r}; allowed: {', '.join(_KINDS)}")
    if (kind == "unit") != (columns is not None):
        raise ValueError("a 'unit' column, and only it, names its three table columns")
    return {"kind": kind, "columns": columns}


def _kind(f: dataclasses.Field) -> str | None:
    return f.metadata.get("kind")


@dataclass(frozen=True, kw_only=True)
class IdentifiedStars(RowColumns):
    """Identified stars of one or more frames, as flat per-star arrays.

    Parameters
    ----------
    frame : ndarray of int, shape (N,)
        Frame (or pointing) number of each star.
    hip : ndarray of int, shape (N,)
        Catalog (HIP) number, -1 when unknown.
    x_px, y_px : ndarray, shape (N,)
        Measured centroid (column, row), px; finite.
    sigma_px : ndarray or float, shape (N,)
        1-sigma centroid noise per axis, px (a scalar applies to every star).

    Subclasses add their directions and other columns with :func:`per_star`.
    """

    frame: NDArray[np.int64] = field(metadata=per_star("int"))
    hip: NDArray[np.int64] = field(metadata=per_star("int"))
    x_px: NDArray[np.float64] = field(metadata=per_star("position"))
    y_px: NDArray[np.float64] = field(metadata=per_star("position"))
    sigma_px: NDArray[np.float64] = field(metadata=per_star("sigma"))

    #: How errors name this table ("matches table lacks column ...").
    what: ClassVar[str] = "identified stars"
    #: Error class raised on bad input.
    error: ClassVar[type[Exception]] = CalibrationError
    #: Whether ``sigma_px`` weighs a fit (finite and > 0) or only describes
    #: the data (>= 0, NaN when unknown).
    sigma_weights: ClassVar[bool] = True
    #: ``sigma_px`` of :meth:`from_arrays` and :meth:`from_table` when not given.
    default_sigma_px: ClassVar[float] = math.nan
    #: Whether rows are stably sorted by ``frame`` (the order recursive
    #: estimators process them).
    sort_by_frame: ClassVar[bool] = False

    def __post_init__(self) -> None:
        fields = self.per_star_fields()
        n = np.asarray(self.frame).size
        values: dict[str, NDArray | None] = {}
        for f in fields:
            values[f.name] = self._coerce(f, getattr(self, f.name), n)
        if self.sort_by_frame:
            order = np.argsort(values["frame"], kind="stable")
            values = {k: None if v is None else v[order] for k, v in values.items()}
        for name, value in values.items():
            object.__setattr__(self, name, value)

    def _coerce(self, f: dataclasses.Field, value: Any, n: int) -> NDArray | None:
        """The field's array, checked (one rule a kind), or None for an absent optional one."""
        if value is None and f.default is None:
            return None
        kind, label = _kind(f), f"{self.what} {f.name}"
        if kind == "int":
            arr = np.asarray(value).astype(np.int64, copy=False).ravel()
        elif kind == "unit":
            arr = np.asarray(value, dtype=np.float64).reshape(-1, 3)
        elif np.ndim(value) == 0:  # a scalar sigma (or magnitude) applies to every star
            arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)).copy()
        else:
            arr = np.asarray(value, dtype=np.float64).ravel()
        if len(arr) != n:
            raise self.error(f"{self.what} column {f.name} has {len(arr)} rows, frame has {n}")
        if kind == "position" and not np.all(np.isfinite(arr)):
            raise self.error(f"{label} must be finite (drop failed centroids)")
        if kind == "sigma":
            if self.sigma_weights:
                check_finite(label, arr, low=0.0, strict=True, array=True, error=self.error)
            elif np.any(arr < 0) or np.any(np.isinf(arr)):
                raise self.error(f"{label} must be >= 0 or NaN (unknown)")
        if kind == "unit":
            norm = np.linalg.norm(arr, axis=1)
            if not np.all(np.isfinite(norm)) or np.any(np.abs(norm - 1.0) > 1e-6):
                raise self.error(
                    f"{self.what} {', '.join(f.metadata['columns'])} must be unit vectors"
                )
            arr = arr / norm[:, None]
        return arr

    # ------------------------------------------------------------------ basics
    @classmethod
    @functools.cache  # a class's fields are fixed: len() and selections ask often
    def per_star_fields(cls) -> tuple[dataclasses.Field, ...]:
        """The per-star fields (with :func:`per_star` metadata), in table order."""
        return tuple(f for f in dataclasses.fields(cls) if _kind(f) is not None)

    def _columns(self) -> list[str]:
        # The row mechanism (len, selection, joins) works on the per-star
        # fields present; per-table arrays, if a subclass has any, are kept.
        return [f.name for f in self.per_star_fields() if getattr(self, f.name) is not None]

    @property
    def frame_ids(self) -> NDArray[np.int64]:
        """Distinct frame numbers, ascending."""
        return np.unique(self.frame)

    def stars_per_frame(self) -> NDArray[np.int64]:
        """Number of stars in each frame of :attr:`frame_ids`."""
        return np.unique(self.frame, return_counts=True)[1]

    def columns(self) -> dict[str, NDArray | None]:
        """Every per-star array by field name (None for an absent optional one)."""
        return {f.name: getattr(self, f.name) for f in self.per_star_fields()}

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_arrays(
        cls,
        *,
        frame: ArrayLike,
        x_px: ArrayLike,
        y_px: ArrayLike,
        sigma_px: ArrayLike | None = None,
        hip: ArrayLike | None = None,
        **others: Any,
    ):
        """Build from arrays; ``sigma_px`` may be a scalar (default :attr:`default_sigma_px`),
        ``hip`` defaults to -1; ``others`` are the subclass's fields."""
        frame = np.asarray(frame)
        return cls(
            frame=frame,
            hip=np.full(frame.shape, -1) if hip is None else hip,
            x_px=x_px,
            y_px=y_px,
            sigma_px=cls.default_sigma_px if sigma_px is None else sigma_px,
            **others,
        )

    @classmethod
    def concatenate(cls, parts: Iterable[IdentifiedStars]):
        """One table of all ``parts``' rows (per-table fields from the first part).

        An optional column must be present in every part or in none.
        """
        parts = list(parts)
        if not parts:
            raise cls.error(f"no {cls.what} to concatenate")
        for name in parts[0].columns():
            if len({getattr(p, name) is None for p in parts}) > 1:
                raise cls.error(f"some {cls.what} have {name} and some do not: give all or none")
        return cls.concat(parts)

    # ------------------------------------------------------------------ tables
    @classmethod
    def table_columns(cls, *, optional: bool = True) -> tuple[str, ...]:
        """The table's column names in order (``optional``: with the optional ones)."""
        names: list[str] = []
        for f in cls.per_star_fields():
            if optional or f.default is _NO_DEFAULT:
                names.extend(f.metadata["columns"] or (f.name,))
        return tuple(names)

    def to_table(self):
        """An astropy Table: a column a per-star field (three a unit one); absent ones left out."""
        from astropy.table import Table

        table = Table()
        for f in self.per_star_fields():
            value = getattr(self, f.name)
            if value is None:
                continue
            if f.metadata["columns"]:
                for k, name in enumerate(f.metadata["columns"]):
                    table[name] = value[:, k]
            else:
                table[f.name] = value
        return table

    @classmethod
    def from_table(cls, table: Any, *, default_sigma_px: float | None = None, **others: Any):
        """Build from an astropy Table, a dict of columns or a pandas-like mapping.

        Required: the columns of the fields without a default, except ``hip``
        (default -1) and ``sigma_px`` (default ``default_sigma_px``, else
        :attr:`default_sigma_px`).  An optional unit field needs all three of
        its columns or none.  ``others`` are the per-table fields.
        """
        names = list(table.colnames) if hasattr(table, "colnames") else list(table.keys())
        required = [c for c in cls.table_columns(optional=False) if c not in ("hip", "sigma_px")]
        missing = [c for c in required if c not in names]
        if missing:
            raise cls.error(
                f"{cls.what} table lacks column(s) {', '.join(missing)}; "
                f"required: {', '.join(required)}"
            )
        n = len(np.asarray(table["frame"]))
        values: dict[str, Any] = {}
        for f in cls.per_star_fields():
            cols = f.metadata["columns"] or (f.name,)
            have = [c for c in cols if c in names]
            if have and len(have) != len(cols):
                raise cls.error(
                    f"{cls.what} table has {', '.join(have)} but not all of {', '.join(cols)}"
                )
            if not have:
                continue
            arrays = [np.asarray(table[c]) for c in cols]
            values[f.name] = np.stack(arrays, axis=-1) if f.metadata["columns"] else arrays[0]
        values.setdefault("hip", np.full(n, -1))
        if "sigma_px" not in values:
            values["sigma_px"] = (
                cls.default_sigma_px if default_sigma_px is None else default_sigma_px
            )
        return cls(**values, **others)
