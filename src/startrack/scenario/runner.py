"""Running a scenario: the timeline, the frames chunk by chunk (on Dask), the summary.

:func:`run_scenario` builds the whole run's truth once
(:func:`~startrack.scenario.timeline.build_timeline`, vectorised over all
frame times), splits the frames into the tracking chunks the scenario fixes
(``[tracking] chunk_frames``; each starts lost-in-space), runs each chunk at
point level (:func:`~startrack.scenario.point.point_chunk`) or image level
(:func:`~startrack.scenario.image.image_chunk`) in this process or on Dask
workers, joins the per-frame records and, with ``calibrate``, runs the
on-orbit calibration.  Because the chunks and every random stream are fixed
by the scenario, the records do not depend on the worker count.

:meth:`ScenarioResult.summary` is ``report.json``'s content; its keys
``frames, identified, availability, unavailable, tracking_frames,
lost_in_space_frames, cross_boresight_arcsec, roll_arcsec,
stars_per_frame_median, calibration, wall_s`` are a contract.  Everything
measured with a clock (and the worker count) is under ``wall_s`` and
``timing``.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from startrack.checks import check_choice
from startrack.scenario.config import LEVELS
from startrack.scenario.matches import concat_matches
from startrack.scenario.records import CAUSES, FrameRecords
from startrack.scenario.timeline import Timeline

__all__ = ["TIMING_KEYS", "ScenarioResult", "run_scenario", "run_scenarios"]

#: Keys of the summary that hold wall-clock measurements (they differ run to run).
TIMING_KEYS = ("wall_s", "timing")
_ERROR_KEYS = ("bias", "low_frequency", "noise", "total_3sigma", "bias_sigma")


def _run_chunk(scenario: Any, timeline: Timeline, level: str, collect: bool, key: tuple):
    """One task: a chunk at point or image level; ``(key, records, matches, seconds)``."""
    from startrack.scenario.image import image_chunk
    from startrack.scenario.point import point_chunk

    t0 = time.perf_counter()
    fn = point_chunk if level == "point" else image_chunk
    records, matches = fn(scenario, timeline, collect_matches=collect)
    return key, records, matches, time.perf_counter() - t0


@dataclass(frozen=True, kw_only=True, eq=False)
class ScenarioResult:
    """What a scenario run measured.

    Attributes
    ----------
    scenario : Scenario
    level : str
    timeline : Timeline
        The truth of every frame.
    records : FrameRecords
        Per frame: outcome, mode, star counts, attitude error.
    calibration : dict or None
        :func:`~startrack.scenario.calibration.calibrate_scenario`'s score.
    calibration_error : str
        Why the calibration could not run (empty otherwise).
    wall_s, timeline_s, frames_s, calibration_s : float
        Wall times: all, the truth, the frame loop, the calibration, s.
    workers : int
    """

    scenario: Any
    level: str
    timeline: Timeline
    records: FrameRecords
    calibration: dict[str, Any] | None
    calibration_error: str
    wall_s: float
    timeline_s: float
    frames_s: float
    calibration_s: float
    workers: int

    def error_terms(self) -> dict[str, Any]:
        from startrack.scenario.metrics import error_terms

        r = self.records
        return error_terms(r.t_s, r.error_rad, r.valid, low_pass_s=self.scenario.report.low_pass_s)

    def summary(self) -> dict[str, Any]:
        """The ``report.json`` content (the contract's keys first)."""
        from startrack.scenario.metrics import analytic_nea_arcsec, availability

        r = self.records
        terms = self.error_terms()
        avail = availability(r.cause, CAUSES)
        cam = self.scenario.sensor.camera
        delivered = r.cause != CAUSES.index("excluded")
        delivered &= r.cause != CAUSES.index("rate")
        modes = {}
        for code, mode in ((1, "tracking"), (2, "lost_in_space")):
            sel = r.mode == code
            ms = r.identify_ms[sel]
            ms = ms[np.isfinite(ms)]
            modes[mode] = {
                "frames": int(sel.sum()),
                "identified": int((sel & r.valid).sum()),
                "identify_median_ms": float(np.median(ms)) if ms.size else math.nan,
                "identify_mean_ms": float(np.mean(ms)) if ms.size else math.nan,
            }
        cal = None
        if self.calibration is not None:
            cal = {k: v for k, v in self.calibration.items() if k != "history"}
        out: dict[str, Any] = {
            "frames": len(r),
            "identified": int(r.valid.sum()),
            "availability": avail["availability"],
            "unavailable": avail["unavailable"],
            "tracking_frames": modes["tracking"]["frames"],
            "lost_in_space_frames": modes["lost_in_space"]["frames"],
            "cross_boresight_arcsec": {k: terms["cross_boresight"][k] for k in _ERROR_KEYS},
            "roll_arcsec": {k: terms["roll"][k] for k in _ERROR_KEYS},
            "stars_per_frame_median": float(np.median(r.n_stars[delivered]))
            if delivered.any()
            else 0.0,
            "calibration": cal,
            "wall_s": self.wall_s,
            # ---- beyond the contract
            "scenario": self.scenario.name,
            "level": self.level,
            "seed": int(self.scenario.seed),
            "duration_s": float(r.t_s[-1] - r.t_s[0]) if len(r) else 0.0,
            "rate_hz": float(self.scenario.time.rate_hz),
            "unavailable_frames": avail["unavailable_frames"],
            "error_axes_arcsec": {
                k: {name: terms[k][name] for name in _ERROR_KEYS} for k in ("x", "y", "roll")
            },
            "low_pass_s": terms["low_pass_s"],
            "matches_per_frame_median": float(np.median(r.n_matches[r.valid]))
            if r.valid.any()
            else 0.0,
            "frames_with_wrong_stars": int((r.n_wrong > 0).sum()),
            "wrong_stars": int(r.n_wrong.sum()),
            "nea_analytic_arcsec": analytic_nea_arcsec(
                r.sigma_px[r.valid],
                r.n_matches[r.valid],
                r.spread_px[r.valid],
                cam.pitch_mm / cam.f_mm,
            ),
            "modes": {
                m: {"frames": v["frames"], "identified": v["identified"]} for m, v in modes.items()
            },
            # Apparent sky simulated and corrected (startrack.scenario.environment).
            "aberration": bool(self.scenario.environment.aberration),
            "calibration_error": self.calibration_error or None,
            "tracking": {
                "enabled": self.scenario.tracking.enabled,
                "chunk_frames": self.scenario.tracking.chunk_frames,
                "rate_source": self.scenario.rate_source,
            },
            "orbit_period_s": self.scenario.orbit_period_s,
            "timing": {
                "workers": self.workers,
                "timeline_s": self.timeline_s,
                "frames_s": self.frames_s,
                "calibration_s": self.calibration_s,
                "frames_per_s": len(r) / self.frames_s if self.frames_s > 0 else math.nan,
                "identify_ms": {
                    m: {k: v[k] for k in ("identify_median_ms", "identify_mean_ms")}
                    for m, v in modes.items()
                },
            },
        }
        return out


def _check_level(level: str | None, scenario: Any) -> str:
    level = scenario.level if level is None else level
    return check_choice("level", level, LEVELS)


def run_scenarios(
    scenarios: list[Any],
    *,
    level: str | None = None,
    calibrate: str | None = None,
    workers: int = 1,
    scheduler: str | None = None,
    client: Any = None,
    n_frames: int | None = None,
    progress: bool | None = None,
    on_result: Callable[[int, ScenarioResult], None] | None = None,
) -> list[ScenarioResult]:
    """Run several scenarios on one cluster, all their chunks at once (sweeps).

    Parameters
    ----------
    scenarios : list of Scenario
    level : {"point", "image"}, optional
        Truth centroids plus noise (fast) or rendered frames through the
        pipeline; default the scenario's ``level`` (``point``).
    calibrate : str, optional
        On-orbit calibration after the frames: a name of
        :data:`startrack.calibrate.onorbit.ESTIMATORS` (``ekf``, ``batch``).
    workers : int
        1: in this process; K > 1: a local Dask cluster of K single-threaded workers.
    scheduler : str, optional
        Address of a running Dask scheduler instead.
    client : distributed.Client, optional
        An open client (overrides ``workers`` and ``scheduler``).
    n_frames : int, optional
        Only the first frames (a quick look); default all.
    progress : bool, optional
        tqdm bar (default: when stderr is a terminal).
    on_result : callable, optional
        ``on_result(k, result)``, called as scenario ``k`` completes.

    Returns
    -------
    list of ScenarioResult
        In input order.
    """
    from tqdm import tqdm

    from startrack.pipeline._cluster import dask_client, map_tasks, progress_enabled, worker_count
    from startrack.pipeline.run.tracking import chunk_bounds
    from startrack.scenario.timeline import build_timeline

    t_start = time.perf_counter()
    levels = [_check_level(level, s) for s in scenarios]
    if calibrate is not None:
        from startrack.scenario.calibration import initial_camera

        for s in scenarios:
            initial_camera(s)  # a non-pinhole camera fails before any work
    bar = tqdm(
        total=0,
        unit="frame",
        desc="scenario",
        disable=not progress_enabled(progress),
        leave=False,
    )
    parts: list[dict[int, tuple]] = [{} for _ in scenarios]
    chunks: list[list[tuple[int, int]]] = []
    timelines: list[Timeline] = []
    timeline_s: list[float] = []
    results: list[ScenarioResult | None] = [None] * len(scenarios)
    t_frames: list[float] = [math.nan] * len(scenarios)

    def calls():
        for k, (s, tl) in enumerate(zip(scenarios, timelines, strict=True)):
            for lo, hi in chunks[k]:
                yield (s, tl[lo:hi], levels[k], calibrate is not None, (k, lo)), {}

    try:
        # An open client is used as given; else dask_client opens one (or
        # none: this process) for the run.
        opened = dask_client(workers=workers, scheduler=scheduler) if client is None else None
        with opened if opened is not None else contextlib.nullcontext(client) as active:
            n_workers = worker_count(active, workers)
            # The workers load their imports, kernels, catalog and database
            # while this process computes the truth.
            warming = _warm_workers(active, scenarios[0], levels[0])
            for s in scenarios:
                t0 = time.perf_counter()
                timelines.append(build_timeline(s, n_frames=n_frames))
                timeline_s.append(time.perf_counter() - t0)
                chunks.append(chunk_bounds(0, len(timelines[-1]), s.tracking.chunk_frames))
            bar.total = sum(len(t) for t in timelines)
            bar.refresh()
            if warming:
                active.gather(warming)
            t_loop = time.perf_counter()

            def done(item):
                (k, lo), rec, matches, _ = item
                parts[k][lo] = (rec, matches)
                bar.update(len(rec))
                if len(parts[k]) == len(chunks[k]):
                    t_frames[k] = time.perf_counter() - t_loop
                    results[k] = _finish(
                        scenarios[k],
                        levels[k],
                        timelines[k],
                        parts[k],
                        calibrate,
                        timeline_s[k],
                        t_frames[k],
                        n_workers,
                        t_start,
                    )
                    if on_result is not None:
                        on_result(k, results[k])

            map_tasks(active, _run_chunk, calls(), done)
    finally:
        bar.close()
    return [r for r in results if r is not None]


def _warm_chunk(scenario: Any, level: str) -> None:
    """A one-frame chunk of ``scenario``, its answer dropped: loads what the real ones need."""
    from startrack.scenario.timeline import build_timeline

    _run_chunk(scenario, build_timeline(scenario, n_frames=1), level, False, ())


def _warm_workers(client: Any, scenario: Any, level: str) -> list:
    """Futures of :func:`_warm_chunk` on every worker of ``client`` (none without one)."""
    if client is None:
        return []
    return [
        client.submit(_warm_chunk, scenario, level, workers=[w], pure=False)
        for w in client.scheduler_info().get("workers", {})
    ]


def _finish(scenario, level, timeline, parts, calibrate, timeline_s, frames_s, workers, t_start):
    records = FrameRecords.concat([parts[lo][0] for lo in sorted(parts)])
    matches = None
    if calibrate is not None:
        matches = concat_matches([parts[lo][1] for lo in sorted(parts)])
    calibration, cal_error, t_cal = None, "", time.perf_counter()
    if calibrate is not None:
        from startrack.errors import CalibrationError
        from startrack.scenario.calibration import calibrate_scenario

        try:
            calibration = calibrate_scenario(scenario, matches, timeline, method=calibrate)
        except CalibrationError as exc:
            cal_error = str(exc).splitlines()[0]
    return ScenarioResult(
        scenario=scenario,
        level=level,
        timeline=timeline,
        records=records,
        calibration=calibration,
        calibration_error=cal_error,
        wall_s=time.perf_counter() - t_start,
        timeline_s=timeline_s,
        frames_s=frames_s,
        calibration_s=time.perf_counter() - t_cal,
        workers=workers,
    )


def run_scenario(scenario: Any, **options: Any) -> ScenarioResult:
    """Run a scenario and measure the star tracker's performance.

    Parameters
    ----------
    scenario : Scenario
    **options
        The keywords of :func:`run_scenarios` (``level``, ``calibrate``,
        ``workers``, ``scheduler``, ``client``, ``n_frames``, ``progress``).

    Returns
    -------
    ScenarioResult
    """
    return run_scenarios([scenario], **options)[0]
