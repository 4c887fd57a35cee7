"""Where a run's frames are processed: on Dask workers, or in this process.

Simulated frames are rendered *on the workers* (each task renders frame ``i``
of the run's :class:`~startrack.hardware.simulated.SimulatedSource` and
processes it, so only results travel); recorded and live frames are read in
this process (a serial port is sequential) and processed on the workers.
Workers are warmed first (catalog, renderer, identification database) so the
frame loop measures the steady state.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

from startrack.camera import Camera
from startrack.pipeline._cluster import map_tasks, worker_count
from startrack.pipeline.run.frame import FrameResult, process_frame, process_simulated_frame

__all__ = ["process_frames", "warm_worker"]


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
) -> tuple[int, float]:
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

    Returns
    -------
    n_workers : int
    t_loop : float
        ``time.perf_counter()`` when the frame loop started (after the warm-up).
    """
    n_workers = worker_count(client, workers)
    centroid = dict(config.centroid)
    if source is None:
        t_loop = time.perf_counter()
        map_tasks(client, process_frame, _recorded_calls(config, centroid), done)
        return n_workers, t_loop
    first = config.first_frame
    n = config.n_frames if source.count is None else min(config.n_frames, source.count)
    warm = (source, config.camera or source.camera, first)
    if client is None:
        warm_worker(*warm)
    else:
        client.run(warm_worker, *warm)
    t_loop = time.perf_counter()
    calls = (
        (
            (source, i, config.camera),
            {"centroid_options": centroid, "keep_image": i == config.keep_frame},
        )
        for i in range(first, first + n)
    )
    map_tasks(client, process_simulated_frame, calls, done)
    return n_workers, t_loop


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
