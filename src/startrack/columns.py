"""Tables held as columns of arrays: row selection and joins, and astropy Tables of them.

Many results are tables held as a frozen dataclass whose array fields share
a leading axis (a row per star, per frame...): :class:`~startrack.sky.ProjectedStars`,
the scenario's ``Timeline`` and ``FrameRecords``.  :class:`RowColumns` gives
them, once, what such a table needs: ``len()``, ``table[rows]`` (a slice,
an index array or a boolean mask applied to every column, the other fields
kept) and :meth:`RowColumns.concat`.

Results that most callers read column by column (a frame's truth stars, a
centroid list) keep their rows as a mapping of 1-D arrays; an astropy Table
of a dozen columns costs about a millisecond to make (astropy builds and
checks each column), more than many of the computations that fill them.
:func:`table_of_columns` is the one way the project makes such a Table (for
fresh arrays without re-checking them), and :class:`LazyTable` is the
dataclass field that holds either a Table or the columns, made into one on
first access.  The module needs numpy only (astropy is imported when a Table
is made), so any stage may use it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from functools import lru_cache
from typing import Any, TypeVar

import numpy as np

__all__ = ["LazyTable", "RowColumns", "table_of_columns"]

_T = TypeVar("_T", bound="RowColumns")


class RowColumns:
    """Mixin for a frozen dataclass whose numpy-array fields are columns on one row axis.

    The columns are the fields holding a ``numpy.ndarray`` (in field order;
    the first gives the length); the other fields (a frame count, an epoch,
    a configuration) are carried over unchanged by a selection and taken
    from the first part by :meth:`concat`.
    """

    def _columns(self) -> list[str]:
        return [
            f.name
            for f in dataclasses.fields(self)  # type: ignore[arg-type]
            if isinstance(getattr(self, f.name), np.ndarray)
        ]

    def __len__(self) -> int:
        return int(getattr(self, self._columns()[0]).shape[0])

    def __getitem__(self: _T, rows: Any) -> _T:
        """The rows ``rows`` (a slice, an integer index array or a boolean mask), same order."""
        if not isinstance(rows, slice):
            rows = np.asarray(rows)
        picked = {k: getattr(self, k)[rows] for k in self._columns()}
        return dataclasses.replace(self, **picked)  # type: ignore[type-var]

    @classmethod
    def concat(cls: type[_T], parts: Sequence[_T]) -> _T:
        """The rows of ``parts`` one after the other (at least one part)."""
        if not parts:
            raise ValueError(f"{cls.__name__}.concat needs at least one part")
        first = parts[0]
        joined = {k: np.concatenate([getattr(p, k) for p in parts]) for k in first._columns()}
        return dataclasses.replace(first, **joined)  # type: ignore[type-var]


def table_of_columns(columns: Mapping[str, Any], *, copy: bool = True) -> Any:
    """An astropy Table of ``columns`` (name -> 1-D array of one length), in their order.

    Parameters
    ----------
    columns : mapping of str to array_like
    copy : bool
        False shares the arrays with the Table (for fresh arrays nobody else holds).

    Returns
    -------
    astropy.table.Table
    """
    from astropy.table import Table  # astropy's import is slow: only when a Table is made

    if not copy:
        table = _shared_table(columns)
        if table is not None:
            return table
    return Table(dict(columns), copy=copy)


def _shared_table(columns: Mapping[str, Any]) -> Any:
    """The Table of fresh 1-D arrays without astropy re-checking each one, or None.

    ``Table(columns, copy=False)`` costs about 1 ms for a centroid list's 13
    columns, as much as measuring its stars; it converts and verifies every
    column again. A view cast (``v.view(Column)``, the way astropy makes a
    column of an array) handed to the Table's own column installer costs a
    fraction of that, and a contiguous array's column made with the view cast's
    attributes copied (:func:`_column_of`) a fraction of the view cast. That
    installer is private astropy API, so this is the one place that uses it, for
    plain 1-D arrays only; without it (a future astropy) the public constructor
    serves, and tests check both give the same Table and columns.
    """
    from astropy.table import Column, Table

    make = getattr(Table, "_make_table_from_cols", None)
    values = list(columns.values())
    if make is None or not all(
        type(v) is np.ndarray and v.ndim == 1 and len(v) == len(values[0]) for v in values
    ):
        return None
    state = _view_column_state(Column)
    cols = []
    for name, v in columns.items():
        if state is None or not v.flags.c_contiguous or v.dtype.hasobject:
            col = v.view(Column)
            col.name = name  # the property (info.name would make the info object first)
        else:
            col = _column_of(Column, v, state, name)
        cols.append(col)
    table = Table()
    try:
        make(table, cols, verify=False, names=list(columns))
    except TypeError:  # the private signature changed: the public constructor serves
        return None
    return table


def _column_of(column_type: type, v: np.ndarray, state: dict[str, Any], name: str) -> Any:
    """``v.view(column_type)`` named ``name``, with the attributes the view cast
    and the name property would set (``state``) written directly.

    The view cast runs astropy's ``__array_finalize__``, which sets six
    attributes one by one through ``Column.__setattr__`` (~10 us a column, most
    of a centroid table's cost); the explicit constructor skips it (astropy's
    hook returns at once for it), and the state is copied in one update.
    """
    col = np.ndarray.__new__(column_type, v.shape, v.dtype, buffer=v)
    col.__dict__.update(state)
    col.__dict__.update(_name=name, indices=[])
    return col


@lru_cache(maxsize=2)
def _view_column_state(column_type: type) -> dict[str, Any] | None:
    """The attributes of a fresh view-cast Column (None unless they are the six
    plain values :func:`_column_of` can copy: a future astropy's view casts serve)."""
    probe = np.zeros(2)
    ref = probe.view(column_type)
    ref.name = "probe"
    state = dict(ref.__dict__)
    bare = np.ndarray.__new__(column_type, probe.shape, probe.dtype, buffer=probe)
    plain = {"_parent_table": None, "indices": [], "_name": "probe"}
    if bare.__dict__ or set(state) != {*plain, "_unit", "_format", "description"}:
        return None
    if any(state[k] != v for k, v in plain.items()) or any(
        state[k] is not None for k in ("_unit", "_format", "description")
    ):
        return None
    return state


class LazyTable:
    """A dataclass field holding an astropy Table, or a mapping of columns made into one
    (:func:`table_of_columns`, copied) when the field is first read.

    :meth:`columns_of` gives the columns without making a Table.
    """

    def __set_name__(self, owner: type, name: str) -> None:
        self._key = f"_{name}"

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        if obj is None:
            return None  # the dataclass default
        value = obj.__dict__.get(self._key)
        if value is not None and not hasattr(value, "colnames"):
            value = obj.__dict__[self._key] = table_of_columns(value)
        return value

    def __set__(self, obj: Any, value: Any) -> None:
        obj.__dict__[self._key] = value

    def raw(self, obj: Any) -> Any:
        """What the field holds: a Table, a mapping of columns, or None."""
        return obj.__dict__.get(self._key)

    def columns_of(self, obj: Any) -> Mapping[str, Any] | None:
        """The field's columns by name (None when it is empty), no Table made."""
        value = self.raw(obj)
        if value is None or not hasattr(value, "colnames"):
            return value
        return value.columns
