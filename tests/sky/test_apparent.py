"""Observer and apparent directions: today's contract (catalog directions without a time)."""

from __future__ import annotations

import astropy.units as u
import numpy as np
import pytest
from astropy.time import Time
from scipy.spatial.transform import Rotation

from startrack.attitude import from_radec_roll, random_attitudes
from startrack.camera import Camera
from startrack.catalog import Catalog
from startrack.errors import ConfigError
from startrack.sky import Observer, apparent_directions, project_stars


@pytest.fixture(scope="module")
def bright() -> Catalog:
    return Catalog.load(mag_limit=5.0)


def test_without_a_time_the_apparent_directions_are_the_catalog_directions(bright):
    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(50, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    for observer in (None, Observer()):
        np.testing.assert_allclose(apparent_directions(dirs, observer=observer), dirs, atol=1e-15)
    got = project_stars(bright, Camera.seed_default(), from_radec_roll(80.0, 20.0, 0.0))
    assert len(got) > 5
    np.testing.assert_allclose(got.u_app, got.u_icrs, atol=1e-15)


def test_a_time_applies_the_apparent_place_rather_than_being_ignored(bright):
    """Aberration is up to 26 arcsec: with a time the directions must move."""
    observer = Observer(time="2027-03-21T00:00:00", gcrs_velocity_km_s=[0.0, 7.5, 0.0])
    assert observer.has_time and observer.time.isscalar
    # JD 2461485.5 is 2027-03-21 0h; Julian years from J2000.0 = JD 2451545.0.
    assert observer.epoch_jyear == pytest.approx(
        2000.0 + (2461485.5 - 2451545.0) / 365.25, abs=1e-5
    )
    moved = apparent_directions(np.eye(3), observer=observer)
    shift_arcsec = np.degrees(np.arccos(np.clip(np.sum(moved * np.eye(3), 1), -1, 1))) * 3600
    # |v| ~ 30 km/s +- 7.5: v/c sin(angle) of 5-27 arcsec for these three axes.
    assert np.all(shift_arcsec > 1.0) and np.all(shift_arcsec < 27.0)
    # |v| <= 29.8 + 7.5 km/s: at most asin(v/c) = 25.6 arcsec; some axis is far from the apex.
    assert shift_arcsec.max() < 25.7 and shift_arcsec.max() > 10.0
    got = project_stars(bright, Camera.seed_default(), Rotation.identity(), observer=observer)
    assert len(got) > 3
    assert np.all(np.sum(got.u_app * got.u_icrs, axis=1) < np.cos(np.radians(1.0 / 3600)))


def test_observer_validation():
    with pytest.raises(ConfigError, match="needs a time"):
        Observer(gcrs_velocity_km_s=[0.0, 7.5, 0.0])
    with pytest.raises(ConfigError, match=r"shape \(3,\) or \(n_frames, 3\)"):
        Observer(time="2027-01-01", gcrs_position_km=[7000.0, 0.0])
    with pytest.raises(ConfigError, match="finite"):
        Observer(time="2027-01-01", gcrs_position_km=[np.nan, 0.0, 0.0])
    with pytest.raises(ConfigError, match="ISO date"):
        Observer(time="tomorrow-ish")
    times = Time("2027-01-01") + np.arange(4) * 60.0 * u.s
    with pytest.raises(ConfigError, match="different frame counts"):
        Observer(time=times, gcrs_velocity_km_s=np.zeros((3, 3)))
    per_frame = Observer(time=times, gcrs_position_km=np.full((4, 3), 7000.0))
    assert per_frame.n_frames == 4
    assert Observer().n_frames is None and not Observer().has_time
    with pytest.raises(ConfigError, match="observer holds 4 frames"):
        project_stars(
            Catalog.load(mag_limit=3.0),
            Camera.seed_default(),
            random_attitudes(5, rng=1),
            observer=per_frame,
        )


def test_row_arguments_must_match_the_directions():
    with pytest.raises(ConfigError, match="one value per direction"):
        apparent_directions(np.eye(3), parallax_mas=[1.0, 2.0])
    with pytest.raises(ConfigError, match="one value per direction"):
        apparent_directions(np.eye(3), frame=[0, 1])
