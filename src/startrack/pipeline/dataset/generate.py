"""Generating a dataset: every missing frame, in parallel (Dask), resuming an interrupted run.

``dataset.json`` is written (atomically) at the start, with ``status:
"in_progress"``, and rewritten complete at the end; frames already complete
(their record and files intact) are skipped.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from startrack.errors import ConfigError, DatasetError
from startrack.fileio import atomic_write_json, check_writable_dir
from startrack.pipeline._cluster import dask_client, map_tasks, progress_enabled, worker_count
from startrack.pipeline.dataset.config import MANIFEST_NAME, DatasetConfig
from startrack.pipeline.dataset.files import (
    PROGRESS_DIR,
    STAGING_DIR,
    config_difference,
    frame_files_ok,
    make_frame,
    manifest,
    read_manifest,
)

__all__ = ["DatasetResult", "generate_dataset"]


@dataclass(frozen=True, kw_only=True)
class DatasetResult:
    """What :func:`generate_dataset` did.

    Attributes
    ----------
    out_dir : Path
    n_frames : int
        Frames in the dataset.
    n_rendered : int
        Frames made by this call.
    n_skipped : int
        Frames already complete from an earlier (interrupted) run.
    seconds : float
        Wall time of this call, s.
    workers : int
        Worker processes used (1: in this process).
    """

    out_dir: Path
    n_frames: int
    n_rendered: int
    n_skipped: int
    seconds: float
    workers: int

    @property
    def frames_per_s(self) -> float:
        """Frames made per second of wall time by this call."""
        return self.n_rendered / self.seconds if self.seconds > 0 else float("nan")


def generate_dataset(
    config: DatasetConfig,
    out_dir: str | os.PathLike[str],
    *,
    workers: int = 1,
    scheduler: str | None = None,
    order: Sequence[int] | None = None,
    progress: bool | None = None,
    on_frame: Callable[[dict], None] | None = None,
) -> DatasetResult:
    """Render a labelled dataset into ``out_dir`` (resuming an interrupted one).

    Parameters
    ----------
    config : DatasetConfig
    out_dir : path-like
        Created if missing.  If it already holds a dataset, its configuration
        must equal ``config`` (then only the missing frames are made).
    workers : int
        1 renders in this process; K > 1 starts a local Dask cluster of K
        single-threaded worker processes.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://HOST:PORT``) to use
        instead; its workers must see ``out_dir`` at the same path.
    order : sequence of int, optional
        Order in which frames are submitted (a permutation of a subset of
        ``range(n)``; default ascending).  Frames not listed are not made, and
        the manifest stays ``in_progress``.  The files do not depend on it.
    progress : bool, optional
        Show a tqdm bar (default: when stderr is a terminal).
    on_frame : callable, optional
        Called with each finished frame's record (in completion order).

    Returns
    -------
    DatasetResult

    Raises
    ------
    DatasetError
        ``out_dir`` holds a dataset with another configuration.
    FrameIOError
        ``out_dir`` cannot be created or written (read-only, full disk).
    SchedulerError
        The scheduler cannot be reached.
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    new_config = config.to_dict()
    # Check an existing dataset before touching anything in the directory.
    existing = read_manifest(out) if out.is_dir() else None
    if existing is not None:
        diff = config_difference(existing.get("config", {}), new_config)
        if diff is not None:
            raise DatasetError(
                f"{out} holds a dataset with another configuration ({diff}); "
                "use a new --out directory or the same settings to resume"
            )
    indices = list(range(config.n_frames)) if order is None else [int(i) for i in order]
    if len(set(indices)) != len(indices) or any(not 0 <= i < config.n_frames for i in indices):
        raise ConfigError(f"order must list distinct frame indices in 0..{config.n_frames - 1}")
    # Fail fast on a read-only or impossible --out, then reach the cluster
    # before writing any file: an unreachable scheduler changes nothing.
    check_writable_dir(out)
    with dask_client(workers=workers, scheduler=scheduler) as client:
        return _generate(
            config,
            out,
            indices,
            client,
            workers=workers,
            progress=progress,
            on_frame=on_frame,
            t_start=t_start,
        )


def _generate(
    config: DatasetConfig,
    out: Path,
    indices: list[int],
    client: Any,
    *,
    workers: int,
    progress: bool | None,
    on_frame: Callable[[dict], None] | None,
    t_start: float,
) -> DatasetResult:
    new_config = config.to_dict()
    existing = read_manifest(out) if out.is_dir() else None
    check_writable_dir(out)
    progress_dir = out / PROGRESS_DIR
    progress_dir.mkdir(exist_ok=True)
    # A previous run killed mid-frame may have left staging debris: never data.
    shutil.rmtree(out / STAGING_DIR, ignore_errors=True)
    done: dict[int, dict] = {}
    for index in range(config.n_frames):
        rec_path = progress_dir / f"frame_{index:06d}.json"
        if not rec_path.is_file():
            continue
        try:
            rec = json.loads(rec_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            continue
        if frame_files_ok(out, rec):
            done[index] = rec
    if existing is not None:
        # Frames of a finished (or earlier) manifest count as done when intact.
        files = existing.get("files") or {}
        for entry in existing.get("frames") or []:
            index = int(entry.get("index", -1))
            if index in done or not 0 <= index < config.n_frames:
                continue
            names = (entry.get("image"), entry.get("truth"))
            if not all(n in files for n in names):
                continue
            rec = dict(entry, files={n: files[n] for n in names})
            if frame_files_ok(out, rec):
                done[index] = rec
    if existing is None or existing.get("status") != "complete" or len(done) < config.n_frames:
        atomic_write_json(
            out / MANIFEST_NAME,
            manifest(config, list(done.values()), status="in_progress"),
            fsync=True,
        )
    todo = [i for i in indices if i not in done]
    n_workers = worker_count(client, workers)
    from tqdm import tqdm

    bar = tqdm(
        total=len(indices),
        initial=len(indices) - len(todo),
        unit="frame",
        desc="dataset",
        disable=not progress_enabled(progress),
        leave=False,
    )

    made: list[int] = []

    def finished(rec: dict) -> None:
        done[rec["index"]] = rec
        made.append(rec["index"])
        bar.update(1)
        if on_frame is not None:
            on_frame(rec)

    try:
        # A list: the frames' tasks go to the scheduler as one graph.
        map_tasks(client, make_frame, [((new_config, i, str(out)), {}) for i in todo], finished)
    finally:
        bar.close()
    complete = len(done) == config.n_frames
    atomic_write_json(
        out / MANIFEST_NAME,
        manifest(config, list(done.values()), status="complete" if complete else "in_progress"),
        fsync=True,
    )
    shutil.rmtree(out / STAGING_DIR, ignore_errors=True)
    if complete:
        shutil.rmtree(progress_dir, ignore_errors=True)
    return DatasetResult(
        out_dir=out,
        n_frames=config.n_frames,
        n_rendered=len(made),
        n_skipped=len(indices) - len(todo),
        seconds=time.perf_counter() - t_start,
        workers=n_workers,
    )
