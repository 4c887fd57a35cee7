"""The run driver: :class:`RunConfig` in, :class:`RunResult` out (:func:`run_pipeline`)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from startrack.camera import Camera
from startrack.checks import check_choice
from startrack.errors import ConfigError
from startrack.pipeline.run.frame import FrameResult, rms

__all__ = ["TRACKING_CHOICES", "RunConfig", "RunResult", "run_pipeline", "simulated_source"]

#: Values of :attr:`RunConfig.tracking`.
TRACKING_CHOICES = ("auto", "on", "off")


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    """Settings of an end-to-end run (immutable).

    Parameters
    ----------
    source : str
        ``sim[?key=value...]`` (the options of
        :mod:`startrack.hardware.sim_options`: attitude profile, timing,
        render settings; attitudes random unless the spec says otherwise),
        ``dir:PATH`` or ``serial:DEVICE[?baud=...]``.
    n_frames : int
        Frames to process (a directory, or a spec's ``count``, may give fewer).
    camera : Camera, optional
        The pipeline's camera model (identification; the calibration's
        initial value).  Default: the simulated camera for ``sim``, else the
        camera each frame carries.
    sim_camera : Camera
        The true camera ``sim`` renders with (default the seed sensor).
    calibrate : str or None
        On-orbit calibration after identification: a name of
        :data:`startrack.calibrate.onorbit.ESTIMATORS` (``ekf``, ``batch``,
        ``paper-ekf``, ``lse``).
    seed : int
        Seed of the simulated frames (attitudes, noise, the sensor's fixed
        pattern); a ``seed=`` in the spec wins.
    render : dict
        ``sim`` options in Python form (e.g. ``{"exposure_s": 0.2}``); the
        spec's options win.
    centroid : dict
        Options of :func:`startrack.centroid.find_stars`.
    keep_frame : int
        Index of the frame whose pixels are kept for the report's picture.
    first_frame : int
        Number of the first simulated frame (frames ``first_frame ..
        first_frame + n_frames - 1`` of the seed's sequence).
    tracking : {"auto", "on", "off"}
        Identify the first frame of each chunk lost-in-space and track the
        others from the previous attitude (:mod:`.tracking`).  ``auto``: on
        for sequences (``scenario:`` sources, ``sim`` slews and fixed or
        tabled attitudes), off for random attitudes and recorded frames.
    chunk_frames : int, optional
        Frames per tracking chunk (each starts lost-in-space; default the
        scenario's, else 100).
    """

    source: str = "sim"
    n_frames: int = 10
    camera: Camera | None = None
    sim_camera: Camera = field(default_factory=Camera.seed_default)
    calibrate: str | None = None
    seed: int = 0
    render: Mapping[str, Any] = field(default_factory=dict)
    centroid: Mapping[str, Any] = field(default_factory=dict)
    keep_frame: int = 0
    first_frame: int = 0
    tracking: str = "auto"
    chunk_frames: int | None = None

    def __post_init__(self) -> None:
        check_choice("tracking", self.tracking, TRACKING_CHOICES)
        if self.chunk_frames is not None and (
            isinstance(self.chunk_frames, bool) or int(self.chunk_frames) < 1
        ):
            raise ConfigError(f"chunk_frames must be >= 1, got {self.chunk_frames!r}")
        if isinstance(self.n_frames, bool) or not isinstance(self.n_frames, (int, np.integer)):
            raise ConfigError(f"n_frames must be an integer, got {self.n_frames!r}")
        if self.n_frames < 1:
            raise ConfigError(f"n_frames must be >= 1, got {self.n_frames}")
        if self.calibrate is not None:
            from startrack.calibrate.onorbit.estimators import get_estimator

            get_estimator(self.calibrate)  # an unknown name fails here, naming the known
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ConfigError(f"seed must be an integer, got {self.seed!r}")
        object.__setattr__(self, "render", dict(self.render))
        object.__setattr__(self, "centroid", dict(self.centroid))

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "n_frames": int(self.n_frames),
            "camera": None if self.camera is None else self.camera.to_dict(),
            "sim_camera": self.sim_camera.to_dict(),
            "calibrate": self.calibrate,
            "seed": int(self.seed),
            "render": dict(self.render),
            "centroid": dict(self.centroid),
            "first_frame": int(self.first_frame),
            "tracking": self.tracking,
            "chunk_frames": self.chunk_frames,
        }


@dataclass(frozen=True, kw_only=True, eq=False)
class RunResult:
    """Everything an end-to-end run measured.

    Attributes
    ----------
    config : RunConfig
    frames : list of FrameResult
        In frame order.
    camera : Camera or None
        The camera identification used (None: each frame's own).
    true_camera : Camera or None
        The truth (``sim``), for calibration errors.
    calibration : dict
        Method name -> ``CalibrationResult`` of :mod:`startrack.calibrate.onorbit`.
    recheck : dict
        Method name -> list of ``(index, cross_err_arcsec, roll_err_arcsec,
        n_wrong, status)`` after re-identifying with the calibrated camera.
    wall_s : float
        Wall time of the frame loop (after warm-up), s.
    warmup_s : float
        Worker start and warm-up (catalog, database), s.
    calibration_s : float
        Wall time of calibration and re-identification, s.
    workers : int
    """

    config: RunConfig
    frames: list[FrameResult]
    camera: Camera | None
    true_camera: Camera | None
    calibration: dict[str, Any]
    recheck: dict[str, list[tuple]]
    wall_s: float
    warmup_s: float
    calibration_s: float
    workers: int

    @property
    def frames_per_s(self) -> float:
        """End-to-end throughput of the frame loop (source + centroid + identify)."""
        return len(self.frames) / self.wall_s if self.wall_s > 0 else math.nan

    def summary(self) -> dict[str, Any]:
        """Headline numbers (the ``summary`` of ``report.json``)."""
        frames = self.frames
        n = len(frames)
        ident = [f for f in frames if f.identified]
        with_truth = [f for f in frames if f.correct is not None]
        cross = np.array([f.cross_err_arcsec for f in ident], float)
        roll = np.array([f.roll_err_arcsec for f in ident], float)
        cross, roll = cross[np.isfinite(cross)], roll[np.isfinite(roll)]
        dx = np.concatenate([f.centroid_dx_px for f in frames]) if n else np.zeros(0)
        dy = np.concatenate([f.centroid_dy_px for f in frames]) if n else np.zeros(0)
        stage = {}
        for key in ("source", "centroid", "identify"):
            vals = np.array([f.timings_ms.get(key, np.nan) for f in frames], float)
            vals = vals[np.isfinite(vals)]
            stage[key] = {
                "median_ms": float(np.median(vals)) if vals.size else math.nan,
                "mean_ms": float(np.mean(vals)) if vals.size else math.nan,
                "p95_ms": float(np.percentile(vals, 95)) if vals.size else math.nan,
            }
        out: dict[str, Any] = {
            "frames": n,
            "identified": len(ident),
            "identified_fraction": len(ident) / n if n else math.nan,
            "errors": sum(f.status == "error" for f in frames),
            "frames_with_truth": len(with_truth),
            "correct": sum(bool(f.correct) for f in with_truth),
            "wrong_stars": int(sum(f.n_wrong or 0 for f in frames)),
            "frames_with_wrong_stars": sum((f.n_wrong or 0) > 0 for f in frames),
            "stars_per_frame_median": float(np.median([f.n_stars for f in frames])) if n else 0,
            "matches_per_frame_median": float(np.median([f.n_matches for f in ident]))
            if ident
            else 0.0,
            "cross_err_arcsec_median": float(np.median(cross)) if cross.size else math.nan,
            "cross_err_arcsec_p95": float(np.percentile(cross, 95)) if cross.size else math.nan,
            "roll_err_arcsec_median": float(np.median(np.abs(roll))) if roll.size else math.nan,
            "centroid_rms_err_px": rms(np.hypot(dx, dy)) / math.sqrt(2) if dx.size else math.nan,
            "centroid_matched": int(dx.size),
            "stage_ms": stage,
            **mode_summary(frames),
            "wall_s": self.wall_s,
            "warmup_s": self.warmup_s,
            "frames_per_s": self.frames_per_s,
            "workers": self.workers,
        }
        if self.calibration:
            out["calibration"] = {
                name: self.calibration_summary(name) for name in self.calibration
            }
        return out

    def calibration_summary(self, method: str) -> dict[str, Any]:
        """Final camera, 1-sigma and (for ``sim``) error against the truth."""
        res = self.calibration[method]
        pitch = res.camera.pitch_mm
        out: dict[str, Any] = {
            "f_mm": res.camera.f_mm,
            "x0_mm": res.camera.x0_mm,
            "y0_mm": res.camera.y0_mm,
            "sigma": dict(zip(res.names, np.asarray(res.sigma).tolist(), strict=True)),
            "frames_used": int(np.asarray(res.frame_ids).size),
            "rejected_frames": int(np.asarray(res.rejected_frames).size),
            "rejected_stars": int(np.asarray(res.rejected_rows).size),
            "seconds": float(res.seconds),
        }
        if self.camera is not None:
            out["initial"] = {
                "f_mm": self.camera.f_mm,
                "x0_mm": self.camera.x0_mm,
                "y0_mm": self.camera.y0_mm,
            }
        if self.true_camera is not None:
            t = self.true_camera
            out["truth"] = {"f_mm": t.f_mm, "x0_mm": t.x0_mm, "y0_mm": t.y0_mm}
            out["f_err_mm"] = res.camera.f_mm - t.f_mm
            out["x0_err_px"] = (res.camera.x0_mm - t.x0_mm) / pitch
            out["y0_err_px"] = (res.camera.y0_mm - t.y0_mm) / pitch
        rows = self.recheck.get(method)
        if rows:
            cross = np.array([r[1] for r in rows], float)
            cross = cross[np.isfinite(cross)]
            out["reidentified"] = sum(r[4] == "identified" for r in rows)
            out["cross_err_arcsec_median_after"] = (
                float(np.median(cross)) if cross.size else math.nan
            )
            out["wrong_stars_after"] = int(sum(r[3] or 0 for r in rows))
        return out


def mode_summary(frames: list[FrameResult]) -> dict[str, Any]:
    """Frames identified by tracking and by lost-in-space, and their identification times.

    ``tracking_frames`` and ``lost_in_space_frames`` count the frames each
    path answered (identified or not, for lost-in-space); ``modes`` gives
    per mode the frames and the median and mean identification time, ms.
    """
    out: dict[str, Any] = {"modes": {}}
    for mode in ("tracking", "lost_in_space"):
        times = np.array(
            [f.timings_ms.get("identify", np.nan) for f in frames if f.mode == mode], float
        )
        out[f"{mode}_frames"] = int(times.size)
        ok = times[np.isfinite(times)]
        out["modes"][mode] = {
            "frames": int(times.size),
            "identify_median_ms": float(np.median(ok)) if ok.size else math.nan,
            "identify_mean_ms": float(np.mean(ok)) if ok.size else math.nan,
        }
    return out


def _tracking_for(config: RunConfig, source: Any) -> Any:
    """The run's :class:`~startrack.pipeline.run.tracking.TrackingConfig`, or None (off)."""
    from startrack.hardware.source import parse_source_spec
    from startrack.pipeline.run.tracking import TrackingConfig

    if config.tracking == "off":
        return None
    own = getattr(source, "tracking_config", None)
    if config.tracking == "auto":
        kind = parse_source_spec(config.source).kind
        profile = getattr(getattr(source, "profile", None), "kind", None)
        if not (own is not None or (kind == "sim" and profile not in (None, "random"))):
            return None
    base = own if own is not None else TrackingConfig(chunk_frames=100)
    if config.chunk_frames is not None:
        import dataclasses

        base = dataclasses.replace(base, chunk_frames=int(config.chunk_frames))
    return base


def simulated_source(config: RunConfig) -> Any:
    """The :class:`~startrack.hardware.simulated.SimulatedSource` of a ``sim`` run.

    Options come from ``config.render`` and then the spec (which wins); the
    camera is ``config.sim_camera`` and the seed ``config.seed`` unless the
    spec has ``seed=``.

    Raises
    ------
    ConfigError
        ``config.source`` is not a ``sim`` spec, or an option is unknown or bad.
    """
    from startrack.hardware.simulated import SimulatedSource
    from startrack.hardware.source import parse_source_spec

    spec = parse_source_spec(config.source)
    if spec.kind != "sim":
        raise ConfigError(f"source {config.source!r} is not a 'sim' spec")
    options = {**config.render, **spec.options}
    return SimulatedSource.from_options("", options, camera=config.sim_camera, rng=config.seed)


def _rendered_source(config: RunConfig) -> Any:
    """The source whose frames the workers render (``sim``, ``scenario:``), else None."""
    from startrack.hardware.source import open_source, parse_source_spec

    spec = parse_source_spec(config.source)
    if spec.kind == "sim":
        return simulated_source(config)
    if spec.kind == "scenario":
        return open_source(spec, count=config.n_frames)
    return None


def run_pipeline(
    config: RunConfig,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    client: Any = None,
    progress: bool | None = None,
    on_frame: Callable[[FrameResult], None] | None = None,
) -> RunResult:
    """Run source -> centroid -> identify -> (calibrate) over ``config.n_frames`` frames.

    Parameters
    ----------
    config : RunConfig
    workers : int
        Worker processes (1: in this process; K > 1: a local Dask cluster).
    scheduler : str, optional
        Address of a running Dask scheduler instead.
    client : distributed.Client, optional
        An open client to use (overrides ``workers`` and ``scheduler``).
    progress : bool, optional
        tqdm bar (default: when stderr is a terminal).
    on_frame : callable, optional
        Called with each :class:`FrameResult` as it completes.

    Returns
    -------
    RunResult

    Raises
    ------
    ConfigError
        Unknown source spec or option.
    SchedulerError
        Scheduler unreachable.
    FrameIOError, HardwareError
        Source cannot be opened.
    """
    from tqdm import tqdm

    from startrack.pipeline._cluster import dask_client, progress_enabled
    from startrack.pipeline.run.calibration import calibrate_run
    from startrack.pipeline.run.workers import process_frames

    t_start = time.perf_counter()
    # Options are checked before any worker starts.
    source = _rendered_source(config)
    tracking = _tracking_for(config, source)
    true_camera = None if source is None else source.camera
    camera = config.camera if config.camera is not None else true_camera
    show = progress_enabled(progress)
    results: dict[int, FrameResult] = {}
    bar = tqdm(total=config.n_frames, unit="frame", desc="run", disable=not show, leave=False)

    def done(res: FrameResult) -> None:
        results[res.index] = res
        bar.update(1)
        if on_frame is not None:
            on_frame(res)

    try:
        with dask_client(workers=workers, scheduler=scheduler, client=client) as active:
            n_workers, t_loop, t_end = process_frames(
                active, config, source, done, workers=workers, tracking=tracking
            )
            wall_s = t_end - t_loop
    finally:
        bar.close()
    frames = [results[i] for i in sorted(results)]
    if not frames:
        raise ConfigError(f"source {config.source!r} gave no frames")
    calibration: dict[str, Any] = {}
    recheck: dict[str, list[tuple]] = {}
    t_cal = time.perf_counter()
    if config.calibrate is not None:
        if camera is None:
            raise ConfigError(
                "calibration needs the camera's initial model: pass --camera F.toml "
                f"(source {config.source!r} frames are identified with their own cameras)"
            )
        calibration[config.calibrate], recheck[config.calibrate] = calibrate_run(
            frames, camera, method=config.calibrate
        )
    return RunResult(
        config=config,
        frames=frames,
        camera=camera,
        true_camera=true_camera,
        calibration=calibration,
        recheck=recheck,
        wall_s=wall_s,
        warmup_s=t_loop - t_start,
        calibration_s=time.perf_counter() - t_cal,
        workers=n_workers,
    )
