"""File helpers below every stage: strict JSON encoding and atomic writes.

Every file startrack writes goes through :func:`atomic_path` (directly, or
through :func:`atomic_write_bytes`, :func:`atomic_write_text` and
:func:`atomic_write_json`): the content is written to a hidden temporary file
in the target's directory and moved into place with :func:`os.replace`, so a
killed run or a full disk never leaves a half-written file under its final
name, and the previous content (if any) survives a failed write.

JSON is strict: NaN and infinities become ``null``, numpy scalars and arrays
become Python numbers and lists (:func:`to_jsonable`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from startrack.errors import FrameIOError

__all__ = [
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "check_writable_dir",
    "dumps_json",
    "read_table",
    "sha256_file",
    "to_jsonable",
]


def to_jsonable(obj: Any) -> Any:
    """Convert ``obj`` to what :func:`json.dumps` accepts with ``allow_nan=False``.

    Mappings, lists and tuples are converted recursively; numpy arrays and
    scalars become lists and Python numbers; NaN and infinities become
    ``None``; paths become strings; dataclass instances become dicts of their
    fields; astropy ``Time`` becomes its ISO string.

    Raises
    ------
    TypeError
        For any other object (so that nothing is silently written as its repr).
    """
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})
    if type(obj).__name__ == "Time" and hasattr(obj, "isot"):
        return to_jsonable(obj.isot)
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


def dumps_json(obj: Any, *, indent: int | None = 2) -> str:
    """Strict JSON text of ``obj`` (see :func:`to_jsonable`), newline-terminated."""
    return json.dumps(to_jsonable(obj), indent=indent, allow_nan=False) + "\n"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], *, mkdir: bool = False) -> Iterator[Path]:
    """A temporary path to write ``path``'s content to; moved into place on success.

    The temporary file is hidden (``.name.XXXX.suffix``), lives in the target's
    directory (same filesystem, so :func:`os.replace` is atomic) and keeps the
    target's suffix, so writers that choose a format by suffix (matplotlib,
    astropy tables, numpy) work on it.  On an exception it is removed and the
    target is left as it was.

    Parameters
    ----------
    path : path-like
        The final file.
    mkdir : bool
        Create the parent directory first.

    Raises
    ------
    FrameIOError
        The directory is missing, read-only or full (an ``OSError`` raised
        inside the block is converted, with the target named).
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    try:
        if mkdir:
            directory.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(
            prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=directory
        )
        os.close(fd)
    except OSError as exc:
        raise FrameIOError(f"cannot write {path}: {exc.strerror or exc}") from None
    tmp = Path(tmp_name)
    # mkstemp makes 0600 files; give the final file the usual permissions.
    os.chmod(tmp, 0o666 & ~_umask())
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, FrameIOError):
            raise
        raise FrameIOError(f"cannot write {path}: {exc.strerror or exc}") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(
    path: str | os.PathLike[str], data: bytes, *, fsync: bool = False, mkdir: bool = False
) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`).

    ``fsync=True`` flushes the data to disk before the rename (for files that
    must survive a power cut, such as dataset manifests).
    """
    with atomic_path(path, mkdir=mkdir) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        if fsync:
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)


def atomic_write_text(
    path: str | os.PathLike[str], text: str, *, fsync: bool = False, mkdir: bool = False
) -> Path:
    """Write UTF-8 text atomically (see :func:`atomic_write_bytes`)."""
    return atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync, mkdir=mkdir)


def atomic_write_json(
    path: str | os.PathLike[str],
    obj: Any,
    *,
    indent: int | None = 2,
    fsync: bool = False,
    mkdir: bool = False,
) -> Path:
    """Write strict JSON (NaN -> null, keys in insertion order) atomically."""
    return atomic_write_text(path, dumps_json(obj, indent=indent), fsync=fsync, mkdir=mkdir)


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


def sha256_file(path: str | os.PathLike[str]) -> str:
    """SHA-256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_table(path: str | os.PathLike[str], *, what: str, error: type[Exception] = FrameIOError):
    """An astropy ``Table`` from an ECSV (``.ecsv``) or CSV (any other suffix) file.

    A missing or unreadable file raises ``error`` with one line naming ``what``
    the file was for (e.g. ``"catalog"``), the path and astropy's reason.
    """
    from astropy.table import Table

    path = Path(path)
    if not path.is_file():
        raise error(f"{what} file not found: {path}")
    fmt = "ascii.ecsv" if path.suffix.lower() == ".ecsv" else "ascii.csv"
    try:
        return Table.read(path, format=fmt)
    except Exception as exc:  # astropy raises many types for malformed text
        raise error(f"cannot read {what} file {path} as {fmt}: {exc}") from None
