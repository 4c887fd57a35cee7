"""Plots of a scenario report (matplotlib Figures on the Agg canvas, no pyplot).

* ``attitude_error.png``: the x, y (cross-boresight) and roll errors against
  time, with their low-frequency part;
* ``availability.png``: availability by cause against orbit phase, and the
  ground track coloured by cause;
* ``sky_track.png``: the boresight on the sky (Mollweide, RA/Dec) with the
  Sun and Moon exclusion circles and the frames the Earth excluded;
* ``calibration_convergence.png``: f, x0, y0 against time with the
  estimator's 3-sigma band and the (drifting) truth.

Long runs are thinned to at most 20,000 points per curve for drawing.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from startrack.figures import new_figure, save_figure
from startrack.scenario.records import CAUSES

__all__ = [
    "CAUSE_COLOURS",
    "ground_track_deg",
    "plot_attitude_error",
    "plot_availability",
    "plot_calibration",
    "plot_sky_track",
]

#: Colour of each cause in the plots.
CAUSE_COLOURS = {
    "valid": "tab:green",
    "excluded": "tab:orange",
    "rate": "tab:purple",
    "too_few_stars": "tab:gray",
    "failed": "tab:red",
}
_MAX_POINTS = 20_000
_ARCSEC = 180.0 / math.pi * 3600.0


def _thin(n: int) -> NDArray[np.int64]:
    step = max(1, math.ceil(n / _MAX_POINTS))
    return np.arange(0, n, step)


def ground_track_deg(timeline: Any) -> tuple[NDArray, NDArray]:
    """Geocentric latitude and longitude (deg) of the spacecraft (ERFA, UT1 = UTC)."""
    import erfa

    jd1, jd2 = timeline.jd_tt1, timeline.jd_tt2
    # UT1 - TT ~ -69 s; 1 s of UT1 - UTC turns the Earth by 0.004 deg: irrelevant here.
    ut2 = jd2 - 69.184 / 86400.0
    era = erfa.era00(jd1, ut2)
    pos = timeline.position_km
    c, s = np.cos(era), np.sin(era)
    x = c * pos[:, 0] + s * pos[:, 1]
    y = -s * pos[:, 0] + c * pos[:, 1]
    lat = np.degrees(np.arctan2(pos[:, 2], np.hypot(x, y)))
    lon = np.degrees(np.arctan2(y, x))
    return lat, lon


def plot_attitude_error(result: Any, path: Path) -> Path | None:
    """x, y and roll errors against time with the low-frequency part."""
    from startrack.scenario.metrics import low_frequency

    r = result.records
    ok = r.valid & np.all(np.isfinite(r.error_rad), axis=1)
    if not ok.any():
        return None
    t = r.t_s[ok]
    e = r.error_rad[ok] * _ARCSEC
    fig = new_figure((9, 7))
    axes = fig.subplots(3, 1, sharex=True)
    idx = _thin(t.size)
    window = result.scenario.report.low_pass_s
    for ax, k, name in zip(
        axes, range(3), ("x (cross-boresight)", "y (cross-boresight)", "roll"), strict=True
    ):
        bias = float(np.mean(e[:, k]))
        lf = low_frequency(t, e[:, k] - bias, window) + bias
        ax.plot(t[idx], e[idx, k], ".", ms=1.5, color="tab:blue", alpha=0.5, label="error")
        ax.plot(t[idx], lf[idx], "-", lw=1.2, color="tab:red", label=f"bias + LFE ({window:g} s)")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(f"{name} [arcsec]")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time from start [s]")
    fig.suptitle("attitude error (estimate vs nominal-mount truth, sensor axes)")
    return save_figure(fig, path, tight=True)


def plot_availability(result: Any, path: Path) -> Path:
    """Availability by cause against orbit phase, and the ground track by cause."""
    r, tl = result.records, result.timeline
    fig = new_figure((10, 8))
    ax1, ax2 = fig.subplots(2, 1)
    bins = np.linspace(0.0, 360.0, 37)
    which = np.clip(np.digitize(tl.phase_deg, bins) - 1, 0, 35)
    counts = np.zeros((len(CAUSES), 36))
    np.add.at(counts, (r.cause.astype(int), which), 1)
    total = np.maximum(counts.sum(axis=0), 1)
    bottom = np.zeros(36)
    centres = 0.5 * (bins[1:] + bins[:-1])
    for k, name in enumerate(CAUSES):
        frac = counts[k] / total
        if frac.any():
            ax1.bar(
                centres, frac, width=10.0, bottom=bottom, color=CAUSE_COLOURS[name], label=name
            )
        bottom += frac
    ax1.set_xlim(0, 360)
    ax1.set_ylim(0, 1)
    ax1.set_xlabel("orbit phase (argument of latitude) [deg]")
    ax1.set_ylabel("fraction of frames")
    ax1.legend(loc="lower right", fontsize=8)
    ax1.set_title(f"availability {np.mean(r.valid):.3f} over {len(r)} frames")
    lat, lon = ground_track_deg(tl)
    idx = _thin(len(r))
    names = r.cause_names()
    for name in CAUSES:
        sel = idx[names[idx] == name]
        if sel.size:
            ax2.scatter(lon[sel], lat[sel], s=2, color=CAUSE_COLOURS[name], label=name)
    ax2.set_xlim(-180, 180)
    ax2.set_ylim(-90, 90)
    ax2.set_xlabel("longitude [deg]")
    ax2.set_ylabel("geocentric latitude [deg]")
    ax2.set_title("ground track")
    ax2.grid(alpha=0.3)
    return save_figure(fig, path, tight=True)


def _circle_lonlat(centre: NDArray, radius_deg: float) -> tuple[NDArray, NDArray]:
    """A small circle on the sky as Mollweide (lon, lat) radians, wrapped to [-pi, pi)."""
    c = centre / np.linalg.norm(centre)
    helper = np.array([0.0, 0.0, 1.0]) if abs(c[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(c, helper)
    u /= np.linalg.norm(u)
    v = np.cross(c, u)
    a = np.linspace(0, 2 * np.pi, 361)
    r = math.radians(radius_deg)
    pts = math.cos(r) * c + math.sin(r) * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v)
    return _lonlat(pts)


def _lonlat(v: NDArray) -> tuple[NDArray, NDArray]:
    """Unit vectors -> (lon, lat) radians for Mollweide (RA increasing to the left)."""
    ra = np.arctan2(v[..., 1], v[..., 0])
    dec = np.arcsin(np.clip(v[..., 2], -1.0, 1.0))
    return -ra, dec


def plot_sky_track(result: Any, path: Path) -> Path:
    """Boresight track (coloured by cause) with the Sun and Moon exclusion zones."""
    r, tl = result.records, result.timeline
    ex = result.scenario.sensor.exclusion
    fig = new_figure((10, 5.5))
    ax = fig.add_subplot(111, projection="mollweide")
    idx = _thin(len(r))
    lon, lat = _lonlat(tl.boresight[idx])
    names = r.cause_names()[idx]
    for name in CAUSES:
        sel = names == name
        if sel.any():
            ax.scatter(
                lon[sel], lat[sel], s=3, color=CAUSE_COLOURS[name], label=f"boresight: {name}"
            )
    for body, direction, radius, colour in (
        ("Sun", tl.sun_direction, ex.sun_deg, "gold"),
        ("Moon", tl.moon_direction, ex.moon_deg, "slategray"),
    ):
        for k, i in enumerate(sorted({0, len(tl) // 2, len(tl) - 1})):
            clon, clat = _circle_lonlat(direction[i], radius)
            # Break the curve where it wraps around the plot's edge.
            jump = np.abs(np.diff(clon)) > np.pi
            clon = np.insert(clon, np.flatnonzero(jump) + 1, np.nan)
            clat = np.insert(clat, np.flatnonzero(jump) + 1, np.nan)
            label = f"{body} exclusion {radius:g} deg" if k == 0 else None
            ax.plot(clon, clat, "-", color=colour, lw=1.2, label=label)
            blon, blat = _lonlat(direction[i])
            ax.plot(blon, blat, "o", color=colour, ms=5)
    ax.grid(alpha=0.3)
    ax.set_xticks(np.radians(np.arange(-150, 151, 30)))
    ax.set_xticklabels([f"{(-d) % 360}" for d in range(-150, 151, 30)], fontsize=8)
    ax.set_title(
        "boresight track (RA increases to the left; Earth limb exclusion "
        f"{ex.earth_limb_deg:g} deg)",
        pad=18,
    )
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, -0.32), ncol=3, fontsize=7)
    return save_figure(fig, path, tight=True)


def plot_calibration(result: Any, path: Path) -> Path | None:
    """Estimate, its 3-sigma band and the truth of f, x0, y0 against time."""
    cal = result.calibration
    if not cal or "history" not in cal:
        return None
    hist = cal["history"]
    names = [n for n in ("f_mm", "x0_mm", "y0_mm") if n in hist]
    if not names:
        return None
    fig = new_figure((9, 2.6 * len(names)))
    axes = np.atleast_1d(fig.subplots(len(names), 1, sharex=True))
    t = np.asarray(hist["t_s"], float)
    idx = _thin(t.size)
    for ax, name in zip(axes, names, strict=True):
        h = hist[name]
        est, sig, truth = (np.asarray(h[k], float)[idx] for k in ("estimate", "sigma", "truth"))
        ref = float(truth[0])
        ax.fill_between(
            t[idx],
            est - 3 * sig - ref,
            est + 3 * sig - ref,
            color="tab:blue",
            alpha=0.2,
            label="3 sigma",
        )
        ax.plot(t[idx], est - ref, "-", color="tab:blue", lw=1, label=f"{cal['method']} estimate")
        ax.plot(t[idx], truth - ref, "--", color="k", lw=1, label="truth")
        within = cal["within_3sigma"].get(name, math.nan)
        ax.set_ylabel(f"{name} - {ref:.4f} [mm]")
        ax.set_title(f"{name}: {100 * within:.1f} % of frames within 3 sigma", fontsize=9)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time from start [s]")
    return save_figure(fig, path, tight=True)
