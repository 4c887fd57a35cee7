"""Every stage's CLI chained by files gives the same answer as the in-memory pipeline.

render (frame FITS) -> centroid (stars ECSV) -> identify (id JSON) -> matches (ECSV)
-> calibrate onorbit (camera TOML), against render_frame -> process_frame ->
collect_matches -> batch calibration in memory.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from startrack.attitude import from_radec_roll
from startrack.calibrate.onorbit import batch
from startrack.camera import Camera
from startrack.centroid import read_stars
from startrack.cli.main import main
from startrack.frames import read_frame
from startrack.pipeline.run import collect_matches, process_frame
from startrack.render import render_frame

ATTITUDES = ((83.8, -5.4, 0.0), (10.7, 41.3, 30.0), (279.2, 38.8, -60.0))


def test_cli_chain_equals_in_memory_pipeline(tmp_path, capsys):
    truth = Camera.seed_default()
    initial = Camera.seed_initial_guess()
    ids, stars_files, in_memory = [], [], []
    for k, (ra, dec, roll) in enumerate(ATTITUDES):
        frame_path = tmp_path / f"frame{k}.fits"
        stars_path = tmp_path / f"stars{k}.ecsv"
        id_path = tmp_path / f"id{k}.json"
        argv_render = [
            "render",
            "--ra-deg",
            str(ra),
            "--dec-deg",
            str(dec),
            "--roll-deg",
            str(roll),
            "--seed",
            str(k),
            "--out",
            str(frame_path),
        ]
        assert main(argv_render) == 0
        assert main(["centroid", str(frame_path), "--out", str(stars_path)]) == 0
        assert main(["identify", str(stars_path), "--camera", "seed", "--out", str(id_path)]) == 0
        ids.append(str(id_path))
        stars_files.append(str(stars_path))
        # The same frame in memory.
        frame = render_frame(
            truth, from_radec_roll(ra, dec, roll), rng=np.random.default_rng(k), sensor_seed=0
        )
        assert np.array_equal(read_frame(frame_path).image, frame.image)
        res = process_frame(frame, truth, index=k, name=f"mem{k}")
        in_memory.append(res)
        # Stars file == in-memory centroids.
        table = read_stars(stars_path)
        assert len(table) == res.n_stars
        np.testing.assert_allclose(table["x_px"], res.stars["x_px"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(table["y_px"], res.stars["y_px"], rtol=0, atol=1e-9)
        # Identification JSON == in-memory identification.
        data = json.loads(id_path.read_text())
        assert data["status"] == res.status == "identified"
        assert [m["hip"] for m in data["matches"]] == list(res.matches["hip"])
        assert (data["ra_deg"], data["dec_deg"], data["roll_deg"]) == pytest.approx(
            (res.ra_deg, res.dec_deg, res.roll_deg), abs=1e-9
        )
        # And the answer is right: every HIP is the truth star, boresight within 10".
        assert res.n_wrong == 0 and res.cross_err_arcsec < 10.0
    capsys.readouterr()
    matches_path = tmp_path / "matches.ecsv"
    assert main(["matches", *ids, "--stars", *stars_files, "--out", str(matches_path)]) == 0
    cal_path = tmp_path / "calibrated.toml"
    assert (
        main(
            [
                "calibrate",
                "onorbit",
                str(matches_path),
                "--initial",
                "seed-initial",
                "--method",
                "batch",
                "--out",
                str(cal_path),
                "--no-progress",
            ]
        )
        == 0
    )
    from_files = Camera.from_toml(cal_path)
    mem = batch(collect_matches(in_memory), initial)
    # Same answer: text round trips (ECSV, JSON) may move the last digits only;
    # 1e-7 mm is 7e-6 px, four orders below the estimator's 1-sigma here.
    for name in ("f_mm", "x0_mm", "y0_mm"):
        assert getattr(from_files, name) == pytest.approx(getattr(mem.camera, name), abs=1e-7)
    # Three frames pull f from 41 mm and the principal point from (45, 15) um
    # to the truth within 4 sigma of the batch's own covariance (from the
    # centroider's per-star sigma): sigma(f) ~ 1.7e-4 mm, sigma(x0, y0) ~ 1.8 um
    # for ~130 stars.  Six noise seeds on these attitudes: worst pull 2.2.
    for name, sigma in zip(mem.names, mem.sigma, strict=True):
        assert abs(getattr(from_files, name) - getattr(truth, name)) < 4 * sigma, name
    assert mem.sigma[mem.names.index("f_mm")] < 5e-4
