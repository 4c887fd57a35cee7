"""Planets, the Moon and the Earth in rendered frames; identification around them.

Dates: 2026-01-10 00:00 UTC is Jupiter's opposition (V = -2.7, 180 deg from the
Sun, in Gemini at RA 111.5, Dec +22.2) with a 57 % Moon 80 deg away;
2027-03-21 00:00 has a 97 % Moon (phase 18 deg) at RA 161.4, Dec +5.9.
Every reference below is computed in the test from astropy (``get_body`` on
the same DE421 kernel, ``SkyCoord.position_angle``) or from closed-form
geometry, not from the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.catalog import vectors_to_radec
from startrack.centroid import find_stars
from startrack.centroid.extended import extended_regions, find_stars_outside_extended
from startrack.identify import identify
from startrack.render import Detector, Photometry, RenderConfig, Renderer
from startrack.render.environment import Environment
from startrack.sky import Observer
from startrack.sky.bodies import EARTH_RADIUS_KM, MOON_RADIUS_KM
from startrack.sky.exclusion import ExclusionAngles

JUPITER_DATE = "2026-01-10T00:00:00"
MOON_DATE = "2027-03-21T00:00:00"


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _astropy_direction(name, time, *, gcrs_position_km=None):
    """Apparent direction (GCRS axes) from astropy's get_body on the DE421 kernel."""
    import astropy.units as u
    from astropy.coordinates import GCRS, CartesianRepresentation, get_body, solar_system_ephemeris
    from astropy.time import Time

    from startrack.sky.ephemeris import de421_path

    t = Time(time, scale="utc")
    pos = np.zeros(3) if gcrs_position_km is None else np.asarray(gcrs_position_km, float)
    frame = GCRS(obstime=t, obsgeoloc=CartesianRepresentation(pos * u.km))
    with solar_system_ephemeris.set(str(de421_path())):
        body = get_body(name, t).transform_to(frame)
    return _unit(body.cartesian.xyz.value), body


def _pointing(direction, offset_deg, toward_deg=0.0, roll_deg=0.0):
    """(ra, dec, roll) of a boresight ``offset_deg`` from ``direction`` (position angle toward)."""
    ra, dec = np.degrees(vectors_to_radec(direction))
    import astropy.units as u
    from astropy.coordinates import SkyCoord

    c = SkyCoord(ra=float(ra) * u.deg, dec=float(dec) * u.deg)
    b = c.directional_offset_by(toward_deg * u.deg, offset_deg * u.deg)
    return float(b.ra.deg), float(b.dec.deg), roll_deg


def _matched_hips_are_right(frame, centroids, result, tol_px=1.5):
    stars = frame.stars[frame.stars["hip"] > 0]
    by_hip = {int(h): i for i, h in enumerate(stars["hip"])}
    for ci, hip in zip(result.centroid_index, result.hip, strict=True):
        i = by_hip.get(int(hip))
        if i is None:
            return False
        d = math.hypot(
            stars["x_px"][i] - centroids["x_px"][ci], stars["y_px"][i] - centroids["y_px"][ci]
        )
        if d > tol_px:
            return False
    return True


@pytest.fixture(scope="module")
def jupiter_frame(seed_camera):
    observer = Observer(time=JUPITER_DATE)
    jupiter, _ = _astropy_direction("jupiter", JUPITER_DATE)
    att = _pointing(jupiter, 3.0, toward_deg=60.0, roll_deg=30.0)
    return Renderer(seed_camera).render(att, rng=5, observer=observer), jupiter


def test_jupiter_frame_identifies_and_jupiter_is_an_unmatched_bright_source(
    seed_camera, jupiter_frame
):
    frame, jupiter = jupiter_frame
    rows = frame.stars[frame.stars["body"] == "jupiter"]
    assert len(rows) == 1 and rows["hip"][0] == -1 and rows["in_frame"][0]
    # Where astropy puts Jupiter (its apparent GCRS direction) through the true attitude.
    x, y, _ = seed_camera.vector_to_pixel(frame.attitude.apply(jupiter)[None, :])
    assert math.hypot(rows["x_px"][0] - x[0], rows["y_px"][0] - y[0]) < 0.05  # 3.6 arcsec
    assert rows["saturated"][0] and rows["bv_mag"][0] == pytest.approx(0.83)
    centroids = find_stars(frame)
    result = identify(centroids, seed_camera)
    assert result.identified and result.n_matches >= 10
    assert _matched_hips_are_right(frame, centroids, result)  # no HIP is wrong
    d = np.hypot(centroids["x_px"] - rows["x_px"][0], centroids["y_px"] - rows["y_px"][0])
    k = int(np.argmin(d))
    assert d[k] < 1.0  # Jupiter was measured ...
    unmatched = sorted(set(range(len(centroids))) - set(result.centroid_index.tolist()))
    assert k in unmatched  # ... and left unmatched: a false star
    assert centroids["flux"][k] == np.max(centroids["flux"])  # the brightest source
    assert len(extended_regions(frame)) == 0  # a planet is never masked as extended


@pytest.fixture(scope="module")
def leo_moon_observer():
    """A spacecraft 6778 km from Earth's centre, 60 deg from the Moon's direction."""
    geo, _ = _astropy_direction("moon", MOON_DATE)
    perp = _unit(np.cross(geo, [0.0, 0.0, 1.0]))
    r_hat = math.cos(math.radians(60)) * geo + math.sin(math.radians(60)) * perp
    v = 7.5 * _unit(np.cross([0.0, 0.0, 1.0], r_hat))
    return Observer(time=MOON_DATE, gcrs_position_km=6778.0 * r_hat, gcrs_velocity_km_s=v), geo


def test_moon_at_the_field_edge_identifies_from_the_remaining_stars(
    seed_camera, leo_moon_observer
):
    """From low orbit: the Moon drawn where its parallax puts it, masked, then identified."""
    observer, geo = leo_moon_observer
    moon, _ = _astropy_direction("moon", MOON_DATE, gcrs_position_km=observer.gcrs_position_km)
    parallax_deg = math.degrees(math.acos(float(moon @ geo)))
    assert 0.8 < parallax_deg < 1.0  # ~ asin(6778 sin 60 / 365000) = 0.92 deg
    # A sensor that tolerates the Moon in its field (Moon exclusion 5 deg).
    cfg = RenderConfig(environment=Environment(exclusion=ExclusionAngles(moon_deg=5.0)))
    att = _pointing(moon, 8.0, toward_deg=90.0, roll_deg=10.0)
    frame = Renderer(seed_camera, cfg).render(att, rng=3, observer=observer)
    env = frame.meta["environment"]
    assert frame.meta["excluded"] == [] and env["moon"]["in_view"]
    assert env["moon"]["illuminated_fraction"] == pytest.approx(0.97, abs=0.01)
    # The saturated disk found on the pixels sits on astropy's topocentric Moon,
    # not on the geocentric one 0.9 deg (45 px) away.
    regions = extended_regions(frame)
    assert len(regions) == 1
    for direction, near in ((moon, True), (geo, False)):
        x, y, _ = seed_camera.vector_to_pixel(frame.attitude.apply(direction)[None, :])
        d = math.hypot(regions.x_px[0] - x[0], regions.y_px[0] - y[0])
        assert (d < 1.0) if near else (d > 40.0)
    # No star is drawn behind the Moon (astropy's direction and radius).
    stars = frame.stars
    s = frame.attitude.inv().apply(seed_camera.pixel_to_vector(stars["x_px"], stars["y_px"]))
    radius = math.asin(MOON_RADIUS_KM / env["moon"]["distance_km"])
    assert np.all(np.arccos(np.clip(s @ moon, -1, 1)) > radius)
    # Plain find_stars finds false sources on the Moon's glare; the mask removes them.
    plain = find_stars(frame)
    masked = find_stars_outside_extended(frame)
    mx, my = regions.x_px[0], regions.y_px[0]
    near_plain = np.hypot(plain["x_px"] - mx, plain["y_px"] - my) < 25
    near_masked = np.hypot(masked["x_px"] - mx, masked["y_px"] - my) < 25
    assert near_plain.sum() >= 1 and near_masked.sum() == 0
    assert masked.meta["n_masked_px"] > math.pi * env["moon"]["radius_px"] ** 2
    result = identify(masked, seed_camera)
    assert result.identified and result.n_matches >= 10
    assert _matched_hips_are_right(frame, masked, result)


def _astropy_moon_geometry(time):
    """Phase angle and bright-limb position angle of the Moon from astropy alone."""
    import astropy.units as u

    moon_u, moon = _astropy_direction("moon", time)
    sun_u, sun = _astropy_direction("sun", time)
    # Phase: the Sun-Moon-Earth angle from the geocentric vectors (km).
    m = moon.cartesian.xyz.to_value(u.km)
    s = sun.cartesian.xyz.to_value(u.km)
    phase = math.acos(float(_unit(s - m) @ _unit(-m)))
    pa = moon.position_angle(sun).to_value(u.rad)  # north through east
    return moon_u, sun_u, phase, float(pa)


def test_moon_phase_bright_limb_and_flux_against_astropy(seed_camera):
    """Ideal detector: the lit part's light centroid lies (4 / 3 pi)(1 - cos a) r from the
    disk centre (uniform lit area bounded by the limb and the terminator ellipse) toward
    astropy's bright-limb position angle; the disk's electrons are its V magnitude's."""
    moon_u, _, phase, pa = _astropy_moon_geometry(JUPITER_DATE)
    assert 1.2 < phase < 1.7  # a near-quarter Moon: k = 0.57
    cfg = RenderConfig(
        detector=Detector.ideal(),
        environment=Environment(stray_light=False, earthshine=False),
        mag_limit_mag=-30.0,  # no stars: the Moon alone
    )
    att = _pointing(moon_u, 0.0, roll_deg=25.0)
    frame = Renderer(seed_camera, cfg).render(att, observer=Observer(time=JUPITER_DATE))
    env = frame.meta["environment"]
    assert math.radians(env["moon"]["phase_angle_deg"]) == pytest.approx(phase, abs=2e-3)
    img = np.asarray(frame.image, float)
    rows, cols = np.indices(img.shape)
    total = img.sum()
    cx, cy = (img * cols).sum() / total, (img * rows).sum() / total
    x0, y0, _ = seed_camera.vector_to_pixel(frame.attitude.apply(moon_u)[None, :])
    r_px = env["moon"]["radius_px"]
    offset_px = math.hypot(cx - x0[0], cy - y0[0])
    expected = 4.0 / (3.0 * math.pi) * (1.0 - math.cos(phase)) * r_px
    assert offset_px == pytest.approx(expected, abs=0.15)
    # Direction: map the light centroid back to the sky; its position angle from the
    # Moon's centre is astropy's bright-limb angle.
    import astropy.units as u
    from astropy.coordinates import SkyCoord

    sky = frame.attitude.inv().apply(seed_camera.pixel_to_vector(cx, cy))
    ra_c, dec_c = vectors_to_radec(moon_u)
    ra_l, dec_l = vectors_to_radec(sky)
    got = SkyCoord(ra=ra_c * u.rad, dec=dec_c * u.rad).position_angle(
        SkyCoord(ra=ra_l * u.rad, dec=dec_l * u.rad)
    )
    diff = (got.to_value(u.rad) - pa + math.pi) % (2 * math.pi) - math.pi
    assert abs(diff) < math.radians(1.0)
    assert math.radians(env["moon"]["bright_limb_position_angle_deg"]) == pytest.approx(
        pa, abs=math.radians(0.2)
    )
    # Flux: the disk's electrons equal the photometry of its V magnitude (B-V 0.92), on
    # the axis and 9 deg off it (where the pixel solid angle is cos^3 = 0.964 of the axis').
    expected_e = Photometry().v_source_electrons(
        env["moon"]["v_mag"], 0.92, f_mm=seed_camera.f_mm, exposure_s=cfg.exposure_s
    )
    assert total == pytest.approx(float(expected_e), rel=1e-4)
    off_axis = Renderer(seed_camera, cfg).render(
        _pointing(moon_u, 9.0, toward_deg=45.0, roll_deg=25.0),
        observer=Observer(time=JUPITER_DATE),
    )
    assert float(np.asarray(off_axis.image, float).sum()) == pytest.approx(
        float(expected_e), rel=3e-3
    )


def test_earthshine_follows_the_earths_light_on_the_moon(seed_camera):
    """Near new Moon (k = 0.10): the dark part's surface brightness is the full Moon's times
    E_earth / E_sun at the Moon, from Mallama & Hilton's eq. 5 for the Earth written here
    with astropy's geometry; about 13 mag/arcsec^2, as earthshine is measured (12.5-13.5)."""
    import astropy.units as u

    time = "2027-02-10T00:00:00"
    moon_u, moon = _astropy_direction("moon", time)
    _, sun = _astropy_direction("sun", time)
    cfg = RenderConfig(
        detector=Detector.ideal(), environment=Environment(stray_light=False), mag_limit_mag=-30
    )
    frame = Renderer(seed_camera, cfg).render(_pointing(moon_u, 0.0), observer=Observer(time=time))
    env = frame.meta["environment"]["moon"]
    img = np.asarray(frame.image, float)
    x0, y0, _ = seed_camera.vector_to_pixel(frame.attitude.apply(moon_u)[None, :])
    rows, cols = np.indices(img.shape)
    inner = np.hypot(cols - x0[0], rows - y0[0]) < 0.7 * env["radius_px"]
    dark = float(np.percentile(img[inner], 5))  # the earthlit part (k = 0.10)
    # Full-Moon surface brightness on the detector, from the same photometry.
    m = moon.cartesian.xyz.to_value(u.km)
    s = sun.cartesian.xyz.to_value(u.km)
    r_au, d_au = np.linalg.norm(s - m) / 1.495978707e8, np.linalg.norm(m) / 1.495978707e8
    full_v = 0.23 + 5 * math.log10(r_au * d_au)
    phot = Photometry()
    e_full = float(phot.v_source_electrons(full_v, 0.92, f_mm=seed_camera.f_mm, exposure_s=0.1))
    omega_disk = 2 * math.pi * (1 - math.cos(math.asin(MOON_RADIUS_KM / np.linalg.norm(m))))
    pix_sr = (seed_camera.pitch_mm / seed_camera.f_mm) ** 2
    full_per_px = e_full / omega_disk * pix_sr
    # The Earth seen from the Moon (phase: Sun-Earth-Moon angle) against the Sun there.
    a = math.degrees(math.acos(float(_unit(s) @ _unit(m))))
    v_earth = 5 * math.log10(np.linalg.norm(s) / 1.495978707e8 * d_au) - 3.99 - 1.060e-3 * a
    v_earth += 2.054e-4 * a * a
    v_sun = -26.74 + 5 * math.log10(r_au)
    expected = full_per_px * 10 ** (-0.4 * (v_earth - v_sun))
    assert dark == pytest.approx(expected, rel=0.03)
    # In V mag/arcsec^2 (the colour terms of B-V 0.92 through the photometry).
    zero = phot.v_source_electrons(0.0, 0.92, f_mm=seed_camera.f_mm, exposure_s=0.1)
    arcsec2 = pix_sr * (180 / math.pi * 3600) ** 2
    sb = -2.5 * math.log10(dark / float(zero) / arcsec2)
    assert 12.5 < sb < 14.0


def _limb_observer(time):
    """600 km over the day side (40 deg from the sub-solar point); boresight 76 deg from nadir."""
    sun_u, _ = _astropy_direction("sun", time)
    n = _unit(np.cross(sun_u, [0.0, 0.0, 1.0]))
    r_hat = math.cos(math.radians(40)) * sun_u + math.sin(math.radians(40)) * n
    nadir = -r_hat
    side = _unit(np.cross(nadir, sun_u))
    bore = math.cos(math.radians(76)) * nadir + math.sin(math.radians(76)) * side
    v = 7.5 * _unit(np.cross(r_hat, [0.0, 0.0, 1.0]))
    pos = (EARTH_RADIUS_KM + 400.0) * r_hat
    return Observer(time=time, gcrs_position_km=pos, gcrs_velocity_km_s=v), bore, sun_u


def test_earth_limb_in_the_field_hides_the_stars_and_saturates_on_the_day_side(seed_camera):
    observer, bore, _ = _limb_observer(MOON_DATE)
    pos = observer.gcrs_position_km
    rho = math.asin(EARTH_RADIUS_KM / np.linalg.norm(pos))
    nadir = -_unit(pos)
    cfg = RenderConfig(environment=Environment(stray_light=False))
    ra, dec = np.degrees(vectors_to_radec(bore))
    frame = Renderer(seed_camera, cfg).render(
        (float(ra), float(dec), 0.0), rng=2, observer=observer
    )
    assert "earth" in frame.meta["excluded"]  # the limb is 4 deg from the boresight
    env = frame.meta["environment"]
    assert env["earth"]["in_view"] and env["n_occulted"] > 20
    # No truth star lies behind the solid Earth.
    stars = frame.stars
    s = frame.attitude.inv().apply(seed_camera.pixel_to_vector(stars["x_px"], stars["y_px"]))
    assert np.all(np.arccos(np.clip(s @ nadir, -1, 1)) > rho)
    # The saturated region's edge is the limb: along the image column through the
    # centre, pixels whose rays miss the Earth by > 2 px are dark, those 2 px inside it
    # are saturated (day side: the incidence angle there is 35 deg).
    img = frame.image
    sat = (1 << frame.meta["detector"]["adc_bits"]) - 1  # the 12-bit ADC's top
    col = 512
    rays = frame.attitude.inv().apply(
        seed_camera.pixel_to_vector(np.full(1024, float(col)), np.arange(1024.0))
    )
    miss = np.arccos(np.clip(rays @ nadir, -1, 1)) - rho  # > 0 outside the disk
    pix = seed_camera.pitch_mm / seed_camera.f_mm
    inside, outside = miss < -2 * pix, miss > 4 * pix
    assert inside.any() and outside.any()
    assert np.all(img[inside, col] == sat)
    assert np.median(img[outside, col]) < 200  # bias 100 ADU + sky and dark
    regions = extended_regions(frame)
    assert len(regions) == 1 and regions.saturated_area_px[0] > 10_000


def test_truth_exclusion_angles_follow_the_geometry(seed_camera):
    """The frame's boresight angles: to the Earth's limb raised by the exclusion's
    ``earth_limb_altitude_km`` (the nadir angle minus the raised disk's radius,
    computed here from the spacecraft position), and the Earth listed as excluded
    exactly when that angle is inside the half-angle; for two limb altitudes."""
    observer, bore, _ = _limb_observer(MOON_DATE)
    pos = np.asarray(observer.gcrs_position_km, float)
    nadir = -_unit(pos)
    nadir_angle = math.degrees(math.acos(float(np.clip(nadir @ bore, -1, 1))))
    ra, dec = np.degrees(vectors_to_radec(bore))
    for altitude_km, half_angle_deg in ((100.0, 25.0), (0.0, 0.5)):
        angles = ExclusionAngles(earth_limb_altitude_km=altitude_km, earth_limb_deg=half_angle_deg)
        cfg = RenderConfig(
            environment=Environment(bodies=False, stray_light=False, exclusion=angles)
        )
        frame = Renderer(seed_camera, cfg).render(
            (float(ra), float(dec), 0.0), rng=1, observer=observer
        )
        raised = math.degrees(math.asin((EARTH_RADIUS_KM + altitude_km) / np.linalg.norm(pos)))
        got = frame.meta["environment"]["boresight_angles_deg"]["earth_limb"]
        assert got == pytest.approx(nadir_angle - raised, abs=1e-6)  # acos: 1e-8 rad
        assert ("earth" in frame.meta["excluded"]) == (got < half_angle_deg)


def test_observer_inside_the_raised_limb_sphere_is_refused(seed_camera):
    """50 km up is above the Earth but inside the exclusion's limb sphere (100 km):
    a one-line ConfigError that names the sphere, not a NaN angle."""
    from startrack.errors import ConfigError

    observer = Observer(time=MOON_DATE, gcrs_position_km=[EARTH_RADIUS_KM + 50.0, 0.0, 0.0])
    cfg = RenderConfig(environment=Environment(bodies=False, stray_light=False))
    with pytest.raises(ConfigError, match=r"above the Earth's limb sphere \(6478\.1 km\)"):
        Renderer(seed_camera, cfg).render((0.0, 60.0, 0.0), rng=1, observer=observer)


def test_earth_far_away_is_a_lambert_sphere(seed_camera):
    """From 90,000 km the whole Earth is in the field: its electrons are the Lambert sphere's
    (2/3) A (R/d)^2 E_sun [sin a + (pi - a) cos a] / pi, through the same photometry."""
    time = MOON_DATE
    sun_u, sun = _astropy_direction("sun", time)
    side = _unit(np.cross(sun_u, [0.0, 0.0, 1.0]))
    a = math.radians(70.0)  # phase angle: Sun-Earth-spacecraft
    r_hat = math.cos(a) * sun_u + math.sin(a) * side
    d = 90_000.0
    observer = Observer(time=time, gcrs_position_km=d * r_hat)
    albedo = 0.3
    cfg = RenderConfig(
        detector=Detector.ideal(),
        environment=Environment(stray_light=False, earth_albedo=albedo),
        mag_limit_mag=-30.0,
    )
    ra, dec = np.degrees(vectors_to_radec(-r_hat))
    frame = Renderer(seed_camera, cfg).render((float(ra), float(dec), 0.0), observer=observer)
    total = float(np.asarray(frame.image, float).sum())
    import astropy.units as u

    d_sun_au = sun.distance.to_value(u.au)  # the Sun from the spacecraft ~ from the Earth
    phase_law = (math.sin(a) + (math.pi - a) * math.cos(a)) / math.pi
    v_sun = -26.74 + 5 * math.log10(d_sun_au)
    ratio = (2 / 3) * albedo * (EARTH_RADIUS_KM / d) ** 2 * phase_law
    v_earth = v_sun - 2.5 * math.log10(ratio)
    expected = Photometry().v_source_electrons(
        v_earth, 0.20, f_mm=seed_camera.f_mm, exposure_s=0.1
    )
    assert total == pytest.approx(float(expected), rel=0.01)


def test_bodies_in_the_truth_table_and_sidecar_round_trip(tmp_path, jupiter_frame):
    from startrack.frames import read_frame, write_frame

    frame, _ = jupiter_frame
    for name in ("f.fits", "f.png"):
        write_frame(frame, tmp_path / name)
        back = read_frame(tmp_path / name)
        rows = back.stars[back.stars["body"] == "jupiter"]
        assert len(rows) == 1 and int(rows["hip"][0]) == -1
        assert set(back.stars["body"]) == {"", "jupiter"}
        assert back.meta["excluded"] == []
        assert back.meta["environment"]["moon"]["in_view"] is False


def test_switches_and_frames_without_a_time(seed_camera):
    observer = Observer(time=JUPITER_DATE)
    jupiter, _ = _astropy_direction("jupiter", JUPITER_DATE)
    att = _pointing(jupiter, 3.0, toward_deg=60.0)
    off = RenderConfig(environment=Environment(bodies=False, stray_light=False))
    frame = Renderer(seed_camera, off).render(att, rng=1, observer=observer)
    assert not (frame.stars["body"] != "").any() and frame.meta["excluded"] == []
    assert frame.meta["detector"]["sky_e_per_px_per_s"] == 40.0
    # Without a time: no environment, Hp-only photometry, today's pixels exactly.
    plain = Renderer(seed_camera).render(att, rng=1, epoch_jyear=2026.0)
    hp_only = Renderer(seed_camera, RenderConfig(photometry=Photometry(colour=False))).render(
        att, rng=1, epoch_jyear=2026.0
    )
    assert "body" not in plain.stars.colnames and "excluded" not in plain.meta
    np.testing.assert_array_equal(plain.image, hp_only.image)
