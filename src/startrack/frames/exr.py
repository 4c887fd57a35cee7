"""OpenEXR frames: float32 pixels in a ``Y`` channel, the sidecar as a header string."""

from __future__ import annotations

import json
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from startrack.errors import FrameFormatError
from startrack.frames.frame import Frame
from startrack.frames.gray import to_gray

__all__ = ["read", "write"]

_HEADER_KEY = "startrack_sidecar"


def write(frame: Frame, fh: BinaryIO, sidecar: dict) -> None:
    """Write ``frame`` as float32 EXR next to ``fh`` (OpenEXR writes to a path)."""
    import OpenEXR

    pixels = np.ascontiguousarray(frame.image, dtype=np.float32)
    if frame.image.dtype.kind in "ui" and np.any(frame.image.astype(np.int64) > 2**24):
        raise FrameFormatError("EXR float32 cannot hold integer pixels above 2^24 exactly")
    header = {
        "compression": OpenEXR.ZIP_COMPRESSION,
        "type": OpenEXR.scanlineimage,
        _HEADER_KEY: json.dumps(sidecar),
    }
    with OpenEXR.File(header, {"Y": pixels}) as f:
        f.write(fh.name)


def read(path: Path) -> tuple[NDArray, dict | None]:
    """Pixels (``Y``/``L``, else RGB by :func:`to_gray`, else the first channel) and sidecar."""
    import OpenEXR

    try:
        with OpenEXR.File(str(path)) as f:
            # The File's dicts are emptied on close: take what we need inside.
            side_text = f.header().get(_HEADER_KEY)
            channels = f.channels()
            name = next(
                (c for c in ("Y", "L", "R", "G", "B") if c in channels), next(iter(channels))
            )
            if name in ("R", "G", "B") and all(c in channels for c in "RGB"):
                rgb = np.stack([np.asarray(channels[c].pixels, np.float32) for c in "RGB"], -1)
                img = to_gray(rgb)
            else:
                img = to_gray(np.array(channels[name].pixels, dtype=np.float32))
    except RuntimeError as exc:
        raise FrameFormatError(f"{path}: not a readable OpenEXR file ({exc})") from None
    side = json.loads(side_text) if isinstance(side_text, str) else None
    return img, side
