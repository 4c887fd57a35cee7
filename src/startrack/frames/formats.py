"""Frame file formats: which exist, which suffixes select them, and resolving a path's format."""

from __future__ import annotations

import os
from pathlib import Path

from startrack.errors import FrameFormatError

__all__ = ["FRAME_FORMATS", "READ_ONLY_FORMATS", "resolve_frame_format"]

#: Writable formats and the file suffixes that select them.
FRAME_FORMATS = {
    "fits": (".fits", ".fit", ".fts"),
    "png": (".png",),
    "tiff": (".tiff", ".tif"),
    "exr": (".exr",),
    "npz": (".npz",),
}
#: Read-only formats (no truth of their own; a sidecar is still used when present).
READ_ONLY_FORMATS = {"jpeg": (".jpg", ".jpeg")}
_ALIASES = {"fit": "fits", "fts": "fits", "tif": "tiff", "jpg": "jpeg"}


def resolve_frame_format(
    path: str | os.PathLike, format: str | None = None, *, reading: bool = False
) -> str:
    """The frame format (``"fits"``, ``"png"``, ...) for a path, or a clear error.

    Parameters
    ----------
    path : path-like
        The file; its suffix selects the format unless ``format`` is given.
    format : str, optional
        An explicit format name (``"fits"``, ``"tif"``, ``".png"``...).
    reading : bool
        Also accept the read-only formats (jpeg).

    Raises
    ------
    FrameFormatError
        Naming the allowed formats or suffixes (for writing: fits, png, tiff,
        exr, npz; reading also accepts jpeg).
    """
    table = dict(FRAME_FORMATS, **(READ_ONLY_FORMATS if reading else {}))
    if format is not None:
        key = format.lower().lstrip(".")
        key = _ALIASES.get(key, key)
        if key not in table:
            raise FrameFormatError(
                f"unknown frame format {format!r}; allowed: {', '.join(sorted(table))}"
            )
        return key
    path = Path(path)
    suffix = path.suffix.lower()
    for key, suffixes in table.items():
        if suffix in suffixes:
            return key
    allowed = ", ".join(s for v in table.values() for s in v)
    raise FrameFormatError(
        f"unknown frame file type {suffix or '(none)'!r} of {path}; allowed: {allowed}"
    )
