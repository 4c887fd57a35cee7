"""``startrack identify`` and ``startrack solve`` on files, and on the real-sky frames."""

from __future__ import annotations

import json

import numpy as np
import pytest

from startrack.attitude import from_radec_roll
from startrack.cli.main import main
from startrack.identify.simulate import FieldConfig, simulate_field

JSON_KEYS = {
    "status",
    "ra_deg",
    "dec_deg",
    "roll_deg",
    "q_cam_from_icrs_xyzw",
    "fov_deg",
    "n_matches",
    "matches",
    "time_ms",
}


@pytest.fixture(scope="module")
def stars_file(tmp_path_factory, catalog, seed_camera):
    truth = from_radec_roll(10.0, 41.0, -20.0)
    field = simulate_field(catalog, seed_camera, truth, config=FieldConfig(), rng=5)
    table = field.to_table()
    table.meta["width_px"] = seed_camera.width_px
    table.meta["height_px"] = seed_camera.height_px
    path = tmp_path_factory.mktemp("id") / "stars.ecsv"
    table.write(path, format="ascii.ecsv")
    return path, field


def test_identify_cli_json(stars_file, capsys, tmp_path):
    path, field = stars_file
    out = tmp_path / "id.json"
    code = main(["identify", str(path), "--camera", "seed", "--json", "--out", str(out)])
    assert code == 0
    d = json.loads(capsys.readouterr().out)
    assert set(d) >= JSON_KEYS
    assert d["status"] == "identified"
    assert d["ra_deg"] == pytest.approx(10.0, abs=0.01)
    assert d["dec_deg"] == pytest.approx(41.0, abs=0.01)
    assert d["roll_deg"] == pytest.approx(-20.0, abs=0.01)
    hips = {m["centroid_index"]: m["hip"] for m in d["matches"]}
    assert all(field.hip[i] == h for i, h in hips.items())
    assert json.loads(out.read_text())["n_matches"] == d["n_matches"]


def test_identify_cli_fov_only_and_prior(stars_file, capsys):
    path, _ = stars_file
    # Square pixels, principal point at the centre, FOV 3 % off: the scale is found.
    code = main(["identify", str(path), "--fov-deg", "19.5", "--json"])
    assert code == 0
    d = json.loads(capsys.readouterr().out)
    assert d["status"] == "identified"
    assert d["fov_deg"] == pytest.approx(2 * np.degrees(np.arctan(512 * 0.015 / 43.3)), rel=3e-3)
    code = main(
        [
            "identify",
            str(path),
            "--camera",
            "seed",
            "--prior-ra-deg",
            "10.5",
            "--prior-dec-deg",
            "41",
            "--prior-roll-deg",
            "-20",
            "--json",
        ]
    )
    assert code == 0
    assert json.loads(capsys.readouterr().out)["mode"] == "tracking"


def test_identify_cli_errors(stars_file, capsys, tmp_path):
    path, _ = stars_file
    assert main(["identify", str(tmp_path / "missing.ecsv"), "--camera", "seed"]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["identify", str(path), "--camera", "seed", "--prior-ra-deg", "3"]) == 2
    assert "together" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["identify", str(path), "--camera", "seed", "--fov-deg", "10"])
    assert exc.value.code == 2


@pytest.mark.realsky
def test_solve_real_frames(realsky_dir, capsys):
    """Every real frame is solved from its approximate FOV alone; checks are physical.

    No solutions ship with the frames, so a solution is accepted when it is
    overwhelmingly unlikely to be chance (false-match bound), many stars
    agree to a fraction of a pixel, and the solved FOV is the nominal one to
    a few percent.
    """
    frames = sorted(p for p in realsky_dir.iterdir() if p.suffix in (".tiff", ".jpg"))
    assert frames
    for frame in frames:
        fov = 11.4 if frame.suffix == ".tiff" else 10.0
        code = main(["solve", str(frame), "--fov-deg", str(fov), "--json"])
        d = json.loads(capsys.readouterr().out)
        assert code == 0, (frame.name, d["message"])
        assert d["n_matches"] >= 6, frame.name
        assert d["false_match_probability"] <= 1e-6, frame.name  # the acceptance bound
        assert d["fov_deg"] == pytest.approx(fov, rel=0.05), frame.name
        plate_arcsec = d["fov_deg"] * 3600 / (1024 if frame.suffix == ".tiff" else 512)
        assert d["residual_rms_arcsec"] < plate_arcsec, frame.name
    # The two named fields are where their names say.
    orion = json.loads(
        (
            main(["solve", str(realsky_dir / "orion_belt.jpg"), "--fov-deg", "10", "--json"]),
            capsys.readouterr().out,
        )[1]
    )
    assert abs(orion["ra_deg"] - 83.9) < 5 and abs(orion["dec_deg"] + 1.0) < 5
