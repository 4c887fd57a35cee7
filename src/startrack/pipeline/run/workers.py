"""Where a run's frames are processed: on Dask workers, or in this process.

Simulated frames are rendered *on the workers* (each task renders frame ``i``
of the run's :class:`~startrack.hardware.simulated.SimulatedSource`, or of a
scenario's source, and processes it, so only results travel); recorded and
live frames are read in this process (a serial port is sequential) and
processed on the workers.  Workers are warmed first (catalog, renderer,
identification database) so the frame loop measures the steady state.

With tracking (:mod:`.tracking`) a task is a chunk of consecutive frames,
identified in order by one :class:`~startrack.pipeline.run.tracking.Tracker`
(:func:`process_chunk`); the chunks are fixed by the tracking configuration,
so the results do not depend on the worker count.  Without tracking, a
simulated run's task is a batch of frames (:func:`process_simulated_frames`,
:func:`batch_bounds`), each frame independent of the others: the same
results as one task per frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

from startrack.camera import Camera
from startrack.pipeline._cluster import map_tasks, warmed_workers, worker_count
from startrack.pipeline.run.frame import FrameResult, process_frame, process_simulated_frame
from startrack.pipeline.run.tracking import TrackingConfig, chunk_bounds

__all__ = [
    "MAX_BATCH_FRAMES",
    "UNAVAILABLE_STATUSES",
    "batch_bounds",
    "process_chunk",
    "process_frames",
    "process_simulated_frames",
    "warm_worker",
]

#: Statuses of frames a source marks as giving no attitude (``meta["unavailable"]``):
#: inside an exclusion angle, or above the sensor's rate limit.
UNAVAILABLE_STATUSES = ("excluded", "rate")


def process_chunk(
    frames: Any,
    indices: range | list[int],
    camera: Camera | None,
    *,
    tracking: TrackingConfig,
    centroid_options: dict | None = None,
    keep_frame: int = -1,
    names: list[str] | None = None,
    source_ms: list[float] | None = None,
    database: Any = None,
    identify_config: Any = None,
) -> list[FrameResult]:
    """Identify consecutive frames in order, tracking from one to the next.

    Parameters
    ----------
    frames : source with ``frame(i)``, or a list of frames
        A renderable source (frames are made here, on the worker) or the
        chunk's frames already read.
    indices : range or list of int
        Frame numbers of the chunk.
    camera : Camera, optional
        Identifying camera (None: each frame's own).
    tracking : TrackingConfig
    centroid_options : dict, optional
    keep_frame : int
        Index whose pixels are kept.
    names, source_ms : list, optional
        Names and read times of frames given as a list.
    database : PairDatabase, optional
        Identification database (default: the camera's default one).
    identify_config : IdentifyConfig, optional
        Identification settings (default: its defaults).

    Returns
    -------
    list of FrameResult
        A frame whose ``meta["unavailable"]`` is ``excluded`` or ``rate``
        gets that status and is not identified (the prior keeps propagating).
    """
    from startrack.pipeline.run.tracking import Tracker

    tracker = None
    out: list[FrameResult] = []
    for k, i in enumerate(indices):
        t0 = time.perf_counter()
        frame = frames[k] if isinstance(frames, list) else frames.frame(i)
        read_ms = source_ms[k] if source_ms is not None else (time.perf_counter() - t0) * 1e3
        name = names[k] if names is not None else f"{getattr(frames, 'frame_prefix', 'sim')}:{i}"
        cam = camera if camera is not None else frame.camera
        if tracker is None and cam is not None:
            tracker = Tracker(
                cam, config=tracking, database=database, identify_config=identify_config
            )
        reason = frame.meta.get("unavailable")
        if reason in UNAVAILABLE_STATUSES:
            out.append(
                FrameResult(
                    index=i,
                    name=name,
                    status=reason,
                    timings_ms={"source": read_ms},
                    attitude_true=frame.attitude,
                    message=f"no attitude: {reason}",
                )
            )
            continue
        out.append(
            process_frame(
                frame,
                camera,
                index=i,
                name=name,
                centroid_options=centroid_options,
                keep_image=i == keep_frame,
                source_ms=read_ms,
                tracker=tracker,
            )
        )
    return out


def warm_worker(source: Any, camera: Camera | None, index: int) -> float:
    """Warm a process: one throw-away frame through every stage; its time, s.

    Loads the catalogs, the renderer's fixed-pattern maps, the centroider and
    the identification database (``camera``: the identifying camera, None
    for the frame's own).
    """
    from startrack.pipeline import stage_calls

    t0 = time.perf_counter()
    frame = source.frame(index)
    stage_calls.identify(stage_calls.find_stars(frame), camera or frame.camera)
    return time.perf_counter() - t0


def process_frames(
    client: Any,
    config: Any,
    source: Any,
    done: Callable[[FrameResult], None],
    *,
    workers: int = 1,
    tracking: TrackingConfig | None = None,
) -> tuple[int, float, float]:
    """Process the frames of a run, calling ``done`` with each result.

    Parameters
    ----------
    client : distributed.Client or None
        None: in this process.
    config : RunConfig
    source : SimulatedSource or None
        The run's simulated source (None: ``config.source`` is read here).
    done : callable
        Called with each :class:`FrameResult` in completion order.
    workers : int
        Worker count to report when the scheduler does not say.
    tracking : TrackingConfig, optional
        Track through chunks of consecutive frames (None: every frame on its own).

    Returns
    -------
    n_workers : int
    t_loop, t_end : float
        ``time.perf_counter()`` when the frame loop started (after the warm-up)
        and when its last result was handled.
    """
    n_workers = worker_count(client, workers)
    centroid = dict(config.centroid)

    def done_chunk(results: list[FrameResult]) -> None:
        for res in results:
            done(res)

    if source is None:
        t_loop = time.perf_counter()
        if tracking is None:
            map_tasks(client, process_frame, _recorded_calls(config, centroid), done)
        else:
            calls = _recorded_chunks(config, centroid, tracking)
            map_tasks(client, process_chunk, calls, done_chunk)
        return n_workers, t_loop, time.perf_counter()
    first = config.first_frame
    n = config.n_frames if source.count is None else min(config.n_frames, source.count)
    warm = (source, config.camera or source.camera, first)
    if tracking is not None:
        task, on_result = process_chunk, done_chunk
        calls: Any = (
            (
                (_chunk_source(source, lo, hi), range(lo, hi), config.camera),
                {
                    "tracking": tracking,
                    "centroid_options": centroid,
                    "keep_frame": config.keep_frame,
                },
            )
            for lo, hi in chunk_bounds(first, n, tracking.chunk_frames)
        )
    elif client is None:  # here: one frame at a time (the progress bar moves per frame)
        task, on_result = process_simulated_frame, done
        calls = (
            (
                (source, i, config.camera),
                {"centroid_options": centroid, "keep_image": i == config.keep_frame},
            )
            for i in range(first, first + n)
        )
    else:
        # On workers: batches of frames per task, so the scheduler's, the
        # client's and the worker's cost per task (~5 ms of CPU in all, on the
        # cores the workers share) is paid once per batch; each batch's results
        # travel back together, and the batches go to the scheduler as one graph.
        task, on_result = process_simulated_frames, done_chunk
        calls = [
            (
                (source, range(lo, hi), config.camera),
                {"centroid_options": centroid, "keep_frame": config.keep_frame},
            )
            for lo, hi in batch_bounds(first, n, n_workers)
        ]
    # What the warm-up loads (catalogs, database, renderer maps) stays out of
    # the workers' garbage collections until the loop ends (this process's
    # heap: map_tasks).
    with warmed_workers(client, warm_worker, *warm):
        t_loop = time.perf_counter()
        map_tasks(client, task, calls, on_result)
        t_end = time.perf_counter()
    return n_workers, t_loop, t_end


#: Most frames in one worker task of an untracked simulated run (about 0.7 s
#: of one core: the progress bar still moves, a batch's results stay ~1 MB).
MAX_BATCH_FRAMES = 32


def batch_bounds(first: int, n_frames: int, n_workers: int) -> list[tuple[int, int]]:
    """``[(lo, hi), ...]`` frame ranges of an untracked run's worker tasks.

    Factoring: round after round, half of the frames still left are cut into
    one batch per worker (at most :data:`MAX_BATCH_FRAMES`), so the batches
    shrink to one frame each at the end and no worker idles through another's
    last batch, in few tasks (120 frames on 2 workers: 30, 30, 15, 15, 8, 8,
    4, 4, 2, 2, 1, 1; every task costs ~10 ms of CPU on the shared cores).
    Half, not all, of what is left: the scheduler hands each worker its next
    task while it computes the current one.
    """
    workers = max(1, n_workers)
    out: list[tuple[int, int]] = []
    lo, end = first, first + n_frames
    while lo < end:
        size = min(MAX_BATCH_FRAMES, max(1, -(-(end - lo) // (2 * workers))))
        for _ in range(workers):
            hi = min(end, lo + size)
            if hi > lo:
                out.append((lo, hi))
            lo = hi
    return out


def process_simulated_frames(
    source: Any,
    indices: range,
    camera: Camera | None,
    *,
    centroid_options: dict | None = None,
    keep_frame: int = -1,
) -> list[FrameResult]:
    """:func:`~startrack.pipeline.run.frame.process_simulated_frame` of each frame of
    ``indices`` (one worker task; ``keep_frame``: the index whose pixels are kept)."""
    return [
        process_simulated_frame(
            source, i, camera, centroid_options=centroid_options, keep_image=i == keep_frame
        )
        for i in indices
    ]


def _chunk_source(source: Any, lo: int, hi: int) -> Any:
    """The part of a source a chunk task needs (a scenario ships only its frames' truth)."""
    chunk = getattr(source, "chunk", None)
    return chunk(lo, hi) if chunk is not None else source


def _recorded_chunks(
    config: Any, centroid: dict, tracking: TrackingConfig
) -> Iterator[tuple[tuple, dict]]:
    """``process_chunk`` calls of a ``dir:`` or ``serial:`` source, frames read here."""
    pending: list[tuple[tuple, dict]] = []

    def flush() -> tuple[tuple, dict]:
        frames = [args[0] for args, _ in pending]
        first = pending[0][1]["index"]
        call = (
            (frames, range(first, first + len(frames)), config.camera),
            {
                "tracking": tracking,
                "centroid_options": centroid,
                "keep_frame": config.keep_frame,
                "names": [kw["name"] for _, kw in pending],
                "source_ms": [kw["source_ms"] for _, kw in pending],
            },
        )
        pending.clear()
        return call

    for call in _recorded_calls(config, centroid):
        pending.append(call)
        if len(pending) == tracking.chunk_frames:
            yield flush()
    if pending:
        yield flush()


def _recorded_calls(config: Any, centroid: dict) -> Iterator[tuple[tuple, dict]]:
    """``process_frame`` calls for the frames of a ``dir:`` or ``serial:`` source."""
    from startrack.hardware.source import open_source

    with open_source(config.source, camera=config.camera, count=config.n_frames) as src:
        frames = iter(src)
        for k in range(config.n_frames):
            t_read = time.perf_counter()
            frame = next(frames, None)
            if frame is None:
                return
            read_ms = (time.perf_counter() - t_read) * 1e3
            name = str(frame.meta.get("source", frame.meta.get("path", f"frame:{k}")))
            yield (
                (frame, config.camera),
                {
                    "index": k,
                    "name": name,
                    "centroid_options": centroid,
                    "keep_image": k == config.keep_frame,
                    "source_ms": read_ms,
                },
            )
