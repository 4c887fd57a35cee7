"""Matplotlib figures for the PNG plots: drawn without pyplot, written atomically.

A :func:`new_figure` is a bare ``matplotlib.figure.Figure``: it is drawn by
the Agg canvas when saved, so a plot neither selects a backend at import time
nor changes the one the caller chose.  :func:`save_figure` writes it through
:func:`startrack.fileio.atomic_path`, so an interrupted save leaves the old
file (or none), never half a PNG.  matplotlib is imported on first use only.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from startrack.fileio import atomic_path

__all__ = ["new_figure", "save_figure"]

# Every plot at one resolution: readable on screen, small enough to commit.
_DPI = 110


def new_figure(figsize_in: tuple[float, float]) -> Any:
    """An empty ``Figure`` of ``figsize_in`` (width, height), inches."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize_in)


def save_figure(
    fig: Any, path: str | os.PathLike[str], *, tight: bool = False, mkdir: bool = False
) -> Path:
    """Write ``fig`` to ``path`` at 110 dpi (format from the suffix, e.g. ``.png``).

    ``tight`` crops to the drawn content (``bbox_inches="tight"``); ``mkdir``
    creates the parent directory first.  Returns the path.
    """
    path = Path(path)
    with atomic_path(path, mkdir=mkdir) as tmp:
        fig.savefig(tmp, dpi=_DPI, bbox_inches="tight" if tight else None)
    return path
