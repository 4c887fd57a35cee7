"""Quick-look previews: a stretched 8-bit image with the truth stars circled."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from startrack.errors import FrameIOError
from startrack.fileio import atomic_path
from startrack.frames import Frame

__all__ = ["preview_image", "write_preview"]


def preview_image(
    frame: Frame | NDArray, *, low_percentile: float = 1.0, high_percentile: float = 99.95
) -> NDArray[np.uint8]:
    """An 8-bit display version of a frame: percentile clip then asinh stretch.

    The asinh stretch (Lupton et al. 2004) shows faint stars and the noise floor
    without blowing out the bright ones.
    """
    image = frame.image if isinstance(frame, Frame) else np.asarray(frame)
    img = image.astype(np.float32)
    lo, hi = np.percentile(img, [low_percentile, high_percentile])
    if not hi > lo:
        hi = lo + 1.0
    x = np.clip((img - lo) / (hi - lo), 0.0, 1.0)
    soft = 0.02  # asinh softening: linear below ~2% of the range
    y = np.arcsinh(x / soft) / np.arcsinh(1.0 / soft)
    return np.round(y * 255.0).astype(np.uint8)


def write_preview(
    frame: Frame, path: str | os.PathLike, *, max_labels: int = 40, dpi: int = 100
) -> Path:
    """Write a PNG preview: stretched image, truth stars circled, brightest labelled.

    Stars whose centre is on the detector get solid circles, stars off the
    detector whose light spills in get dashed ones; the ``max_labels`` brightest
    are labelled with HIP number and magnitude.
    """
    # A Figure drawn by the Agg canvas, without pyplot: the caller's backend
    # and figure list are left alone.
    from matplotlib.figure import Figure

    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise FrameIOError(f"cannot write {path}: directory {directory} does not exist")
    img = preview_image(frame)
    h, w = img.shape
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest", origin="upper")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    stars = frame.stars
    if stars is not None and len(stars):
        x = np.asarray(stars["x_px"], float)
        y = np.asarray(stars["y_px"], float)
        mag = np.asarray(stars["mag"], float)
        inside = np.asarray(stars["in_frame"], bool)
        sat = np.asarray(stars["saturated"], bool)
        radius_px = np.clip(9.0 - 0.8 * mag, 4.0, 12.0)
        size_pt2 = (2 * radius_px * 72.0 / dpi) ** 2  # marker area in points^2
        colors = np.where(sat, "red", "lime")
        # One scatter per line style: far faster than a patch per star.
        for sel, style in ((inside, "-"), (~inside, "--")):
            if np.any(sel):
                ax.scatter(
                    x[sel],
                    y[sel],
                    s=size_pt2[sel],
                    facecolors="none",
                    edgecolors=colors[sel],
                    linewidths=0.8,
                    linestyles=style,
                )
        for i in np.argsort(mag)[:max_labels]:
            ax.annotate(
                f"HIP {int(stars['hip'][i])} {mag[i]:.1f}",
                (x[i] + radius_px[i] + 1, y[i]),
                color="yellow",
                fontsize=6,
                va="center",
                annotation_clip=True,
            )
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path
