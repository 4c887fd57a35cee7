"""Inter-star cosine model, its Jacobians, the correlated pair noise and the CRB."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.calibrate.onorbit import (
    ALL_PARAMETERS,
    FrameStack,
    Matches,
    ParameterSpace,
    crb,
    crb_centroid_space,
    inter_star_cosines,
    linearize,
    simulate_matches,
)
from startrack.calibrate.onorbit.angles import _directions


@pytest.fixture(scope="module")
def distorted_camera(seed_camera):
    return seed_camera.replace(k1_per_mm2=1.2e-5, k2_per_mm4=-4e-8, x0_mm=0.1, y0_mm=-0.05)


def test_cosines_match_camera_model(distorted_camera):
    rng = np.random.default_rng(1)
    x, y = rng.uniform(0, 1023, 12), rng.uniform(0, 1023, 12)
    v = distorted_camera.pixel_to_vector(x, y)  # independent reference: the Camera model
    np.testing.assert_allclose(inter_star_cosines(distorted_camera, x, y), v @ v.T, atol=1e-15)


def test_parameter_jacobian_matches_finite_differences(distorted_camera):
    rng = np.random.default_rng(2)
    x, y = rng.uniform(0, 1023, 8), rng.uniform(0, 1023, 8)
    a, b = distorted_camera.pixel_to_focal(x, y)
    space = ParameterSpace(distorted_camera, ALL_PARAMETERS)
    full = space.full_vector() * space.scale
    _, du, duc = _directions(a[None], b[None], full[None])
    steps = {"x0_mm": 1e-5, "y0_mm": 1e-5, "f_mm": 1e-4, "k1_per_mm2": 1e-8, "k2_per_mm4": 1e-10}
    for k, name in enumerate(ALL_PARAMETERS):
        h = steps[name]
        value = getattr(distorted_camera, name)
        vp = distorted_camera.replace(**{name: value + h}).pixel_to_vector(x, y)
        vm = distorted_camera.replace(**{name: value - h}).pixel_to_vector(x, y)
        fd = (vp - vm) / (2 * h)
        # Central differences: truncation ~h^2, rounding ~1e-16/h of the largest term.
        np.testing.assert_allclose(du[0, :, :, k], fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())
    # Centroid Jacobian (per mm of the measured point).
    hp = 1e-5 / distorted_camera.pitch_mm
    vp = distorted_camera.pixel_to_vector(x + hp, y)
    vm = distorted_camera.pixel_to_vector(x - hp, y)
    np.testing.assert_allclose(duc[0, :, :, 0], (vp - vm) / 2e-5, rtol=1e-5, atol=1e-9)


def test_whitened_residual_is_chi_square(seed_camera):
    """At the truth, e^T e summed over frames has mean = dof (2n - 3 per frame)."""
    run = simulate_matches(400, rng=3)
    stack = FrameStack.build(run.matches, seed_camera)
    space = ParameterSpace(seed_camera)
    lin = linearize(stack.groups, space.vector(), space)
    dof = lin.dof.sum()
    assert dof == sum((2 * g.n - 3) * len(g.position) for g in stack.groups)
    # chi2/dof has std sqrt(2/dof) ~ 0.014 here; 5 sigma.
    assert abs(lin.c.sum() / dof - 1.0) < 5 * np.sqrt(2.0 / dof)


def test_pair_covariance_against_monte_carlo(seed_camera):
    """Empirical covariance of one frame's pair cosines under centroid noise = J S J^T."""
    run = simulate_matches(1, rng=4)
    m = run.matches
    n = len(m)
    assert n >= 6
    rng = np.random.default_rng(5)
    iu, ju = np.triu_indices(n, 1)
    draws = []
    for _ in range(3000):
        v = seed_camera.pixel_to_vector(
            run.x_true_px + 0.1 * rng.standard_normal(n),
            run.y_true_px + 0.1 * rng.standard_normal(n),
        )
        draws.append(np.sum(v[iu] * v[ju], axis=1))
    emp = np.cov(np.array(draws).T)
    # Whitening with the model's pseudo-inverse must turn it into a projector of rank 2n-3.
    clean = Matches(
        frame=m.frame,
        hip=m.hip,
        x_px=run.x_true_px,
        y_px=run.y_true_px,
        sigma_px=m.sigma_px,
        u_icrs=m.u_icrs,
    )
    stack = FrameStack.build(clean, seed_camera)
    space = ParameterSpace(seed_camera)
    lin = linearize(stack.groups, space.vector(), space, keep_whitened=True)
    # e = W r is linear in r: recover W column by column from unit residuals.
    g = stack.groups[0]
    w_cols = []
    for k in range(iu.size):
        d = g.d_obs.copy()
        unit = np.zeros(iu.size)
        unit[k] = 1e-9
        gk = type(g)(g.n, g.position, g.a_mm, g.b_mm, g.sigma_mm, d + unit[None, :], g.rows)
        lk = linearize([gk], space.vector(), space, keep_whitened=True)
        w_cols.append((lk.e[0][0] - lin.e[0][0]) / 1e-9)
    w = np.array(w_cols).T  # (2n, m)
    cov_e = w @ emp @ w.T
    # Eigenvalues: 2n-3 ones and three zeros.  A sample covariance of p
    # dimensions from N draws spreads its unit eigenvalues over the
    # Marchenko-Pastur support (1 +- sqrt(p/N))^2; allow 1.5x that width.
    ev = np.sort(np.linalg.eigvalsh(cov_e))
    q = np.sqrt((2 * n - 3) / 3000)
    assert ev[3] > (1 - 1.5 * q) ** 2
    assert ev[-1] < (1 + 1.5 * q) ** 2
    assert np.all(np.abs(ev[:3]) < 0.05)
    assert abs(np.trace(cov_e) - (2 * n - 3)) < 0.05 * (2 * n - 3)


def test_crb_two_formulations_agree(seed_camera):
    """Angle-space CRB (pseudo-inverse pair covariance) = centroid-space CRB with attitude."""
    run = simulate_matches(300, rng=6)
    m = run.matches
    clean = Matches(
        frame=m.frame,
        hip=m.hip,
        x_px=run.x_true_px,
        y_px=run.y_true_px,
        sigma_px=m.sigma_px,
        u_icrs=m.u_icrs,
    )
    angle = crb(clean, seed_camera)
    centroid = crb_centroid_space(m.frame, run.x_true_px, run.y_true_px, 0.1, seed_camera)
    np.testing.assert_allclose(np.sqrt(np.diag(angle)), np.sqrt(np.diag(centroid)), rtol=2e-3)


def test_crb_for_paper_geometry_matches_issue_estimate(seed_camera):
    """The issue's rough bound: ~0.03 px (x0, y0) and ~4e-5 mm (f) after 5000 frames."""
    run = simulate_matches(1000, rng=7)
    sig = np.sqrt(np.diag(crb(run.matches, seed_camera))) * np.sqrt(1000 / 5000)
    assert 0.02 < sig[0] / seed_camera.pitch_mm < 0.04
    assert 0.02 < sig[1] / seed_camera.pitch_mm < 0.04
    assert 3e-5 < sig[2] < 5.5e-5


def test_leave_one_out_keeps_pairs_consistent(seed_camera):
    run = simulate_matches(20, rng=8)
    stack = FrameStack.build(run.matches, seed_camera)
    g = max(stack.groups, key=lambda g: g.n)
    loo = g.take([0]).leave_one_out()
    u = run.matches.u_icrs
    for k in range(g.n):
        rows = loo.rows[k]
        assert g.rows[0, k] not in rows
        iu, ju = np.triu_indices(g.n - 1, 1)
        np.testing.assert_allclose(loo.d_obs[k], np.sum(u[rows[iu]] * u[rows[ju]], axis=1))
