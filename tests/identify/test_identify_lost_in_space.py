"""Lost-in-space identification on simulated centroid lists (issue 5, point level).

Each claim of the issue has a fast version here and a slow one.  Every
threshold is the binomial bound of the claimed rate (a solver that meets it
fails the test in < 1 % of runs), and the number of trials is the smallest
that makes a solver 5-10 times worse (fast) or 3 times worse (slow) fail it
with probability >= 90 % (``binomial_design`` in ``conftest.py``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import binom

from startrack.attitude import from_radec_roll, random_attitudes
from startrack.identify import Identification, IdentifyConfig, false_match_probability, identify
from startrack.identify.simulate import FieldConfig, boresight_chi2, simulate_field
from startrack.identify.triangle import pattern_shifting_triangles

CLEAN = FieldConfig(mag_limit=5.5, sigma_px=0.1)
FALSE_STARS = FieldConfig(
    mag_limit=5.5, sigma_px=0.1, n_false=3, drop_fraction=0.1, mag_sigma_mag=0.3
)
HARSH = FieldConfig(mag_limit=5.5, sigma_px=1.0, n_false=8, drop_fraction=0.2, mag_sigma_mag=0.3)
#: Claimed wrong-identification rate of every case (issue 5).
WRONG_RATE = 0.001


def _run_case(design, monte_carlo, catalog, camera, db, config, *, fail_rate, factor, seed, **kw):
    """Trials that resolve both the failure and the wrong-rate claims; assert both bounds."""
    n_fail, _ = design(fail_rate, factor)
    # The wrong rate is resolved to a factor 10 in the fast tests, 3 in the slow ones.
    n_wrong, _ = design(WRONG_RATE, 10.0 if factor < 3 or factor >= 5 else factor)
    n = max(n_fail, n_wrong)
    counts = monte_carlo(catalog, camera, db, config, n, seed=seed, **kw)
    bad = counts["failed"] + counts["wrong"]
    assert bad <= binom.ppf(0.99, n, fail_rate), (n, counts)
    assert counts["wrong"] <= binom.ppf(0.99, n, WRONG_RATE), (n, counts)
    return counts


def test_clean_fields(catalog, seed_camera, seed_db, monte_carlo, design):
    # >= 99.5 % correct.
    _run_case(
        design, monte_carlo, catalog, seed_camera, seed_db, CLEAN,
        fail_rate=0.005, factor=5, seed=100,
    )  # fmt: skip


def test_false_stars_drops_and_magnitude_errors(
    catalog, seed_camera, seed_db, monte_carlo, design
):
    # >= 99 % correct, <= 0.1 % wrong.
    _run_case(
        design, monte_carlo, catalog, seed_camera, seed_db, FALSE_STARS,
        fail_rate=0.01, factor=5, seed=200,
    )  # fmt: skip


def test_harsh_fields(catalog, seed_camera, seed_db, monte_carlo, design):
    # >= 95 % correct, <= 0.1 % wrong.  Wrong here counts wrong HIPs; the
    # 1-arcmin attitude criterion is a matter of noise at 1 px (see
    # test_harsh_attitude_error_is_noise_limited).
    _run_case(
        design, monte_carlo, catalog, seed_camera, seed_db, HARSH,
        fail_rate=0.05, factor=2, seed=300, max_error_arcsec=math.inf,
    )  # fmt: skip


def test_harsh_attitude_error_is_at_the_cramer_rao_bound(catalog, seed_camera, seed_db):
    """Harsh fields: the boresight error is chi-square(2) in units of its Cramer-Rao covariance.

    The 1-arcmin criterion of the harsh case is a matter of noise: 1 px is
    71 arcsec on the seed sensor, and an efficient estimator puts about 1 % of
    fields (those with 8-14 matched stars) beyond it.  What identification
    controls is that no false star or wrong pair pulls the attitude: then
    ``boresight_chi2`` (independent of the solver: the QUEST covariance of the
    matched camera vectors) has mean 2 and its 99.9 % tail holds 0.1 %.
    """
    from scipy.stats import chi2

    n = 150
    rots = random_attitudes(n, rng=301)
    f_px = seed_camera.f_mm / seed_camera.pitch_mm
    rng = np.random.default_rng(302)
    d2 = []
    for i in range(n):
        field = simulate_field(catalog, seed_camera, rots[i], config=HARSH, rng=rng)
        r = identify(field.to_table(), seed_camera, database=seed_db)
        if r.identified:
            d2.append(boresight_chi2(r, rots[i], sigma_px=HARSH.sigma_px, f_px=f_px))
    d2 = np.array(d2)
    assert d2.size >= binom.ppf(0.01, n, 0.95)
    # Mean of chi2(2) is 2 with sd 2 / sqrt(m): a 4-sigma band (a solver 30 % off
    # the bound, or one pulled field of chi2 ~ 150, fails it).
    assert abs(float(np.mean(d2)) - 2.0) <= 4.0 * 2.0 / math.sqrt(d2.size), np.sort(d2)[-5:]
    tail = int(np.sum(d2 > chi2.ppf(0.999, 2)))
    assert tail <= binom.ppf(0.9999, d2.size, 0.001), np.sort(d2)[-5:]


def _initial_limit_arcsec(seed_camera, seed_initial_camera) -> float:
    # The principal-point error shifts the boresight by |dpp| * plate scale.
    dpp_px = (
        math.hypot(
            seed_camera.x0_mm - seed_initial_camera.x0_mm,
            seed_camera.y0_mm - seed_initial_camera.y0_mm,
        )
        / seed_camera.pitch_mm
    )
    return 60.0 + dpp_px * seed_camera.plate_scale_arcsec_per_px


def test_initial_guess_camera(
    catalog, seed_camera, seed_initial_camera, seed_db, monte_carlo, design
):
    # >= 99 % correct with the seed's initial camera (f 41 mm, 5.3 % short).
    _run_case(
        design, monte_carlo, catalog, seed_camera, seed_db, CLEAN,
        fail_rate=0.01, factor=5, seed=400, id_camera=seed_initial_camera,
        max_error_arcsec=_initial_limit_arcsec(seed_camera, seed_initial_camera),
    )  # fmt: skip


def test_uncalibrated_focal_scale_found(catalog, seed_camera, seed_db):
    """Focal length +-8 % and principal point up to 20 px off: identified, scale found."""
    from startrack.attitude import random_attitudes

    rng = np.random.default_rng(500)
    rots = random_attitudes(30, rng=501)
    ok = 0
    for i, rel in enumerate(np.linspace(-0.08, 0.08, 30)):
        ang = rng.uniform(0, 2 * np.pi)
        dpp_mm = 20.0 * seed_camera.pitch_mm
        guess = seed_camera.replace(
            f_mm=seed_camera.f_mm * (1 + rel),
            x0_mm=seed_camera.x0_mm + dpp_mm * np.cos(ang),
            y0_mm=seed_camera.y0_mm + dpp_mm * np.sin(ang),
        )
        field = simulate_field(catalog, seed_camera, rots[i], config=CLEAN, rng=i)
        r = identify(field.to_table(), guess, database=seed_db)
        if r.identified and np.all(field.hip[r.centroid_index] == r.hip):
            ok += 1
            f_found = guess.f_mm * r.focal_scale
            # ~25 stars at 0.1 px: the scale is fixed to ~1e-4; the principal-point
            # error biases it by ~(20 px / f_px) * tan(h) ~ 2e-3 at most.
            assert f_found == pytest.approx(seed_camera.f_mm, rel=3e-3)
    assert ok >= 29


def test_too_few_stars_and_no_match(seed_camera, seed_db):
    r = identify(np.array([[10.0, 10.0], [500.0, 500.0]]), seed_camera, database=seed_db)
    assert r.status == "too_few_stars"
    assert not r
    rng = np.random.default_rng(6)
    xy = rng.uniform(0, 1023, (15, 2))
    # A small work bound keeps this hopeless search short.
    r = identify(xy, seed_camera, database=seed_db, config=IdentifyConfig(max_hypotheses=3000))
    assert r.status in ("no_match", "ambiguous")
    assert r.attitude is None
    assert r.time_ms > 0


def test_result_tables_and_json(catalog, seed_camera, seed_db):
    import json

    rot = from_radec_roll(83.8, -5.4, 30.0)
    field = simulate_field(catalog, seed_camera, rot, config=CLEAN, rng=1)
    r = identify(field.to_table(), seed_camera, database=seed_db)
    assert isinstance(r, Identification) and r.identified
    pairs = r.pairs
    for name in [
        "centroid_index",
        "hip",
        "x_px",
        "y_px",
        "sigma_px",
        "ux_icrs",
        "uy_icrs",
        "uz_icrs",
        "cx_cam",
        "cy_cam",
        "cz_cam",
        "residual_arcsec",
    ]:
        assert name in pairs.colnames
    # Residuals are angles between rotated catalog and observed vectors (< 1 arcsec at 0.1 px).
    assert np.all(pairs["residual_arcsec"] < 5 * 0.1 * seed_camera.plate_scale_arcsec_per_px)
    m = r.to_matches(frame=7)
    assert m.colnames == [
        "frame",
        "hip",
        "x_px",
        "y_px",
        "sigma_px",
        "ux_icrs",
        "uy_icrs",
        "uz_icrs",
    ]
    assert np.all(m["frame"] == 7)
    d = json.loads(r.to_json())
    for key in [
        "status",
        "ra_deg",
        "dec_deg",
        "roll_deg",
        "q_cam_from_icrs_xyzw",
        "fov_deg",
        "n_matches",
        "matches",
        "time_ms",
    ]:
        assert key in d
    assert set(d["matches"][0]) == {"centroid_index", "hip", "x_px", "y_px"}
    assert d["ra_deg"] == pytest.approx(83.8, abs=0.01)
    assert d["dec_deg"] == pytest.approx(-5.4, abs=0.01)
    assert d["roll_deg"] == pytest.approx(30.0, abs=0.01)


def test_input_forms_agree(catalog, seed_camera, seed_db):
    rot = from_radec_roll(200.0, 40.0, -70.0)
    field = simulate_field(catalog, seed_camera, rot, config=CLEAN, rng=2)
    a = identify(field.to_table(), seed_camera, database=seed_db)
    b = identify(field.xy, seed_camera, database=seed_db)
    c = identify({"x_px": field.x_px, "y_px": field.y_px}, seed_camera, database=seed_db)
    assert a.identified and b.identified and c.identified
    np.testing.assert_array_equal(np.sort(a.hip), np.sort(b.hip))
    np.testing.assert_array_equal(np.sort(a.hip), np.sort(c.hip))


def test_bad_input_is_a_clear_error(seed_camera, seed_db):
    from startrack.errors import IdentificationError

    with pytest.raises(IdentificationError, match="x_px and y_px"):
        identify({"x": [1, 2, 3]}, seed_camera, database=seed_db)
    with pytest.raises(IdentificationError, match=r"\(N, 2\)"):
        identify(np.zeros((4, 5)), seed_camera, database=seed_db)


def test_false_match_probability_against_scipy():
    p = 20 * math.pi * 3.0**2 / (1024 * 1024)
    got = false_match_probability(
        n_trials=30,
        n_matched=4,
        n_predicted=20,
        radius_px=3.0,
        area_px2=1024 * 1024,
        n_hypotheses=50,
    )
    assert got == pytest.approx(50 * binom.sf(3, 30, p), rel=1e-10)
    assert (
        false_match_probability(
            n_trials=30, n_matched=0, n_predicted=20, radius_px=3.0, area_px2=1e6
        )
        == 1.0
    )


def test_pattern_shifting_covers_every_triangle_once():
    tris = list(pattern_shifting_triangles(9))
    assert len(tris) == math.comb(9, 3)
    assert len(set(tris)) == len(tris)
    assert all(i < j < k for i, j, k in tris)
    # The first n-2 triangles are consecutive triples: a bad star spoils at most 3 of them.
    assert tris[:3] == [(0, 1, 2), (1, 2, 3), (2, 3, 4)]


def test_config_validation():
    from startrack.errors import ConfigError

    with pytest.raises(ConfigError, match="n_pattern_stars"):
        IdentifyConfig(n_pattern_stars=2)
    with pytest.raises(ConfigError, match="n_sigma"):
        IdentifyConfig(n_sigma=0)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "config", "fail_rate", "max_error_arcsec"),
    [
        ("clean", CLEAN, 0.005, 60.0),
        ("false_stars", FALSE_STARS, 0.01, 60.0),
        ("harsh", HARSH, 0.05, math.inf),
    ],
)
def test_full_resolution(
    name, config, fail_rate, max_error_arcsec, catalog, seed_camera, seed_db, monte_carlo, design
):
    """Both claims resolved to a factor 3 (about 6000 fields for the 0.1 % wrong rate)."""
    _run_case(
        design, monte_carlo, catalog, seed_camera, seed_db, config,
        fail_rate=fail_rate, factor=3, seed=1000, max_error_arcsec=max_error_arcsec,
    )  # fmt: skip


@pytest.mark.slow
def test_full_initial_guess_camera(
    catalog, seed_camera, seed_initial_camera, seed_db, monte_carlo, design
):
    _run_case(
        design, monte_carlo, catalog, seed_camera, seed_db, CLEAN,
        fail_rate=0.01, factor=3, seed=2000, id_camera=seed_initial_camera,
        max_error_arcsec=_initial_limit_arcsec(seed_camera, seed_initial_camera),
    )  # fmt: skip


def test_compiled_wahba_equals_attitude_wahba_svd():
    """The kernels' q-method gives startrack.attitude.wahba_svd's (SVD) rotation."""
    from scipy.spatial.transform import Rotation

    from startrack.attitude import wahba_svd
    from startrack.identify.numerics import wahba_matrix

    rng = np.random.default_rng(9)
    for trial in range(50):
        truth = Rotation.random(rng=rng)
        n = 3 + trial % 20
        r = rng.normal(size=(n, 3))
        r /= np.linalg.norm(r, axis=1, keepdims=True)
        b = truth.apply(r) + rng.normal(0, 1e-4, (n, 3))
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        w = rng.uniform(0.5, 2.0, n)
        ref = wahba_svd(b, r, weights=w).as_matrix()
        np.testing.assert_allclose(wahba_matrix(b, r, w), ref, atol=1e-10)
    # Rotations near 180 deg (QUEST's singularity) and the identity.
    for rot in (Rotation.from_rotvec([np.pi - 1e-9, 0, 0]), Rotation.identity()):
        r = rng.normal(size=(5, 3))
        r /= np.linalg.norm(r, axis=1, keepdims=True)
        np.testing.assert_allclose(
            wahba_matrix(rot.apply(r), r, np.zeros(0)), rot.as_matrix(), atol=1e-10
        )


def test_compiled_binomial_tail_against_scipy():
    from startrack.identify.numerics import binomial_sf

    for n, p in ((40, 0.01), (2000, 0.003), (12, 0.5), (300, 1e-6)):
        for m in (0, 1, 2, 5, 11, n // 2, n):
            assert binomial_sf(m, n, p) == pytest.approx(
                binom.sf(m - 1, n, p), rel=1e-9, abs=1e-300
            )
