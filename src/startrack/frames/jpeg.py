"""JPEG frames (read only): 8-bit camera images, colour reduced by :func:`.gray.to_gray`.

A JPEG holds no truth of its own; a sidecar next to it is still used.
"""

from __future__ import annotations

from pathlib import Path

from numpy.typing import NDArray

from startrack.frames.png import read_pil

__all__ = ["read"]


def read(path: Path) -> tuple[NDArray, dict | None]:
    """Pixels of a JPEG file (no embedded sidecar)."""
    image, _ = read_pil(path)
    return image, None
