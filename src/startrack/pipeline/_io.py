"""Small file helpers of the pipeline: atomic writes, hashes, package versions.

Every file the pipeline writes goes through :func:`atomic_write_bytes` (or a
staging directory and :func:`os.replace`), so a killed run never leaves a
half-written file under its final name.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import tempfile
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

from startrack.errors import FrameIOError

__all__ = [
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "check_writable_dir",
    "package_versions",
    "sha256_file",
]

# Packages whose versions can change the bytes of a rendered frame.
_VERSIONED_PACKAGES = (
    "startrack",
    "numpy",
    "scipy",
    "astropy",
    "scikit-image",
    "pillow",
    "tifffile",
    "OpenEXR",
    "dask",
    "distributed",
)


def sha256_file(path: str | os.PathLike[str]) -> str:
    """SHA-256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@contextlib.contextmanager
def _temporary_beside(path: Path) -> Iterator[Path]:
    # The temporary file lives in the target's directory (same filesystem, so
    # os.replace is atomic) under a hidden name that readers ignore.
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp makes 0600 files; give the final file the usual permissions.
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, 0o666 & ~mask)
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file + ``os.replace``).

    Raises
    ------
    FrameIOError
        When the directory is missing, read-only or full; the previous content
        of ``path`` (if any) is left untouched.
    """
    path = Path(path)
    try:
        with _temporary_beside(path) as tmp:
            with open(tmp, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
    except OSError as exc:
        if isinstance(exc, FrameIOError):
            raise
        raise FrameIOError(f"cannot write {path}: {exc.strerror or exc}") from exc


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write UTF-8 text atomically (see :func:`atomic_write_bytes`)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Write strict JSON (NaN -> null) atomically, keys in insertion order."""
    from startrack.cli._common import to_jsonable

    text = json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n"
    atomic_write_text(path, text)


def check_writable_dir(path: str | os.PathLike[str]) -> Path:
    """Create ``path`` if needed and prove it is writable by writing a probe file.

    ``os.access`` is not enough (it says yes to root on a read-only mount), so
    a real file is created and removed.

    Raises
    ------
    FrameIOError
        When the directory cannot be created or written to.
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise FrameIOError(f"output path {path} exists and is not a directory") from None
    except OSError as exc:
        raise FrameIOError(
            f"cannot create output directory {path}: {exc.strerror or exc}"
        ) from None
    if not path.is_dir():
        raise FrameIOError(f"output path {path} exists and is not a directory")
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-probe.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise FrameIOError(
            f"output directory {path} is not writable: {exc.strerror or exc}"
        ) from None
    return path


def package_versions() -> dict[str, str]:
    """Versions of Python and of the packages that shape a frame's bytes."""
    versions = {"python": platform.python_version()}
    for name in _VERSIONED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return versions
