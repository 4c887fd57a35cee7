"""Estimators against independent references: scipy per frame, the CRB, the truth.

Tolerances: a Monte Carlo RMS over R runs has a relative scatter of about
1/sqrt(2R); the fast versions use few runs and widen the factor accordingly
(the full-size claims are in test_onorbit_slow.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from startrack.calibrate.onorbit import (
    batch,
    crb,
    ekf,
    lse,
    lse_frame,
    noise_scale,
    paper_ekf,
    simulate_matches,
)
from startrack.calibrate.onorbit.studies import DISTORTION_NAMES, corner_k1_per_mm2, study_drift

TRUE = np.array([0.075, 0.045, 43.3])


@pytest.fixture(scope="module")
def run1000():
    return simulate_matches(1000, rng=11)


def test_vectorised_lse_matches_scipy(run1000, seed_initial_camera):
    res = lse(run1000.matches, seed_initial_camera)
    m = run1000.matches
    for k, fid in enumerate(res.frame_ids[:4]):
        sel = m.frame == fid
        if sel.sum() < 4:
            continue
        ref = lse_frame(m.x_px[sel], m.y_px[sel], m.u_icrs[sel], seed_initial_camera)
        # 1e-4 mm = 0.007 px in x0, y0: well inside the per-frame scatter of ~4 px.
        np.testing.assert_allclose(res.history[k], ref, atol=1e-4)


def test_lse_is_unbiased(run1000, seed_initial_camera):
    h = lse(run1000.matches, seed_initial_camera).history
    h = h[np.all(np.isfinite(h), axis=1)]
    err = h.mean(axis=0) - TRUE
    sem = h.std(axis=0) / np.sqrt(len(h))
    assert np.all(np.abs(err) < 4 * sem), (err, sem)


def test_ekf_converges_from_initial_guess(run1000, seed_initial_camera, seed_camera):
    res = ekf(run1000.matches, seed_initial_camera)
    err = res.history - TRUE
    # The paper's 5000-frame focal-length accuracy (0.0293 mm) within 50 frames.
    assert np.all(np.abs(err[49:, 2]) < 0.0293)
    # Final error consistent with the filter's own sigma and with the CRB.
    bound = np.sqrt(np.diag(crb(run1000.matches, seed_camera)))
    assert np.all(np.abs(err[-1]) < 4 * bound)
    np.testing.assert_allclose(res.sigma, bound, rtol=0.05)


def test_ekf_sigma_matches_monte_carlo_scatter(seed_initial_camera, ekf_monte_carlo):
    # Independent reference: the scatter of the estimates themselves.  With
    # R runs, mean(chi2) / 3 = (scatter / sigma)^2 has a standard error of
    # sqrt(2 / 3R) = 0.082 for R = 100: the 4-sigma band (+-0.33) catches a
    # measurement variance off by 2x (mean chi2 / 3 = 0.5; R = 30 let it pass),
    # the slow test resolves 20 % in sigma; each parameter's mean(z^2) has
    # sqrt(2 / R) and its mean z (bias) 1 / sqrt(R).
    runs = 100
    chi2, z = ekf_monte_carlo(seed_initial_camera, runs=runs, frames=20, seed=61)
    assert abs(chi2.mean() / 3 - 1) < 4 * np.sqrt(2 / (3 * runs)), chi2.mean() / 3
    assert np.all(np.abs(np.mean(z**2, axis=0) - 1) < 4 * np.sqrt(2 / runs))
    assert np.all(np.abs(z.mean(axis=0)) < 4 / np.sqrt(runs))


def test_chunked_ekf_equals_per_frame_ekf(seed_initial_camera):
    m = simulate_matches(120, rng=12).matches
    a = ekf(m, seed_initial_camera)
    b = ekf(m, seed_initial_camera, relinearize="frame")
    np.testing.assert_allclose(a.estimate, b.estimate, atol=0.02 * a.sigma.min())
    c = paper_ekf(m, seed_initial_camera)
    d = paper_ekf(m, seed_initial_camera, relinearize="frame")
    # The non-iterated EKF keeps a little more of its early linearisation: 0.1 sigma.
    np.testing.assert_allclose(c.estimate, d.estimate, atol=0.1 * a.sigma.min())


def test_paper_and_improved_ekf_agree_on_clean_data(run1000, seed_initial_camera, seed_camera):
    a = paper_ekf(run1000.matches, seed_initial_camera).estimate
    b = ekf(run1000.matches, seed_initial_camera).estimate
    bound = np.sqrt(np.diag(crb(run1000.matches, seed_camera)))
    # Both are consistent estimators of the same truth; they differ by their
    # (weighting-dependent) noise, a few CRB at most.
    assert np.all(np.abs(a - b) < 4 * bound)


def test_monte_carlo_rms_near_crb(seed_initial_camera, seed_camera):
    runs, frames = 6, 250
    seeds = np.random.SeedSequence(21).spawn(runs)
    e_ekf, e_batch, bounds = [], [], []
    for s in seeds:
        m = simulate_matches(frames, rng=np.random.default_rng(s)).matches
        e_ekf.append(ekf(m, seed_initial_camera).estimate - TRUE)
        e_batch.append(batch(m, seed_initial_camera).estimate - TRUE)
        bounds.append(np.sqrt(np.diag(crb(m, seed_camera))))
    bound = np.sqrt(np.mean(np.square(bounds), axis=0))
    for e in (e_ekf, e_batch):
        ratio = np.sqrt(np.mean(np.square(e), axis=0)) / bound
        # 6 runs: RMS scatter ~1/sqrt(12) = 29 %; 1.2 x CRB plus 2.5 sigma of that.
        assert np.all(ratio < 1.2 * (1 + 2.5 * 0.29)), ratio
        assert np.all(ratio > 0.3), ratio


def test_gating_rejects_injected_misidentifications(seed_initial_camera, seed_camera):
    clean = simulate_matches(600, rng=31)
    dirty = simulate_matches(600, misid_fraction=0.01, rng=31)  # same sky and noise
    bad = np.nonzero(dirty.misidentified)[0]
    assert bad.size > 30
    bound = np.sqrt(np.diag(crb(clean.matches, seed_camera)))
    ref = ekf(clean.matches, seed_initial_camera).estimate
    gated = ekf(dirty.matches, seed_initial_camera)
    caught = np.isin(bad, gated.rejected_rows).mean()
    assert caught > 0.95
    # Few false alarms: the gate is at 0.999 per frame.
    assert gated.rejected_rows.size < bad.size + 0.01 * clean.matches.n_frames + 5
    assert np.all(np.abs(gated.estimate - ref) < bound)
    ungated = ekf(dirty.matches, seed_initial_camera, gate_probability=None)
    assert np.max(np.abs(ungated.estimate - TRUE) / bound) > 10
    b = batch(dirty.matches, seed_initial_camera)
    assert np.all(np.abs(b.estimate - ref) < bound)


def test_process_noise_follows_focal_length_drift():
    out = study_drift(frames=2000, drift_mm=0.01, seed=41)
    assert out["within_3sigma_fraction"] > 0.95
    # Without process noise the filter averages the drift and is far outside its sigma.
    assert out["no_q_within_3sigma_fraction"] < 0.5
    assert abs(out["no_q_final_err_mm"]) > 0.003


def test_distortion_recovered_and_bias_without_it(seed_camera, seed_initial_camera):
    truth = seed_camera.replace(k1_per_mm2=corner_k1_per_mm2(seed_camera, 1.0))
    m = simulate_matches(1000, camera=truth, rng=51).matches
    names = DISTORTION_NAMES
    bound = np.sqrt(np.diag(crb(m, truth, names=names)))
    true = np.array([getattr(truth, n) for n in names])
    for res in (
        ekf(m, seed_initial_camera, names=names),
        batch(m, seed_initial_camera, names=names),
    ):
        assert np.all(np.abs(res.estimate - true) < 4 * bound), (res.estimate - true) / bound
    without = ekf(m, seed_initial_camera)
    f_bound = np.sqrt(crb(m, seed_camera)[2, 2])
    assert abs(without.estimate[2] - truth.f_mm) > 20 * f_bound


def test_noise_scale_recovers_misstated_sigma(seed_initial_camera):
    dirty = simulate_matches(300, misid_fraction=0.01, rng=71).matches
    # sigma_px says 0.05 px, the truth is 0.1 px: the factor is 2 (1/sqrt(dof) scatter ~1 %).
    scale = noise_scale(dirty.with_sigma_scale(0.5), seed_initial_camera)
    assert abs(scale - 2.0) < 0.1
