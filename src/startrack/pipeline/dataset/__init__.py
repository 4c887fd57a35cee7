"""Labelled image datasets, generated in parallel (Dask), deterministic and resumable.

A dataset directory holds, per frame ``i``, an image ``frame_<i:06d>.<ext>``
and its JSON truth sidecar ``frame_<i:06d>.json`` (the sidecar layout of
:mod:`startrack.frames`, plus a ``"dataset"`` key with the frame index, the
seed and the values drawn for ``--vary``), and one manifest ``dataset.json``::

    {"format": "startrack-dataset", "version": 1, "status": "complete",
     "config": {...},            # everything that determines the pixels
     "seed": S, "n_frames": N,
     "versions": {"python": ..., "numpy": ..., "startrack": ...},
     "frames": [{"index", "image", "truth", "ra_deg", "dec_deg", "roll_deg",
                 "vary": {...}}, ...],
     "files": {"frame_000000.fits": {"sha256": ..., "bytes": ...}, ...}}

Determinism (the frames of one :class:`~startrack.hardware.simulated.SimulatedSource`)
    Frame ``i`` draws everything (attitude, varied parameters, noise) from
    ``np.random.SeedSequence(seed).spawn(n)[i]`` (spawn key ``(i,)``), split
    into three independent child streams; the detector's fixed pattern comes
    from ``seed`` alone.  Nothing depends on the worker count, the order in
    which frames are made, or on resumption.
Resumption
    Each task renders into a private staging directory, moves the image and
    then the sidecar into place with :func:`os.replace`, and only then writes
    a small completion record ``.progress/frame_<i>.json`` holding both files'
    hashes.  A frame counts as done when its record exists and both files
    still match it; everything else is redone.  A killed run therefore leaves
    only complete files under final names, and a restarted one skips the
    finished frames.  ``dataset.json`` is written (atomically) at the start,
    with ``status: "in_progress"``, and rewritten complete at the end.

The parts: :mod:`.config` (:class:`DatasetConfig`, ``--vary``, the frame
plan), :mod:`.files` (one frame's files and the manifest), :mod:`.generate`
(:func:`generate_dataset`) and :mod:`.verify` (:func:`verify_dataset`).
"""

from startrack.pipeline.dataset.config import (
    DATASET_FORMATS,
    MANIFEST_NAME,
    DatasetConfig,
    frame_plan,
    load_attitudes,
    parse_vary,
)
from startrack.pipeline.dataset.generate import DatasetResult, generate_dataset
from startrack.pipeline.dataset.verify import VerifyResult, verify_dataset

__all__ = [
    "DATASET_FORMATS",
    "MANIFEST_NAME",
    "DatasetConfig",
    "DatasetResult",
    "VerifyResult",
    "frame_plan",
    "generate_dataset",
    "load_attitudes",
    "parse_vary",
    "verify_dataset",
]
