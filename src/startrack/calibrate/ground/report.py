"""Plots of a ground calibration (the camera TOML is the model's own ``to_toml_string``).

Plots (matplotlib ``Figure`` objects drawn by the Agg canvas, without pyplot,
so the caller's backend is left alone): the fitted circle of the
principal-point method, the coefficient method's residual against radius (per
order), the distortion quiver map (fitted vs truth), the tilt signal, and
campaign-planning curves.
Every file is written atomically (temporary file + ``os.replace``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from startrack.camera import Camera
from startrack.figures import new_figure, save_figure
from startrack.fileio import atomic_write_text

__all__ = [
    "plot_circle",
    "plot_distortion_quiver",
    "plot_pair_residuals",
    "plot_residual_profile",
    "plot_series",
    "plot_tilt",
    "write_text_atomic",
]


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically, creating its directory."""
    return atomic_write_text(path, text, mkdir=True)


def plot_circle(result, path: str | Path, *, truth_px: tuple[float, float] | None = None) -> Path:
    """Radial residuals of the fitted circle(s) against azimuth, and the centre vs truth."""
    fig = new_figure((10, 4.5))
    (ax, ax2) = fig.subplots(1, 2)
    for obs, circ in zip(result.observations, result.circles, strict=False):
        phi = np.arctan2(obs.y_px - circ.yc_px, obs.x_px - circ.xc_px)
        ax.plot(
            np.degrees(phi),
            circ.residuals_px,
            "o",
            ms=4,
            label=f"R = {circ.radius_px:.1f} px, rms {circ.rms_px:.3f} px",
        )
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("image azimuth about the fitted centre (deg)")
    ax.set_ylabel("radial residual (px)")
    ax.set_title("circle fit residuals")
    ax.legend(fontsize=8)
    # Each circle's centre, then the adopted estimate: (x, y, sigma, marker, colour, label).
    marks = [
        (c.xc_px, c.yc_px, c.centre_sigma_px, "s", None, f"centre R={c.radius_px:.0f}")
        for c in result.circles
    ]
    marks.append((result.x_px, result.y_px, result.sigma_px, "o", "C3", "estimate"))
    for x, y, sigma, fmt, color, label in marks:
        ax2.errorbar(x, y, xerr=sigma[0], yerr=sigma[1], fmt=fmt, color=color, label=label)
    if truth_px is not None:
        ax2.plot(*truth_px, "k+", ms=14, label="truth")
    ax2.set_xlabel("x (px)")
    ax2.set_ylabel("y (px)")
    ax2.set_title("principal point")
    ax2.legend(fontsize=8)
    ax2.set_aspect("equal", adjustable="datalim")
    ax2.ticklabel_format(useOffset=False)
    for label in ax2.get_xticklabels():
        label.set_rotation(30)
    return save_figure(fig, path, tight=True, mkdir=True)


def plot_residual_profile(results: Sequence, path: str | Path, *, title: str = "") -> Path:
    """RMS residual against radius (fraction of the half-diagonal), one line per fit."""
    fig = new_figure((6.5, 4.5))
    ax = fig.subplots()
    for r in results:
        mids = [0.5 * (b["r_lo"] + b["r_hi"]) for b in r.profile]
        ax.semilogy(
            mids, [b["rms_px"] for b in r.profile], "o-", label=f"order {r.order} ({r.surface})"
        )
    ax.set_xlabel("distance from centre / half-diagonal")
    ax.set_ylabel("residual RMS (px)")
    ax.set_title(title or "coefficient method residuals")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path, tight=True, mkdir=True)


def plot_distortion_quiver(
    fitted: Camera, path: str | Path, *, truth: Camera | None = None, n_grid: int = 15
) -> Path:
    """Quiver map of the eq. (4) correction (fitted, and truth in grey), arrows x50."""
    from startrack.calibrate.ground.distortion import distortion_map

    fig = new_figure((6, 6))
    ax = fig.subplots()
    scale = 50.0
    layers = [(truth, "0.6", 0.007, "truth")] if truth is not None else []
    layers.append((fitted, "C3", 0.003, "fitted"))
    for cam, color, width, label in layers:
        x, y, dx, dy = distortion_map(cam, n_grid=n_grid)
        ax.quiver(
            x,
            y,
            dx * scale,
            dy * scale,
            angles="xy",
            scale_units="xy",
            scale=1,
            color=color,
            width=width,
            label=label,
        )
    ax.set_xlim(-20, fitted.width_px + 20)
    ax.set_ylim(fitted.height_px + 20, -20)
    ax.set_aspect("equal")
    corner = float(np.max(np.hypot(dx, dy)))
    ax.set_title(f"distortion correction x{scale:g} (max {corner:.2f} px)")
    ax.legend(loc="upper right", fontsize=8)
    return save_figure(fig, path, tight=True, mkdir=True)


def plot_pair_residuals(
    obs, cameras: dict, path: str | Path, *, central_radius_px: float = 120.0, n_bins: int = 8
) -> Path:
    """Night-sky pair residual (px) against the outer star's radius, one line per camera.

    Pairs as in the distortion step (one star within ``central_radius_px`` of
    the principal point); the residual is the measured minus catalog angle
    converted to px with ``f / pitch``; points are binned medians of |residual|
    and the signed mean.
    """
    from startrack.calibrate.ground.focal_length import (
        pair_angle_residuals,
        radius_from_principal_point,
    )
    from startrack.calibrate.ground.sky import star_pairs

    fig = new_figure((6.5, 4.5))
    ax = fig.subplots()
    for label, cam in cameras.items():
        radius = radius_from_principal_point(cam, obs)
        i, j = star_pairs(obs, radius_px=radius, central_radius_px=central_radius_px)
        res_px = pair_angle_residuals(cam, obs, i, j) * cam.f_mm / cam.pitch_mm
        r = radius[j]
        edges = np.linspace(central_radius_px, float(r.max()), n_bins + 1)
        mids, mean, rms = [], [], []
        for lo, hi in itertools.pairwise(edges):
            sel = (r >= lo) & (r < hi)
            if sel.sum() >= 3:
                mids.append(0.5 * (lo + hi))
                mean.append(float(np.mean(res_px[sel])))
                rms.append(float(np.sqrt(np.mean(res_px[sel] ** 2))))
        (line,) = ax.plot(mids, rms, "o-", label=f"{label}: RMS")
        ax.plot(mids, mean, "s--", color=line.get_color(), label=f"{label}: mean")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("outer star distance from principal point (px)")
    ax.set_ylabel("pair angle residual (px)")
    ax.set_title("night-sky pair residual vs radius")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path, tight=True, mkdir=True)


def plot_tilt(results: Sequence, path: str | Path) -> Path:
    """The tilt signal of each method against image azimuth, with its first-harmonic fit."""
    fig = new_figure((5 * len(results), 4))
    axes = fig.subplots(1, len(results), squeeze=False)
    for ax, r in zip(axes[0], results, strict=True):
        scale, unit = (1e3, "um") if r.method == "circle" else (206264.806, "arcsec")
        ax.plot(np.degrees(r.phase_rad), r.signal * scale, "o", ms=4)
        phi = np.linspace(-math.pi, math.pi, 200)
        model = r.harmonic[0] * np.cos(phi) + r.harmonic[1] * np.sin(phi)
        ax.plot(np.degrees(phi), model * scale, "-")
        ax.set_xlabel("image azimuth (deg)")
        ax.set_ylabel(f"deviation ({unit})")
        ax.set_title(
            f"tilt {r.method}: {math.degrees(r.tilt_rad):.3f} deg at "
            f"{math.degrees(r.tilt_azimuth_rad):.1f} deg"
        )
    return save_figure(fig, path, tight=True, mkdir=True)


def plot_series(
    x: Sequence[float],
    series: dict[str, Sequence[float]],
    path: str | Path,
    *,
    xlabel: str,
    ylabel: str,
    title: str = "",
    logx: bool = True,
    logy: bool = True,
) -> Path:
    """Simple line plot of several named series (campaign planning curves)."""
    fig = new_figure((6.5, 4.5))
    ax = fig.subplots()
    for name, ys in series.items():
        ax.plot(x, ys, "o-", label=name)
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path, tight=True, mkdir=True)
