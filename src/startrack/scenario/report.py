"""The performance report of a scenario run: ``report.md``, ``report.json``, plots, ECSV.

:func:`write_report` writes into a directory:

* ``report.json``: :meth:`ScenarioResult.summary` (the contract of
  ``startrack scenario run --json``) plus ``format``, the scenario's keys and
  the file names;
* ``report.md``: the same for people, with the plots;
* ``attitude.ecsv``: the per-frame time series (truth and estimate,
  outcome, mode, star counts, errors, exclusion angles);
* the PNG plots of :mod:`startrack.scenario.plots`.

Every file is written atomically (:mod:`startrack.fileio`).
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from startrack.fileio import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    check_writable_dir,
)

__all__ = ["REPORT_FORMAT", "ScenarioReport", "attitude_table", "write_report"]

REPORT_FORMAT = "startrack-scenario-report"
_ARCSEC = 180.0 / math.pi * 3600.0


@dataclass(frozen=True)
class ScenarioReport:
    """Files written by :func:`write_report`, the JSON data and a terminal summary."""

    files: tuple[Path, ...]
    data: dict[str, Any]
    text_summary: str


def attitude_table(result: Any):
    """The per-frame time series as an astropy Table (what ``attitude.ecsv`` holds)."""
    from astropy.table import Table

    from startrack.scenario.plots import ground_track_deg

    r, tl = result.records, result.timeline
    times = tl.times().utc.isot
    err = r.error_rad * _ARCSEC
    lat, lon = ground_track_deg(tl)
    cols: dict[str, Any] = {
        "index": r.index,
        "t_s": r.t_s,
        "time_utc": times,
        "outcome": r.cause_names().astype(str),
        "mode": r.mode_names().astype(str),
        "n_stars": r.n_stars,
        "n_matches": r.n_matches,
        "n_wrong": r.n_wrong,
        "err_x_arcsec": err[:, 0],
        "err_y_arcsec": err[:, 1],
        "err_roll_arcsec": err[:, 2],
        "err_cross_arcsec": np.hypot(err[:, 0], err[:, 1]),
        "identify_ms": r.identify_ms,
    }
    for prefix, q in (("q_true", tl.q_cam_nominal), ("q_est", r.q_est)):
        for k, axis in enumerate("xyzw"):
            cols[f"{prefix}_{axis}"] = q[:, k]
    cols.update(
        {
            "sun_angle_deg": tl.sun_angle_deg,
            "moon_angle_deg": tl.moon_angle_deg,
            "earth_limb_angle_deg": tl.earth_limb_angle_deg,
            "orbit_phase_deg": tl.phase_deg,
            "latitude_deg": lat,
            "longitude_deg": lon,
            "rate_deg_per_s": np.degrees(np.linalg.norm(tl.rate_true_rad_s, axis=1)),
            "f_true_mm": tl.f_mm,
        }
    )
    table = Table(cols)
    table.meta["description"] = (
        "startrack scenario attitude time series: q_true = nominal-mount truth "
        "R_cam_from_icrs, q_est = estimate (scalar last); err_* = rotation vector of "
        "R_est R_true^T in sensor axes, arcsec"
    )
    table.meta["scenario"] = result.scenario.name
    return table


def _fmt(value: Any, spec: str = ".3g") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return format(value, spec)


def _markdown(data: dict[str, Any], plots: dict[str, str]) -> str:
    s = data
    cb, roll = s["cross_boresight_arcsec"], s["roll_arcsec"]
    axes = s["error_axes_arcsec"]
    lines = [
        f"# Scenario report: {s['scenario']}",
        "",
        f"{s['frames']} frames at {s['rate_hz']:g} Hz ({s['duration_s']:.0f} s), "
        f"{s['level']} level, seed {s['seed']}; aberration "
        f"{'applied' if s['aberration'] else 'not applied'}.",
        "",
        "## Attitude error (ECSS-E-ST-60-20C terms, arcsec, 1-sigma unless 3-sigma)",
        "",
        f"Low-frequency cut {s['low_pass_s']:g} s.  Error = rotation vector of "
        "R_est R_true^T in sensor axes (x, y cross-boresight; roll about the boresight).",
        "",
        "| axis | bias | bias 1-sigma | low-frequency | noise (NEA) | total 3-sigma |",
        "|---|---|---|---|---|---|",
    ]
    for name, row in (("x", axes["x"]), ("y", axes["y"]), ("cross-boresight", cb), ("roll", roll)):
        lines.append(
            f"| {name} | {_fmt(row['bias'])} | {_fmt(row['bias_sigma'])} | "
            f"{_fmt(row['low_frequency'])} | {_fmt(row['noise'])} | {_fmt(row['total_3sigma'])} |"
        )
    nea = s["nea_analytic_arcsec"]
    lines += [
        "",
        f"Analytic NEA of the matched stars (sigma IFOV / sqrt(N); sigma / (sqrt(N) s) for "
        f"roll): cross-boresight {_fmt(nea['cross_boresight'])}, roll {_fmt(nea['roll'])} arcsec.",
        "",
        "## Availability",
        "",
        f"Valid attitude in {s['identified']} of {s['frames']} frames: availability "
        f"**{_fmt(s['availability'], '.4f')}**.",
        "",
        "| cause | fraction | frames |",
        "|---|---|---|",
    ]
    for cause, frac in s["unavailable"].items():
        lines.append(f"| {cause} | {_fmt(frac, '.4f')} | {s['unavailable_frames'][cause]} |")
    t = s["timing"]["identify_ms"]
    lines += [
        "",
        f"Stars per frame (median): {_fmt(s['stars_per_frame_median'])}; matched: "
        f"{_fmt(s['matches_per_frame_median'])}; frames with a wrong star: "
        f"{s['frames_with_wrong_stars']}.",
        "",
        "## Identification modes",
        "",
        "| mode | frames | identified | median ms | mean ms |",
        "|---|---|---|---|---|",
    ]
    for mode, row in s["modes"].items():
        lines.append(
            f"| {mode} | {row['frames']} | {row['identified']} | "
            f"{_fmt(t[mode]['identify_median_ms'])} | {_fmt(t[mode]['identify_mean_ms'])} |"
        )
    cal = s["calibration"]
    if cal is not None:
        within = ", ".join(
            f"{k} {_fmt(100 * v, '.1f')} %" for k, v in cal["within_3sigma"].items()
        )
        lines += [
            "",
            f"## On-orbit calibration ({cal['method']})",
            "",
            "Final error against the truth at the last frame: "
            f"f {_fmt(cal['f_err_mm'], '+.3g')} mm, "
            f"x0 {_fmt(cal['x0_err_px'], '+.3g')} px, y0 {_fmt(cal['y0_err_px'], '+.3g')} px; "
            f"frames within 3 sigma of the truth: {within}; {cal['frames']} frames used.",
        ]
    elif s.get("calibration_error"):
        lines += ["", f"On-orbit calibration did not run: {s['calibration_error']}"]
    tm = s["timing"]
    lines += [
        "",
        f"Wall time {tm_fmt(s['wall_s'])} s ({tm['workers']} worker(s); frames "
        f"{tm_fmt(tm['frames_s'])} s, {_fmt(tm['frames_per_s'], '.4g')} frames/s).",
        "",
    ]
    for label, name in plots.items():
        lines += [f"### {label}", "", f"![{label}]({name})", ""]
    return "\n".join(lines)


def tm_fmt(value: float) -> str:
    return _fmt(value, ".3g")


def write_report(result: Any, out_dir: str | os.PathLike[str]) -> ScenarioReport:
    """Write the report of a :class:`~startrack.scenario.runner.ScenarioResult` into ``out_dir``.

    Returns
    -------
    ScenarioReport
    """
    from startrack.scenario import plots as p

    out = check_writable_dir(out_dir)
    names: dict[str, str] = {}
    for label, name, fn in (
        ("attitude error against time", "attitude_error.png", p.plot_attitude_error),
        ("availability along the orbit", "availability.png", p.plot_availability),
        ("boresight sky track and exclusion zones", "sky_track.png", p.plot_sky_track),
        ("calibration convergence", "calibration_convergence.png", p.plot_calibration),
    ):
        if fn(result, out / name) is not None:
            names[label] = name
    table = attitude_table(result)
    buf = io.StringIO()
    table.write(buf, format="ascii.ecsv")
    atomic_write_bytes(out / "attitude.ecsv", buf.getvalue().encode("utf-8"))
    summary = result.summary()
    data = {
        "format": REPORT_FORMAT,
        "version": 1,
        **summary,
        "config": result.scenario.to_dict(),
        "files": ["report.md", "report.json", "attitude.ecsv", *names.values()],
    }
    atomic_write_json(out / "report.json", data)
    atomic_write_text(out / "report.md", _markdown(summary, names))
    files = tuple(out / f for f in data["files"])
    return ScenarioReport(files=files, data=data, text_summary=_text(summary, out))


def _text(s: dict[str, Any], out: Path) -> str:
    cb, roll = s["cross_boresight_arcsec"], s["roll_arcsec"]
    lines = [
        f"{s['frames']} frames ({s['level']} level): "
        f"availability {_fmt(s['availability'], '.4f')} "
        + "("
        + ", ".join(f"{k} {_fmt(v, '.3f')}" for k, v in s["unavailable"].items())
        + ")",
        f"cross-boresight: bias {_fmt(cb['bias'])}, LFE {_fmt(cb['low_frequency'])}, "
        f"NEA {_fmt(cb['noise'])}, total 3-sigma {_fmt(cb['total_3sigma'])} arcsec",
        f"roll: bias {_fmt(roll['bias'])}, LFE {_fmt(roll['low_frequency'])}, "
        f"NEA {_fmt(roll['noise'])}, total 3-sigma {_fmt(roll['total_3sigma'])} arcsec",
        f"tracking {s['tracking_frames']} frames, lost-in-space {s['lost_in_space_frames']}; "
        f"{s['frames_with_wrong_stars']} frames with a wrong star",
    ]
    cal = s["calibration"]
    if cal is not None:
        lines.append(
            f"calibration ({cal['method']}): error f {_fmt(cal['f_err_mm'], '+.3g')} mm, "
            f"x0 {_fmt(cal['x0_err_px'], '+.3g')} px, y0 {_fmt(cal['y0_err_px'], '+.3g')} px"
        )
    lines.append(f"report: {out / 'report.md'}")
    return "\n".join(lines)
