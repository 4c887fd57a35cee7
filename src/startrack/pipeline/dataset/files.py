"""A dataset's files: one frame written atomically with its record, and the manifest.

Each task renders into a private staging directory, moves the image and then
the sidecar into place with :func:`os.replace`, and only then writes a small
completion record ``.progress/frame_<i>.json`` holding both files' hashes
(:func:`make_frame`).  A frame counts as done when its record exists and both
files still match it (:func:`frame_files_ok`).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from startrack.errors import DatasetError, FrameIOError
from startrack.fileio import atomic_write_json, sha256_file
from startrack.pipeline._provenance import package_versions
from startrack.pipeline.dataset.config import MANIFEST_NAME, DatasetConfig

__all__ = [
    "PROGRESS_DIR",
    "STAGING_DIR",
    "config_difference",
    "frame_files_ok",
    "make_frame",
    "manifest",
    "read_manifest",
]

MANIFEST_FORMAT = "startrack-dataset"
MANIFEST_VERSION = 1
#: Completion records of finished frames (removed when the dataset is complete).
PROGRESS_DIR = ".progress"
#: Private directories frames are written in before they move into place.
STAGING_DIR = ".staging"


def frame_files_ok(out: Path, record: Mapping[str, Any]) -> bool:
    """Whether every file of a frame's record exists with its recorded size and hash."""
    try:
        for name, info in record["files"].items():
            path = out / name
            if not path.is_file() or path.stat().st_size != info["bytes"]:
                return False
            if sha256_file(path) != info["sha256"]:
                return False
    except (KeyError, TypeError, OSError):
        return False
    return True


def make_frame(config_dict: dict, index: int, out_dir: str) -> dict:
    """Render, write and record one frame (runs on a worker; picklable by reference).

    Returns
    -------
    dict
        The frame's record (the manifest's ``frames`` entry, its ``files``
        and the render time ``render_s``).
    """
    from startrack.frames import write_frame

    config = DatasetConfig.from_dict(config_dict)
    out = Path(out_dir)
    source = config.source()
    plan = source.plan(index)
    t0 = time.perf_counter()
    frame = source.render(plan)
    render_s = time.perf_counter() - t0
    meta = dict(frame.meta)
    meta["dataset"] = {"index": index, "seed": config.seed, "vary": plan.vary}
    frame = frame.replace(meta=meta)
    image_name, truth_name = config.image_name(index), config.truth_name(index)
    staging_root = out / STAGING_DIR
    staging_root.mkdir(exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f"frame_{index:06d}.", dir=staging_root))
    try:
        write_frame(frame, staging / image_name, format=config.format)
        files = {}
        for name in (image_name, truth_name):
            p = staging / name
            files[name] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
        # Image first, sidecar second, record last: a frame with a record is
        # complete; anything else is redone on resumption.
        for name in (image_name, truth_name):
            os.replace(staging / name, out / name)
    except OSError as exc:
        if isinstance(exc, FrameIOError):
            raise
        raise FrameIOError(f"cannot write frame {index} to {out}: {exc.strerror or exc}") from exc
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    from startrack.attitude import to_radec_roll

    ra, dec, roll = to_radec_roll(plan.attitude)
    record = {
        "index": index,
        "image": image_name,
        "truth": truth_name,
        "ra_deg": float(ra),
        "dec_deg": float(dec),
        "roll_deg": float(roll),
        "vary": plan.vary,
        "n_stars_in_frame": _n_in_frame(frame),
        "files": files,
    }
    atomic_write_json(out / PROGRESS_DIR / f"frame_{index:06d}.json", record, fsync=True)
    record["render_s"] = render_s
    return record


def _n_in_frame(frame: Any) -> int | None:
    if frame.stars is None or "in_frame" not in frame.stars.colnames:
        return None
    return int(np.count_nonzero(np.asarray(frame.stars["in_frame"])))


# ---------------------------------------------------------------------- manifest
def read_manifest(out: Path) -> dict | None:
    """The manifest of dataset directory ``out`` (None when there is none)."""
    path = out / MANIFEST_NAME
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: unreadable manifest ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise DatasetError(f"{path} is not a startrack dataset manifest")
    return data


def config_difference(old: Mapping[str, Any], new: Mapping[str, Any]) -> str | None:
    """The first key two configurations differ in, for an error message (None: equal)."""
    keys = sorted(set(old) | set(new))
    for key in keys:
        if old.get(key) != new.get(key):
            a, b = json.dumps(old.get(key)), json.dumps(new.get(key))
            if len(a) > 60 or len(b) > 60:
                return f"{key} differs"
            return f"{key} is {a} there, {b} now"
    return None


def manifest(config: DatasetConfig, records: Sequence[dict], *, status: str) -> dict:
    """The manifest of a dataset with these frame records."""
    files: dict[str, Any] = {}
    frames = []
    for rec in sorted(records, key=lambda r: r["index"]):
        files.update(rec["files"])
        frames.append({k: v for k, v in rec.items() if k not in ("files", "render_s")})
    return {
        "format": MANIFEST_FORMAT,
        "version": MANIFEST_VERSION,
        "status": status,
        "config": config.to_dict(),
        "seed": config.seed,
        "n_frames": config.n_frames,
        "versions": package_versions(),
        "frames": frames,
        "files": files,
    }
