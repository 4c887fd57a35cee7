"""NPZ frames: ``image`` and ``sidecar`` (JSON text) arrays in a deterministic zip."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from startrack.errors import FrameFormatError
from startrack.frames.frame import Frame
from startrack.frames.gray import to_gray

__all__ = ["read", "write"]


def write(frame: Frame, fh: BinaryIO, sidecar: dict) -> None:
    """Write ``frame`` as NPZ to the open binary file ``fh``."""
    # np.savez stamps the zip entries with the current time; a fixed stamp keeps
    # the file bytes a pure function of the frame (same seed -> same bytes).
    arrays = {"image": np.ascontiguousarray(frame.image), "sidecar": np.array(json.dumps(sidecar))}
    with zipfile.ZipFile(fh, mode="w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, arr, allow_pickle=False)


def read(path: Path) -> tuple[NDArray, dict | None]:
    """The ``image`` array (``(H, W)`` or colour, by :func:`to_gray`) and the sidecar."""
    with np.load(path, allow_pickle=False) as data:
        if "image" not in data.files:
            raise FrameFormatError(f"{path}: NPZ frame has no 'image' array")
        image = to_gray(np.array(data["image"]))
        side = json.loads(str(data["sidecar"])) if "sidecar" in data.files else None
    return image, side
