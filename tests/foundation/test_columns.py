"""The row tables' one mechanism (:class:`startrack.columns.RowColumns`) against numpy indexing.

Every table built on it (``ProjectedStars``, the scenario's ``Timeline`` and
``FrameRecords``) must select and join its rows as numpy does on each column
separately, and keep its other fields.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray

from startrack.columns import RowColumns
from startrack.scenario.records import FrameRecords


@dataclass(frozen=True, kw_only=True, eq=False)
class _Stars(RowColumns):
    hip: NDArray[np.int64]
    xy_px: NDArray[np.float64]
    epoch_jyear: float


def _stars(n, rng):
    return _Stars(hip=rng.permutation(1000)[:n], xy_px=rng.normal(size=(n, 2)), epoch_jyear=2026.5)


@pytest.mark.parametrize(
    "rows", [slice(2, 9, 3), [7, 1, 1, 4], np.arange(11) % 3 == 0, np.zeros(0, np.int64)]
)
def test_rows_are_numpys_rows_of_every_column(rows):
    s = _stars(11, np.random.default_rng(1))
    got = s[rows]
    np.testing.assert_array_equal(got.hip, s.hip[rows])
    np.testing.assert_array_equal(got.xy_px, s.xy_px[rows])
    assert len(got) == len(s.hip[rows]) and got.epoch_jyear == 2026.5
    assert len(s) == 11


def test_concat_is_numpys_concatenate_of_every_column():
    rng = np.random.default_rng(2)
    parts = [_stars(n, rng) for n in (3, 0, 5)]
    joined = _Stars.concat(parts)
    np.testing.assert_array_equal(joined.hip, np.concatenate([p.hip for p in parts]))
    np.testing.assert_array_equal(joined.xy_px, np.concatenate([p.xy_px for p in parts]))
    assert len(joined) == 8 and joined.epoch_jyear == 2026.5
    with pytest.raises(ValueError, match="at least one"):
        _Stars.concat([])


def test_frame_records_join_in_frame_order():
    a = FrameRecords.empty(np.array([4, 5]), np.array([0.4, 0.5]))
    b = FrameRecords.empty(np.array([0, 1, 2]), np.array([0.0, 0.1, 0.2]))
    b.n_stars[:] = [7, 8, 9]
    joined = FrameRecords.concat([a, b])
    np.testing.assert_array_equal(joined.index, [0, 1, 2, 4, 5])
    np.testing.assert_array_equal(joined.n_stars, [7, 8, 9, 0, 0])
    np.testing.assert_array_equal(joined.t_s, [0.0, 0.1, 0.2, 0.4, 0.5])
    assert len(joined) == 5 and len(joined[joined.n_stars > 7]) == 2
    assert len(FrameRecords.concat([])) == 0
