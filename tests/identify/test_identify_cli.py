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


#: The named object of each JPEG (Hipparcos numbers): Alcyone (eta Tau), Alnilam (eps Ori).
NAMED = {"pleiades.jpg": 17702, "orion_belt.jpg": 26311}


def _solve_json(main, capsys, *argv) -> dict:
    code = main(["solve", *map(str, argv), "--json"])
    d = json.loads(capsys.readouterr().out)
    assert code == 0, (argv, d["message"])
    return d


def _real_frames(realsky_dir):
    frames = sorted(p for p in realsky_dir.iterdir() if p.suffix in (".tiff", ".jpg"))
    assert len(frames) == 10
    return frames


@pytest.mark.realsky
def test_solve_real_frames(realsky_dir, capsys):
    """Every real frame is solved from its approximate FOV alone; checks are physical.

    A solution must be overwhelmingly unlikely to be chance (false-match
    bound), many stars must agree to a fraction of a pixel, and the solved FOV
    must be the nominal one to a few percent.
    """
    for frame in _real_frames(realsky_dir):
        fov = 11.4 if frame.suffix == ".tiff" else 10.0
        d = _solve_json(main, capsys, frame, "--fov-deg", fov)
        assert d["n_matches"] >= 6, frame.name
        assert d["false_match_probability"] <= 1e-6, frame.name  # the acceptance bound
        assert d["fov_deg"] == pytest.approx(fov, rel=0.05), frame.name
        plate_arcsec = d["fov_deg"] * 3600 / (1024 if frame.suffix == ".tiff" else 512)
        assert d["residual_rms_arcsec"] < plate_arcsec, frame.name


@pytest.mark.realsky
def test_named_objects_in_the_solved_fields(realsky_dir, capsys, catalog):
    """Alcyone and Alnilam project inside their frames through the solved attitude.

    Independent reference: the Hipparcos position of the named star (not the
    solver's output), projected with the solved attitude and field of view;
    both are bright (Hp < 3.1), so the identified list must contain them.
    """
    from startrack.attitude import from_radec_roll
    from startrack.camera import Camera

    for name, hip in NAMED.items():
        d = _solve_json(main, capsys, realsky_dir / name, "--fov-deg", 10.0)
        star = catalog[catalog.index_of([hip])]
        assert float(star.mag[0]) < 3.1
        cam = Camera.from_fov(fov_deg=d["fov_deg"], width_px=512, height_px=512, pitch_mm=1.0)
        rot = from_radec_roll(d["ra_deg"], d["dec_deg"], d["roll_deg"])
        x, y, inside = cam.vector_to_pixel(rot.apply(star.vectors))
        assert bool(inside[0]), (name, float(x[0]), float(y[0]))
        assert hip in {m["hip"] for m in d["matches"]}, name
        # Its matched centroid is where the catalog puts it (to the fit's residual).
        m = next(m for m in d["matches"] if m["hip"] == hip)
        assert np.hypot(m["x_px"] - x[0], m["y_px"] - y[0]) < 3.0, name


@pytest.mark.realsky
def test_blind_solve_real_frames(realsky_dir, capsys):
    """``solve --fov-range-deg 5 30`` with no other hint: the same field as the known-FOV solve.

    The fitted FOV must agree with the known-FOV solve within 0.5 % (issue
    16), and the boresight within a pixel.
    """
    for frame in _real_frames(realsky_dir):
        fov = 11.4 if frame.suffix == ".tiff" else 10.0
        ref = _solve_json(main, capsys, frame, "--fov-deg", fov)
        d = _solve_json(main, capsys, frame, "--fov-range-deg", 5, 30)
        assert d["fov_deg"] == pytest.approx(ref["fov_deg"], rel=5e-3), frame.name
        width = 1024 if frame.suffix == ".tiff" else 512
        sep_deg = np.degrees(
            np.arccos(
                np.clip(
                    np.sin(np.radians(d["dec_deg"])) * np.sin(np.radians(ref["dec_deg"]))
                    + np.cos(np.radians(d["dec_deg"]))
                    * np.cos(np.radians(ref["dec_deg"]))
                    * np.cos(np.radians(d["ra_deg"] - ref["ra_deg"])),
                    -1,
                    1,
                )
            )
        )
        assert sep_deg < ref["fov_deg"] / width, frame.name
        assert d["false_match_probability"] <= 1e-6, frame.name


@pytest.mark.realsky
def test_solve_several_frames_in_one_process(realsky_dir, capsys):
    """``solve F1 F2 --json``: one JSON object per frame, each naming its frame."""
    frames = [realsky_dir / "orion_belt.jpg", realsky_dir / "pleiades.jpg"]
    code = main(["solve", *map(str, frames), "--fov-range-deg", "5", "30", "--json"])
    records = json.loads(capsys.readouterr().out)
    assert code == 0
    assert [r["frame"] for r in records] == [str(f) for f in frames]
    assert all(r["status"] == "identified" and set(r) >= JSON_KEYS for r in records)


def test_identify_cli_blind(stars_file, capsys, seed_camera):
    """``identify STARS --fov-range-deg``: only the image size (table metadata) is known."""
    path, field = stars_file
    assert main(["identify", str(path), "--fov-range-deg", "14", "26", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["fov_deg"] == pytest.approx(seed_camera.fov_deg, rel=1e-3)
    assert all(field.hip[m["centroid_index"]] == m["hip"] for m in d["matches"])


def test_blind_cli_errors(stars_file, capsys):
    path, _ = stars_file
    assert main(["identify", str(path), "--fov-range-deg", "30", "5"]) == 2
    assert "--fov-range-deg" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["identify", str(path), "--camera", "seed", "--fov-range-deg", "5", "30"])
    assert exc.value.code == 2
