"""Convergence plots like the seed paper's Fig. 4 (estimates) and Fig. 5 (errors)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from startrack.camera import Camera
from startrack.figures import new_figure, save_figure

from .crb import crb

__all__ = ["plot_convergence", "plot_errors", "plot_estimates"]

_LABELS = ("x0 (px)", "y0 (px)", "f (mm)")


def _units(v: np.ndarray, pitch: float) -> np.ndarray:
    return np.asarray(v, float) * np.array([1 / pitch, 1 / pitch, 1.0])


def plot_estimates(results: dict[str, Any], truth: Camera, path: str | Path) -> Path:
    """Fig. 4: per-frame LSE estimates and the recursive estimates vs frame number."""
    pitch = truth.pitch_mm
    true = _units([truth.x0_mm, truth.y0_mm, truth.f_mm], pitch)
    fig = new_figure((8, 8))
    axes = fig.subplots(3, 1, sharex=True)
    for name, style in (("lse", "."), ("paper-ekf", "-"), ("ekf", "-"), ("batch", "--")):
        res = results.get(name)
        if res is None:
            continue
        h = _units(res.history, pitch)
        k = np.arange(1, len(h) + 1)
        for i, ax in enumerate(axes):
            if style == ".":
                ax.plot(k, h[:, i], ".", ms=1.5, color="0.6", label=name)
            else:
                ax.plot(k, h[:, i], style, lw=1.2, label=name)
    for i, ax in enumerate(axes):
        ax.axhline(true[i], color="k", lw=0.8, ls=":", label="truth")
        ax.set_ylabel(_LABELS[i])
        lse = results.get("lse")
        if lse is not None:
            h = _units(lse.history, pitch)[:, i]
            med, sd = np.nanmedian(h), np.nanstd(h)
            ax.set_ylim(med - 4 * sd, med + 4 * sd)
    axes[0].legend(loc="upper right", fontsize=8, ncol=5)
    axes[-1].set_xlabel("frame")
    fig.suptitle("On-orbit calibration: estimates (cf. seed paper Fig. 4)")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_errors(results: dict[str, Any], truth: Camera, path: str | Path) -> Path:
    """Fig. 5: |error| of the recursive estimators vs frame, with the CRB."""
    pitch = truth.pitch_mm
    true = np.array([truth.x0_mm, truth.y0_mm, truth.f_mm])
    fig = new_figure((8, 8))
    axes = fig.subplots(3, 1, sharex=True)
    matches = results.get("_matches")
    if matches is not None:
        bound = _units(crb(matches, truth, cumulative=True), pitch)
        k = np.arange(1, len(bound) + 1)
        for i, ax in enumerate(axes):
            ax.plot(k, bound[:, i], "k--", lw=1, label="CRB (1 sigma)")
    for name in ("paper-ekf", "ekf"):
        res = results.get(name)
        if res is None:
            continue
        err = np.abs(_units(res.history - true, pitch))
        sig = _units(res.history_sigma, pitch)
        k = np.arange(1, len(err) + 1)
        for i, ax in enumerate(axes):
            (line,) = ax.plot(k, err[:, i], lw=1, label=f"|{name} error|")
            ax.plot(k, sig[:, i], ":", lw=1, color=line.get_color(), label=f"{name} sigma")
    lse = results.get("lse")
    if lse is not None:
        err = np.abs(_units(lse.history - true, pitch))
        k = np.arange(1, len(err) + 1)
        for i, ax in enumerate(axes):
            ax.plot(k, err[:, i], ".", ms=1, color="0.7", label="|lse error| (per frame)")
    for i, ax in enumerate(axes):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylabel("|error| " + _LABELS[i])
    axes[0].legend(loc="lower left", fontsize=7, ncol=2)
    axes[-1].set_xlabel("frames")
    fig.suptitle("On-orbit calibration: errors (cf. seed paper Fig. 5)")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_convergence(result, truth: Camera | None, path: str | Path) -> Path:
    """One estimator's history (with 1-sigma band) for ``calibrate onorbit --plot``."""
    pitch = result.camera.pitch_mm
    n = len(result.names)
    fig = new_figure((8, 2.4 * n + 1))
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)
    k = np.arange(1, len(result.history) + 1)
    for i, (ax, name) in enumerate(zip(axes[:, 0], result.names, strict=True)):
        scale = 1 / pitch if name in ("x0_mm", "y0_mm") else 1.0
        unit = name.replace("_mm", " (px)") if scale != 1.0 else name
        h = result.history[:, i] * scale
        s = result.history_sigma[:, i] * scale
        ax.plot(k, h, ".-" if result.method == "lse" else "-", ms=1.5, lw=1)
        if np.all(np.isfinite(s)):
            ax.fill_between(k, h - s, h + s, alpha=0.3)
        if truth is not None:
            ax.axhline(getattr(truth, name) * scale, color="k", ls=":", lw=0.8)
        ax.set_ylabel(unit)
        fin = h[np.isfinite(h)]
        if fin.size > 10:
            lo, hi = np.percentile(fin, [2, 98])
            pad = 0.2 * (hi - lo) + 1e-12
            ax.set_ylim(lo - pad, hi + pad)
    axes[-1, 0].set_xlabel("frame")
    fig.suptitle(f"calibrate onorbit --method {result.method}")
    fig.tight_layout()
    return save_figure(fig, path)
