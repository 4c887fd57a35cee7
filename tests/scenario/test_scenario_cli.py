"""``startrack scenario run|sweep``: the issue's minimal file as written, the JSON
contract, the report's files, sweeps, bad input, and worker-count independence."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from astropy.table import Table

from startrack.cli.main import main

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
#: The contract of ``scenario run --json`` (issue 14): names only ever added.
CONTRACT = {
    "frames",
    "identified",
    "availability",
    "unavailable",
    "tracking_frames",
    "lost_in_space_frames",
    "cross_boresight_arcsec",
    "roll_arcsec",
    "stars_per_frame_median",
    "calibration",
    "wall_s",
}
ERROR_KEYS = {"bias", "low_frequency", "noise", "total_3sigma"}
CAUSES = {"excluded", "too_few_stars", "failed", "rate"}


def _run(argv, capsys) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_minimal_file_runs_as_written_and_keeps_the_contract(tmp_path, capsys):
    out = tmp_path / "rep"
    path = EXAMPLES / "scenario_minimal.toml"
    code, text, _ = _run(
        [
            "scenario",
            "run",
            str(path),
            "--out",
            str(out),
            "--frames",
            "60",
            "--json",
            "--no-progress",
        ],
        capsys,
    )
    assert code == 0
    data = json.loads(text)
    assert set(data) >= CONTRACT
    assert set(data["unavailable"]) == CAUSES
    for axis in ("cross_boresight_arcsec", "roll_arcsec"):
        assert set(data[axis]) >= ERROR_KEYS
        row = data[axis]
        assert row["total_3sigma"] == pytest.approx(
            abs(row["bias"]) + 3 * math.hypot(row["low_frequency"], row["noise"])
        )
    assert data["calibration"] is None
    assert data["frames"] == 60
    assert data["tracking_frames"] + data["lost_in_space_frames"] <= data["frames"]
    assert data["availability"] == pytest.approx(data["identified"] / data["frames"])
    assert sum(data["unavailable"].values()) == pytest.approx(1 - data["availability"])
    assert isinstance(data["wall_s"], float) and data["wall_s"] > 0
    # report.json holds the same summary; report.md, the ECSV and the plots exist.
    saved = json.loads((out / "report.json").read_text())
    assert {k: saved[k] for k in CONTRACT - {"wall_s"}} == {
        k: data[k] for k in CONTRACT - {"wall_s"}
    }
    for name in ("report.md", "attitude_error.png", "availability.png", "sky_track.png"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "attitude.ecsv").is_file()
    table = Table.read(out / "attitude.ecsv", format="ascii.ecsv")
    assert len(table) == 60
    for col in ("t_s", "mode", "n_stars", "q_true_w", "q_est_w", "err_cross_arcsec"):
        assert col in table.colnames
    # Truth and estimate are unit quaternions of nearly the same rotation.
    q_true = np.stack([table[f"q_true_{a}"] for a in "xyzw"], -1)
    q_est = np.stack([table[f"q_est_{a}"] for a in "xyzw"], -1)
    ok = np.isfinite(q_est).all(axis=1)
    assert ok.sum() == data["identified"]
    assert np.all(np.abs(np.abs(np.sum(q_true[ok] * q_est[ok], axis=1)) - 1) < 1e-8)


def test_calibrate_writes_the_convergence_plot(tmp_path, capsys, as_dict, write_toml):
    path = write_toml(
        tmp_path / "cal.toml",
        as_dict(
            time={"duration_s": 120},
            thermal={"profile": "linear", "f_mm_per_orbit": 0.01},
        ),
    )
    code, text, _ = _run(
        [
            "scenario",
            "run",
            str(path),
            "--out",
            str(tmp_path / "r"),
            "--calibrate",
            "ekf",
            "--json",
            "--no-progress",
        ],
        capsys,
    )
    assert code == 0
    cal = json.loads(text)["calibration"]
    assert {"f_err_mm", "x0_err_px", "y0_err_px"} <= set(cal)
    assert (tmp_path / "r" / "calibration_convergence.png").stat().st_size > 0


def test_sweep_over_the_rate_plots_availability_and_nea(tmp_path, capsys, as_dict, write_toml):
    data = as_dict(
        time={"duration_s": 10, "rate_hz": 2.0},
        attitude={
            "law": "spin",
            "ra_deg": 30.0,
            "dec_deg": 0.0,
            "axis": [1.0, 0.0, 0.0],
            "rate_deg_per_s": 0.5,
        },
    )
    data["sensor"].update(sun_exclusion_deg=0.0, earth_exclusion_deg=0.0, moon_exclusion_deg=0.0)
    data["sensor"]["max_rate_deg_per_s"] = 1.5
    path = write_toml(tmp_path / "spin.toml", data)
    out = tmp_path / "sweep"
    code, text, _ = _run(
        [
            "scenario",
            "sweep",
            str(path),
            "--out",
            str(out),
            "--vary",
            "attitude.rate_deg_per_s=0,0.5,1,2",
            "--json",
            "--no-progress",
        ],
        capsys,
    )
    assert code == 0
    sweep = json.loads(text)
    points = sweep["points"]
    assert [p["values"]["attitude.rate_deg_per_s"] for p in points] == [0, 0.5, 1, 2]
    # Above the sensor's rate limit (1.5 deg/s) no frame gives an attitude.
    assert [p["availability"] for p in points][:3] == [1.0, 1.0, 1.0]
    assert points[3]["availability"] == 0.0 and points[3]["unavailable"]["rate"] == 1.0
    # Smear widens the centroids along the streak: the NEA grows with the rate.
    nea = [p["cross_boresight_arcsec"]["noise"] for p in points[:3]]
    assert nea[0] < nea[1] < nea[2]
    assert (out / "sweep.png").stat().st_size > 0 and (out / "sweep.md").is_file()


@pytest.mark.parametrize(
    ("table", "key", "value", "needle"),
    [
        ("time", "rate_hz", -1.0, "rate_hz"),
        ("sensor", "centroid_noise", 0.1, "unknown key"),
        ("attitude", "law", "tumble", "law"),
    ],
)
def test_bad_files_fail_in_one_line(
    tmp_path, capsys, as_dict, write_toml, table, key, value, needle
):
    data = as_dict(time={"duration_s": 10})
    data[table][key] = value
    path = write_toml(tmp_path / "bad.toml", data)
    assert main(["scenario", "run", str(path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "r" / "report.json").exists()


def _same_reports(tmp_path, capsys, path, frames: int) -> None:
    reports = []
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}"
        code, _, _ = _run(
            [
                "scenario",
                "run",
                str(path),
                "--out",
                str(out),
                "--frames",
                str(frames),
                "--workers",
                workers,
                "--no-progress",
            ],
            capsys,
        )
        assert code == 0
        data = json.loads((out / "report.json").read_text())
        assert data["timing"]["workers"] == int(workers)
        for key in ("wall_s", "timing"):
            data.pop(key)
        reports.append(data)
    assert reports[0] == reports[1]
    assert reports[0]["frames"] == frames and reports[0]["lost_in_space_frames"] >= 2


@pytest.mark.xdist_group("dask")
def test_two_workers_give_the_same_report(tmp_path, capsys, as_dict, write_toml):
    data = as_dict()
    data["tracking"] = {"chunk_frames": 50}
    _same_reports(tmp_path, capsys, write_toml(tmp_path / "s.toml", data), 200)


@pytest.mark.slow
@pytest.mark.xdist_group("dask")
def test_two_workers_give_the_same_report_1000_frames(tmp_path, capsys):
    _same_reports(tmp_path, capsys, EXAMPLES / "scenario_minimal.toml", 1000)
