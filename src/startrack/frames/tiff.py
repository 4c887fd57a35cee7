"""TIFF frames: any pixel dtype, the sidecar as the JSON ``ImageDescription``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from startrack.frames.frame import Frame
from startrack.frames.gray import to_gray
from startrack.frames.sidecar import is_startrack_sidecar

__all__ = ["read", "write"]


def write(frame: Frame, fh: BinaryIO, sidecar: dict) -> None:
    """Write ``frame`` as a single-page greyscale TIFF to the open binary file ``fh``."""
    import tifffile

    tifffile.imwrite(
        fh,
        np.ascontiguousarray(frame.image),
        photometric="minisblack",
        description=json.dumps(sidecar),
        metadata=None,
    )


def read(path: Path) -> tuple[NDArray, dict | None]:
    """Pixels of the first page (colour by :func:`to_gray`) and the sidecar, if it holds one."""
    import tifffile

    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        img = page.asarray()
        side = None
        desc = page.description
        if desc and desc.lstrip().startswith("{"):
            try:
                data = json.loads(desc)
            except json.JSONDecodeError:
                data = None
            if is_startrack_sidecar(data):
                side = data
    return to_gray(np.asarray(img)), side
