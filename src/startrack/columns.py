"""Frozen dataclasses of parallel arrays on a leading row axis: length, row selection, joins.

Many results are tables held as a frozen dataclass whose array fields share
a leading axis (a row per star, per frame...): :class:`~startrack.sky.ProjectedStars`,
the scenario's ``Timeline`` and ``FrameRecords``.  :class:`RowColumns` gives
them, once, what such a table needs: ``len()``, ``table[rows]`` (a slice,
an index array or a boolean mask applied to every column, the other fields
kept) and :meth:`RowColumns.concat`.  It needs numpy only, so any stage may
use it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, TypeVar

import numpy as np

__all__ = ["RowColumns"]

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
