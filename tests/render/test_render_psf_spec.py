"""One way to name a PSF: ``gaussian|moffat|optical|FILE.fits`` in render, dataset and sim."""

from __future__ import annotations

import json

import numpy as np
import pytest

from startrack.cli.main import main
from startrack.errors import ConfigError
from startrack.hardware.sim_options import check_vary, convert_sim_options, render_config
from startrack.render import GaussianPSF, MoffatPSF, OpticalPSF, SampledPSF
from startrack.render.psf import FWHM_PER_SIGMA, write_psf_fits


@pytest.fixture(scope="module")
def grid_file(tmp_path_factory):
    g = np.arange(-16, 17) / 4.0
    gx, gy = np.meshgrid(g, g)
    zero = np.zeros(gx.size, int)
    psf = GaussianPSF(sigma_px=1.3)
    stamp = psf.draw(-gx.ravel(), -gy.ravel(), x0_px=zero, y0_px=zero, nx=1, ny=1)
    path = tmp_path_factory.mktemp("psf") / "grid.fits"
    return write_psf_fits(SampledPSF(stamp.reshape(gx.shape), oversampling=4), path)


def test_sim_options_name_the_psf(seed_camera, grid_file):
    opts = convert_sim_options({"psf": "Moffat", "psf_sigma_px": "1.5"})
    assert opts["psf"] == "moffat"
    config, _ = render_config(seed_camera, opts)
    assert isinstance(config.psf, MoffatPSF)
    assert config.psf.fwhm_px == pytest.approx(1.5 * FWHM_PER_SIGMA)
    config, _ = render_config(seed_camera, convert_sim_options({"psf": "optical"}))
    assert isinstance(config.psf, OpticalPSF)
    # A file becomes its absolute path (workers in other directories find it).
    opts = convert_sim_options({"psf": str(grid_file)})
    config, _ = render_config(seed_camera, opts)
    assert config.psf.path == str(grid_file.resolve())
    with pytest.raises(ConfigError, match="psf must be one of gaussian, moffat, optical"):
        convert_sim_options({"psf": "airy"})
    with pytest.raises(ConfigError, match="--vary psf: unknown parameter"):
        check_vary([("psf", 0.0, 1.0)], seed_camera)


def test_sim_source_renders_the_optical_psf():
    from startrack.pipeline import RunConfig, run_pipeline

    spec = "sim?ra_deg=83.8&dec_deg=-5.4&psf=optical"
    run = run_pipeline(RunConfig(source=spec, n_frames=1), progress=False)
    frame = run.frames[0]
    assert frame.identified, frame.message


def test_dataset_set_psf_file(tmp_path, grid_file, capsys):
    out = tmp_path / "ds"
    argv = ["dataset", "--frames", "1", "--out", str(out), "--set", f"psf={grid_file}"]
    assert main([*argv, "--no-progress", "--json"]) == 0
    capsys.readouterr()
    sidecar = json.loads(next(out.glob("frame_*.json")).read_text())
    path = str(grid_file.resolve())
    assert sidecar["meta"]["psf"] == f"GridPSF(quadrature_order=4, path={path!r})"
    argv = ["dataset", "--frames", "1", "--out", str(tmp_path / "bad"), "--set", "psf=nope.fits"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "nope.fits" in err and len(err.strip().splitlines()) == 1
