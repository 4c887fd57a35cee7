"""Identification against apparent directions (issue 13): aberration corrected, not absorbed.

Frames are rendered at a frame time with an orbital velocity (the stars drawn
at their apparent directions) and solved with and without that observer.
References are independent of the project's apparent-place code: the true
attitude of the render, and astropy's ICRS -> GCRS transformation (with the
spacecraft's geocentric position and velocity) for the shift the uncorrected
solve must show.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from startrack.attitude import boresight_icrs, random_attitudes
from startrack.centroid import find_stars
from startrack.cli.main import main
from startrack.identify import identify
from startrack.render import RenderConfig, render_frame
from startrack.render.environment import Environment
from startrack.sky import Observer

TIME = "2027-03-21T00:00:00"
# A LEO state (GCRS): 6,878 km radius, 7.6 km/s; with Earth's motion v/c ~ 25 arcsec.
POSITION_KM = (6878.0, 0.0, 0.0)
VELOCITY_KM_S = (0.0, -7.6, 0.0)
N_FRAMES = 20
ARCSEC = math.radians(1.0 / 3600.0)


def _astropy_apparent(u: np.ndarray) -> np.ndarray:
    """Apparent directions of ICRS unit vectors ``u`` (N, 3) for the observer (astropy GCRS)."""
    import astropy.units as un
    from astropy.coordinates import GCRS, ICRS, CartesianRepresentation, SkyCoord
    from astropy.time import Time

    u = np.atleast_2d(u)
    # Stars 1e9 au away: no parallax.
    c = SkyCoord(CartesianRepresentation(*(u.T * 1e9), unit=un.au), frame=ICRS())
    frame = GCRS(
        obstime=Time(TIME, scale="utc"),
        obsgeoloc=CartesianRepresentation(*POSITION_KM, unit=un.km),
        obsgeovel=CartesianRepresentation(*VELOCITY_KM_S, unit=un.km / un.s),
    )
    g = c.transform_to(frame).cartesian.xyz.value.T
    return g / np.linalg.norm(g, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def solved(seed_camera):
    """Per frame: truth, solves with / without the observer, no-aberration twin, result, R."""
    observer = Observer(time=TIME, gcrs_position_km=POSITION_KM, gcrs_velocity_km_s=VELOCITY_KM_S)
    config = RenderConfig(environment=Environment(bodies=False, stray_light=False))
    rots = random_attitudes(N_FRAMES, rng=2027)
    rows = []
    for i in range(N_FRAMES):
        truth = boresight_icrs(rots[i])
        aberrated = find_stars(
            render_frame(seed_camera, rots[i], rng=500 + i, config=config, observer=observer)
        )
        plain = find_stars(render_frame(seed_camera, rots[i], rng=500 + i, config=config))
        with_obs = identify(aberrated, seed_camera, observer=observer)
        without = identify(aberrated, seed_camera)
        reference = identify(plain, seed_camera)
        assert with_obs.identified and without.identified and reference.identified
        rows.append(
            (
                truth,
                boresight_icrs(with_obs.attitude),
                boresight_icrs(without.attitude),
                boresight_icrs(reference.attitude),
                with_obs,
                rots[i],
            )
        )
    return rows


def _angle_arcsec(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, float(a @ b)))) * 3600.0


def test_apparent_solve_as_accurate_as_without_aberration(solved):
    err_app = np.array([_angle_arcsec(r[1], r[0]) for r in solved])
    err_ref = np.array([_angle_arcsec(r[3], r[0]) for r in solved])
    # The median of 20 Rayleigh-like errors scatters by ~16 %, the ratio of two
    # medians by ~23 %: 3 sigma of it.  An uncorrected v/c (~25") fails at once.
    assert np.median(err_app) <= 1.0
    assert np.median(err_app) <= np.median(err_ref) * (1.0 + 3 * 0.23)
    # No systematic shift left: the mean error vector is within 4 sigma of 0.
    d = np.array([r[1] - r[0] for r in solved]) / ARCSEC
    sigma_mean = np.median(err_ref) / 1.177 / math.sqrt(len(solved))
    assert np.linalg.norm(d.mean(axis=0)) <= 4.0 * sigma_mean * math.sqrt(2.0)


def test_uncorrected_solve_is_off_by_v_over_c(solved):
    """Solved on catalog directions, the attitude is astropy's aberrated one.

    The expected attitude of such a solve: the rotation that takes the matched
    stars' catalog directions to where the true attitude images their
    apparent directions (astropy), fitted by scipy's ``align_vectors``.
    """
    from scipy.spatial.transform import Rotation

    shift, expected = [], []
    for truth, _, without, _, ident, rot in solved:
        seen = rot.apply(_astropy_apparent(ident.icrs_vectors))
        r_exp, _ = Rotation.align_vectors(seen, ident.icrs_vectors)
        shift.append((without - truth) / ARCSEC)
        expected.append((boresight_icrs(r_exp) - truth) / ARCSEC)
    shift, expected = np.array(shift), np.array(expected)
    assert np.max(np.linalg.norm(expected, axis=1)) > 15.0  # the frames do see v/c
    # Same size and direction: the regression slope of the shift on the
    # expected one is 1 (noise ~0.35" on shifts of ~20", 20 frames: < 0.01) ...
    slope = float(np.sum(shift * expected) / np.sum(expected * expected))
    assert slope == pytest.approx(1.0, abs=0.03)
    # ... and what is left is the solve's own noise (as for the corrected solve).
    residual = np.linalg.norm(shift - expected, axis=1)
    assert np.median(residual) <= 1.0


def test_apparent_result_records_the_observer(solved):
    r = solved[0][4]
    d = r.to_dict()
    assert d["aberration"] is True
    assert d["timestamp"].startswith(TIME)
    assert d["observer_gcrs_velocity_km_s"] == pytest.approx(list(VELOCITY_KM_S))
    m = r.to_matches(frame=3)
    app = np.column_stack([m["ux_app"], m["uy_app"], m["uz_app"]])
    icrs = np.column_stack([m["ux_icrs"], m["uy_icrs"], m["uz_icrs"]])
    # Catalog columns stay catalog directions (a contract); apparent ones are
    # astropy's apparent place of them (to 0.05": parallax ignored here).
    sep = [_angle_arcsec(a, b) for a, b in zip(app, _astropy_apparent(icrs), strict=True)]
    assert max(sep) <= 0.05
    assert np.median([_angle_arcsec(a, u) for a, u in zip(app, icrs, strict=True)]) > 5.0


def test_solve_reads_the_observer_from_the_frame(tmp_path, capsys):
    frame = tmp_path / "f.npz"
    args = ["render", "--ra-deg", "80", "--dec-deg", "20", "--roll-deg", "10", "--seed", "3"]
    observer = ["--time", TIME, "--observer-velocity-km-s", *map(str, VELOCITY_KM_S),
                "--observer-position-km", *map(str, POSITION_KM)]  # fmt: skip
    assert main([*args, "--no-bodies", "--no-stray-light", *observer, "--out", str(frame)]) == 0
    capsys.readouterr()
    truth = _boresight(80.0, 20.0)
    assert main(["solve", str(frame), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["aberration"] is True
    assert _angle_arcsec(_boresight(d["ra_deg"], d["dec_deg"]), truth) <= 3.0
    # The same flags on the command line give the same answer.
    assert main(["solve", str(frame), "--json", *observer]) == 0
    e = json.loads(capsys.readouterr().out)
    assert e["ra_deg"] == pytest.approx(d["ra_deg"], abs=1e-9)
    # A velocity without a time is refused in one line.
    assert main(["solve", str(frame), "--observer-velocity-km-s", "0", "0", "7"]) == 2
    assert "--time" in capsys.readouterr().err


def _boresight(ra_deg: float, dec_deg: float) -> np.ndarray:
    ra, dec = math.radians(ra_deg), math.radians(dec_deg)
    return np.array([math.cos(dec) * math.cos(ra), math.cos(dec) * math.sin(ra), math.sin(dec)])


def test_tracking_a_sequence_observer_corrects_each_frame(seed_camera, catalog):
    """One observer for a sequence (``observer_frame=k``): each frame tracked on its apparent sky.

    Fields are projected at the apparent directions of each frame's state
    (the LEO velocity turns through the frames); the tracked attitude must
    be the true one, and the same frames solved without the observer must
    be off by the aberration of the boresight for that frame's state
    (astropy's), up to ~25 arcsec against 0.05 px of noise.
    """
    from astropy.time import Time
    from scipy.spatial.transform import Rotation

    from startrack.sky import project_stars

    n = 12
    import astropy.units as un

    t = Time(TIME, scale="utc") + np.arange(n) * 300.0 * un.s
    phase = 2 * np.pi * np.arange(n) * 300.0 / 5700.0
    pos = 6878.0 * np.column_stack([np.cos(phase), np.sin(phase), np.zeros(n)])
    vel = 7.6 * np.column_stack([-np.sin(phase), np.cos(phase), np.zeros(n)])
    observer = Observer(time=t, gcrs_position_km=pos, gcrs_velocity_km_s=vel)
    rots = random_attitudes(n, rng=77)
    stars = project_stars(catalog, seed_camera, rots, observer=observer, mag_limit_mag=5.5)
    stars = stars[stars.in_frame]
    rng = np.random.default_rng(5)
    for k in range(n):
        sel = stars.frame == k
        cents = {
            "x_px": stars.x_px[sel] + rng.normal(0, 0.05, sel.sum()),
            "y_px": stars.y_px[sel] + rng.normal(0, 0.05, sel.sum()),
            "sigma_px": np.full(sel.sum(), 0.05),
            "flux": 10 ** (-0.4 * stars.mag[sel]),
        }
        prior = Rotation.from_rotvec(np.radians([0.05, -0.03, 0.02])) * rots[k]
        res = identify(
            cents, seed_camera, prior=prior, prior_sigma_deg=0.1, observer=observer,
            observer_frame=k, catalog=catalog,
        )  # fmt: skip
        plain = identify(cents, seed_camera, prior=prior, prior_sigma_deg=0.1)
        assert res.identified and res.mode == "tracking" and res.observer_frame == k
        truth = boresight_icrs(rots[k])
        err = math.acos(min(1.0, float(boresight_icrs(res.attitude) @ truth))) / ARCSEC
        off = math.acos(min(1.0, float(boresight_icrs(plain.attitude) @ truth))) / ARCSEC
        assert err < 2.0, (k, err)
        # Uncorrected, the boresight is off by the aberration of its own
        # direction for this frame's state (astropy's GCRS, the reference).
        from astropy.coordinates import GCRS, ICRS, CartesianRepresentation, SkyCoord

        c = SkyCoord(CartesianRepresentation(*(truth * 1e9), unit=un.au), frame=ICRS())
        g = c.transform_to(
            GCRS(
                obstime=t[k],
                obsgeoloc=CartesianRepresentation(*pos[k], unit=un.km),
                obsgeovel=CartesianRepresentation(*vel[k], unit=un.km / un.s),
            )
        ).cartesian.xyz.value
        shift = math.acos(min(1.0, float(g @ truth / np.linalg.norm(g)))) / ARCSEC
        assert off == pytest.approx(shift, abs=2.0), (k, off, shift)
        assert res.to_dict()["timestamp"] == observer.frame(k).iso_utc
        assert res.apparent_vectors.shape == res.icrs_vectors.shape


def test_observer_frame_is_checked(seed_camera):
    from astropy.time import Time

    times = Time(["2027-03-21T00:00:00", "2027-03-21T00:00:01"], scale="utc")
    observer = Observer(time=times, gcrs_position_km=np.zeros((2, 3)))
    cents = np.array([[10.0, 10.0], [100.0, 300.0], [500.0, 700.0]])
    with pytest.raises(Exception, match="observer_frame"):
        identify(cents, seed_camera, observer=observer, observer_frame=5)
    with pytest.raises(Exception, match="holds 2 frames"):
        identify(cents, seed_camera, observer=observer)
