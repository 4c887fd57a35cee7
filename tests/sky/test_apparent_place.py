"""Apparent star directions against astropy/ERFA and against closed-form physics."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.errors import ConfigError
from startrack.sky.apparent_place import (
    C_KM_S,
    SCHWARZSCHILD_RADIUS_SUN_AU,
    ObserverState,
    aberrate,
    aberration,
    apparent_place,
    catalog_place,
    deflect,
    light_deflection,
    parallax_shift,
)
from startrack.sky.ephemeris import observer_state

MAS = np.pi / 180 / 3600 / 1000
EPOCHS = ("2026-03-21T00:00:00", "2027-09-01T12:00:00", "2030-06-01T00:00:00")
# A 7.5 km/s low orbit: 6778 km radius (400 km altitude), velocity perpendicular.
ORBIT_POSITION_KM = np.array([6778.0, 0.0, 0.0])
ORBIT_VELOCITY_KM_S = 7.5 * np.array([0.0, 0.6, 0.8])


def _angle(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def _random_stars(n, rng):
    ra = rng.uniform(0, 2 * np.pi, n)
    dec = np.arcsin(rng.uniform(-1, 1, n))
    plx = 10 ** rng.uniform(0, np.log10(770), n)  # 1 mas to Proxima's 768 mas
    u = np.stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)], -1)
    return ra, dec, plx, u


@pytest.mark.filterwarnings("ignore::erfa.ErfaWarning", "ignore::UserWarning")
@pytest.mark.parametrize("epoch", EPOCHS)
@pytest.mark.parametrize("orbiting", [False, True], ids=["geocentre", "orbit-7.5km/s"])
def test_apparent_place_matches_astropy_gcrs_within_1_mas(epoch, orbiting):
    """Issue 13 must-show: 100 random stars (distance from parallax) at 3 epochs.

    astropy applies parallax (ICRS position minus the observer's barycentric
    position), the Sun's deflection and aberration for ``obsgeoloc`` /
    ``obsgeovel`` with its own built-in Earth ephemeris (ERFA epv00, not our
    DE421), so the comparison checks geometry, velocities and units end to end.
    """
    import astropy.units as u
    from astropy.coordinates import GCRS, CartesianRepresentation, Distance, SkyCoord
    from astropy.time import Time

    ra, dec, plx, vec = _random_stars(100, np.random.default_rng(13))
    t = Time(epoch, scale="utc")
    pos = ORBIT_POSITION_KM if orbiting else np.zeros(3)
    vel = ORBIT_VELOCITY_KM_S if orbiting else np.zeros(3)
    state = observer_state(t, gcrs_position_km=pos, gcrs_velocity_km_s=vel)
    ours = apparent_place(vec, observer=state, parallax_mas=plx)

    stars = SkyCoord(ra=ra * u.rad, dec=dec * u.rad, distance=Distance(parallax=plx * u.mas))
    frame = GCRS(
        obstime=t,
        obsgeoloc=CartesianRepresentation(pos * u.km),
        obsgeovel=CartesianRepresentation(vel * u.km / u.s),
    )
    ref = stars.transform_to(frame).cartesian.xyz.value.T
    err_mas = _angle(ours, ref) / MAS
    assert err_mas.max() < 1.0, f"max {err_mas.max():.4f} mas"  # the requirement
    # What the physics allows: the two Earth ephemerides (DE421, ERFA epv00:
    # 1.4 mm/s, 5 km apart) move stars by < 0.01 mas, so 0.05 mas catches even
    # the second-order aberration term (beta^2 / 4 = 0.55 mas).
    assert err_mas.max() < 0.05
    # The effect is really there: shifts of 10-25 arcsec, not zero.
    shift_arcsec = _angle(ours, vec) / MAS / 1000
    assert 15.0 < shift_arcsec.max() < 26.0


def test_aberration_matches_relativistic_closed_form():
    """cos theta' = (cos theta + b) / (1 + b cos theta), theta from the apex."""
    v = np.array([29.0, -8.0, 4.0])
    b = np.linalg.norm(v) / C_KM_S
    apex = v / np.linalg.norm(v)
    theta = np.radians(np.linspace(0.5, 179.5, 50))
    perp = np.cross(apex, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    p = np.cos(theta)[:, None] * apex + np.sin(theta)[:, None] * perp
    # Sun infinitely far: the ERFA time-dilation term vanishes.
    out = aberration(p, v, sun_distance_au=1e30)
    expected = np.arccos((np.cos(theta) + b) / (1 + b * np.cos(theta)))
    assert np.allclose(_angle(out, apex), expected, atol=1e-13)
    # Toward the apex, in the plane of apex and star.
    assert np.allclose(np.sum(np.cross(p, out) * np.cross(p, apex), -1) > 0, True)


@pytest.mark.parametrize("path", ["aberrate", "aberration", "apparent_place"])
def test_every_aberration_path_is_the_exact_lorentz_formula(path):
    """``tan(theta'/2) = sqrt((1 - b) / (1 + b)) tan(theta/2)``, theta from the apex.

    The exact special-relativistic aberration (the Sun's time-dilation term
    switched off by a far Sun), for a fast 37.5 km/s observer: its
    second-order term ``b^2 sin(2 theta) / 4`` reaches 3.9e-9 rad, so the
    5e-15 rad tolerance (a few roundings of unit vectors) holds only for the
    full closed form.  ``aberrate`` is the one compiled implementation the
    stars' and bodies' kernels call; ``aberration`` and ``apparent_place``
    (no parallax, no deflection) must be it too.
    """
    v = np.array([-4.0, -33.5, -16.4])  # Earth's 30 km/s plus a low orbit's 7.5, aligned
    b = np.linalg.norm(v) / C_KM_S
    apex = v / np.linalg.norm(v)
    theta = np.radians(np.concatenate([[1e-3, 0.5], np.linspace(1.0, 179.0, 61), [179.5]]))
    perp = np.cross(apex, [0.3, -0.2, 0.9])
    perp /= np.linalg.norm(perp)
    p = np.cos(theta)[:, None] * apex + np.sin(theta)[:, None] * perp
    if path == "aberrate":
        out = np.array([aberrate(*pk, *(v / C_KM_S), 0.0) for pk in p])
    elif path == "aberration":
        out = aberration(p, v, sun_distance_au=1e30)
    else:
        far_sun = ObserverState(
            position_bcrs_au=[0.0, 0.0, 0.0],
            velocity_bcrs_km_s=v,
            heliocentric_position_au=[1e30, 0.0, 0.0],
        )
        out = apparent_place(p, observer=far_sun, deflection=False)
    expected = 2.0 * np.arctan(np.sqrt((1.0 - b) / (1.0 + b)) * np.tan(theta / 2.0))
    assert np.max(np.abs(_angle(out, apex) - expected)) < 5e-15
    # Each star moves toward the apex, in the plane of apex and star.
    assert np.allclose(out @ np.cross(apex, perp), 0.0, atol=1e-15)
    assert np.all(_angle(out, apex) < theta)


def test_light_deflection_matches_cot_half_elongation():
    """Deflection of starlight = (2GM/c^2 r) cot(psi/2): 1.75 arcsec at the limb, 4 mas at 90."""
    em = 0.983
    e = np.array([1.0, 0.0, 0.0])  # Sun -> observer
    psi = np.radians([0.2666, 1.0, 10.0, 45.0, 90.0, 150.0])  # elongation from the Sun
    p = np.stack([-np.cos(psi), np.sin(psi), np.zeros_like(psi)], -1)
    out = light_deflection(p, p, e, em)
    expected = SCHWARZSCHILD_RADIUS_SUN_AU / em / np.tan(psi / 2)
    assert np.allclose(_angle(out, p), expected, rtol=1e-3)
    assert _angle(out, p)[0] / MAS / 1000 == pytest.approx(1.75 / 0.983, rel=0.01)
    # Away from the Sun: elongation grows.
    assert np.all(_angle(out, -e) > psi)


@pytest.mark.parametrize("path", ["deflect", "light_deflection", "apparent_place"])
def test_every_deflection_path_is_the_closed_form(path):
    """A star at elongation psi from the Sun turns away from it by ``atan(R_s / e_m cot(psi/2))``.

    With ``q = p`` the displacement ``w (e - p (p.e))`` is perpendicular to
    ``p`` and of length ``R_s / e_m sin(psi) / (1 - cos psi)``, so the angle
    is exact (no series): 1e-15 rad holds only for the right formula (the
    deflection is 1.8e-11 rad to 8.5e-6 rad here; a 1e-6 relative error
    fails).  ``deflect`` is the one compiled implementation the stars' and
    bodies' kernels call.
    """
    em = 0.983
    e = np.array([0.6, -0.7, 0.3])
    e /= np.linalg.norm(e)
    other = np.cross(e, [0.0, 0.0, 1.0])
    other /= np.linalg.norm(other)
    psi = np.radians([0.27, 0.5, 1.0, 10.0, 45.0, 90.0, 150.0, 179.9])
    p = -np.cos(psi)[:, None] * e + np.sin(psi)[:, None] * other
    if path == "deflect":
        srs_em = SCHWARZSCHILD_RADIUS_SUN_AU / em
        out = np.array([deflect(*pk, *pk, *e, srs_em) for pk in p])
    elif path == "light_deflection":
        out = light_deflection(p, p, e, em)
    else:
        at_rest = ObserverState(
            position_bcrs_au=em * e,
            velocity_bcrs_km_s=[0.0, 0.0, 0.0],
            heliocentric_position_au=em * e,
        )
        out = apparent_place(p, observer=at_rest)
    expected = np.arctan(SCHWARZSCHILD_RADIUS_SUN_AU / em / np.tan(psi / 2))
    assert np.max(np.abs(_angle(out, p) - expected)) < 1e-15
    assert np.all(_angle(out, -e) > psi)  # away from the Sun


def test_parallax_shift_is_one_arcsec_at_one_parsec():
    star = np.array([[0.0, 0.0, 1.0]])
    shifted = parallax_shift(star, [1000.0], [1.0, 0.0, 0.0])  # 1 au along x
    assert _angle(shifted, star)[0] / MAS == pytest.approx(1000.0, rel=1e-6)
    assert shifted[0, 0] < 0  # away from the observer's offset
    # No parallax (NaN, <= 0): unchanged.
    same = parallax_shift(np.tile(star, (2, 1)), [np.nan, -3.0], [1.0, 0.0, 0.0])
    assert np.allclose(same, star)


def _state():
    return ObserverState(
        position_bcrs_au=[-0.98, 0.17, 0.07],
        velocity_bcrs_km_s=[-4.0, -27.5, -11.9],
        heliocentric_position_au=[-0.985, 0.168, 0.073],
    )


def test_inverse_recovers_catalog_directions_including_near_the_sun():
    rng = np.random.default_rng(5)
    _, _, plx, vec = _random_stars(2000, rng)
    state = _state()
    sun = -state.heliocentric_position_au / np.linalg.norm(state.heliocentric_position_au)
    near = sun + 0.01 * rng.normal(size=(50, 3))  # within ~1 deg of the Sun
    vec = np.vstack([vec, near / np.linalg.norm(near, axis=1, keepdims=True)])
    plx = np.concatenate([plx, np.full(50, 5.0)])
    app = apparent_place(vec, observer=state, parallax_mas=plx)
    back = catalog_place(app, observer=state, parallax_mas=plx)
    assert _angle(back, vec).max() < 1e-12


def test_times_broadcast_like_one_call_per_time():
    import astropy.units as u
    from astropy.time import Time

    times = Time("2027-01-01T00:00:00", scale="utc") + np.array([0.0, 91.0, 182.0, 273.0]) * u.day
    states = observer_state(times)
    _, _, plx, vec = _random_stars(30, np.random.default_rng(2))
    together = apparent_place(vec, observer=states[:, None], parallax_mas=plx)
    assert together.shape == (4, 30, 3)
    for i in range(4):
        alone = apparent_place(vec, observer=states[i], parallax_mas=plx)
        assert np.allclose(together[i], alone, atol=1e-15)


def test_earth_velocity_sets_the_aberration_size():
    """Geocentric: the largest shift over the sky is |v_earth|/c (20.1-20.7 arcsec)."""
    state = observer_state("2026-06-01T00:00:00")
    speed = np.linalg.norm(state.velocity_bcrs_km_s)
    assert 29.2 < speed < 30.4  # Earth's orbital speed, km/s
    _, _, _, vec = _random_stars(20000, np.random.default_rng(3))
    shift = _angle(apparent_place(vec, observer=state, deflection=False), vec)
    assert shift.max() == pytest.approx(speed / C_KM_S, rel=2e-3)
    assert np.linalg.norm(state.position_bcrs_au) == pytest.approx(1.0, abs=0.03)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"u_catalog": np.ones((4, 2))}, "shape"),
        ({"u_catalog": [[np.nan, 0, 1]]}, "finite"),
        ({"u_catalog": np.ones((4, 3)), "parallax_mas": np.ones(3)}, "parallax_mas"),
    ],
)
def test_bad_input_is_a_clear_error(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        apparent_place(observer=_state(), **kwargs)


def test_observer_faster_than_light_is_refused():
    with pytest.raises(ConfigError, match="< c"):
        ObserverState(
            position_bcrs_au=[1, 0, 0],
            velocity_bcrs_km_s=[C_KM_S, 0, 0],
            heliocentric_position_au=[1, 0, 0],
        )
