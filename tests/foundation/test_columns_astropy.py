"""Tables of column arrays (:mod:`startrack.columns`): made on first use, once.

References: astropy's own Table of the same columns, numpy equality, and the
frame's field state (columns stay columns until the Table is asked for).
"""

from __future__ import annotations

import numpy as np
import pytest
from astropy.table import Table

from startrack.columns import table_of_columns
from startrack.frames import Frame


def _truth(n=5):
    rng = np.random.default_rng(0)
    return {
        "hip": np.arange(n),
        "mag": rng.uniform(2, 8, n),
        "x_px": rng.uniform(0, 64, n),
        "y_px": rng.uniform(0, 48, n),
        "electrons": rng.uniform(1e3, 1e5, n),
        "in_frame": np.ones(n, bool),
        "saturated": np.zeros(n, bool),
    }


def test_table_of_columns_keeps_order_values_and_copy_semantics():
    cols = _truth()
    ref = Table(cols)
    for copy in (True, False):
        t = table_of_columns(cols, copy=copy)
        assert t.colnames == list(cols)
        for name in cols:
            np.testing.assert_array_equal(t[name], ref[name])
        t["mag"][0] = -99.0
        assert bool(cols["mag"][0] == -99.0) == (not copy)  # shared only without a copy
        cols["mag"][0] = ref["mag"][0]


def test_frame_stars_made_into_a_table_on_first_use_only():
    cols = _truth()
    fr = Frame(image=np.zeros((48, 64), np.uint16), stars=cols)
    # Column reads make no Table: the field still holds the mapping.
    assert fr.star_columns is cols
    assert not hasattr(fr.__dict__["_stars"], "colnames")
    first = fr.stars
    assert isinstance(first, Table) and fr.stars is first  # made once, then kept
    np.testing.assert_array_equal(first["x_px"], cols["x_px"])
    first["x_px"][0] = -1.0
    assert cols["x_px"][0] != -1.0  # a copy: the caller's arrays are untouched
    # After the Table exists, star_columns reads its columns; replace keeps them.
    np.testing.assert_array_equal(fr.star_columns["x_px"], first["x_px"])
    assert fr.replace(units="electron").stars is first


def test_shared_table_is_the_public_constructors_table():
    """The no-copy fast path and astropy's public constructor give the same Table."""
    cols = _truth(7)
    fast = table_of_columns({k: v.copy() for k, v in cols.items()}, copy=False)
    public = Table({k: v.copy() for k, v in cols.items()}, copy=False)
    assert type(fast) is Table
    for t in (fast, public):
        assert t.colnames == list(cols) and len(t) == 7
        assert [t[k].dtype for k in cols] == [v.dtype for v in cols.values()]
        for name in cols:
            np.testing.assert_array_equal(t[name], cols[name])
        # The Table behaves as a Table: row selection, sorting and a new column.
        sub = t[t["mag"] > 4]
        np.testing.assert_array_equal(sub["hip"], cols["hip"][cols["mag"] > 4])
        t.sort("x_px")
        assert np.all(np.diff(t["x_px"]) >= 0)
        t["snr"] = np.ones(7)
        assert t.colnames[-1] == "snr"


def test_shared_columns_carry_the_view_casts_state():
    """The columns made without astropy's view-cast hook have the state a view cast
    named through the property gives (the same attributes, values and data)."""
    from astropy.table import Column

    from startrack.columns import _view_column_state

    cols = _truth(6)
    cols["name"] = np.array(list("abcdef"))
    if _view_column_state(Column) is None:
        pytest.skip("this astropy's view casts set other attributes: the view casts serve")
    fast = table_of_columns({k: v.copy() for k, v in cols.items()}, copy=False)
    for name, v in cols.items():
        ref = v.copy().view(Column)
        ref.name = name
        col = fast[name]
        assert type(col) is Column and col.dtype == v.dtype and col.flags.writeable
        state = {k: x for k, x in col.__dict__.items() if k != "_parent_table"}
        assert state == {k: x for k, x in ref.__dict__.items() if k != "_parent_table"}
        assert col.parent_table is fast and col.info.name == name
        np.testing.assert_array_equal(col, v)
    assert fast.pformat() == Table({k: v.copy() for k, v in cols.items()}).pformat()
