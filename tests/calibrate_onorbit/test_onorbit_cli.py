"""``startrack calibrate onorbit`` and ``reproduce-paper``: flags, JSON keys, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from startrack.calibrate.onorbit import simulate_matches
from startrack.camera import Camera
from startrack.cli.main import main


@pytest.fixture(scope="module")
def matches_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("onorbit") / "matches.ecsv"
    simulate_matches(150, rng=61).matches.write(path)
    return path


@pytest.mark.parametrize("method", ["ekf", "paper-ekf", "lse", "batch"])
def test_onorbit_json_and_outputs(method, matches_file, tmp_path, capsys):
    out = tmp_path / "cal.toml"
    plot = tmp_path / "conv.png"
    init = tmp_path / "init.toml"
    Camera.seed_initial_guess().to_toml(init)
    code = main(
        [
            "calibrate", "onorbit", str(matches_file), "--initial", str(init),
            "--method", method, "--out", str(out), "--plot", str(plot), "--json",
        ]
    )  # fmt: skip
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert data["method"] == method
    cam = Camera.from_toml(out)
    # 150 frames: f within a few 1e-3 mm of 43.3 even for per-frame LSE medians.
    assert abs(cam.f_mm - 43.3) < 0.01
    assert abs(data["estimate"]["f_mm"] - cam.f_mm) < 1e-9
    assert plot.stat().st_size > 1000
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_onorbit_errors_are_one_line(tmp_path, capsys):
    assert main(["calibrate", "onorbit", str(tmp_path / "missing.ecsv")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("startrack: error:") and err.count("\n") == 1
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", "onorbit", "x.ecsv", "--method", "kalman"])
    assert exc.value.code == 2


def test_reproduce_paper_json_contract(tmp_path, capsys):
    code = main(
        [
            "calibrate", "reproduce-paper", "--frames", "60", "--runs", "2", "--seed", "3",
            "--out", str(tmp_path), "--no-progress", "--json",
        ]
    )  # fmt: skip
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data["methods"]) == {"lse", "paper-ekf", "ekf", "batch"}
    for entry in data["methods"].values():
        for key in ("x0_err_px", "y0_err_px", "f_err_mm", "seconds"):
            assert np.isfinite(entry[key])
    assert set(data["crb"]) >= {"x0_px", "y0_px", "f_mm"}
    assert data["paper"]["ekf_error"]["f_mm"] == 0.0293
    assert data["frames"] == 60 and data["runs"] == 2
    for name in ("reproduce.json", "table.md", "fig4_estimates.png", "fig5_errors.png"):
        assert (tmp_path / name).stat().st_size > 0
