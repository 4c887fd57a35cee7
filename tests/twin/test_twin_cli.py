"""``startrack twin``: bad input gives one line and exit code 2, nothing half-written."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.cli.main import main


@pytest.fixture(scope="module")
def flat_frame(tmp_path_factory):
    """A starless 16-bit frame of the seed camera's size, with no gain recorded."""
    from startrack.frames import Frame, write_frame

    d = tmp_path_factory.mktemp("twin_cli")
    rng = np.random.default_rng(0)
    image = (1000 + rng.normal(0, 10, (1024, 1024))).astype(np.uint16)
    path = d / "flat.fits"
    write_frame(Frame(image=image, units="adu"), path, sidecar=False)
    return d, path


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--psf", "psf.fits"], "--psf psf.fits: no such PSF grid file"),
        (["--psf", "airy"], "--psf must be one of gaussian, moffat or a PSF grid .fits file"),
        (["--time", "yesterday"], "is not an ISO 8601 time"),
        ([], "the gain is unknown"),
        (["--photon-transfer", "missing.tiff"], "frame not found: missing.tiff"),
    ],
)
def test_bad_input_one_line_exit_2(flat_frame, capsys, extra, message):
    d, path = flat_frame
    code = main(["twin", str(path), "--camera", "seed", "--out", str(d / "out"), *extra])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err
    assert len(err.strip().splitlines()) == 1
    assert not (d / "out" / "comparison.json").exists()


def test_unidentifiable_frame_exit_2(flat_frame, capsys):
    d, path = flat_frame
    code = main(
        ["twin", str(path), "--camera", "seed", "--gain-e-per-adu", "2", "--out", str(d / "o2")]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "not identified" in err
    assert not (d / "o2" / "twin.fits").exists()


def test_missing_frame_exit_2(tmp_path, capsys):
    code = main(["twin", str(tmp_path / "nope.fits"), "--camera", "seed", "--out", str(tmp_path)])
    assert code == 2
    assert "frame not found" in capsys.readouterr().err
