"""Matplotlib figures for the PNG plots: drawn without pyplot, written atomically.

A :func:`new_figure` is a bare ``matplotlib.figure.Figure``: it is drawn by
the Agg canvas when saved, so a plot neither selects a backend at import time
nor changes the one the caller chose.  :func:`write_plots` writes a report's
plots from a table of them.  :func:`save_figure` writes it through
:func:`startrack.fileio.atomic_path`, so an interrupted save leaves the old
file (or none), never half a PNG.  matplotlib is imported on first use only.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from startrack.fileio import atomic_path

__all__ = ["new_figure", "save_figure", "write_plots"]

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


def write_plots(
    result: Any,
    out_dir: str | os.PathLike[str],
    plots: Iterable[tuple[str, str, Callable[[Any, Path], Any]]],
) -> dict[str, str]:
    """Draw each ``(label, file name, plot)`` of ``plots`` for ``result`` into ``out_dir``.

    ``plot(result, path)`` writes the file, or returns None when ``result``
    has nothing to show (no file then).  Returns ``{label: file name}`` of the
    plots written, in the order given (a report lists and links them).
    """
    out = Path(out_dir)
    written: dict[str, str] = {}
    for label, name, plot in plots:
        if plot(result, out / name) is not None:
            written[label] = name
    return written
