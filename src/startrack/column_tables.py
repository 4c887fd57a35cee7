"""Astropy Tables of column arrays: the one constructor, and tables made on first use.

Results that most callers read column by column (a frame's truth stars, a
centroid list) keep their rows as a mapping of 1-D arrays; an astropy Table
of a dozen columns costs about a millisecond to make (astropy builds and
checks each column), more than many of the computations that fill them.
:func:`table_of_columns` is the one way the project makes such a Table (the
public constructor), and :class:`LazyTable` is the dataclass field that
holds either a Table or the columns, made into one on first access.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["LazyTable", "table_of_columns"]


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

    return Table(dict(columns), copy=copy)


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
