"""Frame timestamps and epochs straight from ERFA (issue 13's per-frame cost)."""

from __future__ import annotations

import warnings

import pytest
from astropy.time import Time

from startrack.sky import Observer
from startrack.sky.timescale import julian_year, utc_isot


@pytest.mark.parametrize(
    ("text", "precision", "expected"),
    [
        ("2027-03-21T00:00:00", 3, "2027-03-21T00:00:00.000"),
        ("2027-07-04T12:34:56.7896", 3, "2027-07-04T12:34:56.790"),  # rounded, not cut
        ("2027-12-31T23:59:59.9996", 3, "2028-01-01T00:00:00.000"),  # rounds into a new year
        ("2016-12-31T23:59:60.25", 2, "2016-12-31T23:59:60.25"),  # the 2016 leap second
        ("2026-01-02T03:04:05.123456", 6, "2026-01-02T03:04:05.123456"),
        ("2026-01-02T03:04:05.6", 0, "2026-01-02T03:04:06"),
    ],
)
def test_utc_isot_writes_the_calendar_date_and_time(text, precision, expected):
    t = Time(text, scale="utc", precision=precision)
    assert utc_isot(t) == expected


def test_utc_isot_converts_other_scales_to_utc():
    # TT - UTC = 69.184 s since 2017 (32 s + 37 leap seconds).
    t = Time("2027-03-21T00:01:09.184", scale="tt")
    assert utc_isot(t) == "2027-03-21T00:00:00.000"


def test_julian_year_is_the_julian_epoch():
    # J2000.0 is JD 2451545.0 and a Julian year is 365.25 days.
    assert julian_year(Time(2451545.0, format="jd", scale="tt")) == 2000.0
    assert julian_year(Time(2451545.0 + 365.25 * 27.5, format="jd", scale="tt")) == 2027.5


def test_observer_timestamp_past_the_leap_second_table_is_silent():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        observer = Observer(time="2031-05-06T07:08:09.5")
        assert observer.iso_utc == "2031-05-06T07:08:09.500Z"
        # 11447.797 days after J2000.0 (2000-01-01T12:00), in Julian years of 365.25 days.
        assert observer.epoch_jyear == pytest.approx(2000.0 + 11447.797332 / 365.25, abs=1e-8)
