"""The empirical PSF: fitted on rendered frames, it recovers the PSF that rendered them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from startrack.attitude import random_attitudes
from startrack.cli.main import main
from startrack.errors import ConfigError
from startrack.frames import write_frame
from startrack.render import GaussianPSF, GridPSF, RenderConfig, Renderer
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


@pytest.mark.slow
def test_empirical_psf_recovers_the_rendering_psf(seed_camera):
    # 8 frames of the default detector (full noise, PRNU, hot pixels): ~600
    # isolated stars of SNR >= 30.  The bound: the fitted effective PSF
    # within 2 % of the peak of the rendering one everywhere within 5 px.
    result = fit_empirical_psf(_frames(seed_camera, 8, seed=11))
    d = np.linspace(-5.0, 5.0, 101)
    dx, dy = np.meshgrid(d, d)
    truth = _truth_epsf(dx, dy)
    fitted = result.psf.effective(dx, dy)
    assert result.n_stars.sum() >= 400
    assert np.max(np.abs(fitted - truth)) <= 0.02 * truth.max()
