"""ECSS error terms: white centroid noise gives the analytic NEA and no bias; a mount
misalignment is a bias and nothing else."""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.scenario import metrics, run_scenario
from startrack.sky import project_stars

ARCSEC = 180 / math.pi * 3600
MISALIGNMENT_DEG = (0.002, -0.003, 0.01)  # 7.2", -10.8", 36"


@pytest.fixture(scope="module")
def white(make):
    # Nadir, the mount (30 deg off zenith): the field sweeps the sky,
    # so N and the star spread vary frame to frame. No jitter; exact catalog.
    sc = make(time={"duration_s": 600, "rate_hz": 1.0})
    return sc, run_scenario(sc, progress=False)


@pytest.fixture(scope="module")
def misaligned(make):
    sc = make(
        time={"duration_s": 600, "rate_hz": 1.0},
        sensor={"mount_misalignment_deg": list(MISALIGNMENT_DEG)},
    )
    return run_scenario(sc, progress=False)


def _truth_counts(sc, tl):
    """Stars in each frame of the apparent sky from the projector (not identification)."""
    from startrack.scenario.point import catalog_for, epoch_jyear
    from startrack.sky import Observer

    cat = catalog_for(float(sc.sensor.mag_limit), epoch_jyear(tl))
    observer = Observer(
        time=tl.times(), gcrs_position_km=tl.position_km, gcrs_velocity_km_s=tl.velocity_km_s
    )
    stars = project_stars(
        cat,
        sc.sensor.camera,
        tl.attitude_true,
        observer=observer,
        mag_limit_mag=sc.sensor.mag_limit,
    )
    return np.bincount(stars.frame[stars.in_frame], minlength=len(tl))


def test_white_noise_gives_the_analytic_nea_and_no_bias(white):
    sc, res = white
    r = res.records
    assert r.valid.all()
    # Identification's final gate (2.5 sigma) drops a few true stars: the
    # estimate, and so the analytic NEA, use the matched ones.
    truth = _truth_counts(sc, res.timeline)
    assert np.all(r.n_matches <= truth)
    assert np.mean(truth - r.n_matches) < 0.05 * truth.mean()
    n, spread = r.n_matches.astype(float), r.spread_px
    cam = sc.sensor.camera
    sigma = sc.sensor.centroid_noise_px
    ifov = cam.pitch_mm / cam.f_mm
    # sigma IFOV / sqrt(N) per cross-boresight axis; sigma / (sqrt(N) s) about the
    # boresight (derived in startrack.scenario.metrics), RMS over frames.
    nea_cross = sigma * ifov * math.sqrt(np.mean(1.0 / n)) * ARCSEC
    nea_roll = sigma * math.sqrt(np.mean(1.0 / (n * spread**2))) * ARCSEC
    terms = res.error_terms()
    # White noise splits into the LFE (1/60 of its variance for a 60 s boxcar at
    # 1 Hz) and the rest; the NEA is the whole.
    for axis in ("x", "y"):
        total = math.hypot(terms[axis]["noise"], terms[axis]["low_frequency"])
        assert total == pytest.approx(nea_cross, rel=0.10), (axis, total, nea_cross)
    total_roll = math.hypot(terms["roll"]["noise"], terms["roll"]["low_frequency"])
    assert total_roll == pytest.approx(nea_roll, rel=0.10)
    for axis in ("x", "y", "roll"):
        assert abs(terms[axis]["bias"]) < 4.0 * terms[axis]["bias_sigma"], terms[axis]
    # The contract's combined entry and the ECSS total.
    s = res.summary()
    cb = s["cross_boresight_arcsec"]
    assert cb["noise"] == pytest.approx(
        math.sqrt(0.5 * (terms["x"]["noise"] ** 2 + terms["y"]["noise"] ** 2))
    )
    assert cb["total_3sigma"] == pytest.approx(
        cb["bias"] + 3 * math.hypot(cb["low_frequency"], cb["noise"])
    )
    # (The report's analytic NEA uses each star's sigma, widened along its 0.3 px streak.)
    assert s["nea_analytic_arcsec"]["cross_boresight"] == pytest.approx(nea_cross, rel=0.01)


def test_mount_misalignment_is_a_bias_and_nothing_else(white, misaligned):
    _, base = white
    mis = misaligned
    t_base, t_mis = base.error_terms(), mis.error_terms()
    expected = np.array(MISALIGNMENT_DEG) * 3600.0
    for k, axis in enumerate(("x", "y", "roll")):
        assert t_mis[axis]["bias"] == pytest.approx(expected[k], abs=4 * t_mis[axis]["bias_sigma"])
        # Same noise draws: the error moved by the misalignment only.
        assert t_mis[axis]["noise"] == pytest.approx(t_base[axis]["noise"], rel=0.05)
        assert t_mis[axis]["low_frequency"] == pytest.approx(
            t_base[axis]["low_frequency"], rel=0.2
        )
    # The cross-boresight total moves by the bias alone.
    cb_base, cb_mis = (
        base.summary()["cross_boresight_arcsec"],
        mis.summary()["cross_boresight_arcsec"],
    )
    assert cb_mis["bias"] == pytest.approx(math.hypot(*expected[:2]), abs=4 * cb_mis["bias_sigma"])
    assert cb_mis["total_3sigma"] - cb_mis["bias"] == pytest.approx(
        cb_base["total_3sigma"] - cb_base["bias"], rel=0.05
    )


def test_error_terms_of_known_signals():
    """Bias, a slow sinusoid (LFE) and white noise are told apart (synthetic series)."""
    rng = np.random.default_rng(4)
    t = np.arange(20_000) * 1.0
    slow = 3.0 * np.sin(2 * np.pi * t / 1800.0)  # a 30-min thermal term
    e = np.stack([2.0 + slow + rng.normal(0, 1.5, t.size)] * 3, axis=1) / ARCSEC
    terms = metrics.error_terms(t, e, np.ones(t.size, bool), low_pass_s=60.0)
    x = terms["x"]
    assert x["bias"] == pytest.approx(2.0, abs=4 * x["bias_sigma"])
    # The 60 s boxcar passes a 1800 s sinusoid almost whole (sinc(60/1800) = 0.998)
    # plus 1/60 of the white variance.
    assert x["low_frequency"] == pytest.approx(
        math.hypot(3 / math.sqrt(2), 1.5 / math.sqrt(60)), rel=0.03
    )
    assert x["noise"] == pytest.approx(1.5 * math.sqrt(1 - 1 / 60), rel=0.03)
    assert x["total_3sigma"] == pytest.approx(
        abs(x["bias"]) + 3 * math.hypot(x["low_frequency"], x["noise"])
    )
    # Gaps: the running mean uses the valid frames only.
    valid = np.ones(t.size, bool)
    valid[5000:9000] = False
    gapped = metrics.error_terms(t, e, valid, low_pass_s=60.0)
    assert gapped["frames"] == valid.sum()
    assert gapped["x"]["noise"] == pytest.approx(x["noise"], rel=0.05)
