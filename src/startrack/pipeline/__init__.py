"""The pipeline: end-to-end runs, labelled datasets at scale, reports and the demo.

* :mod:`startrack.pipeline.run` - source -> centroid -> identify -> (calibrate),
  timed per stage, with per-frame results (:func:`run_pipeline`);
* :mod:`startrack.pipeline.stages` - every stage alone, with file hand-offs
  (frame FITS -> stars ECSV -> identification JSON -> camera TOML);
* :mod:`startrack.pipeline.dataset` - deterministic, resumable, Dask-distributed
  dataset generation and verification (:func:`generate_dataset`,
  :func:`verify_dataset`);
* :mod:`startrack.pipeline.report` - ``report.md``, ``report.json`` and PNG plots;
* :mod:`startrack.pipeline.demo` - ``startrack demo`` (what ``make demo`` runs).

See ``docs/pipeline.md``.
"""

from startrack.pipeline.dataset import (
    DatasetConfig,
    DatasetResult,
    VerifyResult,
    generate_dataset,
    verify_dataset,
)
from startrack.pipeline.run import FrameResult, RunConfig, RunResult, run_pipeline

__all__ = [
    "DatasetConfig",
    "DatasetResult",
    "FrameResult",
    "RunConfig",
    "RunResult",
    "VerifyResult",
    "generate_dataset",
    "run_pipeline",
    "verify_dataset",
]
