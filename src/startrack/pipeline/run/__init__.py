"""End-to-end runs: source -> centroid -> identify -> (calibrate), timed per stage.

:func:`run_pipeline` takes frames from a source spec (``sim``, ``dir:PATH``,
``serial:DEVICE``), finds and centroids the stars of each, identifies them
with the pipeline's camera (which may be uncalibrated), compares everything
with the truth when the frame carries it, and optionally calibrates the camera
on orbit from all identified frames (any estimator of
:data:`startrack.calibrate.onorbit.ESTIMATORS`), then identifies the frames
again with the calibrated camera.  Each frame gives a :class:`FrameResult`;
the run gives a :class:`RunResult` that :mod:`startrack.pipeline.report` turns
into ``report.md``, ``report.json`` and plots.

Simulated frames come from one
:class:`~startrack.hardware.simulated.SimulatedSource` (the same source as
``startrack dataset`` and the camera emulator, keyed by frame index) and are
rendered *on the workers* (only results travel), so ``run --source sim
--seed S`` sees the same frames as ``dataset --seed S``.  Recorded and live
frames are read in this process (a serial port is sequential) and processed
on the workers.

Sequences (``scenario:`` sources, ``sim`` slews) are tracked: the first
frame of each chunk is identified lost-in-space and the others from the
previous attitude propagated by the measured or commanded rate, falling back
to lost-in-space when tracking fails (:mod:`.tracking`); the summary counts
frames by mode with their identification time.

The parts: :mod:`.frame` (one frame: :func:`process_frame`, truth
comparison), :mod:`.tracking` (:class:`Tracker`, :class:`TrackingConfig`),
:mod:`.workers` (Dask scheduling, warm-up, tracked chunks), :mod:`.calibration`
(the calibration hand-off) and :mod:`.driver` (:class:`RunConfig`,
:class:`RunResult`, :func:`run_pipeline`).
"""

from startrack.pipeline.run.calibration import (
    CALIBRATION_GATE_SIGMA,
    REIDENTIFY_PASSES,
    calibrate_run,
    collect_matches,
    debiased_matches,
    reidentify,
)
from startrack.pipeline.run.driver import RunConfig, RunResult, run_pipeline, simulated_source
from startrack.pipeline.run.frame import FrameResult, process_frame, process_simulated_frame
from startrack.pipeline.run.tracking import MODES, Tracker, TrackingConfig, TrackStep
from startrack.pipeline.run.workers import process_chunk

__all__ = [
    "CALIBRATION_GATE_SIGMA",
    "MODES",
    "REIDENTIFY_PASSES",
    "FrameResult",
    "RunConfig",
    "RunResult",
    "TrackStep",
    "Tracker",
    "TrackingConfig",
    "calibrate_run",
    "collect_matches",
    "debiased_matches",
    "process_chunk",
    "process_frame",
    "process_simulated_frame",
    "reidentify",
    "run_pipeline",
    "simulated_source",
]
