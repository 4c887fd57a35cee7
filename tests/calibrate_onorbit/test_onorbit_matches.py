"""The matches container: validation, tables, ECSV round trip, identify adapter."""

from __future__ import annotations

import numpy as np
import pytest
from astropy.table import Table

from startrack.calibrate.onorbit import MATCH_COLUMNS, Matches, simulate_matches
from startrack.errors import CalibrationError


@pytest.fixture(scope="module")
def small_matches():
    return simulate_matches(5, rng=1).matches


def test_ecsv_round_trip(tmp_path, small_matches):
    path = tmp_path / "m.ecsv"
    small_matches.write(path)
    back = Matches.read(path)
    assert list(Table.read(path).colnames) == list(MATCH_COLUMNS)
    np.testing.assert_array_equal(back.frame, small_matches.frame)
    np.testing.assert_allclose(back.x_px, small_matches.x_px, rtol=0, atol=0)
    np.testing.assert_allclose(back.u_icrs, small_matches.u_icrs, atol=1e-15)
    assert not list(tmp_path.glob("*.tmp*"))


def test_from_table_sorts_and_defaults():
    t = {
        "frame": [2, 1, 2],
        "x_px": [1.0, 2.0, 3.0],
        "y_px": [4.0, 5.0, 6.0],
        "ux_icrs": [1.0, 0.0, 0.0],
        "uy_icrs": [0.0, 1.0, 0.0],
        "uz_icrs": [0.0, 0.0, 1.0],
    }
    m = Matches.from_table(t)
    assert list(m.frame) == [1, 2, 2]
    assert list(m.x_px) == [2.0, 1.0, 3.0]
    assert np.all(m.hip == -1)
    assert np.all(m.sigma_px == 0.1)
    assert m.n_frames == 2


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"sigma_px": [0.1, -1.0]}, "sigma_px"),
        ({"x_px": [np.nan, 1.0]}, "finite"),
        ({"ux_icrs": [2.0, 0.0]}, "unit vectors"),
    ],
)
def test_bad_input_is_one_clear_error(change, message):
    t = {
        "frame": [0, 0],
        "x_px": [1.0, 2.0],
        "y_px": [1.0, 2.0],
        "sigma_px": [0.1, 0.1],
        "ux_icrs": [1.0, 0.0],
        "uy_icrs": [0.0, 1.0],
        "uz_icrs": [0.0, 0.0],
    }
    t.update(change)
    with pytest.raises(CalibrationError, match=message):
        Matches.from_table(t)


def test_missing_column_and_missing_file(tmp_path):
    with pytest.raises(CalibrationError, match="lacks column"):
        Matches.from_table({"frame": [0], "x_px": [1.0]})
    with pytest.raises(CalibrationError, match="not found"):
        Matches.read(tmp_path / "nope.ecsv")


def test_from_identifications_uses_pairs(small_matches):
    class FakeIdent:
        def __init__(self, table):
            self.pairs = table

    t = small_matches.to_table()
    idents = [FakeIdent(t[t["frame"] == f]) for f in small_matches.frame_ids]
    idents.append(FakeIdent(t[:0]))  # a failed frame: skipped
    m = Matches.from_identifications(idents)
    assert len(m) == len(small_matches)
    assert m.n_frames == small_matches.n_frames
