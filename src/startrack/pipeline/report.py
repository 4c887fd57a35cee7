"""Reports of a pipeline run: ``report.md``, ``report.json`` and PNG plots.

Plots (matplotlib ``Figure`` objects drawn by the Agg canvas, without pyplot,
so the caller's backend and pyplot state are left alone):

* ``frame_identified.png`` - one frame, stretched, with every centroid marked
  and the identified stars circled and labelled by HIP number;
* ``attitude_error_hist.png`` - cross-boresight and roll errors against the
  truth, before and (when calibrated) after calibration;
* ``calibration_convergence.png`` - f, x0, y0 against frames processed, with
  the estimator's 1-sigma band and the truth;
* ``centroid_error_vs_mag.png`` - centroid error against the truth star's
  magnitude, with the binned RMS per axis and the centroider's own sigma.

Every number in the report is measured by the run; nothing is filled in.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from startrack.centroid.match import pull_bins
from startrack.figures import new_figure, save_figure, write_plots
from startrack.fileio import atomic_write_json, atomic_write_text

__all__ = [
    "Report",
    "magnitude_bins",
    "plot_attitude_errors",
    "plot_centroid_errors",
    "plot_convergence",
    "plot_frame",
    "write_report",
]

_REPORT_FORMAT = "startrack-report"
# Largest number of history points stored per calibration in report.json.
_MAX_HISTORY_POINTS = 500


@dataclass(frozen=True)
class Report:
    """Files written by :func:`write_report` and a plain-text summary.

    Attributes
    ----------
    files : tuple of Path
        ``report.md``, ``report.json`` and the PNG plots.
    text_summary : str
        A few lines for the terminal.
    data : dict
        The content of ``report.json``.
    """

    files: tuple[Path, ...]
    text_summary: str
    data: dict[str, Any]


def magnitude_bins(
    mag: np.ndarray, dx_px: np.ndarray, dy_px: np.ndarray, sigma_px: np.ndarray, *, width_mag=1.0
) -> list[dict[str, float]]:
    """Centroid RMS error per axis and pull in magnitude bins.

    Parameters
    ----------
    mag : ndarray, shape (N,)
        Truth magnitude of each matched centroid [mag].
    dx_px, dy_px : ndarray, shape (N,)
        Measured minus true position [px].
    sigma_px : ndarray, shape (N,)
        Reported 1-sigma per axis [px].
    width_mag : float
        Bin width [mag].

    Returns
    -------
    list of dict
        ``mag_lo, mag_hi, n, rms_x_px, rms_y_px, median_sigma_px`` and
        ``pull_std`` (RMS of error / reported sigma over both axes, the figure
        that is 1 when the sigmas are honest) per non-empty bin.
    """
    err = np.column_stack([np.asarray(dx_px, float), np.asarray(dy_px, float)])
    sig = np.asarray(sigma_px, float)
    # A star without a finite sigma (a failed measurement) is left out of its bin.
    failed = ~(np.isfinite(sig) & np.isfinite(err).all(axis=1))
    rows = pull_bins(mag, err, np.column_stack([sig, sig]), excused=failed, width_mag=width_mag)
    return [
        {
            "mag_lo": r["mag_lo"],
            "mag_hi": r["mag_hi"],
            "n": r["n"],
            "rms_x_px": r["rms_px_x"],
            "rms_y_px": r["rms_px_y"],
            "median_sigma_px": r["median_sigma_px"],
            "pull_std": r["pull_std"],
        }
        for r in rows
    ]


# ---------------------------------------------------------------------- plots
def _stretch(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image, float)
    lo, hi = np.percentile(img, [50.0, 99.9])
    hi = max(hi, lo + 1.0)
    return np.arcsinh(np.clip((img - lo) / (hi - lo), 0, None) * 10.0) / np.arcsinh(10.0)


def plot_frame(result: Any, path: Path) -> Path | None:
    """The kept frame with centroids marked and identified stars labelled by HIP."""
    # On-board centroids carry no pixels: nothing to draw for those frames.
    frame = next((f for f in result.frames if f.image is not None and f.image.size), None)
    if frame is None:
        return None
    fig = new_figure((7.5, 7.5))
    ax = fig.subplots()
    ax.imshow(_stretch(frame.image), cmap="gray", origin="upper", interpolation="nearest")
    if frame.stars is not None and len(frame.stars):
        ax.plot(
            np.asarray(frame.stars["x_px"]),
            np.asarray(frame.stars["y_px"]),
            "+",
            color="tab:orange",
            ms=4,
            mew=0.6,
            label=f"{len(frame.stars)} centroids",
        )
    m = frame.matched_xy_hip
    if m is not None and len(m):
        ax.scatter(
            m[:, 0],
            m[:, 1],
            s=110,
            facecolors="none",
            edgecolors="lime",
            linewidths=0.9,
            label=f"{len(m)} identified",
        )
        for x, y, hip in m[:40]:
            ax.annotate(
                f"HIP {int(hip)}",
                (x, y),
                xytext=(6, 6),
                textcoords="offset points",
                color="lime",
                fontsize=7,
            )
    h, w = frame.image.shape
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    title = f"frame {frame.index} ({frame.name}): {frame.status}"
    if math.isfinite(frame.ra_deg):
        title += f", ra {frame.ra_deg:.3f} dec {frame.dec_deg:.3f} roll {frame.roll_deg:.2f} deg"
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x [px]")
    ax.set_ylabel("y [px]")
    ax.legend(loc="lower right", fontsize=8, framealpha=0.6)
    return save_figure(fig, path, tight=True)


def plot_attitude_errors(result: Any, path: Path) -> Path | None:
    """Histograms of cross-boresight and roll errors (before/after calibration)."""
    cross = np.array([f.cross_err_arcsec for f in result.frames], float)
    roll = np.array([f.roll_err_arcsec for f in result.frames], float)
    ok = np.isfinite(cross)
    if not np.any(ok):
        return None
    series = [("as identified", cross[ok], np.abs(roll[ok]))]
    for method, rows in result.recheck.items():
        c = np.array([r[1] for r in rows], float)
        r_ = np.array([r[2] for r in rows], float)
        good = np.isfinite(c)
        if np.any(good):
            series.append((f"after {method} calibration", c[good], np.abs(r_[good])))
    fig = new_figure((10, 3.8))
    axes = fig.subplots(1, 2)
    for k, (label, c, r_) in enumerate(series):
        for ax, values in zip(axes, (c, r_), strict=True):
            pos = values[values > 0]
            if pos.size == 0:
                continue
            bins = np.logspace(np.log10(pos.min()) - 0.1, np.log10(pos.max()) + 0.1, 30)
            ax.hist(
                values,
                bins=bins,
                histtype="step",
                lw=1.5,
                color=f"C{k}",
                label=f'{label} (median {np.median(values):.2f}")',
            )
    for ax, name in zip(axes, ("cross-boresight", "|roll|"), strict=True):
        ax.set_xscale("log")
        ax.set_xlabel(f"{name} error [arcsec]")
        ax.set_ylabel("frames")
        ax.legend(fontsize=7)
    fig.suptitle(f"attitude error against the truth ({int(ok.sum())} identified frames)")
    return save_figure(fig, path, tight=True)


def plot_convergence(result: Any, path: Path) -> Path | None:
    """f, x0, y0 of every calibration against frames processed.

    With a known truth the panels show the error (estimate - truth: px for
    x0, y0 and mm for f, symmetric-log axis so that the initial error and the
    converged one both show); otherwise the estimates themselves.
    """
    if not result.calibration:
        return None
    names = ("f_mm", "x0_mm", "y0_mm")
    truth = result.true_camera
    pitch = next(iter(result.calibration.values())).camera.pitch_mm
    # Display scale and label of each parameter.
    if truth is not None:
        scale = {"f_mm": 1.0, "x0_mm": 1 / pitch, "y0_mm": 1 / pitch}
        label = {"f_mm": "f error [mm]", "x0_mm": "x0 error [px]", "y0_mm": "y0 error [px]"}
        ref = {n: getattr(truth, n) for n in names}
    else:
        scale = {"f_mm": 1.0, "x0_mm": 1e3, "y0_mm": 1e3}
        label = {"f_mm": "f [mm]", "x0_mm": "x0 [um]", "y0_mm": "y0 [um]"}
        ref = dict.fromkeys(names, 0.0)
    fig = new_figure((8, 8.5))
    axes = fig.subplots(3, 1, sharex=True)
    final_sigma = dict.fromkeys(names, np.inf)
    for k, (method, res) in enumerate(result.calibration.items()):
        hist = np.asarray(res.history, float)
        sig = np.asarray(res.history_sigma, float)
        n = np.arange(1, hist.shape[0] + 1)
        for ax, name in zip(axes, names, strict=True):
            if name not in res.names:
                continue
            j = res.names.index(name)
            final_sigma[name] = min(final_sigma[name], float(res.sigma[j]) * scale[name])
            if method == "batch" or hist.shape[0] == 1:
                value = (res.estimate[j] - ref[name]) * scale[name]
                ax.errorbar(
                    [n[-1]],
                    [value],
                    yerr=[res.sigma[j] * scale[name]],
                    fmt="s",
                    color=f"C{k}",
                    ms=5,
                    capsize=3,
                    label=f"{method} (all frames)",
                )
                continue
            y = (hist[:, j] - ref[name]) * scale[name]
            ax.plot(n, y, color=f"C{k}", lw=1.2, label=method)
            band = sig[:, j] * scale[name]
            if np.all(np.isfinite(band)):
                ax.fill_between(n, y - band, y + band, color=f"C{k}", alpha=0.2, lw=0)
    for ax, name in zip(axes, names, strict=True):
        if truth is not None:
            ax.axhline(0.0, color="k", ls="--", lw=1, label="truth")
            lin = final_sigma[name] if np.isfinite(final_sigma[name]) else 1e-3
            ax.set_yscale("symlog", linthresh=max(lin, 1e-9))
        if result.camera is not None:
            init = (getattr(result.camera, name) - ref[name]) * scale[name]
            ax.axhline(init, color="0.6", ls="-.", lw=0.8, label=f"initial ({init:+.3g})")
        ax.set_ylabel(label[name])
        ax.legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("frames processed")
    axes[-1].set_xscale("log")
    fig.suptitle("on-orbit calibration convergence (band: the estimator's 1-sigma)")
    return save_figure(fig, path, tight=True)


def plot_centroid_errors(result: Any, path: Path) -> Path | None:
    """Centroid error against truth magnitude, binned RMS and reported sigma."""
    mag = np.concatenate([f.centroid_mag for f in result.frames])
    if mag.size == 0:
        return None
    dx = np.concatenate([f.centroid_dx_px for f in result.frames])
    dy = np.concatenate([f.centroid_dy_px for f in result.frames])
    sig = np.concatenate([f.centroid_sigma_px for f in result.frames])
    err = np.hypot(dx, dy)
    fig = new_figure((8, 4.5))
    ax = fig.subplots()
    ax.scatter(
        mag,
        np.maximum(err, 1e-4),
        s=3,
        alpha=0.25,
        color="0.4",
        lw=0,
        label=f"|error| of {mag.size} matched centroids",
    )
    rows = magnitude_bins(mag, dx, dy, sig, width_mag=0.5)
    if rows:
        centres = [0.5 * (r["mag_lo"] + r["mag_hi"]) for r in rows]
        ax.plot(centres, [r["rms_x_px"] for r in rows], "o-", color="C0", label="RMS x")
        ax.plot(centres, [r["rms_y_px"] for r in rows], "s-", color="C1", label="RMS y")
        ax.plot(
            centres,
            [r["median_sigma_px"] for r in rows],
            "k--",
            lw=1,
            label="median reported sigma",
        )
    ax.set_yscale("log")
    ax.set_xlabel("truth magnitude [Hp mag]")
    ax.set_ylabel("centroid error [px]")
    ax.set_title("centroid error against magnitude")
    ax.legend(fontsize=8)
    return save_figure(fig, path, tight=True)


# ---------------------------------------------------------------------- text
def _fmt(value: Any, spec: str = ".4g") -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return "-"
    if isinstance(value, float):
        return format(value, spec)
    return str(value)


def _calibration_rows(result: Any) -> list[str]:
    lines = []
    for method in result.calibration:
        c = result.calibration_summary(method)
        sig = c["sigma"]
        pitch = result.calibration[method].camera.pitch_mm
        lines.append(f"### {method}\n")
        lines.append("| parameter | initial | calibrated | 1-sigma | truth | error |")
        lines.append("|---|---|---|---|---|---|")
        for name, _unit in (("f_mm", "mm"), ("x0_mm", "mm"), ("y0_mm", "mm")):
            init = c.get("initial", {}).get(name)
            truth = c.get("truth", {}).get(name)
            err = None if truth is None else c[name] - truth
            err_txt = _fmt(err, ".3g")
            if err is not None and name != "f_mm":
                err_txt += f" mm ({err / pitch:+.3f} px)"
            elif err is not None:
                err_txt += " mm"
            lines.append(
                f"| {name} | {_fmt(init, '.5f')} | {c[name]:.5f} | {_fmt(sig.get(name), '.2g')} "
                f"| {_fmt(truth, '.5f')} | {err_txt} |"
            )
        lines.append("")
        lines.append(
            f"{c['frames_used']} frames used, {c['rejected_frames']} frames and "
            f"{c['rejected_stars']} stars rejected by gating, {c['seconds']:.2f} s."
        )
        if "reidentified" in c:
            lines.append(
                f"Identified again with the calibrated camera: {c['reidentified']} frames, "
                f"median cross-boresight error {_fmt(c['cross_err_arcsec_median_after'], '.3g')}"
                f" arcsec, {c['wrong_stars_after']} wrong stars."
            )
        lines.append("")
    return lines


def _markdown(data: dict[str, Any], plots: dict[str, str], result: Any, title: str) -> str:
    s = data["summary"]
    cfg = data["config"]
    lines = [f"# {title}", ""]
    lines.append(
        f"Source `{cfg['source']}`, {s['frames']} frames, seed {cfg['seed']}, "
        f"{s['workers']} worker(s). All numbers below were measured by this run."
    )
    lines.append("")
    lines.append("## Summary\n")
    lines.append("| quantity | value |")
    lines.append("|---|---|")
    rows = [
        ("frames identified", f"{s['identified']} / {s['frames']}"),
        ("correct (identified, every HIP right)", f"{s['correct']} / {s['frames_with_truth']}"),
        ("wrong stars (frames)", f"{s['wrong_stars']} ({s['frames_with_wrong_stars']})"),
        ("stage errors", str(s["errors"])),
        ("centroids per frame (median)", _fmt(s["stars_per_frame_median"], ".0f")),
        ("identified stars per frame (median)", _fmt(s["matches_per_frame_median"], ".0f")),
        (
            "cross-boresight error median / p95",
            f"{_fmt(s['cross_err_arcsec_median'], '.3g')} / "
            f"{_fmt(s['cross_err_arcsec_p95'], '.3g')} arcsec",
        ),
        ("roll error median |.|", f"{_fmt(s['roll_err_arcsec_median'], '.3g')} arcsec"),
        (
            "centroid RMS error per axis",
            f"{_fmt(s['centroid_rms_err_px'], '.3g')} px ({s['centroid_matched']} matched)",
        ),
        (
            "throughput",
            f"{_fmt(s['frames_per_s'], '.3g')} frames/s "
            f"({s['wall_s']:.2f} s wall, warm-up {s['warmup_s']:.2f} s)",
        ),
    ]
    lines += [f"| {a} | {b} |" for a, b in rows]
    lines.append("")
    lines.append("## Time per stage\n")
    lines.append("| stage | median ms | mean ms | p95 ms |")
    lines.append("|---|---|---|---|")
    for stage, t in s["stage_ms"].items():
        lines.append(
            f"| {stage} | {_fmt(t['median_ms'], '.3g')} | {_fmt(t['mean_ms'], '.3g')} "
            f"| {_fmt(t['p95_ms'], '.3g')} |"
        )
    lines.append("")
    if s.get("tracking_frames"):
        lines.append("## Identification modes\n")
        lines.append("| mode | frames | median identify ms | mean identify ms |")
        lines.append("|---|---|---|---|")
        for mode, t in s["modes"].items():
            lines.append(
                f"| {mode} | {t['frames']} | {_fmt(t['identify_median_ms'], '.3g')} "
                f"| {_fmt(t['identify_mean_ms'], '.3g')} |"
            )
        lines.append("")
    if data["centroid_bins"]:
        lines.append("## Centroid error by magnitude\n")
        lines.append(
            "The pull is the RMS of error / reported sigma over both axes: 1 when the "
            "reported sigmas are honest.\n"
        )
        lines.append("| Hp mag | n | RMS x px | RMS y px | median sigma px | pull std |")
        lines.append("|---|---|---|---|---|---|")
        for r in data["centroid_bins"]:
            lines.append(
                f"| {r['mag_lo']:g} to {r['mag_hi']:g} | {r['n']} | {r['rms_x_px']:.4f} "
                f"| {r['rms_y_px']:.4f} | {_fmt(r['median_sigma_px'], '.4f')} "
                f"| {_fmt(r['pull_std'], '.2f')} |"
            )
        lines.append("")
    if result.calibration:
        lines.append("## On-orbit calibration\n")
        lines += _calibration_rows(result)
    if data.get("extra_markdown"):
        lines.append(data["extra_markdown"])
        lines.append("")
    if plots:
        lines.append("## Plots\n")
        for label, name in plots.items():
            lines.append(f"### {label}\n\n![{label}]({name})\n")
    return "\n".join(lines) + "\n"


def _history_json(res: Any) -> dict[str, Any]:
    hist = np.asarray(res.history, float)
    sig = np.asarray(res.history_sigma, float)
    n = hist.shape[0]
    idx = np.unique(np.geomspace(1, n, min(n, _MAX_HISTORY_POINTS)).astype(int) - 1)
    return {
        "names": list(res.names),
        "frames_processed": (idx + 1).tolist(),
        "estimate": hist[idx].tolist(),
        "sigma": sig[idx].tolist(),
    }


def write_report(
    result: Any,
    out_dir: str | os.PathLike[str],
    *,
    title: str = "startrack run report",
    extra: dict[str, Any] | None = None,
    extra_markdown: str | None = None,
) -> Report:
    """Write ``report.md``, ``report.json`` and the PNG plots of a run.

    Parameters
    ----------
    result : RunResult
    out_dir : path-like
        Created if missing; existing report files are replaced atomically.
    title : str
        Heading of ``report.md``.
    extra : dict, optional
        More JSON content (stored under ``"extra"``).
    extra_markdown : str, optional
        More Markdown, placed before the plots.

    Returns
    -------
    Report
    """
    from startrack.fileio import check_writable_dir

    out = check_writable_dir(out_dir)
    plots = write_plots(
        result,
        out,
        (
            ("identified stars", "frame_identified.png", plot_frame),
            ("attitude error", "attitude_error_hist.png", plot_attitude_errors),
            ("calibration convergence", "calibration_convergence.png", plot_convergence),
            (
                "centroid error against magnitude",
                "centroid_error_vs_mag.png",
                plot_centroid_errors,
            ),
        ),
    )
    frames = result.frames
    mag = np.concatenate([f.centroid_mag for f in frames]) if frames else np.zeros(0)
    bins = magnitude_bins(
        mag,
        np.concatenate([f.centroid_dx_px for f in frames]) if frames else np.zeros(0),
        np.concatenate([f.centroid_dy_px for f in frames]) if frames else np.zeros(0),
        np.concatenate([f.centroid_sigma_px for f in frames]) if frames else np.zeros(0),
    )
    data: dict[str, Any] = {
        "format": _REPORT_FORMAT,
        "version": 1,
        "config": result.config.to_dict(),
        "summary": result.summary(),
        "centroid_bins": bins,
        "calibration": {
            m: dict(result.calibration_summary(m), history=_history_json(r))
            for m, r in result.calibration.items()
        },
        "frames": [f.to_dict() for f in frames],
        "plots": plots,
    }
    if extra:
        data["extra"] = extra
    if extra_markdown:
        data["extra_markdown"] = extra_markdown
    md = _markdown(data, plots, result, title)
    data.pop("extra_markdown", None)
    atomic_write_json(out / "report.json", data)
    atomic_write_text(out / "report.md", md)
    files = tuple([out / "report.md", out / "report.json"] + [out / p for p in plots.values()])
    return Report(
        files=files,
        text_summary=_text_summary(data, out),
        data=json.loads(json.dumps(data, default=str)),
    )


def _text_summary(data: dict[str, Any], out: Path) -> str:
    s = data["summary"]
    lines = [
        f"{s['frames']} frames: {s['identified']} identified, {s['correct']} of "
        f"{s['frames_with_truth']} with truth correct, {s['wrong_stars']} wrong stars",
        f"attitude error median {_fmt(s['cross_err_arcsec_median'], '.3g')} arcsec cross, "
        f"{_fmt(s['roll_err_arcsec_median'], '.3g')} arcsec roll; centroid RMS "
        f"{_fmt(s['centroid_rms_err_px'], '.3g')} px/axis",
        "per frame (median ms): "
        + ", ".join(f"{k} {_fmt(v['median_ms'], '.3g')}" for k, v in s["stage_ms"].items())
        + f"; {_fmt(s['frames_per_s'], '.3g')} frames/s with {s['workers']} worker(s)",
    ]
    modes = s.get("modes") or {}
    if modes.get("tracking", {}).get("frames"):
        lines.append(
            "identification: "
            + ", ".join(
                f"{m} {v['frames']} frames (median {_fmt(v['identify_median_ms'], '.3g')} ms)"
                for m, v in modes.items()
            )
        )
    for method, c in data["calibration"].items():
        line = f"{method}: f {c['f_mm']:.5f} mm, x0 {c['x0_mm']:.5f} mm, y0 {c['y0_mm']:.5f} mm"
        if "f_err_mm" in c:
            line += (
                f" (error f {c['f_err_mm']:+.2g} mm, x0 {c['x0_err_px']:+.3f} px, "
                f"y0 {c['y0_err_px']:+.3f} px)"
            )
        lines.append(line)
    lines.append(f"report: {out / 'report.md'}")
    return "\n".join(lines)
