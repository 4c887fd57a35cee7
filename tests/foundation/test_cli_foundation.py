"""The CLI's foundation commands and its error contract (exit 2, one line, no traceback)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from startrack import __version__
from startrack.catalog import Catalog


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "startrack", *args], capture_output=True, text=True, timeout=120
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, fragment: str) -> None:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert fragment in lines[0]


def test_version():
    proc = run_cli("--version")
    assert proc.returncode == 0
    assert proc.stdout.strip() == f"startrack {__version__}"


def test_camera_show_json_is_seed_sensor():
    proc = run_cli("camera", "show", "--json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert data["camera"]["f_mm"] == 43.3
    assert data["camera"]["x0_mm"] == 0.075
    assert data["derived"]["fov_deg"] == pytest.approx(20.1155, abs=1e-3)


def test_camera_show_reads_toml(tmp_path):
    path = tmp_path / "cam.toml"
    path.write_text("width_px = 640\nheight_px = 480\npitch_mm = 0.005\nf_mm = 16.0\n")
    data = json.loads(run_cli("camera", "show", "--camera", str(path), "--json").stdout)
    assert data["camera"]["width_px"] == 640
    assert data["derived"]["fov_deg"] == pytest.approx(
        2 * np.degrees(np.arctan(640 * 0.005 / 2 / 16.0)), abs=1e-6
    )


def test_catalog_cone_json_matches_library():
    proc = run_cli(
        "catalog",
        "cone",
        "--ra-deg",
        "83.8",
        "--dec-deg",
        "-1.2",
        "--radius-deg",
        "3",
        "--mag-limit",
        "5",
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    direct = Catalog.load(mag_limit=5).cone(ra_deg=83.8, dec_deg=-1.2, radius_deg=3)
    assert data["n_stars"] == len(direct)
    assert [s["hip"] for s in data["stars"]] == direct.hip.tolist()
    assert data["epoch_jyear"] == 2026.0


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (("camera", "show", "--bogus"), "unrecognized arguments: --bogus"),
        (
            ("catalog", "cone", "--ra-deg", "0", "--dec-deg", "-95", "--radius-deg", "1"),
            "--dec-deg must be within [-90, 90], got -95",
        ),
        (
            ("catalog", "cone", "--ra-deg", "x", "--dec-deg", "0", "--radius-deg", "1"),
            "must be a number",
        ),
        (("camera", "show", "--camera", "/nonexistent/cam.toml"), "camera file not found"),
        (("frobnicate",), "invalid choice"),
    ],
)
def test_bad_input_one_line_exit_2(args, fragment):
    assert_one_line_error(run_cli(*args), fragment)


def test_malformed_toml(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("f_mm = \n")
    assert_one_line_error(run_cli("camera", "show", "--camera", str(path)), "malformed TOML")
    path.write_text("width_px = 10\nheight_px = 10\npitch_mm = 0.01\nf_mm = 5\nfoo = 1\n")
    assert_one_line_error(run_cli("camera", "show", "--camera", str(path)), "unknown camera key")
