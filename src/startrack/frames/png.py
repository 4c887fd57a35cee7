"""PNG frames: 8- or 16-bit greyscale pixels, the sidecar in a compressed ``iTXt`` chunk.

:func:`read_pil` is also the decoder of the other Pillow formats (JPEG).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from startrack.errors import FrameFormatError
from startrack.frames.frame import Frame
from startrack.frames.gray import to_gray

__all__ = ["read", "read_pil", "write"]

_TEXT_KEY = "startrack_sidecar"


def write(frame: Frame, fh: BinaryIO, sidecar: dict) -> None:
    """Write ``frame`` as a greyscale PNG to the open binary file ``fh``."""
    from PIL import Image
    from PIL.PngImagePlugin import PngInfo

    img = frame.image
    if img.dtype not in (np.uint8, np.uint16):
        raise FrameFormatError(
            f"PNG holds uint8 or uint16 pixels, this frame is {img.dtype} {frame.units}; "
            "use fits, tiff, exr or npz"
        )
    info = PngInfo()
    info.add_itxt(_TEXT_KEY, json.dumps(sidecar), zip=True)
    # Pillow picks "L" for uint8 and "I;16" for uint16 (16-bit greyscale PNG).
    Image.fromarray(np.ascontiguousarray(img)).save(
        fh, format="PNG", compress_level=1, pnginfo=info
    )


def read_pil(path: Path) -> tuple[NDArray, dict | None]:
    """Pixels (grey, 16-bit kept; colour by :func:`~startrack.frames.gray.to_gray`) and sidecar."""
    from PIL import Image

    try:
        return _read_pil_image(path)
    except (SyntaxError, Image.DecompressionBombError) as exc:
        # PIL's ways of saying "broken file" that are not ValueError/OSError.
        raise FrameFormatError(f"{path}: malformed image ({exc})") from None


def _read_pil_image(path: Path) -> tuple[NDArray, dict | None]:
    from PIL import Image

    with Image.open(path) as im:
        text = getattr(im, "text", {}) or {}
        side = None
        if isinstance(text.get(_TEXT_KEY), str):
            side = json.loads(text[_TEXT_KEY])
        if im.mode in ("I;16", "I;16B", "I;16L"):
            img = np.array(im, dtype=np.uint16)
        elif im.mode == "I":
            arr = np.array(im)
            img = arr.astype(np.uint16) if arr.min() >= 0 and arr.max() < 65536 else arr
        elif im.mode == "F":
            img = np.array(im, dtype=np.float32)
        elif im.mode in ("L", "1"):
            img = np.array(im.convert("L"))
        elif im.mode in ("LA", "La"):
            img = to_gray(np.array(im))
        else:  # RGB(A), CMYK, YCbCr, palette: through RGB to one grey channel
            img = to_gray(np.array(im.convert("RGB")))
    return img, side


read = read_pil
