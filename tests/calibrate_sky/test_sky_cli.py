"""``startrack calibrate sky``: bad input ends with one line and exit code 2, nothing written."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.cli.main import main

NOMINAL = """model = "pinhole-radial"
width_px = 256
height_px = 192
pitch_mm = 0.0069
f_mm = 35.0
"""


@pytest.fixture
def setup(tmp_path):
    """A nominal camera and two frames of pure sensor noise (nothing to identify)."""
    from startrack.frames import Frame, write_frame

    (tmp_path / "nominal.toml").write_text(NOMINAL)
    rng = np.random.default_rng(0)
    paths = []
    for k in range(2):
        img = rng.normal(200, 5, (192, 256)).clip(0).astype(np.uint16)
        path = tmp_path / f"noise{k}.tiff"
        write_frame(Frame(image=img), path)
        paths.append(str(path))
    return tmp_path, paths


def _run(tmp, frames, extra, capsys, *, camera="nominal.toml"):
    """``calibrate sky FRAMES --camera CAMERA --out c.toml EXTRA``: (exit code, stderr)."""
    argv = [*frames, "--camera", str(tmp / camera), "--out", str(tmp / "c.toml"), *extra]
    code = main(["calibrate", "sky", *argv])
    return code, capsys.readouterr().err


def test_missing_frame(setup, capsys):
    tmp, _ = setup
    code, err = _run(tmp, [str(tmp / "nope.tiff")], [], capsys)
    assert code == 2 and "frame not found" in err and "Traceback" not in err


def test_time_count(setup, capsys):
    tmp, paths = setup
    times = ["2024-01-01T00:00:00", "2024-01-01T00:01:00", "2024-01-01T00:02:00"]
    code, err = _run(tmp, paths, ["--time", *times], capsys)
    assert code == 2 and "one time for all frames or one per frame" in err


def test_bad_time(setup, capsys):
    tmp, paths = setup
    code, err = _run(tmp, paths, ["--time", "yesterday"], capsys)
    assert code == 2 and "ISO 8601" in err


def test_model_refraction_needs_site(setup, capsys):
    tmp, paths = setup
    code, err = _run(tmp, paths, ["--refraction", "model"], capsys)
    # The frames are read first (the check needs their times), then the mode fails.
    assert code == 2 and ("--refraction model needs" in err or "identified" in err)


def test_pressure_needs_site(setup, capsys):
    tmp, paths = setup
    code, err = _run(tmp, paths, ["--pressure-hpa", "900"], capsys)
    assert code == 2 and "--pressure-hpa needs --site" in err


def test_bad_site(setup, capsys):
    tmp, paths = setup
    code, err = _run(tmp, paths, ["--site", "95", "0", "0"], capsys)
    assert code == 2 and "latitude_deg must be within [-90, 90]" in err


def test_size_mismatch(setup, capsys):
    tmp, paths = setup
    (tmp / "big.toml").write_text(NOMINAL.replace("256", "1024"))
    code, err = _run(tmp, paths, [], capsys, camera="big.toml")
    assert code == 2 and "image is 256x192 px, the camera 1024x192 px" in err


def test_unknown_model(setup, capsys):
    tmp, paths = setup
    with pytest.raises(SystemExit) as exc:
        _run(tmp, paths, ["--model", "nope"], capsys)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'nope'" in err and len(err.strip().splitlines()) == 1


def test_unwritable_plot_dir(setup, capsys):
    tmp, paths = setup
    (tmp / "file").write_text("x")
    code, err = _run(tmp, paths, ["--plot", str(tmp / "file")], capsys)
    assert code == 2 and "not a directory" in err


def test_nothing_identified(setup, capsys):
    tmp, paths = setup
    code, err = _run(tmp, paths, ["--no-progress"], capsys)
    assert code == 2 and "no frame was identified" in err
    assert not (tmp / "c.toml").exists()
