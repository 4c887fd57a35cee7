"""``startrack demo``: the seed paper's on-orbit calibration, end to end, in minutes.

What it does (every number printed is measured, nothing is canned):

1. renders ``frames`` images of the seed sensor (1024 x 1024, 15 um pixels,
   f = 43.3 mm, principal point (75, 45) um) with the *true* camera, at random
   attitudes, with the full noise model;
2. centroids them and identifies them with the seed's *initial*, uncalibrated
   camera (f = 41 mm, principal point (45, 15) um: a 5.3 % scale error, 2 px
   off), so identification has to find the plate scale itself;
3. calibrates f, x0, y0 on orbit from the identified star pairs: a first
   batch calibration, every frame identified again with it (identification's
   gating otherwise biases the pairs toward the camera used), then the
   improved EKF and batch least squares from the initial camera (and the
   paper's per-frame least squares as the baseline);
4. identifies every frame again with each calibrated camera and measures the
   attitude error against the truth before and after;
5. writes ``report.md``, ``report.json`` and the plots to ``out_dir`` and
   returns a summary table with the paper's numbers beside ours.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from startrack.camera import Camera

__all__ = ["DemoConfig", "DemoResult", "format_demo", "run_demo"]

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """Embedded defaults of the demo (sized for <= 3 min on a 2-core machine).

    Parameters
    ----------
    frames : int
        Rendered frames (default 300).
    seed : int
        Seed of attitudes and noise (default 2026).
    workers : int
        Worker processes (default: 2, or 1 on a single-core machine).
    out_dir : str
        Output directory (default ``demo-output``).
    bootstrap_identified : int
        If > 0, lost-in-space with the initial camera runs on the first frames,
        in order, until this many are identified; a batch calibration of those
        first fixes then gives the camera used to identify the remaining
        frames, as a tracker refines its model after its first fixes.
        Default 0: every frame is identified with the initial camera.
    bootstrap_max_frames : int
        Give up bootstrapping after this many frames (default 20).
    """

    frames: int = 300
    seed: int = 2026
    workers: int = 0
    out_dir: str = "demo-output"
    bootstrap_identified: int = 0
    bootstrap_max_frames: int = 20

    def resolved_workers(self) -> int:
        if self.workers > 0:
            return self.workers
        return max(1, min(2, os.cpu_count() or 1))


@dataclass(frozen=True, kw_only=True, eq=False)
class DemoResult:
    """What the demo measured: the run, the table and the files written.

    ``lse`` is the per-frame LSE baseline's result, or None when it failed;
    ``lse_error`` then says why (it is printed and written in the report).
    """

    run: Any
    table: list[dict[str, Any]]
    lse: Any
    lse_error: str | None
    report: Any
    seconds: float
    steps_s: dict[str, float]
    working_camera: Camera
    n_bootstrap: int


def _paper_results() -> dict[str, Any]:
    from startrack.calibrate.onorbit.reproduce import PAPER_RESULTS

    return PAPER_RESULTS


def _comparison_table(run: Any, lse: Any) -> list[dict[str, Any]]:
    """Rows (quantity, paper, ours) for the printed and written summary."""
    paper = _paper_results()
    truth = run.true_camera
    pitch = truth.pitch_mm
    rows: list[dict[str, Any]] = []
    for method in ("ekf", "batch"):
        if method not in run.calibration:
            continue
        c = run.calibration_summary(method)
        ref = paper["ekf_error"] if method == "ekf" else None
        for key, ours, sig in (
            ("x0_px", abs(c["x0_err_px"]), c["sigma"]["x0_mm"] / pitch),
            ("y0_px", abs(c["y0_err_px"]), c["sigma"]["y0_mm"] / pitch),
            ("f_mm", abs(c["f_err_mm"]), c["sigma"]["f_mm"]),
        ):
            rows.append(
                {
                    "quantity": f"{method} |error| {key}",
                    "paper": None if ref is None else ref[key],
                    "paper_frames": None if ref is None else paper["frames"],
                    "ours": ours,
                    "ours_sigma": sig,
                    "ours_frames": c["frames_used"],
                }
            )
    if lse is not None:
        hist = np.asarray(lse.history, float)
        names = list(lse.names)
        ok = np.all(np.isfinite(hist), axis=1)
        for key, name, scale in (
            ("x0_px", "x0_mm", 1 / pitch),
            ("y0_px", "y0_mm", 1 / pitch),
            ("f_mm", "f_mm", 1.0),
        ):
            j = names.index(name)
            std = float(np.std(hist[ok, j] * scale, ddof=1)) if ok.sum() > 1 else math.nan
            rows.append(
                {
                    "quantity": f"per-frame LSE std {key}",
                    "paper": paper["lse_std"][key],
                    "paper_frames": paper["frames"],
                    "ours": std,
                    "ours_sigma": None,
                    "ours_frames": int(ok.sum()),
                }
            )
    return rows


def _lse_baseline(matches: Any, initial: Camera) -> tuple[Any, str | None]:
    """The paper's per-frame LSE on the demo's matches, or None and the reason it failed.

    A ``CalibrationError`` (no frame gave a usable fit) is a property of the
    data and is reported as such; anything else is a defect: logged with its
    traceback and flagged in the report, while the demo's own results stand.
    """
    from startrack.errors import CalibrationError
    from startrack.pipeline import stage_calls

    try:
        return stage_calls.calibrate(matches, initial, method="lse"), None
    except CalibrationError as exc:
        return None, f"per-frame LSE baseline not available: {exc}"
    except Exception as exc:  # logged whole and flagged, see above
        _LOG.exception("per-frame LSE baseline failed")
        return None, f"per-frame LSE baseline FAILED ({type(exc).__name__}: {exc}); see the log"


def _table_markdown(rows: list[dict[str, Any]], lse_error: str | None = None) -> str:
    lines = [
        "## The seed paper beside this run\n",
        "The paper's numbers are point-level (0.1 px Gaussian centroid noise) after about "
        "5000 frames; ours are image-level (rendered, centroided and identified frames) "
        "after the number of frames shown. A single run's final error is one draw: compare it "
        "with the 1-sigma the estimator reports.\n",
        "| quantity | paper | ours | ours 1-sigma | our frames |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['quantity']} | {_g(r['paper'])} | {_g(r['ours'])} | {_g(r['ours_sigma'])} "
            f"| {r['ours_frames']} |"
        )
    if lse_error:
        lines += ["", f"**{lse_error}**"]
    return "\n".join(lines) + "\n"


def _g(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.3g}"


def run_demo(config: DemoConfig | None = None, *, progress: bool | None = None) -> DemoResult:
    """Run the demo (see the module docstring) and write its report.

    Returns
    -------
    DemoResult
    """
    from startrack.pipeline import stage_calls
    from startrack.pipeline._cluster import dask_client
    from startrack.pipeline.report import write_report
    from startrack.pipeline.run import (
        RunConfig,
        RunResult,
        debiased_matches,
        reidentify,
        run_pipeline,
    )

    cfg = config if config is not None else DemoConfig()
    t0 = time.perf_counter()
    truth = Camera.seed_default()
    initial = Camera.seed_initial_guess()
    run_cfg = RunConfig(
        source="sim",
        n_frames=cfg.frames,
        camera=initial,
        sim_camera=truth,
        seed=cfg.seed,
    )
    steps: dict[str, float] = {}
    with dask_client(workers=cfg.resolved_workers()) as client:
        steps["start workers"] = time.perf_counter() - t0
        t = time.perf_counter()
        boot, working = _bootstrap(run_cfg, cfg)
        boot_s = time.perf_counter() - t
        if boot:
            steps["bootstrap (initial camera)"] = boot_s
        t = time.perf_counter()
        rest = None
        if len(boot) < cfg.frames:
            rest = run_pipeline(
                replace(
                    run_cfg,
                    camera=working,
                    first_frame=len(boot),
                    n_frames=cfg.frames - len(boot),
                    keep_frame=-1 if boot else 0,  # the report shows one frame
                ),
                client=client,
                progress=progress,
            )
        steps["render + centroid + identify"] = time.perf_counter() - t
    frames = boot + ([] if rest is None else rest.frames)
    run = RunResult(
        config=run_cfg,
        frames=frames,
        camera=initial,
        true_camera=truth,
        calibration={},
        recheck={},
        wall_s=boot_s + (0.0 if rest is None else rest.wall_s),
        warmup_s=steps["start workers"] + (0.0 if rest is None else rest.warmup_s),
        calibration_s=0.0,
        workers=1 if rest is None else rest.workers,
    )
    # Matches made with the initial camera pull a calibration toward it:
    # calibrate once and re-identify twice with a wide gate (docs/pipeline.md).
    t = time.perf_counter()
    matches = debiased_matches(run.frames, initial)
    steps["first calibration + 2 re-identifications"] = time.perf_counter() - t
    calibration: dict[str, Any] = {}
    recheck: dict[str, list[tuple]] = {}
    for method in ("ekf", "batch"):
        t = time.perf_counter()
        calibration[method] = stage_calls.calibrate(matches, initial, method=method)
        steps[f"calibrate {method}"] = time.perf_counter() - t
        t = time.perf_counter()
        recheck[method] = reidentify(run.frames, calibration[method].camera)
        steps[f"re-identify with {method} camera"] = time.perf_counter() - t
    t = time.perf_counter()
    lse, lse_error = _lse_baseline(matches, initial)
    steps["per-frame LSE baseline"] = time.perf_counter() - t
    run = replace(
        run,
        calibration=calibration,
        recheck=recheck,
        config=replace(run.config, calibrate="ekf"),
        calibration_s=sum(
            v for k, v in steps.items() if k.startswith(("calibrate", "re-id", "first"))
        ),
    )
    table = _comparison_table(run, lse)
    t = time.perf_counter()
    report = write_report(
        run,
        Path(cfg.out_dir),
        title="startrack demo: on-orbit calibration of the seed sensor",
        extra={
            "paper_comparison": table,
            "steps_s": steps,
            "demo": cfg.__dict__,
            "bootstrap": {"frames": len(boot), "working_f_mm": working.f_mm},
            "lse_error": lse_error,
        },
        extra_markdown=(_bootstrap_markdown(boot, initial, working) if boot else "")
        + _table_markdown(table, lse_error)
        + _steps_markdown(steps),
    )
    steps["report + plots"] = time.perf_counter() - t
    return DemoResult(
        run=run,
        table=table,
        lse=lse,
        lse_error=lse_error,
        report=report,
        seconds=time.perf_counter() - t0,
        steps_s=steps,
        working_camera=working,
        n_bootstrap=len(boot),
    )


def _bootstrap(run_cfg: Any, cfg: DemoConfig) -> tuple[list[Any], Camera]:
    """Identify the first frames with the initial camera; return them and the working camera.

    The working camera is a batch calibration of those first frames, started
    from the initial camera (if it fails: the initial camera with the median
    plate-scale factor identification found).
    """
    from startrack.pipeline.run import process_simulated_frame, simulated_source

    initial = run_cfg.camera
    if cfg.bootstrap_identified <= 0:
        return [], initial
    source = simulated_source(run_cfg)
    frames = []
    for i in range(min(cfg.bootstrap_max_frames, cfg.frames)):
        frames.append(
            process_simulated_frame(
                source, i, initial, centroid_options=run_cfg.centroid, keep_image=True
            )
        )
        if sum(f.identified for f in frames) >= cfg.bootstrap_identified:
            break
    # Keep the pixels of the first identified frame only (the report's picture).
    shown = next((f for f in frames if f.identified), frames[0])
    frames = [f if f is shown else replace(f, image=None) for f in frames]
    if not any(f.identified for f in frames):
        return frames, initial
    # First fixes -> a first calibration (batch, from the initial camera): the
    # working camera for the rest, as a tracker refines its model on orbit.
    from startrack.errors import StartrackError
    from startrack.pipeline import stage_calls
    from startrack.pipeline.run import collect_matches

    try:
        return frames, stage_calls.calibrate(
            collect_matches(frames), initial, method="batch"
        ).camera
    except (StartrackError, ValueError):
        scales = [f.focal_scale for f in frames if f.identified and np.isfinite(f.focal_scale)]
        return frames, initial.replace(f_mm=initial.f_mm * float(np.median(scales)))


def _bootstrap_markdown(boot: list[Any], initial: Camera, working: Camera) -> str:
    n_ok = sum(f.identified for f in boot)
    return (
        "## Identification with the uncalibrated camera\n\n"
        f"The first {len(boot)} frames were identified lost-in-space with the initial camera "
        f"(f {initial.f_mm} mm, x0 {initial.x0_mm * 1e3:.0f} um, y0 {initial.y0_mm * 1e3:.0f} "
        f"um): {n_ok} identified. A batch calibration of those first fixes gave the camera used "
        f"for the remaining frames (f {working.f_mm:.4f} mm, x0 {working.x0_mm * 1e3:.1f} um, "
        f"y0 {working.y0_mm * 1e3:.1f} um). The calibrations below start again from the "
        "initial camera and use every identified frame.\n"
    )


def _steps_markdown(steps: dict[str, float]) -> str:
    lines = ["## Wall time of each step\n", "| step | s |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in steps.items()]
    return "\n".join(lines) + "\n"


def _median_cross(frames: list[Any]) -> str:
    cross = np.array([f.cross_err_arcsec for f in frames], float)
    cross = cross[np.isfinite(cross)]
    return f"{np.median(cross):.1f} arcsec" if cross.size else "-"


def format_demo(result: DemoResult) -> str:
    """The terminal summary of a demo run (measured numbers only)."""
    run = result.run
    s = run.summary()
    truth, initial = run.true_camera, run.camera
    lines = [
        f"startrack demo: {s['frames']} frames of the seed sensor rendered with the true camera "
        f"(f {truth.f_mm} mm, x0 {truth.x0_mm * 1e3:.0f} um, y0 {truth.y0_mm * 1e3:.0f} um),",
        f"identified with the initial camera (f {initial.f_mm} mm, x0 "
        f"{initial.x0_mm * 1e3:.0f} um, y0 {initial.y0_mm * 1e3:.0f} um) on {s['workers']} "
        f"worker(s).",
        (
            f"bootstrap: the first {result.n_bootstrap} frame(s), solved lost-in-space with the "
            f"initial camera, gave a first calibration (f {result.working_camera.f_mm:.4f} mm) "
            "used to identify the rest."
            if result.n_bootstrap
            else "every frame identified lost-in-space with the initial camera."
        ),
        "",
        f"  identified       {s['identified']}/{s['frames']} frames, {s['correct']} correct, "
        f"{s['wrong_stars']} wrong stars, median {s['matches_per_frame_median']:.0f} stars/frame",
        f"  centroid error   {s['centroid_rms_err_px']:.3f} px RMS per axis "
        f"({s['centroid_matched']} stars matched to the truth)",
        f"  time per frame   render {s['stage_ms']['source']['median_ms']:.1f} ms, centroid "
        f"{s['stage_ms']['centroid']['median_ms']:.1f} ms, identify "
        f"{s['stage_ms']['identify']['median_ms']:.1f} ms (medians); "
        f"{s['frames_per_s']:.1f} frames/s",
        "",
        "  camera           f [mm]      x0 [um]   y0 [um]   cross-boresight error (median)",
        f"  initial          {initial.f_mm:<10.4f}  {initial.x0_mm * 1e3:<8.2f}  "
        f"{initial.y0_mm * 1e3:<8.2f}  "
        f"{_median_cross(run.frames[: result.n_bootstrap or len(run.frames)])} "
        f"({result.n_bootstrap or len(run.frames)} frames)",
    ]
    work = result.working_camera
    if 0 < result.n_bootstrap < len(run.frames):
        lines.append(
            f"  first fixes      {work.f_mm:<10.4f}  {work.x0_mm * 1e3:<8.2f}  "
            f"{work.y0_mm * 1e3:<8.2f}  {_median_cross(run.frames[result.n_bootstrap :])} "
            "(other frames)"
        )
    for method in run.calibration:
        c = run.calibration_summary(method)
        lines.append(
            f"  {method:<16} {c['f_mm']:<10.4f}  {c['x0_mm'] * 1e3:<8.2f}  "
            f"{c['y0_mm'] * 1e3:<8.2f}  "
            f"{c.get('cross_err_arcsec_median_after', math.nan):.1f} arcsec (all frames again)"
        )
    lines.append(
        f"  truth            {truth.f_mm:<10.4f}  {truth.x0_mm * 1e3:<8.2f}  "
        f"{truth.y0_mm * 1e3:<8.2f}"
    )
    lines += ["", "  quantity                     paper     ours      ours 1-sigma  our frames"]
    for r in result.table:
        lines.append(
            f"  {r['quantity']:<28} {_g(r['paper']):<9} {_g(r['ours']):<9} "
            f"{_g(r['ours_sigma']):<13} {r['ours_frames']}"
        )
    if result.lse_error:
        lines.append(f"  {result.lse_error}")
    lines.append("")
    lines.append(
        "  (paper: point level, 0.1 px noise, ~5000 frames; ours: rendered images, "
        f"{s['frames']} frames)"
    )
    lines.append("  steps: " + ", ".join(f"{k} {v:.1f} s" for k, v in result.steps_s.items()))
    lines.append(
        f"  total {result.seconds:.1f} s; report and plots in {result.report.files[0].parent}/"
    )
    return "\n".join(lines)
