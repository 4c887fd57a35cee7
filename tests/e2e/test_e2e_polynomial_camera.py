"""A coefficient (eq. 2) camera from ``calibrate ground coefficient`` works with every --camera.

calibrate ground coefficient (camera.toml, ``model = "polynomial"``) -> render
--camera -> centroid -> solve --camera / identify --camera, and run / dataset
--camera; commands that need the pinhole's parameters refuse it in one line.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from startrack.camera import PolynomialCamera, load_camera
from startrack.centroid import read_stars
from startrack.cli.main import main
from startrack.frames import read_frame

RA_DEG, DEC_DEG, ROLL_DEG = 83.8, -5.4, 30.0
# Probability that the attitude test fails by chance when the code is right.
_FALSE_ALARM = 1e-4


@pytest.fixture(scope="module")
def poly_toml(tmp_path_factory):
    out = tmp_path_factory.mktemp("ground")
    argv = ["calibrate", "ground", "coefficient", "--no-progress", "--json"]
    code = main([*argv, "--out", str(out)])
    assert code == 0
    return out / "camera.toml"


@pytest.fixture(scope="module")
def rendered(poly_toml, tmp_path_factory):
    d = tmp_path_factory.mktemp("chain")
    frame_path = d / "frame.fits"
    argv = ["render", "--ra-deg", str(RA_DEG), "--dec-deg", str(DEC_DEG)]
    argv += ["--roll-deg", str(ROLL_DEG), "--camera", str(poly_toml), "--seed", "3"]
    assert main([*argv, "--out", str(frame_path)]) == 0
    stars_path = d / "stars.ecsv"
    assert main(["centroid", str(frame_path), "--out", str(stars_path)]) == 0
    return frame_path, stars_path


def test_ground_toml_is_a_polynomial_camera(poly_toml):
    cam = load_camera(poly_toml)
    assert isinstance(cam, PolynomialCamera)
    assert (cam.order, cam.surface, cam.width_px, cam.height_px) == (2, "direction", 1024, 1024)


def test_rendered_frame_carries_the_polynomial_camera(poly_toml, rendered):
    frame_path, _ = rendered
    cam = load_camera(poly_toml)
    frame = read_frame(frame_path)
    assert frame.camera == cam  # through the sidecar
    frame_path.with_suffix(".json").unlink()
    assert read_frame(frame_path).camera == cam  # through the FITS file alone
    # The truth positions are the camera's projection of the truth attitude.
    stars = frame.stars
    x, y, _ = cam.vector_to_pixel(_icrs(stars) @ frame.attitude.as_matrix().T)
    np.testing.assert_allclose(x, stars["x_px"], atol=1e-6)
    np.testing.assert_allclose(y, stars["y_px"], atol=1e-6)


def _icrs(stars) -> np.ndarray:
    ra, dec = np.radians(stars["ra_deg"]), np.radians(stars["dec_deg"])
    return np.column_stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])


def _attitude_chi2(cam, result: dict, stars, truth: Rotation) -> float:
    """Mahalanobis distance of the attitude error under the centroid noise (3 dof).

    QUEST measurement model (Shuster 1981): a unit vector measured with
    isotropic angular noise sigma gives the attitude information
    ``(I - b b^T) / sigma^2``; sigma is each matched star's ``sigma_px`` from
    the centroider converted with the camera's plate scale.
    """
    idx = np.array([m["centroid_index"] for m in result["matches"]])
    x = np.asarray(stars["x_px"])[idx]
    y = np.asarray(stars["y_px"])[idx]
    sigma_rad = np.asarray(stars["sigma_px"])[idx] * cam.pitch_mm / cam.f_mm
    b = cam.pixel_to_vector(x, y)
    info = np.einsum("n,nij->ij", 1.0 / sigma_rad**2, np.eye(3) - b[:, :, None] * b[:, None, :])
    est = Rotation.from_quat(result["q_cam_from_icrs_xyzw"])
    err = (est * truth.inv()).as_rotvec()  # small rotation in the camera frame
    return float(err @ info @ err)


@pytest.mark.parametrize("command", ["solve", "identify"])
def test_solve_with_the_polynomial_camera(poly_toml, rendered, tmp_path, capsys, command):
    frame_path, stars_path = rendered
    cam = load_camera(poly_toml)
    out = tmp_path / "id.json"
    target = frame_path if command == "solve" else stars_path
    assert main([command, str(target), "--camera", str(poly_toml), "--out", str(out)]) == 0
    capsys.readouterr()
    result = json.loads(out.read_text())
    assert result["status"] == "identified"
    frame = read_frame(frame_path)
    truth_hip = {int(h) for h in frame.stars["hip"]}
    assert all(m["hip"] in truth_hip for m in result["matches"])
    assert result["n_matches"] >= 20
    # The solved attitude agrees with the rendered truth within the centroid noise:
    # chi-square with 3 dof below its 1 - 1e-4 quantile (about 4.6 sigma).
    stars = read_stars(stars_path)
    assert _attitude_chi2(cam, result, stars, frame.attitude) < chi2.ppf(1 - _FALSE_ALARM, 3)


def test_run_and_dataset_take_the_polynomial_camera(poly_toml, tmp_path, capsys):
    ds = tmp_path / "ds"
    argv = ["dataset", "--camera", str(poly_toml), "--frames", "1", "--out", str(ds)]
    assert main([*argv, "--format", "png", "--no-progress", "--json"]) == 0
    assert read_frame(ds / "frame_000000.png").camera == load_camera(poly_toml)
    capsys.readouterr()
    argv = ["run", "--source", f"dir:{ds}", "--camera", str(poly_toml), "--frames", "1"]
    assert main([*argv, "--out", str(tmp_path / "run"), "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)["summary"]
    assert summary["identified"] == 1 and summary["correct"] == 1 and summary["wrong_stars"] == 0


@pytest.mark.parametrize(
    ("argv", "needs"),
    [
        (["calibrate", "onorbit", "MATCHES", "--initial", "POLY"], "calibrate onorbit --initial"),
        (["calibrate", "onorbit", "MATCHES", "--truth", "POLY"], "calibrate onorbit --truth"),
        (["calibrate", "ground", "all", "--truth-camera", "POLY"], "--truth-camera"),
        (["run", "--calibrate", "ekf", "--camera", "POLY", "--frames", "1"], "run --calibrate"),
        (["dataset", "--vary", "f_mm=43:44", "--camera", "POLY", "--frames", "1"], "--vary f_mm"),
    ],
)
def test_commands_needing_a_pinhole_refuse_it_in_one_line(
    poly_toml, tmp_path, capsys, argv, needs
):
    matches = tmp_path / "matches.ecsv"
    matches.write_text("# %ECSV 1.0\n")  # never read: the camera is refused first
    out = tmp_path / "out"
    argv = [str(poly_toml) if a == "POLY" else str(matches) if a == "MATCHES" else a for a in argv]
    if argv[0] in ("run", "dataset"):
        argv += ["--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert needs in err and "'pinhole-radial'" in err and "'polynomial'" in err
    assert not out.exists()  # nothing written
