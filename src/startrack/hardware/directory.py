"""Frames from image files in a directory (``dir:PATH`` sources).

Reads FITS, PNG, TIFF, JPEG, OpenEXR and NPZ files with
:func:`startrack.frames.read_frame` in natural order (``f2`` before ``f10``),
so recorded frames from a real camera stand in for rendered ones.  Metadata
comes from, in order of precedence: a startrack sidecar or FITS header (via
``read_frame``); a plain JSON sidecar ``<stem>.json`` with any of the keys
``exposure_s``, ``timestamp``, ``epoch_jyear``, ``gain_e_per_adu``,
``bias_adu`` (others go to ``meta``); and a timestamp in the file name
(``2019-07-29T204726`` or ``2019-07-29T20:47:26``).  Optional dark and flat
frames correct the pixels: ``(raw - dark) / flat_norm``, where ``flat_norm``
is the (dark-subtracted) flat divided by its median; corrected frames are
float32 ADU.
"""

from __future__ import annotations

import contextlib
import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from startrack.errors import FrameFormatError, FrameIOError
from startrack.hardware._frame import jyear_from_unix, unix_from_iso
from startrack.hardware.source import BaseSource, opt_bool, opt_int, option_schema

__all__ = ["FRAME_SUFFIXES", "DirectorySource", "natural_key"]

#: File suffixes a directory source reads (case-insensitive).
FRAME_SUFFIXES = (
    ".fits",
    ".fit",
    ".fts",
    ".png",
    ".tif",
    ".tiff",
    ".jpg",
    ".jpeg",
    ".exr",
    ".npz",
)
_PLAIN_KEYS = ("exposure_s", "timestamp", "epoch_jyear", "gain_e_per_adu", "bias_adu")
_NAME_TIME = re.compile(r"(\d{4}-\d{2}-\d{2})[T_ ](\d{2}):?(\d{2}):?(\d{2}(?:\.\d+)?)")


def natural_key(name: str) -> list[Any]:
    """Sort key that orders digit runs by value: ``a2 < a10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


class DirectorySource(BaseSource):
    """Every frame file in a directory, in natural order.

    Parameters
    ----------
    path : path-like
        Directory (not searched recursively).
    pattern : str
        Glob the names must match (default ``*``); only frame suffixes count.
    dark, flat : path-like, optional
        A dark frame (same exposure and size) and a flat field.
    camera : Camera, optional
        Attached to frames of the camera's shape that carry no camera.
    loop : bool
        Start again after the last file (endless).
    count : int, optional
        Stop after this many frames.

    Spec options (``dir:PATH?key=value&...``): ``pattern, dark, flat, loop, count``.

    Raises
    ------
    FrameIOError
        The directory does not exist or holds no frame files.
    """

    name = "dir"
    spec_options = option_schema(
        (str, "pattern dark flat"), (opt_bool, "loop"), (opt_int, "count")
    )

    def __init__(
        self,
        path: str | Path,
        *,
        pattern: str = "*",
        dark: str | Path | None = None,
        flat: str | Path | None = None,
        camera: Any = None,
        loop: bool = False,
        count: int | None = None,
    ) -> None:
        super().__init__(count=count)
        self.path = Path(path)
        self.name = f"dir:{self.path}"
        if not self.path.is_dir():
            raise FrameIOError(f"frame directory not found: {self.path}")
        self.files = sorted(
            (
                p
                for p in self.path.glob(pattern)
                if p.is_file() and p.suffix.lower() in FRAME_SUFFIXES
            ),
            key=lambda p: natural_key(p.name),
        )
        if not self.files:
            raise FrameIOError(
                f"no frame files ({', '.join(FRAME_SUFFIXES)}) matching {pattern!r} in {self.path}"
            )
        self.camera = camera
        self.loop = bool(loop)
        self.dark_path = None if dark is None else Path(dark)
        self.flat_path = None if flat is None else Path(flat)
        self._dark = None if dark is None else _calibration_image(dark, "dark")
        self._flat_norm = None
        if flat is not None:
            flat_img = _calibration_image(flat, "flat")
            if self._dark is not None:
                _same_shape(self._dark, flat_img, dark, flat)
                flat_img = flat_img - self._dark
            median = float(np.median(flat_img))
            if not median > 0:
                raise FrameFormatError(f"flat {flat}: median {median} must be > 0")
            flat_norm = flat_img / median
            if np.any(flat_norm <= 0):
                raise FrameFormatError(f"flat {flat}: has pixels <= 0 after normalisation")
            self._flat_norm = flat_norm.astype(np.float32)

    @property
    def len_hint(self) -> int | None:
        return self._capped_len(len(self.files), loop=self.loop)

    def _frames(self) -> Iterator[Any]:
        while True:
            for index, path in enumerate(self.files):
                yield self.read(path, index=index)
            if not self.loop:
                return

    def read(self, path: str | Path, *, index: int | None = None) -> Any:
        """One file as a corrected :class:`~startrack.frames.Frame`."""
        from startrack.frames import read_frame

        path = Path(path)
        frame = read_frame(path)
        changes: dict[str, Any] = {}
        meta = dict(frame.meta)
        meta.update({"source": "dir", "path": str(path)})
        if index is not None:
            meta["index"] = index
        plain = _plain_sidecar(path)
        for key in _PLAIN_KEYS:
            if getattr(frame, key) is None and plain.get(key) is not None:
                changes[key] = plain.pop(key)
        meta.update({k: v for k, v in plain.items() if k not in _PLAIN_KEYS})
        timestamp = changes.get("timestamp", frame.timestamp)
        if timestamp is None:
            timestamp = _timestamp_from_name(path.name)
            if timestamp is not None:
                changes["timestamp"] = timestamp
                meta["timestamp_from"] = "file name"
        epoch = changes.get("epoch_jyear", frame.epoch_jyear)
        if epoch is None and timestamp is not None:
            with contextlib.suppress(ValueError):
                changes["epoch_jyear"] = jyear_from_unix(unix_from_iso(str(timestamp)))
        image = frame.image
        if self._dark is not None or self._flat_norm is not None:
            image = image.astype(np.float32)
            if self._dark is not None:
                _same_shape(self._dark, image, self.dark_path, path)
                image = image - self._dark
                meta["dark"] = str(self.dark_path)
            if self._flat_norm is not None:
                _same_shape(self._flat_norm, image, self.flat_path, path)
                image = image / self._flat_norm
                meta["flat"] = str(self.flat_path)
            changes["image"] = image
        if (
            frame.camera is None
            and self.camera is not None
            and tuple(self.camera.shape) == image.shape
        ):
            changes["camera"] = self.camera
        changes["meta"] = meta
        return frame.replace(**changes)


def _calibration_image(path: str | Path, what: str) -> np.ndarray:
    from startrack.frames import read_frame

    try:
        return np.asarray(read_frame(path).image, dtype=np.float32)
    except FrameIOError as exc:
        raise FrameIOError(f"{what} frame: {exc}") from None


def _same_shape(a: np.ndarray, b: np.ndarray, name_a: Any, name_b: Any) -> None:
    if a.shape != b.shape:
        raise FrameFormatError(f"{name_a} has shape {a.shape} but {name_b} has {b.shape}")


def _plain_sidecar(path: Path) -> dict[str, Any]:
    """A JSON sidecar that is not a startrack one (read_frame ignores those)."""
    side = path.with_suffix(".json")
    if not side.is_file():
        return {}
    try:
        data = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise FrameFormatError(f"{side}: malformed JSON sidecar ({exc})") from None
    return dict(data) if isinstance(data, dict) else {}


def _timestamp_from_name(name: str) -> str | None:
    match = _NAME_TIME.search(name)
    if match is None:
        return None
    date, hh, mm, ss = match.groups()
    text = f"{date}T{hh}:{mm}:{ss}Z"
    try:
        unix_from_iso(text)
    except ValueError:
        return None
    return text
