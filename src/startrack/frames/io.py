"""Frame files: :func:`write_frame` and the one image reader, :func:`read_frame`.

Each format has its codec module (:mod:`~startrack.frames.fits`,
:mod:`~startrack.frames.png`, :mod:`~startrack.frames.tiff`,
:mod:`~startrack.frames.exr`, :mod:`~startrack.frames.npz`, and
:mod:`~startrack.frames.jpeg` for reading only), each with ``write(frame, fh,
sidecar)`` and ``read(path) -> (image, sidecar or None)``.  This module picks
the codec by format, writes atomically with the JSON sidecar beside the image,
and reads the sidecar back when present.  Colour images become one channel
through :func:`startrack.frames.gray.to_gray` in every codec.
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from startrack.errors import FrameFormatError, FrameIOError
from startrack.fileio import atomic_path, dumps_json
from startrack.frames import exr, fits, jpeg, npz, png, tiff
from startrack.frames.formats import resolve_frame_format
from startrack.frames.frame import Frame
from startrack.frames.sidecar import (
    frame_from_sidecar,
    frame_to_sidecar,
    is_startrack_sidecar,
    sidecar_path,
)

__all__ = ["read_frame", "write_frame"]

_WRITERS: dict[str, Callable] = {
    "fits": fits.write,
    "png": png.write,
    "tiff": tiff.write,
    "exr": exr.write,
    "npz": npz.write,
}
_READERS: dict[str, Callable] = {
    "fits": fits.read,
    "png": png.read,
    "jpeg": jpeg.read,
    "tiff": tiff.read,
    "exr": exr.read,
    "npz": npz.read,
}


def write_frame(
    frame: Frame, path: str | os.PathLike, *, format: str | None = None, sidecar: bool = True
) -> Path:
    """Write a frame atomically, plus its JSON sidecar.

    Parameters
    ----------
    frame : Frame
    path : path-like
        Output image file; its suffix selects the format unless ``format`` is given.
    format : {"fits", "png", "tiff", "exr", "npz"}, optional
        Explicit format.
    sidecar : bool
        Also write ``<stem>.json`` (default True).

    Returns
    -------
    Path
        The image path written.

    Raises
    ------
    FrameFormatError
        Unknown format, or pixels the format cannot hold (e.g. float in PNG).
    FrameIOError
        The directory does not exist or is not writable.  Nothing is left behind.
    """
    if not isinstance(frame, Frame):
        raise FrameFormatError(f"write_frame needs a Frame, got {type(frame).__name__}")
    path = Path(path)
    fmt = resolve_frame_format(path, format, reading=False)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise FrameIOError(f"cannot write {path}: directory {directory} does not exist")
    side = frame_to_sidecar(frame, image_file=path.name, fmt=fmt)
    # Contexts exit last-in first-out: the image is moved into place first,
    # then its sidecar, so a sidecar never describes a missing image.
    with contextlib.ExitStack() as stack:
        tmp_side = stack.enter_context(atomic_path(sidecar_path(path))) if sidecar else None
        tmp_image = stack.enter_context(atomic_path(path))
        with open(tmp_image, "wb") as fh:
            _WRITERS[fmt](frame, fh, side)
        if tmp_side is not None:
            tmp_side.write_text(dumps_json(side, indent=1), encoding="utf-8")
    return path


def read_frame(path: str | os.PathLike, *, format: str | None = None) -> Frame:
    """Read a frame written by :func:`write_frame`, or a plain camera image.

    Parameters
    ----------
    path : path-like
        FITS, PNG (8/16-bit), TIFF, JPEG, OpenEXR or NPZ file.
    format : str, optional
        Override the format chosen from the suffix.

    Returns
    -------
    Frame
        Pixels as stored (uint8/uint16 ADU, float32 for EXR; an ADU frame
        written to EXR comes back in its original integer dtype); colour
        images as float32 BT.709 luminance (:func:`~startrack.frames.gray.to_gray`).
        Truth from the sidecar ``<stem>.json`` when present, else from what
        the file holds itself (FITS header/``STARS``, TIFF description, EXR
        header, NPZ); a plain image gives a frame with ``camera``,
        ``attitude`` and ``stars`` None.

    Raises
    ------
    FrameIOError
        The file does not exist or cannot be read.
    FrameFormatError
        Unknown type, or malformed content.
    """
    path = Path(path)
    fmt = resolve_frame_format(path, format, reading=True)
    if not path.is_file():
        raise FrameIOError(f"frame file not found: {path}")
    try:
        image, side = _READERS[fmt](path)
    except (FrameFormatError, FrameIOError):
        raise
    except OSError as exc:
        raise FrameIOError(f"cannot read {path}: {exc}") from None
    except (
        ValueError,
        KeyError,
        TypeError,
        IndexError,
        EOFError,
        ArithmeticError,
        struct.error,
        NotImplementedError,
        zlib.error,
        zipfile.BadZipFile,
    ) as exc:
        # What the decoders (astropy, PIL, tifffile, OpenEXR, zip) raise on
        # malformed content; found by tests/hardware/test_hardware_fuzz.py.
        raise FrameFormatError(f"{path}: malformed {fmt} frame ({exc})") from None
    except MemoryError:
        raise FrameFormatError(
            f"{path}: {fmt} header announces an image too large to read"
        ) from None
    side_file = sidecar_path(path)
    if side_file.is_file():
        try:
            data = json.loads(side_file.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise FrameFormatError(f"{side_file}: malformed JSON sidecar ({exc})") from None
        except OSError as exc:
            raise FrameIOError(f"cannot read {side_file}: {exc.strerror}") from None
        if is_startrack_sidecar(data):
            side = data
    if side is None:
        return Frame(image=image, units="adu", meta={"source": str(path)})
    dtype = (side.get("image") or {}).get("dtype")
    if fmt == "exr" and dtype and dtype != "float32":
        with contextlib.suppress(TypeError):
            image = image.astype(np.dtype(dtype))
    return frame_from_sidecar(side, image, source=str(side_file if side_file.is_file() else path))
