"""The pipeline: end-to-end runs, labelled datasets at scale, reports and the demo.

* :mod:`startrack.pipeline.run` - source -> centroid -> identify -> (calibrate),
  timed per stage, with per-frame results (:func:`run_pipeline`);
* :mod:`startrack.pipeline.stage_calls` - the stages called one at a time, in
  memory or with file hand-offs (frame FITS -> stars ECSV -> identification
  JSON -> matches ECSV -> camera TOML);
* :mod:`startrack.pipeline.dataset` - deterministic, resumable, Dask-distributed
  dataset generation and verification (:func:`generate_dataset`,
  :func:`verify_dataset`);
* :mod:`startrack.pipeline.report` - ``report.md``, ``report.json`` and PNG plots;
* :mod:`startrack.pipeline.demo` - ``startrack demo`` (what ``make demo`` runs).

Simulated frames, in runs and datasets alike, come from
:class:`startrack.hardware.SimulatedSource`.  See ``docs/pipeline.md``.
"""

from startrack.pipeline.dataset import (
    DatasetConfig,
    DatasetResult,
    VerifyResult,
    frame_plan,
    generate_dataset,
    verify_dataset,
)
from startrack.pipeline.run import (
    FrameResult,
    RunConfig,
    RunResult,
    calibrate_run,
    collect_matches,
    debiased_matches,
    process_frame,
    process_simulated_frame,
    reidentify,
    run_pipeline,
    simulated_source,
)
from startrack.pipeline.stage_calls import (
    calibrate_file,
    centroid_file,
    identify_file,
    matches_from_files,
    render_to_file,
)

__all__ = [
    "DatasetConfig",
    "DatasetResult",
    "FrameResult",
    "RunConfig",
    "RunResult",
    "VerifyResult",
    "calibrate_file",
    "calibrate_run",
    "centroid_file",
    "collect_matches",
    "debiased_matches",
    "frame_plan",
    "generate_dataset",
    "identify_file",
    "matches_from_files",
    "process_frame",
    "process_simulated_frame",
    "reidentify",
    "render_to_file",
    "run_pipeline",
    "simulated_source",
    "verify_dataset",
]
