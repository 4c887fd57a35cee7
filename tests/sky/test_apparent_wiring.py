"""The apparent place wired into the projector: pixels against astropy's GCRS directions.

``tests/sky/test_apparent_place.py`` checks the physics itself against
astropy; here the same kind of reference (astropy's ``SkyCoord`` ICRS ->
``GCRS(obstime, obsgeoloc, obsgeovel)``, with its own ERFA ``epv00`` Earth,
not our DE421) checks what every simulator and the renderer get from
:func:`startrack.sky.project_stars`: the projected pixel of a star is the
pinhole projection (the conventions' formula, written out here) of astropy's
apparent direction.
"""

from __future__ import annotations

import math

import astropy.units as u
import numpy as np
import pytest
from astropy.coordinates import GCRS, CartesianRepresentation, Distance, SkyCoord
from astropy.time import Time

from startrack.attitude import from_radec_roll
from startrack.camera import Camera
from startrack.catalog import Catalog
from startrack.errors import ConfigError
from startrack.frames.sidecar import OBSERVER_KEYS
from startrack.sky import Observer, apparent_directions, project_stars, star_directions

MAS = math.pi / 180 / 3600 / 1000
EPOCHS = ("2026-03-21T00:00:00", "2027-09-01T12:00:00", "2030-06-01T00:00:00")
ORBIT_POSITION_KM = np.array([6778.0, 0.0, 0.0])
ORBIT_VELOCITY_KM_S = 7.5 * np.array([0.0, 0.6, 0.8])  # a 400 km circular orbit's speed
CAMERA = Camera.seed_default()  # pinhole (no distortion), principal point (75, 45) um
PX_SCALE_MAS = CAMERA.pitch_mm / CAMERA.f_mm / MAS  # 71.4 arcsec per pixel


def _astropy_gcrs(ra_rad, dec_rad, plx_mas, time, pos_km, vel_km_s):
    stars = SkyCoord(
        ra=ra_rad * u.rad, dec=dec_rad * u.rad, distance=Distance(parallax=plx_mas * u.mas)
    )
    frame = GCRS(
        obstime=time,
        obsgeoloc=CartesianRepresentation(np.asarray(pos_km, float) * u.km),
        obsgeovel=CartesianRepresentation(np.asarray(vel_km_s, float) * u.km / u.s),
    )
    xyz = stars.transform_to(frame).cartesian.xyz.value.T
    return xyz / np.linalg.norm(xyz, axis=1, keepdims=True)


def _pinhole_px(r, s_icrs):
    """docs/conventions.md: s = R u, x = x0 - f s_x / s_z, pixels from the detector centre."""
    s = s_icrs @ r.T
    x_mm = CAMERA.x0_mm - CAMERA.f_mm * s[:, 0] / s[:, 2]
    y_mm = CAMERA.y0_mm - CAMERA.f_mm * s[:, 1] / s[:, 2]
    return (
        x_mm / CAMERA.pitch_mm + (CAMERA.width_px - 1) / 2,
        y_mm / CAMERA.pitch_mm + (CAMERA.height_px - 1) / 2,
    )


def _stars_in_field(n, ra0_deg, dec0_deg, rng):
    """``n`` stars within 8 deg of a boresight, with parallaxes 1-770 mas (no proper motion)."""
    ra = np.radians(ra0_deg) + np.radians(rng.uniform(-8, 8, n)) / math.cos(math.radians(dec0_deg))
    dec = np.radians(dec0_deg + rng.uniform(-8, 8, n))
    plx = 10 ** rng.uniform(0, np.log10(770), n)
    cat = Catalog.from_arrays(
        hip=np.arange(1, n + 1), ra_rad=ra, dec_rad=dec, mag=np.full(n, 3.0), parallax_mas=plx
    )
    return cat, ra, dec, plx


def _angle_mas(a, b):
    return 2 * np.arctan2(np.linalg.norm(a - b, axis=1), np.linalg.norm(a + b, axis=1)) / MAS


@pytest.mark.filterwarnings("ignore::erfa.ErfaWarning", "ignore::UserWarning")
@pytest.mark.parametrize("epoch", EPOCHS)
@pytest.mark.parametrize("orbiting", [False, True], ids=["geocentre", "orbit-7.5km/s"])
def test_projected_pixels_are_the_pinhole_of_astropys_apparent_directions(epoch, orbiting):
    """Issue 13 must-show, through the projector: 100 random stars, 3 epochs, +- 7.5 km/s."""
    rng = np.random.default_rng(2 * EPOCHS.index(epoch) + orbiting)
    ra0, dec0, roll0 = rng.uniform(0, 360), rng.uniform(-60, 60), rng.uniform(0, 360)
    cat, ra, dec, plx = _stars_in_field(100, ra0, dec0, rng)
    pos = ORBIT_POSITION_KM if orbiting else np.zeros(3)
    vel = ORBIT_VELOCITY_KM_S if orbiting else np.zeros(3)
    t = Time(epoch, scale="utc")
    observer = Observer(time=t, gcrs_position_km=pos if orbiting else None, gcrs_velocity_km_s=vel)
    att = from_radec_roll(ra0, dec0, roll0)
    got = project_stars(cat, CAMERA, att, observer=observer, margin_px=2000.0)
    assert len(got) == 100  # every star lands in the grown detector
    ref = _astropy_gcrs(ra[got.index], dec[got.index], plx[got.index], t, pos, vel)
    # The apparent directions, and the pixels they project to, within 1 mas.
    assert _angle_mas(got.u_app, ref).max() < 1.0
    x_ref, y_ref = _pinhole_px(att.as_matrix(), ref)
    err_mas = np.hypot(got.x_px - x_ref, got.y_px - y_ref) * PX_SCALE_MAS
    assert err_mas.max() < 1.0, f"max {err_mas.max():.4f} mas"
    # u_icrs stays the catalog direction; the shift is the apparent place's (v/c sin, up
    # to 26 arcsec), well above the 1 mas tolerance.
    shift_arcsec = _angle_mas(got.u_app, got.u_icrs) / 1000
    assert 5.0 < shift_arcsec.max() < 27.0
    np.testing.assert_allclose(got.s_cam, got.u_app @ att.as_matrix().T, atol=1e-15)


@pytest.mark.filterwarnings("ignore::erfa.ErfaWarning", "ignore::UserWarning")
def test_one_state_per_frame_in_one_vectorised_call():
    """Five frames three months apart, each with its own velocity: row by row against astropy."""
    rng = np.random.default_rng(8)
    times = Time("2027-01-01T00:00:00", scale="utc") + np.arange(5) * 91.3 * u.day
    vel = rng.normal(0.0, 4.3, (5, 3))
    pos = rng.normal(0.0, 4000.0, (5, 3))
    observer = Observer(time=times, gcrs_position_km=pos, gcrs_velocity_km_s=vel)
    cat, ra, dec, plx = _stars_in_field(60, 40.0, 10.0, rng)
    atts = from_radec_roll(np.full(5, 40.0), np.full(5, 10.0), np.arange(5) * 30.0)
    got = project_stars(cat, CAMERA, atts, observer=observer, margin_px=2000.0)
    assert np.bincount(got.frame).tolist() == [60] * 5
    state = observer.state
    assert state is observer.state  # the barycentric state is computed once per observer
    assert state.velocity_bcrs_km_s.shape == (5, 3)
    for k in range(5):
        rows = got.frame == k
        i = got.index[rows]
        ref = _astropy_gcrs(ra[i], dec[i], plx[i], times[k], pos[k], vel[k])
        assert _angle_mas(got.u_app[rows], ref).max() < 1.0
        # the same as projecting that frame alone with its own observer
        alone = project_stars(cat, CAMERA, atts[k], observer=observer.frame(k), margin_px=2000.0)
        np.testing.assert_allclose(alone.x_px, got.x_px[rows], atol=1e-9)
    # The velocity changes direction through the year: frames differ by up to 2 v/c.
    shifts = [_angle_mas(got.u_app[got.frame == k], got.u_icrs[got.frame == k]) for k in range(5)]
    assert max(s.max() for s in shifts) > 15_000 and min(s.min() for s in shifts) < 15_000


def test_one_time_with_per_frame_velocities_repeats_the_time():
    observer = Observer(time="2027-03-21T00:00:00", gcrs_velocity_km_s=[[0, 7.5, 0], [0, -7.5, 0]])
    assert observer.n_frames == 2
    v = observer.state.velocity_bcrs_km_s
    np.testing.assert_allclose(v[0] - v[1], [0.0, 15.0, 0.0], atol=1e-12)
    with pytest.raises(ConfigError, match="give frame="):
        apparent_directions(np.eye(3), observer=observer)
    with pytest.raises(ConfigError, match=r"within 0\.\.1"):
        apparent_directions(np.eye(3), observer=observer, frame=[0, 1, 2])


def test_star_directions_are_the_projectors():
    cat = Catalog.load(mag_limit=5.0)
    observer = Observer(time="2027-03-21T06:00:00", gcrs_velocity_km_s=[1.0, -7.0, 2.0])
    got = project_stars(cat, CAMERA, from_radec_roll(200.0, -30.0, 10.0), observer=observer)
    u_icrs, u_app = star_directions(cat, got.hip, observer=observer)
    np.testing.assert_allclose(u_icrs, got.u_icrs, atol=1e-15)
    np.testing.assert_allclose(u_app, got.u_app, atol=1e-15)
    with pytest.raises(Exception, match="HIP 999999999 is not in the catalog"):
        star_directions(cat, [999_999_999], observer=observer)


def test_sidecar_record_round_trip_and_a_timestamp_alone_is_no_observer():
    observer = Observer(
        time="2027-03-21T00:00:00",
        gcrs_position_km=ORBIT_POSITION_KM,
        gcrs_velocity_km_s=ORBIT_VELOCITY_KM_S,
    )
    record = observer.sidecar_record()
    assert set(record) == set(OBSERVER_KEYS) and record["aberration"] is True
    earth_v = np.asarray(record["observer_bcrs_velocity_km_s"]) - ORBIT_VELOCITY_KM_S
    assert 29.0 < np.linalg.norm(earth_v) < 30.6  # Earth's orbital speed, perihelion-aphelion
    back = Observer.from_sidecar({**record, "timestamp": observer.iso_utc})
    assert abs((back.time - observer.time).to_value(u.s)) < 1e-6
    np.testing.assert_array_equal(back.gcrs_velocity_km_s, ORBIT_VELOCITY_KM_S)
    np.testing.assert_allclose(back.state.velocity_bcrs_km_s, observer.state.velocity_bcrs_km_s)
    none = Observer().sidecar_record()
    assert none["aberration"] is False and none["observer_bcrs_velocity_km_s"] is None
    # A frame's timestamp alone never switches aberration on.
    assert not Observer.from_sidecar({"timestamp": "2027-03-21T00:00:00Z"}).has_time
    assert not Observer.from_sidecar({"timestamp": "2027-03-21T00:00:00Z", **none}).has_time
    with pytest.raises(ConfigError, match="no timestamp"):
        Observer.from_sidecar({"aberration": True})


def test_stacked_observers_are_one_state_per_frame():
    a = Observer(time="2027-03-21T00:00:00", gcrs_velocity_km_s=[0.0, 7.5, 0.0])
    b = Observer(time="2027-03-21T00:10:00")
    both = Observer.stack([a, b])
    assert both.n_frames == 2
    np.testing.assert_allclose(both.state.velocity_bcrs_km_s[0], a.state.velocity_bcrs_km_s)
    np.testing.assert_allclose(both.state.velocity_bcrs_km_s[1], b.state.velocity_bcrs_km_s)
    assert both.frame(1).iso_utc == "2027-03-21T00:10:00.000Z"
    with pytest.raises(ConfigError, match="with a time"):
        Observer.stack([a, Observer()])


def test_identification_fields_are_simulated_at_the_apparent_directions():
    from startrack.identify.simulate import FieldConfig, simulate_field

    cat = Catalog.load(mag_limit=5.5)
    att = from_radec_roll(150.0, 10.0, 0.0)
    observer = Observer(time="2027-03-21T00:00:00", gcrs_velocity_km_s=[0.0, 7.5, 0.0])
    config = FieldConfig(sigma_px=0.0, blend_px=0.0)
    seen = simulate_field(cat, CAMERA, att, config=config, observer=observer, rng=1)
    truth = project_stars(cat, CAMERA, att, observer=observer, mag_limit_mag=5.5)
    order = np.argsort(seen.hip)
    np.testing.assert_allclose(seen.x_px[order], truth.x_px[np.argsort(truth.hip)], atol=1e-9)
    plain = simulate_field(cat, CAMERA, att, config=config, rng=1)
    assert np.hypot(seen.x_px - plain.x_px, seen.y_px - plain.y_px).min() > 0.1  # ~20 arcsec
