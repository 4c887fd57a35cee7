"""PSF grids: a node is reproduced exactly, the PSF is smooth between nodes, FITS round trip."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.errors import ConfigError
from startrack.render import GaussianPSF, GridPSF, SampledPSF, psf_from_spec
from startrack.render.psf import FieldPositions, read_psf_fits, write_psf_fits

OVERSAMPLING = 4
HALF = 6 * OVERSAMPLING  # samples each side: 6 px


def _gaussian_epsf(sigma_px: float) -> np.ndarray:
    """Samples of a pixel-integrated Gaussian (the independent analytic reference)."""
    g = np.arange(-HALF, HALF + 1) / OVERSAMPLING
    gx, gy = np.meshgrid(g, g)
    psf = GaussianPSF(sigma_px=sigma_px)
    n = gx.size
    # A pixel centred at offset d from the star: the star at -d from pixel [0, 0].
    vals = psf.draw(
        -gx.ravel(), -gy.ravel(), x0_px=np.zeros(n, int), y0_px=np.zeros(n, int), nx=1, ny=1
    )
    return vals.reshape(gx.shape)


SIGMAS = np.array([[0.9, 1.1, 1.3], [1.0, 1.2, 1.5], [1.1, 1.4, 1.8]])  # [y, x] nodes


@pytest.fixture(scope="module")
def grid_psf() -> SampledPSF:
    stamps = np.array([[_gaussian_epsf(s) for s in row] for row in SIGMAS])
    return SampledPSF(
        stamps,
        oversampling=OVERSAMPLING,
        node_x=[100.0, 500.0, 900.0],
        node_y=[200.0, 500.0, 800.0],
        coordinates="px",
    )


def _draw(psf, x_px, y_px, *, nx=15):
    x = np.atleast_1d(np.asarray(x_px, float))
    y = np.atleast_1d(np.asarray(y_px, float))
    n = x.size
    x0 = np.floor(x).astype(int) - nx // 2
    y0 = np.floor(y).astype(int) - nx // 2
    nan = np.zeros(n)
    field = FieldPositions(nan, nan, nan, x, y)
    return psf.draw(x, y, x0_px=x0, y0_px=y0, nx=nx, ny=nx, field=field), x0, y0


@pytest.mark.parametrize(("iy", "ix"), [(0, 0), (1, 1), (2, 1), (0, 2)])
def test_grid_reproduces_a_node_exactly(grid_psf, iy, ix):
    # A star exactly at a node (there its bilinear weight is 1): each pixel's
    # value is the node's sample at that offset (the B-spline interpolant
    # passes through the samples).
    x = grid_psf.node_x[ix]
    y = grid_psf.node_y[iy]
    stamp, x0, y0 = _draw(grid_psf, x, y, nx=11)
    cols = np.arange(11) + x0[0]
    rows = np.arange(11) + y0[0]
    # Pixel offsets from the star, in samples.
    sx = np.rint((cols - x) * OVERSAMPLING).astype(int) + HALF
    sy = np.rint((rows - y) * OVERSAMPLING).astype(int) + HALF
    ref = _gaussian_epsf(SIGMAS[iy, ix])[np.ix_(sy, sx)]
    assert np.max(np.abs(stamp[0] - ref)) <= 1e-12


def _second_moment(stamp, x, x0):
    cols = np.arange(stamp.shape[-1]) + x0
    w = stamp.sum(axis=0)
    return float((w * (cols - x) ** 2).sum() / w.sum())


def test_grid_is_smooth_and_monotone_between_nodes(grid_psf):
    # Along the row y = 500 from node x=100 (sigma 1.0) to x=900 (sigma 1.5).
    xs = np.linspace(100.0, 900.0, 81) + 0.37
    stamps, x0, _ = _draw(grid_psf, xs, np.full(xs.size, 500.0))
    m2 = np.array([_second_moment(s, x, a) for s, x, a in zip(stamps, xs, x0, strict=True)])
    # Continuous: neighbours 10 px apart differ by a tiny fraction of the range;
    # no jump across the middle node (x = 500, between samples 39 and 41).
    steps = np.diff(m2)
    assert np.all(steps > 0)  # the width grows monotonically toward sigma 1.5
    assert np.max(steps) <= 3 * np.median(steps)
    # The end points are the nodes' pixel-integrated Gaussians: sigma^2 + 1/12.
    assert m2[0] == pytest.approx(1.0**2 + 1 / 12, rel=2e-3)
    assert m2[-1] == pytest.approx(1.5**2 + 1 / 12, rel=2e-3)
    # Halfway between two nodes the stamp is the mean of theirs.
    mid, _, _ = _draw(grid_psf, 300.0, 500.0)
    a, _, _ = _draw(grid_psf, 100.0, 500.0)
    b, _, _ = _draw(grid_psf, 500.0, 500.0)
    assert np.max(np.abs(mid - 0.5 * (a + b))) <= 1e-12


def test_grid_fits_round_trip(tmp_path, grid_psf, seed_camera):
    path = write_psf_fits(grid_psf, tmp_path / "grid.fits", header={"LENS": "test"})
    back = read_psf_fits(path)
    assert back.node_x.tolist() == grid_psf.node_x.tolist()
    np.testing.assert_allclose(back.stamps, grid_psf.stamps, rtol=1e-12, atol=1e-15)
    psf = psf_from_spec(str(path))
    assert isinstance(psf, GridPSF)
    bound = psf.for_camera(seed_camera)
    s1, _, _ = _draw(bound, 321.3, 654.7)
    s2, _, _ = _draw(grid_psf, 321.3, 654.7)
    assert np.max(np.abs(s1 - s2)) <= 1e-12


def test_grid_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        psf_from_spec(str(tmp_path / "missing.fits"))
    bad = tmp_path / "bad.fits"
    from astropy.io import fits

    fits.PrimaryHDU(np.ones((9, 9))).writeto(bad)
    with pytest.raises(ConfigError, match="OVERSAMP"):
        psf_from_spec(str(bad))
    with pytest.raises(ConfigError, match="psf must be one of"):
        psf_from_spec("airy")
