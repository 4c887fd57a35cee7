"""Checking a dataset: every file against the size and SHA-256 in its manifest."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from startrack.errors import DatasetError
from startrack.fileio import sha256_file
from startrack.pipeline.dataset.config import MANIFEST_NAME
from startrack.pipeline.dataset.files import read_manifest

__all__ = ["VerifyResult", "verify_dataset"]


@dataclass(frozen=True, kw_only=True)
class VerifyResult:
    """Outcome of :func:`verify_dataset`.

    Attributes
    ----------
    ok : bool
        Every file listed in the manifest exists with the recorded size and hash,
        and the dataset is complete.
    n_files : int
        Files checked.
    bad : tuple of (name, reason)
        Problems, in file order (the first is the one the CLI names).
    """

    ok: bool
    n_files: int
    bad: tuple[tuple[str, str], ...]


def verify_dataset(
    out_dir: str | os.PathLike[str], *, stop_at_first: bool = False
) -> VerifyResult:
    """Check every file of a dataset against the hashes in its manifest.

    Raises
    ------
    DatasetError
        When ``out_dir`` has no readable manifest.
    """
    out = Path(out_dir)
    if not out.is_dir():
        raise DatasetError(f"dataset directory not found: {out}")
    manifest = read_manifest(out)
    if manifest is None:
        raise DatasetError(f"{out} has no {MANIFEST_NAME}; not a dataset directory")
    bad: list[tuple[str, str]] = []
    files = manifest.get("files") or {}
    if manifest.get("status") != "complete":
        bad.append((MANIFEST_NAME, "dataset is incomplete (interrupted run; rerun to resume)"))
    n_expected = int(manifest.get("n_frames", 0))
    listed = {f["index"] for f in manifest.get("frames", [])}
    missing = sorted(set(range(n_expected)) - listed)
    if missing:
        bad.append((MANIFEST_NAME, f"{len(missing)} frame(s) missing, first is {missing[0]}"))
    for name in sorted(files):
        if bad and stop_at_first:
            break
        info = files[name]
        path = out / name
        if not path.is_file():
            bad.append((name, "missing"))
            continue
        size = path.stat().st_size
        if size != info.get("bytes"):
            bad.append((name, f"size {size} bytes, manifest says {info.get('bytes')}"))
            continue
        if sha256_file(path) != info.get("sha256"):
            bad.append((name, "SHA-256 differs from the manifest"))
    return VerifyResult(ok=not bad, n_files=len(files), bad=tuple(bad))
