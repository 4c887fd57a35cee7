"""On-orbit calibration of frames seen with aberration (issue 13).

The sky a star tracker images is the apparent one: aberration compresses the
field toward the apex of the observer's barycentric velocity by a scale
``1 - (v/c) cos(theta)`` (theta: boresight from the apex; aberration is
conformal, so to first order it is a pure scale over a 20 deg field).  A
calibration that fits catalog inter-star angles therefore finds the focal
length ``f (1 - (v/c) cos theta)``: over many frames the information-weighted
mean of ``-f (v/c) cos(theta_k)``, which is the reference here, computed
with astropy's Earth velocity (ERFA ``epv00``, not the DE421 the simulator
uses) and the per-frame Fisher information of :mod:`.crb`.  With the apparent
directions (``Matches.u_app``) the estimators must reach the Cramer-Rao bound.
"""

from __future__ import annotations

import numpy as np
import pytest
from astropy.coordinates import get_body_barycentric_posvel
from astropy.table import Table
from astropy.time import Time
from scipy.spatial.transform import Rotation

from startrack.calibrate.onorbit import ESTIMATORS, Matches, batch, ekf, simulate_matches
from startrack.calibrate.onorbit.crb import crb, fisher_per_frame
from startrack.camera import Camera
from startrack.errors import CalibrationError
from startrack.sky import Observer

C_KM_S = 299_792.458
TIME = "2027-03-21T00:00:00"
TRUTH, INITIAL = Camera.seed_default(), Camera.seed_initial_guess()
TRUE = np.array([TRUTH.x0_mm, TRUTH.y0_mm, TRUTH.f_mm])


def _earth_velocity_km_s() -> np.ndarray:
    """Earth's barycentric velocity from astropy (independent of our ephemeris)."""
    import astropy.units as u

    _, v = get_body_barycentric_posvel("earth", Time(TIME, scale="utc").tdb)
    return v.xyz.to_value(u.km / u.s)


EARTH_V_KM_S = _earth_velocity_km_s()
# A low orbit's 7.5 km/s across Earth's motion: |v| = 30.7 km/s, v/c = 1.02e-4.
_ACROSS = np.cross(EARTH_V_KM_S, [0.0, 0.0, 1.0])
ORBIT_VELOCITY_KM_S = 7.5 * _ACROSS / np.linalg.norm(_ACROSS)
V_KM_S = EARTH_V_KM_S + ORBIT_VELOCITY_KM_S
APEX = V_KM_S / np.linalg.norm(V_KM_S)
BETA = np.linalg.norm(V_KM_S) / C_KM_S
OBSERVER = Observer(time=TIME, gcrs_velocity_km_s=ORBIT_VELOCITY_KM_S)


def near_apex(n: int, rng, *, within_deg: float = 60.0) -> Rotation:
    """``n`` attitudes uniform over SO(3) with the boresight within ``within_deg`` of the apex."""
    rng = np.random.default_rng(rng)
    kept = np.zeros((0, 4))
    while len(kept) < n:
        r = Rotation.random(4 * n, rng=rng)
        boresight = r.as_matrix()[:, 2, :]  # R^T e_z: the third row of R
        kept = np.vstack([kept, r.as_quat()[boresight @ APEX > np.cos(np.radians(within_deg))]])
    return Rotation.from_quat(kept[:n])


def predicted_bias(matches: Matches, attitudes: Rotation) -> np.ndarray:
    """Bias (x0, y0, f) of a fit to catalog angles: ``(sum F_k)^-1 sum F_k b_k``,
    ``b_k = (0, 0, -f (v/c) cos theta_k)``, F_k the frame's Fisher information."""
    ids, fisher = fisher_per_frame(matches, TRUTH)
    cos_theta = attitudes.as_matrix()[ids, 2, :] @ APEX
    b = np.zeros((len(ids), 3))
    b[:, 2] = -TRUTH.f_mm * BETA * cos_theta
    return np.linalg.solve(fisher.sum(axis=0), np.einsum("kij,kj->i", fisher, b))


def monte_carlo(runs: int, frames: int, methods: dict, seed: int, *, catalog_runs: int) -> dict:
    """Errors of each method with the apparent directions (``runs`` runs) and without
    them (the first ``catalog_runs``), the mean CRB and the mean predicted bias."""
    errors = {f"{m}_{k}": [] for m in methods for k in ("app", "cat")}
    bounds, biases = [], []
    for r, ss in enumerate(np.random.SeedSequence(seed).spawn(runs)):
        rng = np.random.default_rng(ss)
        attitudes = near_apex(frames, rng)
        run = simulate_matches(frames, observer=OBSERVER, attitudes=attitudes, rng=rng)
        for name, fn in methods.items():
            errors[f"{name}_app"].append(fn(run.matches, INITIAL).estimate - TRUE)
            if r < catalog_runs:
                uncorrected = fn(run.matches.with_apparent(None), INITIAL)
                errors[f"{name}_cat"].append(uncorrected.estimate - TRUE)
        bounds.append(np.sqrt(np.diag(crb(run.matches, TRUTH))))
        biases.append(predicted_bias(run.matches, attitudes))
    out = {k: np.array(v) for k, v in errors.items()}
    out["crb"] = np.mean(bounds, axis=0)
    out["predicted_bias"] = np.mean(biases[:catalog_runs], axis=0)
    return out


def _check(mc: dict, methods, *, label: str) -> None:
    crb_1sigma, bias = mc["crb"], mc["predicted_bias"]
    for name in methods:
        rms = np.sqrt(np.mean(mc[f"{name}_app"] ** 2, axis=0))
        cat_mean = mc[f"{name}_cat"].mean(axis=0)
        print(
            f"{label} {name}: RMS/CRB (x0, y0, f) with u_app {np.round(rms / crb_1sigma, 3)}; "
            f"f error without {cat_mean[2]:.3e} mm (predicted {bias[2]:.3e}, "
            f"CRB {crb_1sigma[2]:.2e} mm)"
        )
        # With the correction: the bound (RMS^2/CRB^2 ~ chi2_runs / runs; 1.5^2 = 2.25 is
        # ~3.5 sigma above 1 for 20 runs).
        assert np.all(rms <= 1.5 * crb_1sigma), (name, rms / crb_1sigma)
        # Without it: the predicted bias, to the scatter of the mean (4 sigma) plus 2 %
        # for the second-order terms the prediction leaves out.
        n_cat = len(mc[f"{name}_cat"])
        tol = 4 * crb_1sigma[2] / np.sqrt(n_cat) + 0.02 * abs(bias[2])
        assert abs(cat_mean[2] - bias[2]) < tol, (name, cat_mean[2], bias[2], tol)
        # ... which the correction removes: far outside the bound, > 10 sigma here.
        assert abs(cat_mean[2]) > 10 * crb_1sigma[2] / np.sqrt(n_cat)


def test_monte_carlo_with_the_apparent_directions_reaches_the_crb():
    """Issue 13 must-show, normal-suite size: 20 runs of 100 frames near the apex."""
    mc = monte_carlo(20, 100, {"ekf": ekf}, seed=13, catalog_runs=5)
    _check(mc, ["ekf"], label="100 frames x 20 runs (5 without u_app)")


@pytest.mark.slow
def test_monte_carlo_2000_frames_reproduces_the_issues_bias():
    """Issue 13: batch f error -3.3e-3 mm at 2000 frames without the correction."""
    mc = monte_carlo(20, 2000, {"batch": batch, "ekf": ekf}, seed=2000, catalog_runs=20)
    _check(mc, ["batch", "ekf"], label="2000 frames x 20 runs")
    # The issue's number (seed sensor, 0.1 px, within 60 deg of the apex): -3.3e-3 mm.
    assert -3.8e-3 < mc["batch_cat"][:, 2].mean() < -2.8e-3


def _image_level(frames: int, seed: int) -> None:
    """Render (with the observer), centroid, identify; calibrate with and without u_app."""
    from startrack.calibrate.onorbit.image_level import simulate_image_matches

    attitudes = near_apex(frames, seed)
    matches, stats = simulate_image_matches(
        frames, observer=OBSERVER, attitudes=attitudes, rng=seed, progress=False
    )
    assert matches.has_apparent and stats["identified"] >= 0.9 * frames
    # The bound from the centroider's own sigma_px; f only (x0, y0 carry the image
    # chain's own small bias, with or without aberration).
    bound_f = np.sqrt(crb(matches, TRUTH)[2, 2])
    bias_f = predicted_bias(matches, attitudes)[2]
    with_app = batch(matches, INITIAL).estimate[2] - TRUTH.f_mm
    without = batch(matches.with_apparent(None), INITIAL).estimate[2] - TRUTH.f_mm
    print(
        f"image level, {frames} frames: f error {with_app:.2e} mm with u_app, {without:.3e} "
        f"without (predicted {bias_f:.3e}), CRB {bound_f:.1e} mm"
    )
    assert abs(with_app) < 4 * bound_f
    assert abs(without - bias_f) < 4 * bound_f + 0.02 * abs(bias_f)
    assert abs(bias_f) > 10 * bound_f


def test_image_level_frames_rendered_with_aberration():
    """Issue 13 must-show, image level, shorter run (20 frames)."""
    _image_level(20, seed=31)


@pytest.mark.slow
def test_image_level_300_frames_rendered_with_aberration():
    _image_level(300, seed=32)


def test_every_estimator_fits_the_apparent_directions():
    """Small noise (0.01 px): each registry estimator's f moves by the predicted bias."""
    attitudes = near_apex(100, 1)
    run = simulate_matches(100, observer=OBSERVER, attitudes=attitudes, rng=2, sigma_px=0.01)
    bias = predicted_bias(run.matches, attitudes)
    assert bias[2] < -2e-3
    for name, estimator in ESTIMATORS.items():
        with_app = estimator(run.matches, INITIAL).estimate
        without = estimator(run.matches.with_apparent(None), INITIAL).estimate
        # The difference removes each estimator's own (noise, convergence) error.
        assert without[2] - with_app[2] == pytest.approx(bias[2], rel=0.05), name


def test_matches_keep_the_catalog_contract_and_add_the_apparent_columns(tmp_path):
    run = simulate_matches(5, observer=OBSERVER, rng=4)
    m = run.matches
    assert m.has_apparent and m.u_observed is m.u_app
    shift_arcsec = np.degrees(np.arccos(np.clip(np.sum(m.u_app * m.u_icrs, 1), -1, 1))) * 3600
    assert shift_arcsec.max() > 10.0  # u_icrs stays the catalog direction
    path = tmp_path / "m.ecsv"
    m.write(path)
    table = Table.read(path, format="ascii.ecsv")
    assert table.colnames == [
        "frame",
        "hip",
        "x_px",
        "y_px",
        "sigma_px",
        "ux_icrs",
        "uy_icrs",
        "uz_icrs",
        "ux_app",
        "uy_app",
        "uz_app",
    ]
    back = Matches.read(path)
    np.testing.assert_allclose(back.u_app, m.u_app, atol=1e-15)
    np.testing.assert_allclose(back[np.arange(3)].u_app, m.u_app[:3], atol=1e-15)
    plain = m.with_apparent(None)
    assert not plain.has_apparent and plain.u_observed is plain.u_icrs
    assert "ux_app" not in plain.to_table().colnames
    with pytest.raises(CalibrationError, match="some matches have apparent"):
        Matches.concatenate([m, plain])
    table.remove_column("uz_app")
    with pytest.raises(CalibrationError, match="not all of ux_app"):
        Matches.from_table(table)
    # Without a time the simulator gives catalog directions only (no aberration).
    assert not simulate_matches(3, observer=Observer(), rng=4).matches.has_apparent
