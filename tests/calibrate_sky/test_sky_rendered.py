"""``calibrate sky`` on rendered frames of a ground camera seeing a refracted sky.

Frames come from ``conftest.render_refracted`` (truth refraction and aberration by
astropy's ``AltAz``), taken like the ESA frames at 40 and 60 deg altitude.
The Cramer-Rao bound is the inverse Fisher matrix of the modelled-refraction
bundle at the true camera and attitudes, with the true centroid sigmas (the
reported ones scaled by the pull scatter measured against the render truth).

* Site and time known (refraction modelled): f, principal point and k1 within
  2x the CRB as an RMS over independent noise (slow test), within 3.5x on one
  set (the 4-sigma rule of the test suite, here).
* No site (refraction absorbed per frame): the focal length is the camera's
  times ``1 - A`` (the isotropic part of refraction, ERFA's ``refco`` A), the
  rest as above within 3x (slow) / 3.5x (one set); the absorbed compressions
  match ``A tan^2 z`` along the image vertical.
* Refraction off: the focal length is off by many CRB (the test can fail).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.calibrate.sky import (
    SkyCalibrationConfig,
    bundle_crb,
    calibrate_sky,
    load_sky_frames,
)

PARAMS = ("f_mm", "x0_mm", "y0_mm", "k1_per_mm2")


def _nominal(truth):
    return truth.camera.replace(f_mm=35.0, x0_mm=0.0, y0_mm=0.0, k1_per_mm2=0.0)


def _calibrate(truth, rendered, *, site, refraction="auto"):
    nominal = _nominal(truth)
    frames = load_sky_frames(rendered.frames, nominal, site=site)
    return calibrate_sky(frames, nominal, config=SkyCalibrationConfig(refraction=refraction))


def _true_sigma(cal, rendered) -> np.ndarray:
    """The reported sigmas scaled by the robust scatter of the pulls against the truth."""
    pulls = []
    s = cal.stars
    for k, pos in enumerate(cal.fitted):
        truth = rendered.frames[pos].stars
        row = {int(h): i for i, h in enumerate(truth["hip"])}
        for i in np.flatnonzero(s.frame == k):
            j = row.get(int(s.hip[i]))
            if j is None:
                continue
            pulls.append((s.x_px[i] - truth["x_px"][j]) / s.sigma_px[i])
            pulls.append((s.y_px[i] - truth["y_px"][j]) / s.sigma_px[i])
    pulls = np.asarray(pulls)
    scale = 1.4826 * np.median(np.abs(pulls - np.median(pulls)))
    return scale * s.sigma_px


def _crb(truth, cal, rendered) -> dict[str, float]:
    """CRB (1-sigma) of the modelled bundle at the truth, with the true sigmas."""
    from scipy.spatial.transform import Rotation

    atts = Rotation.concatenate([rendered.attitudes_enu[p] for p in cal.fitted])
    names, cov = bundle_crb(
        cal.stars,
        truth.camera,
        atts,
        sigma_px=_true_sigma(cal, rendered),
        pixel_phase=True,
    )
    return dict(zip(names, np.sqrt(np.diag(cov)), strict=True))


def _errors(truth, cal, *, absorbed: bool) -> dict[str, float]:
    out = {n: getattr(cal.camera, n) - getattr(truth.camera, n) for n in PARAMS}
    if absorbed:
        # The absorbed model folds refraction's isotropic shrink A into f.
        a_rad, _ = truth.site.refraction_coefficients()
        out["f_mm"] = cal.camera.f_mm - truth.camera.f_mm * (1.0 - a_rad)
    return out


@pytest.fixture(scope="module")
def rendered(sky_truth):
    return sky_truth.render(rng_seed=1)


@pytest.fixture(scope="module")
def modelled(sky_truth, rendered):
    cal = _calibrate(sky_truth, rendered, site=sky_truth.site)
    return cal, _crb(sky_truth, cal, rendered)


def test_modelled_refraction_recovers_camera(sky_truth, modelled):
    cal, crb = modelled
    assert cal.refraction == "modelled"
    assert cal.n_frames == len(sky_truth.pointings)
    err = _errors(sky_truth, cal, absorbed=False)
    for name in PARAMS:
        assert abs(err[name]) < 3.5 * crb[name], (name, err[name] / crb[name])
    # The fit's own 1-sigma is the CRB's (its variance components are right).
    sig = cal.parameter_sigma()
    for name in PARAMS:
        assert sig[name] == pytest.approx(crb[name], rel=0.25), name


def test_absorbed_refraction(sky_truth, rendered, modelled):
    """No site: refraction absorbed; f carries 1 - A; compression = A tan^2 z, vertical."""
    _, crb = modelled
    cal = _calibrate(sky_truth, rendered, site=None)
    assert cal.refraction == "absorbed"
    err = _errors(sky_truth, cal, absorbed=True)
    a_rad, _ = sky_truth.site.refraction_coefficients()
    for name in PARAMS:
        assert abs(err[name]) < 3.5 * crb[name], (name, err[name] / crb[name])
    for k, pos in enumerate(cal.fitted):
        f = cal.frames[pos]
        alt, _ = sky_truth.pointings[pos]
        expect = a_rad * math.tan(math.radians(90.0 - alt)) ** 2
        assert abs(f.refraction_scale - expect) < 4 * f.refraction_scale_sigma, (pos, expect)
        # Image rows are horizontal: the vertical is the image's y axis (90 deg).
        sigma_phi_deg = math.degrees(f.refraction_scale_sigma / f.refraction_scale)
        assert abs(f.refraction_angle_deg - 90.0) < 4 * sigma_phi_deg + 1.0, (pos, k)


def test_refraction_off_is_biased(sky_truth, rendered, modelled):
    """The negative control: ignoring refraction biases f by far more than the CRB."""
    _, crb = modelled
    cal = _calibrate(sky_truth, rendered, site=sky_truth.site, refraction="off")
    assert cal.refraction == "off"
    err = _errors(sky_truth, cal, absorbed=False)
    assert abs(err["f_mm"]) > 6 * crb["f_mm"]


@pytest.mark.slow
def test_crb_monte_carlo(sky_truth):
    """RMS error over independent noise: <= 2x CRB modelled, <= 3x absorbed (f: vs f (1 - A))."""
    n = 5
    sq = {"modelled": [], "absorbed": []}
    for seed in range(10, 10 + n):
        rendered = sky_truth.render(rng_seed=seed)
        cal = _calibrate(sky_truth, rendered, site=sky_truth.site)
        crb = _crb(sky_truth, cal, rendered)
        err = _errors(sky_truth, cal, absorbed=False)
        sq["modelled"].append([(err[p] / crb[p]) ** 2 for p in PARAMS])
        cal = _calibrate(sky_truth, rendered, site=None)
        err = _errors(sky_truth, cal, absorbed=True)
        sq["absorbed"].append([(err[p] / crb[p]) ** 2 for p in PARAMS])
    for mode, bound in (("modelled", 2.0), ("absorbed", 3.0)):
        rms = np.sqrt(np.mean(sq[mode], axis=0))
        assert np.all(rms < bound), (mode, dict(zip(PARAMS, rms, strict=True)))
