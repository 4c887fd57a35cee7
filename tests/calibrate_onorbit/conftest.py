"""Fixtures of the on-orbit tests."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.calibrate.onorbit import ekf, simulate_matches
from startrack.camera import Camera


def _ekf_monte_carlo(initial: Camera, *, runs: int, frames: int, seed: int):
    truth = Camera.seed_default()
    true = np.array([truth.x0_mm, truth.y0_mm, truth.f_mm])
    chi2, z = [], []
    for ss in np.random.SeedSequence(seed).spawn(runs):
        res = ekf(simulate_matches(frames, rng=np.random.default_rng(ss)).matches, initial)
        err = res.estimate - true
        chi2.append(err @ np.linalg.solve(res.covariance, err))
        z.append(err / res.sigma)
    return np.array(chi2), np.array(z)


@pytest.fixture(scope="session")
def ekf_monte_carlo():
    """``ekf_monte_carlo(initial, *, runs, frames, seed) -> (chi2, z)``.

    Final errors of the EKF (x0, y0, f) over independent simulated runs of
    the seed sensor, whitened by the filter's own covariance: ``chi2 = e^T
    P^-1 e`` per run (chi-square with 3 degrees of freedom if P is the true
    covariance) and ``z = e / sigma`` per parameter.
    """
    return _ekf_monte_carlo
