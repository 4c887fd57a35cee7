"""Stray light and exclusion of rendered frames, against hand computations and astropy.

The Sun's direction and distance come from astropy (``get_sun``, which uses
ERFA's own Earth ephemeris, independent of the DE421 kernel the code reads);
PST values are interpolated in the test from the documented default table.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.catalog import vectors_to_radec
from startrack.identify import STATUSES, Identification
from startrack.render import Detector, Photometry, RenderConfig, Renderer
from startrack.render.environment import Environment
from startrack.sky import Observer
from startrack.sky.exclusion import EXCLUDED_STATUS, ExclusionAngles, excluded_by

DATE = "2027-03-21T00:00:00"
# The default PST table (docs/environment.md), for the hand computations.
PST_DEG = (10, 15, 20, 25, 30, 35, 40, 45, 60, 90, 120, 180)
PST = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 3e-9, 1e-9, 5e-10, 1e-10, 1e-12, 1e-12)


def _pst(deg):
    return 10 ** np.interp(deg, PST_DEG, np.log10(PST))


def _sun(time=DATE):
    import astropy.units as u
    from astropy.coordinates import get_sun
    from astropy.time import Time

    s = get_sun(Time(time, scale="utc"))
    xyz = s.cartesian.xyz.value
    return xyz / np.linalg.norm(xyz), float(s.distance.to_value(u.au))


def _boresight_at(direction, angle_deg, *, seed=0):
    """A unit vector at ``angle_deg`` from ``direction`` (random azimuth)."""
    rng = np.random.default_rng(seed)
    perp = np.cross(direction, rng.normal(size=3))
    perp /= np.linalg.norm(perp)
    a = math.radians(angle_deg)
    return math.cos(a) * direction + math.sin(a) * perp


def _radec(v):
    ra, dec = np.degrees(vectors_to_radec(v))
    return float(ra), float(dec)


def _ideal(exposure_s=1.0):
    return RenderConfig(
        exposure_s=exposure_s,
        detector=Detector.ideal().replace(sky_e_per_px_per_s=40.0),
        environment=Environment(bodies=False),
        mag_limit_mag=-30.0,  # no stars: the background alone
    )


def test_sun_stray_light_level_and_gradient_by_hand(seed_camera, synthetic):
    """Sun 50 deg off-axis: 40 e-/px/s of sky plus PST(50) F0 10^(-0.4 V_sun) A_px QE
    10^(-0.4 (m_inst - V)), with m_inst - V of the Sun's B-V = 0.65 from the independent
    blackbody integration; brighter on the side toward the Sun."""
    sun, d_au = _sun()
    bore = _boresight_at(sun, 50.0, seed=1)
    frame = Renderer(seed_camera, _ideal()).render(
        (*_radec(bore), 0.0), observer=Observer(time=DATE)
    )
    assert frame.meta["excluded"] == []
    img = np.asarray(frame.image, float)
    centre = float(np.median(img[500:524, 500:524]))
    v_sun = -26.74 + 5 * math.log10(d_au)
    qe = Photometry().qe_curve
    inst_minus_v = synthetic.delta_mag(0.65, qe, "hp") + synthetic.delta_mag(0.65, "hp", "v")
    expected = (
        40.0 + _pst(50.0) * 1.9e10 * 10 ** (-0.4 * (v_sun + inst_minus_v)) * (15e-6) ** 2 * 0.6
    )
    assert expected > 100.0  # the stray light dominates the 40 e-/px/s sky
    assert centre == pytest.approx(expected, rel=0.01)
    # Gradient: the edge nearer the Sun is brighter, by about what the PST changes there.
    x_sun, y_sun, _ = seed_camera.vector_to_pixel(frame.attitude.apply(sun)[None, :])
    toward = np.array([x_sun[0] - 511.5, y_sun[0] - 511.5])
    toward /= np.linalg.norm(toward)
    near = np.rint(511.5 + 400 * toward).astype(int)
    far = np.rint(511.5 - 400 * toward).astype(int)
    b_near = float(np.median(img[near[1] - 5 : near[1] + 6, near[0] - 5 : near[0] + 6]))
    b_far = float(np.median(img[far[1] - 5 : far[1] + 6, far[0] - 5 : far[0] + 6]))
    assert b_near > centre > b_far
    pix = seed_camera.pitch_mm / seed_camera.f_mm
    true_ratio = _pst(50.0 - math.degrees(400 * pix)) / _pst(50.0 + math.degrees(400 * pix))
    stray_ratio = (b_near - 40.0) / (b_far - 40.0)
    assert 0.5 * true_ratio < stray_ratio < 2.0 * true_ratio  # a linear model of a log curve


def test_the_sun_behind_the_sensor_and_the_switch(seed_camera):
    sun, _ = _sun()
    back = _boresight_at(-sun, 10.0, seed=2)  # the Sun 170 deg off-axis
    frame = Renderer(seed_camera, _ideal()).render(
        (*_radec(back), 0.0), observer=Observer(time=DATE)
    )
    added = float(np.median(np.asarray(frame.image))) - 40.0
    assert 0.0 < added < 1.0  # behind the aperture plane: 1e-12
    bore = _boresight_at(sun, 50.0, seed=1)
    off = _ideal().replace(environment=Environment(bodies=False, stray_light=False))
    frame = Renderer(seed_camera, off).render((*_radec(bore), 0.0), observer=Observer(time=DATE))
    assert np.asarray(frame.image).max() == pytest.approx(40.0)  # the sky alone, exactly
    assert frame.meta["environment"]["stray_light_e_per_px_s"] == {}


def test_sun_exclusion_boundary_against_astropys_sun():
    """excluded_by at 44.5 / 45.5 deg from astropy's Sun (ERFA's ephemeris; DE421 agrees
    to < 1 arcsec, far inside the 0.5 deg margin)."""
    sun, _ = _sun()
    observer = Observer(time=DATE)
    for angle, expected in ((44.5, ("sun",)), (45.5, ()), (10.0, ("sun",)), (120.0, ())):
        bore = _boresight_at(sun, angle, seed=3)
        assert excluded_by((*_radec(bore), 0.0), observer) == expected
    tight = ExclusionAngles(sun_deg=30.0)
    assert excluded_by((*_radec(_boresight_at(sun, 35.0)), 0.0), observer, tight) == ()
    assert excluded_by((0.0, 0.0, 0.0), Observer()) == ()  # no time: nothing to judge


def test_frame_inside_the_sun_exclusion_is_reported_excluded_not_failed(seed_camera):
    """The truth says excluded; the pipeline's status for it is 'excluded' (the hook:
    excluded_by with the prior attitude -> Identification(status=EXCLUDED_STATUS))."""
    sun, _ = _sun()
    bore = _boresight_at(sun, 30.0, seed=4)
    att = (*_radec(bore), 0.0)
    observer = Observer(time=DATE)
    frame = Renderer(seed_camera).render(att, rng=1, observer=observer)
    assert frame.meta["excluded"] == ["sun"]
    angle = frame.meta["environment"]["boresight_angles_deg"]["sun"]
    assert angle == pytest.approx(30.0, abs=0.01)
    # Stray light at 30 deg: PST 1e-7 -> ~1.4e4 e-/px/s, 350x the zodiacal sky.
    assert frame.meta["detector"]["sky_e_per_px_per_s"] > 100 * 40.0
    names = excluded_by(frame.attitude, observer)
    assert names == ("sun",)
    assert EXCLUDED_STATUS in STATUSES
    report = Identification(status=EXCLUDED_STATUS, message=f"inside the {names[0]} exclusion")
    assert not report.identified and report.to_dict()["status"] == "excluded"


def test_the_moon_adds_stray_light_outside_its_exclusion(seed_camera, synthetic):
    """The full Moon 20 deg off-axis adds PST(20) F0 10^(-0.4 (V + m_inst - V)) A_px QE,
    its B-V = 0.92 through the independent integration: a few e-/px/s."""
    import astropy.units as u
    from astropy.coordinates import get_body
    from astropy.time import Time

    t = Time(DATE, scale="utc")
    moon = get_body("moon", t)
    m = moon.cartesian.xyz.value
    m = m / np.linalg.norm(m)
    bore = _boresight_at(m, 20.0, seed=5)
    frame = Renderer(seed_camera, _ideal()).render(
        (*_radec(bore), 0.0), observer=Observer(time=DATE)
    )
    stray = frame.meta["environment"]["stray_light_e_per_px_s"]
    v = frame.meta["environment"]["moon"]["v_mag"]
    assert -12.6 < v < -12.1  # a 97 % Moon (Horizons-checked formula in tests/sky)
    qe = Photometry().qe_curve
    inst_minus_v = synthetic.delta_mag(0.92, qe, "hp") + synthetic.delta_mag(0.92, "hp", "v")
    hand = _pst(20.0) * 1.9e10 * 10 ** (-0.4 * (v + inst_minus_v)) * (15e-6) ** 2 * 0.6
    assert 1.0 < hand < 10.0
    assert stray["moon"] == pytest.approx(hand, rel=0.01)
    assert moon.distance.to_value(u.km) > 3e5
