"""The empirical PSF: fitted on rendered frames, it recovers the PSF that rendered them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import optimize

from startrack.attitude import random_attitudes
from startrack.cli.main import main
from startrack.errors import ConfigError
from startrack.frames import write_frame
from startrack.render import GaussianPSF, GridPSF, MoffatPSF, OpticalPSF, RenderConfig, Renderer
from startrack.render.psf.empirical import fit_empirical_psf
from startrack.render.psf.sampled import half_max_width_px

SIGMA_PX = 1.2


def _frames(camera, n, *, seed):
    renderer = Renderer(camera, RenderConfig(psf=GaussianPSF(sigma_px=SIGMA_PX), exposure_s=0.2))
    attitudes = random_attitudes(n, rng=seed)
    return [renderer.render(attitudes[i], rng=seed + i) for i in range(n)]


def _truth_epsf(dx, dy):
    # The pixel-integrated Gaussian (exact erf products) at pixel offsets.
    n = dx.size
    vals = GaussianPSF(sigma_px=SIGMA_PX).draw(
        -dx.ravel(), -dy.ravel(), x0_px=np.zeros(n, int), y0_px=np.zeros(n, int), nx=1, ny=1
    )
    return vals.reshape(dx.shape)


@pytest.fixture(scope="module")
def frame_files(tmp_path_factory, seed_camera):
    out = tmp_path_factory.mktemp("psf_frames")
    paths = []
    for i, frame in enumerate(_frames(seed_camera, 2, seed=40)):
        path = out / f"f{i}.fits"
        write_frame(frame, path)
        paths.append(str(path))
    return paths


def test_cli_psf_fit_writes_a_grid_render_reads(frame_files, tmp_path, capsys, seed_camera):
    out = tmp_path / "psf.fits"
    argv = ["psf", "fit", *frame_files, "--out", str(out), "--oversampling", "2"]
    code = main([*argv, "--no-progress", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_frames"] == 2 and summary["n_stars"][0][0] >= 100
    psf = GridPSF(path=str(out)).for_camera(seed_camera)
    # The width of the pixel-integrated Gaussian, measured the same way on the
    # exact reference: with >= 100 stars of SNR >= 30 the fit's width is good to
    # well under 1 %; 3 % is the half-max area's own sampling step at 2/px.
    g = np.arange(-12, 13) / 2.0
    ref = half_max_width_px(_truth_epsf(*np.meshgrid(g, g)), 2.0)
    assert psf.base_width_px == pytest.approx(ref, rel=0.03)
    frame = tmp_path / "r.fits"
    sky = ["--ra-deg", "10", "--dec-deg", "20", "--roll-deg", "0"]
    code = main(["render", *sky, "--psf", str(out), "--seed", "1", "--out", str(frame), "--json"])
    assert code == 0 and json.loads(capsys.readouterr().out)["psf"] == str(out)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--min-stars", "100000"], "too few isolated stars"),
        (["--out", "OUT/missing/psf.fits"], "missing"),
        (["--out", "OUT/psf.png"], ".fits"),
        (["MISSING.fits"], "MISSING.fits"),
    ],
)
def test_cli_psf_fit_bad_input_exit_2(frame_files, tmp_path, capsys, extra, message):
    extra = [
        a.replace("OUT", str(tmp_path)).replace("MISSING", str(tmp_path / "nope")) for a in extra
    ]
    frames = [*frame_files, *(a for a in extra if a.endswith("nope.fits"))]
    options = [a for a in extra if not a.endswith("nope.fits")]
    argv = ["psf", "fit", *frames, "--out", str(tmp_path / "psf.fits"), "--no-progress", *options]
    code = main(argv)
    assert code == 2
    err = capsys.readouterr().err
    assert message.replace("MISSING", "") in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "psf.fits").exists()


def test_fit_rejects_bad_options():
    img = np.zeros((64, 64))
    with pytest.raises(ConfigError, match="builder"):
        fit_empirical_psf([img], builder="stack")
    with pytest.raises(ConfigError, match="oversampling"):
        fit_empirical_psf([img], oversampling=0)
    with pytest.raises(ConfigError, match="one shape"):
        fit_empirical_psf([img, np.zeros((32, 32))])


def _pixel_effective(psf, camera, dx, dy):
    """The rendering PSF's effective PSF at pixel offsets: exact for the analytic ones."""
    bound = psf.for_camera(camera, f_number=2.0)
    if hasattr(bound, "effective"):
        return bound.effective(dx, dy)
    n = dx.size
    zero = np.zeros(n, int)
    return bound.draw(-dx.ravel(), -dy.ravel(), x0_px=zero, y0_px=zero, nx=1, ny=1).reshape(
        dx.shape
    )


RECOVERY_PSFS = {
    "gaussian": GaussianPSF(sigma_px=SIGMA_PX),
    "moffat": MoffatPSF(fwhm_px=3.0, beta=4.0),
    # The default optical PSF without its field terms: one PSF over the frame,
    # the defocused spot (sharp-edged, 3 px) of a star tracker.
    "optical": OpticalPSF(coma_waves=0.0, astigmatism_waves=0.0, field_curvature_waves=0.0),
}


def _registered_max_residual(fitted, truth, dx, dy):
    """Largest ``|s fitted(x + u, y + v) - truth|`` at the best (u, v, s): minimax.

    An effective PSF's origin is a convention (the star positions absorb any
    sub-pixel shift of it: the images are the same) and so is its flux scale
    (the stars' fluxes absorb it), so the distance between two ePSFs is the
    least one over shift and scale; measured in the issue's max norm, the
    least largest difference (never more than the unregistered one).
    """

    def worst(p):
        return float(np.max(np.abs(p[2] * fitted(dx + p[0], dy + p[1]) - truth)))

    start = np.array([0.0, 0.0, 1.0])
    simplex = start + np.vstack([np.zeros(3), 0.01 * np.eye(3)])
    res = optimize.minimize(
        worst, start, method="Nelder-Mead", options={"initial_simplex": simplex, "xatol": 1e-5}
    )
    return min(float(res.fun), worst(start))


def test_fitted_psf_sums_to_one_at_every_pixel_phase(frame_files):
    # A pixel-integrated PSF whose light all falls on pixels puts the same
    # total on the pixel lattice at any sub-pixel phase: sum_k E(k - phi) = 1
    # (the pixels tile the plane).  Unconstrained, a phase-periodic flux
    # modulation of the ePSF is invisible (each star's flux absorbs it): 0.56 %
    # peak-to-peak over the phases at 4 samples/px on these frames; the
    # builder's constraint holds it to ~1e-7 (the re-centring's re-spline).
    from startrack.frames import read_frame

    result = fit_empirical_psf([read_frame(p) for p in frame_files], oversampling=4)
    k = np.arange(-result.size_px, result.size_px + 1)
    phases = np.linspace(0.0, 1.0, 7)
    sums = [
        result.psf.effective(k[None, :] - fx, k[:, None] - fy).sum()
        for fx in phases
        for fy in phases
    ]
    assert np.ptp(sums) <= 1e-4 and np.mean(sums) == pytest.approx(1.0, abs=1e-4)


#: Frames per recovery fit: ~3000 isolated stars of SNR >= 30.  The pixel-phase
#: warp (an exact degeneracy of the ePSF and the positions) is removed from the
#: stars' phase distribution, whose sampling noise leaves ~1 / (pi sqrt(n)) px:
#: 0.011 px with the ~800 stars of 8 frames (the optical spot 3.35 % off, seed 11,
#: no better than without), 0.006 px with 32 frames (empirical.py's docstring).
RECOVERY_FRAMES = 32


@pytest.mark.slow
@pytest.mark.parametrize("seed", [11, 21])
@pytest.mark.parametrize("name", ["gaussian", "moffat", "optical"])
def test_empirical_psf_recovers_the_rendering_psf(seed_camera, name, seed):
    # 32 frames of the default detector (full noise, PRNU, hot pixels): 1200-3100
    # isolated stars of SNR >= 30.  The bound: the fitted effective PSF
    # within 2 % of the peak of the rendering one everywhere within 5 px, up to
    # the ePSF's conventions (origin and flux scale: _registered_max_residual).
    # An empirical PSF cannot hold the light beyond its cutout (the frame's
    # background estimate and each star's local background take it), so both
    # are first normalised to unit flux within the cutout's inscribed circle,
    # as photutils' EPSFBuilder normalises within its norm_radius.
    psf = RECOVERY_PSFS[name]
    renderer = Renderer(seed_camera, RenderConfig(psf=psf, exposure_s=0.2))
    attitudes = random_attitudes(RECOVERY_FRAMES, rng=seed)
    frames = [renderer.render(attitudes[i], rng=seed + i) for i in range(RECOVERY_FRAMES)]
    result = fit_empirical_psf(frames)
    assert result.n_stars.sum() >= 1000
    radius = (result.size_px - 1) / 2.0
    g = np.arange(-radius, radius + 0.01, 0.1)
    gx, gy = np.meshgrid(g, g)
    disc = np.hypot(gx, gy) <= radius
    truth_flux = _pixel_effective(psf, seed_camera, gx, gy)[disc].sum()
    fitted_flux = result.psf.effective(gx, gy)[disc].sum()
    d = np.linspace(-5.0, 5.0, 101)
    dx, dy = np.meshgrid(d, d)
    truth = _pixel_effective(psf, seed_camera, dx, dy) / truth_flux

    def fitted(x, y):
        return result.psf.effective(x, y) / fitted_flux

    assert _registered_max_residual(fitted, truth, dx, dy) <= 0.02 * truth.max()
