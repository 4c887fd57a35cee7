"""Reading frames for centroiding and writing centroid tables (ECSV, CSV, FITS).

:func:`read_image` reads every format :func:`startrack.frames.read_frame`
reads and, as a fallback (or when that module is absent), 8/16-bit PNG,
TIFF and JPEG from real cameras (RGB converted to luminance), FITS and NPZ.
:func:`write_stars` writes atomically: a temporary file in the target
directory, then ``os.replace``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from astropy.table import Table
from numpy.typing import NDArray

from startrack.centroid.core import to_luminance
from startrack.errors import FrameFormatError, FrameIOError
from startrack.fileio import atomic_path

__all__ = ["STAR_FORMATS", "read_image", "read_stars", "write_stars"]

#: Table formats by file suffix.
STAR_FORMATS = {".ecsv": "ascii.ecsv", ".csv": "ascii.csv", ".fits": "fits", ".fit": "fits"}
_IMAGE_SUFFIXES = (
    ".png",
    ".tif",
    ".tiff",
    ".jpg",
    ".jpeg",
    ".fits",
    ".fit",
    ".fts",
    ".npz",
    ".exr",
)


def _read_fallback(path: Path) -> NDArray:
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        import tifffile

        return np.asarray(tifffile.imread(path))
    if suffix in (".png", ".jpg", ".jpeg"):
        from PIL import Image

        with Image.open(path) as im:
            return np.asarray(im)
    if suffix in (".fits", ".fit", ".fts"):
        from astropy.io import fits

        with fits.open(path, memmap=False) as hdul:
            for hdu in hdul:
                if hdu.data is not None and getattr(hdu.data, "ndim", 0) >= 2:
                    return np.asarray(hdu.data)
        raise FrameFormatError(f"{path}: no image HDU")
    if suffix == ".npz":
        with np.load(path) as data:
            key = "image" if "image" in data.files else data.files[0]
            return np.asarray(data[key])
    raise FrameFormatError(
        f"{path}: unsupported image format {suffix!r}; allowed: {', '.join(_IMAGE_SUFFIXES)}"
    )


def read_image(path: str | os.PathLike) -> Any:
    """Read a frame file: a :class:`startrack.frames.Frame` when the renderer's
    reader understands it, else a 2-D pixel array (RGB converted to luminance).

    Raises
    ------
    FrameIOError
        The file does not exist or cannot be read.
    FrameFormatError
        The format is unsupported or the content is not an image.
    """
    p = Path(path)
    if not p.is_file():
        raise FrameIOError(f"{p}: no such file")
    try:
        from startrack.frames import read_frame
    except ImportError:
        read_frame = None
    if read_frame is not None:
        try:
            return read_frame(p)
        except (FrameFormatError, FrameIOError, ValueError, OSError, KeyError):
            pass  # real-camera files the renderer's reader does not know: fall back
    try:
        img = _read_fallback(p)
    except (FrameFormatError, FrameIOError):
        raise
    except Exception as exc:  # any decoder failure is a bad file
        raise FrameFormatError(f"{p}: cannot decode image ({exc})") from exc
    img = to_luminance(img)
    if img.ndim != 2:
        raise FrameFormatError(f"{p}: not a 2-D image (shape {img.shape})")
    return img


def write_stars(table: Table, path: str | os.PathLike, *, format: str | None = None) -> Path:
    """Write a centroid table atomically as ECSV, CSV or FITS (by suffix or ``format``)."""
    p = Path(path)
    fmt = format or STAR_FORMATS.get(p.suffix.lower())
    if fmt is None:
        raise FrameFormatError(
            f"{p}: unknown table format {p.suffix!r}; allowed: {', '.join(STAR_FORMATS)}"
        )
    directory = p.parent if str(p.parent) else Path(".")
    if not directory.is_dir():
        raise FrameIOError(f"{p}: directory {directory} does not exist")
    out = table.copy(copy_data=False)
    # FITS headers want plain scalars; keep only those meta values.
    out.meta = {
        k: v for k, v in table.meta.items() if isinstance(v, (int, float, str, bool)) or v is None
    }
    if fmt == "fits":
        out.meta = {k[:8].upper(): ("" if v is None else v) for k, v in out.meta.items()}
    with atomic_path(p) as tmp:
        out.write(tmp, format=fmt, overwrite=True)
    return p


def read_stars(path: str | os.PathLike) -> Table:
    """Read a centroid table written by :func:`write_stars`."""
    p = Path(path)
    fmt = STAR_FORMATS.get(p.suffix.lower())
    if fmt is None:
        raise FrameFormatError(f"{p}: unknown table format; allowed: {', '.join(STAR_FORMATS)}")
    if not p.is_file():
        raise FrameIOError(f"{p}: no such file")
    try:
        return Table.read(p, format=fmt)
    except OSError as exc:
        raise FrameIOError(f"cannot read {p}: {exc}") from None
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        # astropy's parsers on malformed text (found by test_hardware_fuzz.py).
        raise FrameFormatError(f"{p}: malformed {fmt} star table ({exc})") from None
