"""Write a ground-calibration run to a directory: camera TOML, JSON, markdown report, PNGs."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from startrack.calibrate.ground import report
from startrack.camera import Camera

__all__ = ["comparison_rows", "write_outputs"]

# Estimate-only quantities worth a row when the truth has no counterpart.
_EXTRA = {
    "coefficient": ("rms_px", "central_rms_px", "edge_rms_px", "validation_rms_px"),
    "field": ("bias_px", "modelled_px"),
}


def _num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def comparison_rows(steps) -> list[tuple[str, str, Any, Any, Any]]:
    """``(method, quantity, estimate, truth, error)`` rows for every compared quantity."""
    rows = []
    for s in steps:
        blocks = [(s.method, s.estimate)]
        for sub in ("shrinking", "star_pair", "combined"):
            if isinstance(s.estimate.get(sub), dict):
                blocks.append((f"{s.method}/{sub}", s.estimate[sub]))
        for label, est in blocks:
            for key, truth in s.truth.items():
                if key in est and _num(est[key]) and _num(truth):
                    err = est[key] - truth
                    if key.endswith("azimuth_deg"):
                        err = (err + 180.0) % 360.0 - 180.0
                    rows.append((label, key, est[key], truth, err))
        for key in _EXTRA.get(s.method, ()):
            if _num(s.estimate.get(key)):
                rows.append((s.method, key, s.estimate[key], math.nan, math.nan))
        for key, truth in s.truth.items():
            if key not in s.estimate and _num(truth):
                rows.append((s.method, key, math.nan, truth, math.nan))
    return rows


def write_outputs(
    out: Path,
    *,
    steps,
    model,
    truth: Camera,
    payload: dict,
) -> list[Path]:
    """Write ``camera.toml``, ``steps.json``, ``report.md`` and the PNG plots into ``out``.

    ``model`` is the calibrated camera (any model; its own ``to_toml_string``
    writes ``camera.toml``) or None.
    """
    from startrack.fileio import atomic_write_json

    out.mkdir(parents=True, exist_ok=True)
    written = []
    if model is not None:
        written.append(report.write_text_atomic(out / "camera.toml", model.to_toml_string()))
    written.append(atomic_write_json(out / "steps.json", payload))
    plots = []
    for s in steps:
        a = s.artifacts
        if s.method == "principal-point" and "circle" in a:
            plots.append(
                report.plot_circle(
                    a["circle"],
                    out / "principal_point_circle.png",
                    truth_px=truth.principal_point_px,
                )
            )
        if s.method == "coefficient" and "results" in a:
            plots.append(
                report.plot_residual_profile(
                    a["results"],
                    out / "coefficient_residual_radius.png",
                    title=f"eq. (2) residual vs radius, FOV {truth.fov_deg:.1f} deg",
                )
            )
        if s.method == "distortion" and "result" in a:
            cams = {"before (k = 0)": a["start"], "calibrated": a["result"].camera}
            plots.append(report.plot_pair_residuals(a["sky"], cams, out / "residual_radius.png"))
            plots.append(
                report.plot_distortion_quiver(
                    a["result"].camera, out / "distortion_quiver.png", truth=truth
                )
            )
        if s.method == "tilt":
            plots.append(report.plot_tilt([a["circle"], a["star_pair"]], out / "tilt.png"))
    written += plots
    lines = [
        "# Ground calibration report",
        "",
        "| method | quantity | estimate | truth | error |",
        "|---|---|---|---|---|",
    ]
    for method, name, est, tru, err in comparison_rows(steps):
        lines.append(f"| {method} | {name} | {_f(est)} | {_f(tru)} | {_f(err)} |")
    lines += ["", "Calibrated camera: `camera.toml`.", ""]
    lines += [f"![{p.stem}]({p.name})" for p in plots]
    written.append(report.write_text_atomic(out / "report.md", "\n".join(lines) + "\n"))
    return written


def _f(v: Any) -> str:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return str(v)
