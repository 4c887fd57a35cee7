"""Residual plots of a night-sky calibration: over the field, per frame, by radius and magnitude.

Figures are drawn on the Agg canvas without pyplot, so the caller's
matplotlib backend is left alone, and written atomically.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from startrack.figures import new_figure, save_figure
from startrack.fileio import check_writable_dir

__all__ = ["binned_rms", "plot_residuals", "quiver_field", "quiver_frames"]

# Arrow of this length (px) drawn as the key of every quiver.
_KEY_PX = 0.1


def _figure(figsize: tuple[float, float]) -> Any:
    fig = new_figure(figsize)
    fig.set_layout_engine("constrained")
    return fig


def binned_rms(x: NDArray, r: NDArray, edges: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Bin centres, RMS of ``r`` and counts in each bin of ``x`` (NaN where empty)."""
    idx = np.digitize(x, edges) - 1
    n = len(edges) - 1
    rms = np.full(n, np.nan)
    count = np.zeros(n, int)
    for k in range(n):
        sel = idx == k
        count[k] = int(np.count_nonzero(sel))
        if count[k]:
            rms[k] = math.sqrt(float(np.mean(r[sel] ** 2)))
    return 0.5 * (edges[1:] + edges[:-1]), rms, count


def _grid_means(x, y, dx, dy, width, height, nx, ny):
    gx = np.clip((x / width * nx).astype(int), 0, nx - 1)
    gy = np.clip((y / height * ny).astype(int), 0, ny - 1)
    cells = []
    for i in range(nx):
        for j in range(ny):
            sel = (gx == i) & (gy == j)
            if np.count_nonzero(sel) >= 3:
                cells.append(
                    (
                        (i + 0.5) * width / nx,
                        (j + 0.5) * height / ny,
                        dx[sel].mean(),
                        dy[sel].mean(),
                    )
                )
    return np.array(cells).reshape(-1, 4)


def quiver_field(
    ax: Any,
    x,
    y,
    dx,
    dy,
    *,
    width: int,
    height: int,
    scale: float,
    title: str,
    cells: tuple[int, int] = (6, 4),
    cell_gain: float = 3.0,
):
    """Residual arrows of every star (grey, x ``scale``) and cell means (red, x ``cell_gain``
    more) on ``ax``; a cell needs three stars."""
    kw = {"angles": "xy", "scale_units": "xy"}
    ax.quiver(x, y, dx, dy, scale=1.0 / scale, width=0.002, color="0.6", **kw)
    means = _grid_means(x, y, dx, dy, width, height, *cells)
    if means.size:
        ax.quiver(
            means[:, 0],
            means[:, 1],
            means[:, 2],
            means[:, 3],
            scale=1.0 / (cell_gain * scale),
            width=0.006,
            color="C3",
            **kw,
        )
    ax.quiver(
        [0.05 * width],
        [-0.07 * height],
        [_KEY_PX],
        [0.0],
        scale=1.0 / scale,
        width=0.004,
        color="0.3",
        **kw,
    )
    ax.text(
        0.05 * width + _KEY_PX * scale * 1.05,
        -0.07 * height,
        f"{_KEY_PX} px (grey), {_KEY_PX / cell_gain:.2g} px (red)",
        fontsize=7,
        va="center",
    )
    ax.set_xlim(0, width)
    ax.set_ylim(height, -0.14 * height)  # row 0 at the top, as the image is shown
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)


def _short(name: str) -> str:
    stem = Path(name).stem
    return stem if len(stem) <= 22 else "..." + stem[-19:]


def quiver_frames(
    fig: Any,
    cal: Any,
    *,
    scale: float = 1000.0,
    label: str = "",
    frames: list | None = None,
    cells: tuple[int, int] = (3, 2),
    cell_gain: float = 2.0,
) -> None:
    """One quiver panel per calibrated frame of ``cal`` (or of the bundle frames ``frames``)."""
    ks = list(range(len(cal.fitted))) if frames is None else list(frames)
    n = len(ks)
    cols = min(4, n)
    rows = math.ceil(n / cols)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    s, b, inl = cal.stars, cal.bundle, cal.inlier
    w, h = cal.camera.width_px, cal.camera.height_px
    for pos, ax in enumerate(axes):
        if pos >= n:
            ax.set_axis_off()
            continue
        k = ks[pos]
        sel = (s.frame == k) & inl
        f = cal.frames[cal.fitted[k]]
        quiver_field(
            ax,
            s.x_px[sel],
            s.y_px[sel],
            b.dx_px[sel],
            b.dy_px[sel],
            width=w,
            height=h,
            scale=scale,
            cells=cells,
            cell_gain=cell_gain,
            title=f"{label}{_short(f.name)}\n{f.n_stars} stars, {f.rms_px:.3f} px",
        )
        ax.tick_params(labelsize=6)


def plot_residuals(cal: Any, directory: str | Path) -> list[Path]:
    """Write ``residual_quiver.png``, ``residual_frames.png``, ``residual_radius.png``,
    ``residual_magnitude.png`` into ``directory``; returns their paths."""
    out = check_writable_dir(directory)
    s, b, inl = cal.stars, cal.bundle, cal.inlier
    w, h = cal.camera.width_px, cal.camera.height_px
    x, y, dx, dy = s.x_px[inl], s.y_px[inl], b.dx_px[inl], b.dy_px[inl]
    rms = cal.residual_rms_px()
    paths = []

    fig = _figure((8, 6.4))
    quiver_field(
        fig.subplots(),
        x,
        y,
        dx,
        dy,
        width=w,
        height=h,
        scale=800.0,
        title=f"residuals of {cal.n_stars} stars in {cal.n_frames} frames, "
        f"{rms['radial']:.3f} px RMS; refraction {cal.refraction}",
    )
    paths.append(save_figure(fig, out / "residual_quiver.png"))

    n = len(cal.fitted)
    fig = _figure((3.2 * min(4, n), 2.9 * math.ceil(n / 4)))
    quiver_frames(fig, cal)
    paths.append(save_figure(fig, out / "residual_frames.png"))

    xp, yp = cal.camera.principal_point_px
    ux, uy = x - xp, y - yp
    rad = np.hypot(ux, uy)
    with np.errstate(invalid="ignore", divide="ignore"):
        radial = np.where(rad > 0, (dx * ux + dy * uy) / rad, 0.0)
        tangential = np.where(rad > 0, (dy * ux - dx * uy) / rad, 0.0)
    edges = np.linspace(0.0, float(rad.max()) + 1e-9, 11)
    fig = _figure((7, 4.5))
    ax = fig.subplots()
    ax.plot(rad, radial, ".", ms=2, color="0.6", label="radial component")
    for comp, lab, c in ((radial, "radial", "C0"), (tangential, "tangential", "C1")):
        centres, r, _ = binned_rms(rad, comp, edges)
        ax.plot(centres, r, "-o", ms=3, color=c, label=f"RMS, {lab}")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("distance from the principal point (px)")
    ax.set_ylabel("residual (px)")
    ax.set_title("residual against field radius", fontsize=9)
    ax.legend(fontsize=7)
    paths.append(save_figure(fig, out / "residual_radius.png"))

    mag = s.mag[inl]
    fin = np.isfinite(mag)
    fig = _figure((7, 4.5))
    ax = fig.subplots()
    r = np.hypot(dx, dy)
    ax.plot(mag[fin], r[fin], ".", ms=2, color="0.6", label="|residual|")
    if np.any(fin):
        edges = np.arange(math.floor(mag[fin].min()), math.ceil(mag[fin].max()) + 0.5, 0.5)
        if edges.size >= 2:
            centres, rr, _ = binned_rms(mag[fin], r[fin], edges)
            expect = b.sigma_px(s.sigma_px[inl][fin]) * math.sqrt(2.0)
            _, ee, _ = binned_rms(mag[fin], expect, edges)
            ax.plot(centres, rr, "-o", ms=3, color="C0", label="RMS (radial)")
            ax.plot(centres, ee, "--", color="C1", label="expected from the fit's sigmas")
    ax.set_xlabel("catalog magnitude (Hp)")
    ax.set_ylabel("residual (px)")
    ax.set_title("residual against magnitude", fontsize=9)
    ax.legend(fontsize=7)
    paths.append(save_figure(fig, out / "residual_magnitude.png"))
    return paths
