"""Reproduce the seed paper's on-orbit experiment (section 5) and compare with the CRB.

The paper: 20 x 20 deg field, 1024 x 1024 pixels of 15 um, "Mv 5" stars
(here Hipparcos Hp <= 5.0, about 14 a frame), truth x0 = 75 um, y0 = 45 um,
f = 43.3 mm, initial 45 um, 15 um, 41 mm, 0.1 px Gaussian centroid noise,
random boresights, about 5000 frames.  It reports one run: EKF final error
0.0036 px, 0.0006 px, 0.0293 mm; standard deviation of the converged EKF
output 0.0105 px, 0.0048 px, 0.0038 mm; per-frame LSE standard deviation
2.03 px, 1.95 px, 1.49 mm.

A single run's final error and the scatter of a converged filter's output
are not an estimator's accuracy, so besides those two numbers (from run 0)
we report the Monte Carlo RMS error over independent runs and the
Cramer-Rao bound of the same frames.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from startrack.camera import Camera
from startrack.errors import CalibrationError
from startrack.fileio import atomic_write_json, atomic_write_text

from .crb import crb
from .estimators import METHODS, get_estimator, run_method
from .simulate import PAPER_MAG_LIMIT, simulate_matches

__all__ = [
    "PAPER_RESULTS",
    "format_markdown",
    "reproduce_paper",
]

#: Numbers reported by the seed paper (section 5) after about 5000 frames.
PAPER_RESULTS = {
    "ekf_error": {"x0_px": 0.0036, "y0_px": 0.0006, "f_mm": 0.0293},
    "ekf_converged_std": {"x0_px": 0.0105, "y0_px": 0.0048, "f_mm": 0.0038},
    "lse_std": {"x0_px": 2.03, "y0_px": 1.95, "f_mm": 1.49},
    "frames": 5000,
}
_KEYS = ("x0_px", "y0_px", "f_mm")


def _to_units(v: np.ndarray, pitch_mm: float) -> np.ndarray:
    """(x0_mm, y0_mm, f_mm) -> (x0_px, y0_px, f_mm)."""
    return np.asarray(v, float) * np.array([1 / pitch_mm, 1 / pitch_mm, 1.0])


def _frames_to_reach(history_err: np.ndarray, limit: float) -> int:
    """First frame count after which |error| stays below ``limit`` (-1 if never)."""
    above = np.nonzero(~(np.abs(history_err) < limit))[0]
    if above.size == 0:
        return 1
    if above[-1] == len(history_err) - 1:
        return -1
    return int(above[-1] + 2)


def reproduce_paper(
    *,
    frames: int = 5000,
    runs: int = 50,
    level: str = "point",
    seed: int = 0,
    out_dir: str | Path | None = None,
    methods: Sequence[str] = METHODS,
    mag_limit: float = PAPER_MAG_LIMIT,
    sigma_px: float = 0.1,
    progress: bool = True,
) -> dict[str, Any]:
    """The paper's experiment, Monte Carlo over ``runs`` independent runs.

    Parameters
    ----------
    frames : int
        Frames per run (the paper: about 5000).
    runs : int
        Independent runs (different sky, noise); RMS errors are over runs.
    level : {"point", "image"}
        ``point``: stars projected through the true camera plus Gaussian
        noise; ``image``: rendered, centroided and identified frames.
    seed : int
        Master seed; run ``r`` uses ``SeedSequence(seed).spawn(runs)[r]``.
    out_dir : path, optional
        Where to write ``reproduce.json``, ``table.md`` and the convergence
        plots (``fig4_estimates.png``, ``fig5_errors.png``).
    methods : sequence of str
        Estimators to run.

    Returns
    -------
    dict
        ``{"methods": {name: {"x0_err_px", "y0_err_px", "f_err_mm", "seconds",
        ...}}, "crb": {"x0_px", "y0_px", "f_mm"}, "paper": {...}, "frames",
        "runs", ...}``.  Errors are Monte Carlo RMS when ``runs > 1``.
    """
    if level not in ("point", "image"):
        raise CalibrationError(f"level must be 'point' or 'image', got {level!r}")
    if frames < 10:
        raise CalibrationError(f"frames must be >= 10, got {frames}")
    if runs < 1:
        raise CalibrationError(f"runs must be >= 1, got {runs}")
    for m in methods:
        get_estimator(m)  # an unknown name fails here, before any work
    t_start = time.perf_counter()
    truth = Camera.seed_default()
    initial = Camera.seed_initial_guess()
    true_vec = np.array([truth.x0_mm, truth.y0_mm, truth.f_mm])
    pitch = truth.pitch_mm
    children = np.random.SeedSequence(seed).spawn(runs)
    errs: dict[str, list] = {m: [] for m in methods}
    secs: dict[str, list] = {m: [] for m in methods}
    reach: dict[str, list] = {m: [] for m in methods}
    crbs, first, image_stats = [], {}, []
    show = progress and sys.stderr.isatty()
    from tqdm import tqdm

    for r in tqdm(range(runs), desc="reproduce-paper", disable=not show):
        rng = np.random.default_rng(children[r])
        if level == "point":
            matches = simulate_matches(
                frames, mag_limit=mag_limit, sigma_px=sigma_px, rng=rng
            ).matches
        else:
            from .image_level import simulate_image_matches

            matches, stats = simulate_image_matches(frames, rng=rng, progress=progress)
            image_stats.append(stats)
        crbs.append(np.sqrt(np.diag(crb(matches, truth))))
        for m in methods:
            res = run_method(m, matches, initial)
            errs[m].append(res.estimate - true_vec)
            secs[m].append(res.seconds)
            if m in ("paper-ekf", "ekf"):
                reach[m].append(
                    _frames_to_reach(
                        res.history[:, 2] - true_vec[2], PAPER_RESULTS["ekf_error"]["f_mm"]
                    )
                )
            if r == 0:
                first[m] = res
        if r == 0:
            first["_matches"] = matches
    crb_mean = _to_units(np.mean(crbs, axis=0), pitch)
    out_methods: dict[str, dict[str, Any]] = {}
    for m in methods:
        e = _to_units(np.array(errs[m]), pitch)
        rms = np.sqrt(np.mean(e**2, axis=0)) if runs > 1 else np.abs(e[0])
        res0 = first[m]
        entry = {
            "x0_err_px": float(rms[0]),
            "y0_err_px": float(rms[1]),
            "f_err_mm": float(rms[2]),
            "seconds": float(np.mean(secs[m])),
            "bias": dict(zip(_KEYS, np.mean(e, axis=0).tolist(), strict=True)),
            "rms_over_crb": dict(zip(_KEYS, (rms / crb_mean).tolist(), strict=True)),
            "run0_error": dict(zip(_KEYS, e[0].tolist(), strict=True)),
        }
        h = _to_units(res0.history, pitch)
        if m == "lse":
            entry["per_frame_std"] = dict(zip(_KEYS, np.nanstd(h, axis=0).tolist(), strict=True))
            entry["frames_failed"] = int(res0.info.get("frames_failed", 0))
        elif m in ("paper-ekf", "ekf"):
            tail = h[len(h) // 2 :]
            entry["converged_std"] = dict(zip(_KEYS, np.std(tail, axis=0).tolist(), strict=True))
            entry["filter_sigma"] = dict(
                zip(_KEYS, _to_units(res0.sigma, pitch).tolist(), strict=True)
            )
            entry["frames_to_paper_f_accuracy"] = int(np.max(reach[m]))
            entry["frames_to_paper_f_accuracy_median"] = float(np.median(reach[m]))
        out_methods[m] = entry
    result: dict[str, Any] = {
        "methods": out_methods,
        "crb": dict(zip(_KEYS, crb_mean.tolist(), strict=True)),
        "paper": PAPER_RESULTS,
        "frames": int(frames),
        "runs": int(runs),
        "level": level,
        "seed": int(seed),
        "mag_limit": float(mag_limit),
        "sigma_px": float(sigma_px),
        "stars_per_frame": float(len(first["_matches"]) / first["_matches"].n_frames),
        "seconds": time.perf_counter() - t_start,
    }
    if image_stats:
        result["image"] = image_stats[0]
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        from .plots import plot_errors, plot_estimates

        result["plots"] = {
            "fig4": str(plot_estimates(first, truth, out / "fig4_estimates.png")),
            "fig5": str(plot_errors(first, truth, out / "fig5_errors.png")),
        }
        atomic_write_text(out / "table.md", format_markdown(result))
        atomic_write_json(out / "reproduce.json", result)
    return result


def _row(label: str, d: dict[str, float], fmt: str = ".4g") -> str:
    return f"| {label} | {d['x0_px']:{fmt}} | {d['y0_px']:{fmt}} | {d['f_mm']:{fmt}} |"


def format_markdown(result: dict[str, Any]) -> str:
    """The paper's numbers beside ours, as a markdown table."""
    p = result["paper"]
    mc = "MC RMS" if result["runs"] > 1 else "error"
    lines = [
        f"Seed-paper reproduction ({result['level']} level): {result['frames']} frames, "
        f"{result['runs']} runs, {result['stars_per_frame']:.1f} stars/frame "
        f"(Hp <= {result['mag_limit']:g}), {result['sigma_px']:g} px centroid noise.",
        "",
        "| quantity | x0 (px) | y0 (px) | f (mm) |",
        "|---|---|---|---|",
        _row("paper: EKF final error", p["ekf_error"]),
        _row("paper: EKF converged std", p["ekf_converged_std"]),
        _row("paper: LSE per-frame std", p["lse_std"]),
        _row(f"**CRB** ({result['frames']} frames)", result["crb"], ".3g"),
    ]
    for name, m in result["methods"].items():
        err = {"x0_px": m["x0_err_px"], "y0_px": m["y0_err_px"], "f_mm": m["f_err_mm"]}
        lines.append(_row(f"{name}: {mc}", err, ".3g"))
        lines.append(_row(f"{name}: {mc} / CRB", m["rms_over_crb"], ".2f"))
        lines.append(_row(f"{name}: run-0 final error", m["run0_error"], ".3g"))
        if "converged_std" in m:
            lines.append(_row(f"{name}: run-0 converged std", m["converged_std"], ".3g"))
        if "per_frame_std" in m:
            lines.append(_row(f"{name}: per-frame std", m["per_frame_std"], ".3g"))
    lines.append("")
    secs = ", ".join(f"{k} {v['seconds']:.2f} s" for k, v in result["methods"].items())
    lines.append(f"Mean time per run: {secs}.")
    for name in ("paper-ekf", "ekf"):
        if name in result["methods"]:
            k = result["methods"][name]["frames_to_paper_f_accuracy"]
            lines.append(
                f"{name}: frames until |f error| stays below the paper's 0.0293 mm "
                f"(worst run): {k}."
            )
    return "\n".join(lines) + "\n"
