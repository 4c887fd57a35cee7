"""Image level: a chunk of rendered frames through the pipeline of ``startrack run``.

:func:`image_chunk` renders the chunk's frames with a
:class:`~startrack.scenario.source.ScenarioSource` and processes them with
:func:`startrack.pipeline.run.workers.process_chunk` (centroid, then
identification with tracking), the code ``startrack run --source
scenario:FILE.toml`` runs, and turns the pipeline's results into the
scenario's :class:`~startrack.scenario.records.FrameRecords`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from startrack.scenario.matches import concat_matches
from startrack.scenario.records import CAUSES, FrameRecords
from startrack.scenario.timeline import Timeline

__all__ = ["image_chunk", "records_from_results"]

_STATUS_CAUSE = {"identified": 0, "excluded": 1, "rate": 2, "too_few_stars": 3}


def records_from_results(
    results: list[Any], timeline: Timeline, *, collect_matches: bool = False
) -> tuple[FrameRecords, Any]:
    """Scenario records (and calibration matches) from the pipeline's ``FrameResult`` list."""
    by_index = {r.index: r for r in results}
    records = FrameRecords.empty(timeline.index, timeline.t_s)
    tables = []
    for k, i in enumerate(timeline.index):
        res = by_index.get(int(i))
        if res is None:
            continue
        records.cause[k] = _STATUS_CAUSE.get(res.status, CAUSES.index("failed"))
        records.mode[k] = {"tracking": 1, "lost_in_space": 2}.get(res.mode, 0)
        records.n_stars[k] = res.n_stars
        records.identify_ms[k] = res.timings_ms.get("identify", np.nan)
        if not res.identified or res.attitude is None:
            continue
        records.n_matches[k] = res.n_matches
        records.n_wrong[k] = int(res.n_wrong or 0)
        records.q_est[k] = res.attitude.as_quat()
        m = res.match_columns
        if m is not None and len(m["frame"]):
            x, y = np.asarray(m["x_px"], float), np.asarray(m["y_px"], float)
            records.sigma_px[k] = float(np.sqrt(np.mean(np.asarray(m["sigma_px"], float) ** 2)))
            records.spread_px[k] = float(
                np.sqrt(np.mean((x - x.mean()) ** 2 + (y - y.mean()) ** 2))
            )
            if collect_matches:
                tables.append(m)
    records.finish_errors(timeline.q_cam_nominal)
    matches = None
    if collect_matches:
        from startrack.calibrate.onorbit import Matches

        matches = concat_matches([Matches.from_table(t) for t in tables])
    return records, matches


def image_chunk(
    scenario: Any,
    timeline: Timeline,
    *,
    collect_matches: bool = False,
    centroid_options: dict | None = None,
) -> tuple[FrameRecords, Any]:
    """Render, centroid and identify (with tracking) one chunk of frames.

    Parameters
    ----------
    scenario : Scenario
    timeline : Timeline
        The chunk's frames.
    collect_matches : bool
        Also return the identified stars for on-orbit calibration.
    centroid_options : dict, optional
        Options of :func:`startrack.centroid.find_stars`.
    """
    from startrack.pipeline.run.workers import process_chunk
    from startrack.scenario.point import database_for, epoch_jyear, identify_config
    from startrack.scenario.source import ScenarioSource

    source = ScenarioSource(scenario, timeline=timeline)
    camera = scenario.sensor.camera
    results = process_chunk(
        source,
        [int(i) for i in timeline.index],
        camera,
        tracking=scenario.tracking,
        centroid_options=centroid_options,
        database=database_for(camera, None, epoch_jyear(timeline)),
        identify_config=identify_config(collect_matches),
    )
    return records_from_results(results, timeline, collect_matches=collect_matches)
