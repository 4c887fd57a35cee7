"""The shared option checks of :mod:`startrack.checks` (choices and lookup tables)."""

from __future__ import annotations

import pytest

from startrack.checks import check_choice, check_table
from startrack.errors import ConfigError, FrameFormatError


def test_check_choice_returns_an_allowed_value_and_names_the_choices_otherwise():
    assert check_choice("tracking", "on", ("auto", "on", "off")) == "on"
    with pytest.raises(ConfigError) as err:
        check_choice("tracking", "yes", ("auto", "on", "off"))
    assert str(err.value) == "unknown tracking 'yes'; allowed: auto, on, off"
    # Integer choices print plainly; the caller's error class is raised.
    with pytest.raises(FrameFormatError, match=r"^unknown protocol_version 3; allowed: 1, 2$"):
        check_choice("protocol_version", 3, (1, 2), error=FrameFormatError)


def test_check_table_floats_both_columns_and_refuses_each_kind_of_bad_table():
    xs, ys = check_table("x_nm", [300, 400], "y", ["0.1", 0.2], x_low=0.0, strict=True)
    assert xs == (300.0, 400.0) and ys == (0.1, 0.2)
    assert all(type(v) is float for v in xs + ys)
    bad = [
        ((1.0,), (1.0,), {}, "x and y must be two tables of the same length >= 2"),
        ((1.0, 2.0), (1.0,), {}, "x and y must be two tables of the same length >= 2"),
        ((2.0, 2.0), (1.0, 1.0), {}, "x must increase and be >= 0, got (2.0, 2.0)"),
        ((0.0, 1.0), (1.0, 1.0), {"strict": True}, "x must increase and be > 0, got (0.0, 1.0)"),
        ((-1.0, 1.0), (1.0, 1.0), {}, "x must increase and be >= 0, got (-1.0, 1.0)"),
        (
            (0.0, 190.0),
            (1.0, 1.0),
            {"x_high": 180.0, "unit": " deg"},
            "x must increase within [0, 180] deg, got (0.0, 190.0)",
        ),
    ]
    for x, y, options, message in bad:
        with pytest.raises(ConfigError) as err:
            check_table("x", x, "y", y, x_low=0.0, **options)
        assert str(err.value) == message
    # The end points themselves are allowed unless strict.
    assert check_table("x", (0.0, 180.0), "y", (1, 1), x_low=0.0, x_high=180.0)[0] == (0.0, 180.0)
