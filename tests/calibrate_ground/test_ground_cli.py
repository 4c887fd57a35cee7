"""``startrack calibrate ground``: flags, JSON contract, output files, truth beside estimate."""

from __future__ import annotations

import importlib.util
import json
import math

import pytest

from startrack.calibrate.ground import GroundConfig
from startrack.camera import Camera
from startrack.cli.calibrate_ground import register_ground
from startrack.cli.main import ArgumentParser


def _run(argv, capsys):
    parser = ArgumentParser(prog="startrack calibrate")
    sub = parser.add_subparsers(
        dest="calibrate_command", required=True, parser_class=ArgumentParser
    )
    register_ground(sub)
    args = parser.parse_args(argv)
    code = args.func(args)
    return code, capsys.readouterr()


def _steps(payload):
    return {s["method"]: s for s in payload["steps"]}


def test_all_json_recovers_truth(capsys, tmp_path, shrinking_sigma_px):
    code, out = _run(["ground", "all", "--json", "--out", str(tmp_path)], capsys)
    assert code == 0
    payload = json.loads(out.out)
    assert set(payload) == {"steps", "camera"}
    steps = _steps(payload)
    assert list(steps) == ["principal-point", "focal-length", "tilt", "distortion"]
    for s in payload["steps"]:
        assert set(s) == {"method", "estimate", "truth"}
    pp = steps["principal-point"]
    assert abs(pp["estimate"]["x_px"] - pp["truth"]["x_px"]) < 0.05
    assert abs(pp["estimate"]["y_px"] - pp["truth"]["y_px"]) < 0.05
    cfg = GroundConfig()
    shrink_sigma = shrinking_sigma_px(
        cfg.truth,
        sigma_px=cfg.sigma_px,
        n_frames=cfg.n_frames,
        n_positions=4,
        wobble_arcsec=cfg.wobble_arcsec,
        angle_error_arcsec=cfg.angle_error_arcsec,
        misalignment_arcsec=cfg.misalignment_arcsec,
    )
    for axis in ("x_px", "y_px"):
        # 4 sigma = 0.073 px per axis (the target is 0.2 px).
        assert abs(pp["estimate"]["shrinking"][axis] - pp["truth"][axis]) < 4 * shrink_sigma
    fl = steps["focal-length"]
    assert fl["estimate"]["f_mm"] == pytest.approx(43.3, abs=0.005)
    ds = steps["distortion"]
    assert ds["estimate"]["k1_per_mm2"] == pytest.approx(ds["truth"]["k1_per_mm2"], rel=0.05)
    assert ds["truth"]["corner_distortion_px"] == pytest.approx(2.0, rel=1e-6)
    cam = payload["camera"]
    assert cam["model"] == "pinhole-radial"
    assert cam["f_mm"] == pytest.approx(43.3, abs=0.005)
    assert cam["x0_mm"] == pytest.approx(0.075, abs=0.05 * 0.015)
    assert cam["y0_mm"] == pytest.approx(0.045, abs=0.05 * 0.015)
    # The written camera round-trips through Camera.from_toml with the same keys.
    written = Camera.from_toml(tmp_path / "camera.toml")
    assert {"model", *written.to_dict()} == set(cam)
    assert written.f_mm == pytest.approx(cam["f_mm"])
    for name in (
        "report.md",
        "steps.json",
        "principal_point_circle.png",
        "distortion_quiver.png",
        "tilt.png",
    ):
        assert (tmp_path / name).stat().st_size > 0


def test_text_output_prints_truth_beside_estimate(capsys):
    code, out = _run(["ground", "principal-point", "--frames", "3"], capsys)
    assert code == 0
    assert "estimate" in out.out and "truth" in out.out
    assert "principal-point" in out.out and "x_px" in out.out


def test_coefficient_writes_polynomial_camera(capsys, tmp_path):
    code, out = _run(
        ["ground", "coefficient", "--order", "3", "--json", "--out", str(tmp_path)], capsys
    )
    assert code == 0
    payload = json.loads(out.out)
    assert payload["camera"]["model"] == "polynomial"
    assert payload["camera"]["order"] == 3
    assert len(payload["camera"]["kx"]) == 10
    est = payload["steps"][0]["estimate"]
    assert est["central_rms_px"] < 0.1
    assert (tmp_path / "coefficient_residual_radius.png").exists()
    assert 'model = "polynomial"' in (tmp_path / "camera.toml").read_text()


def test_field_reports_both_numbers(capsys):
    code, out = _run(["ground", "field", "--json"], capsys)
    assert code == 0
    est = json.loads(out.out)["steps"][0]["estimate"]
    assert est["bias_px"] > 2 * est["modelled_px"]
    assert math.isfinite(est["modelled_px"])


def test_truth_camera_flag(capsys, tmp_path):
    truth = Camera.seed_default().replace(f_mm=40.0)
    truth.to_toml(tmp_path / "t.toml")
    code, out = _run(
        ["ground", "focal-length", "--json", "--truth-camera", str(tmp_path / "t.toml")], capsys
    )
    assert code == 0
    fl = json.loads(out.out)["steps"][0]
    assert fl["truth"]["f_mm"] == 40.0
    assert fl["estimate"]["f_mm"] == pytest.approx(40.0, abs=0.005)


@pytest.mark.parametrize(
    "argv",
    [
        ["ground", "nonsense"],
        ["ground", "all", "--frames", "0"],
        ["ground", "all", "--noise-px", "-1"],
    ],
)
def test_bad_flags_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        _run(argv, capsys)
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


@pytest.mark.skipif(
    importlib.util.find_spec("startrack.cli.calibrate") is None,
    reason="cli/calibrate.py (on-orbit engineer) not present yet",
)
def test_through_the_main_entry_point(capsys):
    from startrack.cli.main import main

    assert main(["calibrate", "ground", "principal-point", "--frames", "2", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["steps"][0]["method"] == "principal-point"


def test_missing_truth_camera_is_a_one_line_error(capsys):
    from startrack.errors import CameraError

    with pytest.raises(CameraError, match="not found"):
        _run(["ground", "all", "--truth-camera", "/nonexistent.toml"], capsys)


def test_all_with_tilted_detector(capsys, tmp_path):
    from startrack.calibrate.ground.equipment import seed_truth_camera

    truth = seed_truth_camera().replace(
        tilt_rad=math.radians(0.5), tilt_azimuth_rad=math.radians(40.0)
    )
    truth.to_toml(tmp_path / "tilted.toml")
    code, out = _run(
        ["ground", "all", "--json", "--truth-camera", str(tmp_path / "tilted.toml")], capsys
    )
    assert code == 0
    steps = _steps(json.loads(out.out))
    tilt = steps["tilt"]["estimate"]
    for est in (tilt, tilt["star_pair"], tilt["combined"]):
        assert est["tilt_deg"] == pytest.approx(0.5, rel=0.2)
        assert abs((est["tilt_azimuth_deg"] - 40.0 + 180) % 360 - 180) < 10.0
    assert tilt["applied"] is True
    # Zero-radius extrapolation keeps the principal point unbiased by the tilt.
    pp = steps["principal-point"]
    assert abs(pp["estimate"]["x_px"] - pp["truth"]["x_px"]) < 0.05
    assert abs(pp["estimate"]["y_px"] - pp["truth"]["y_px"]) < 0.05
    ds = steps["distortion"]
    assert ds["estimate"]["k1_per_mm2"] == pytest.approx(ds["truth"]["k1_per_mm2"], rel=0.05)
    assert ds["estimate"]["f_mm"] == pytest.approx(43.3, abs=0.005)
