"""Night-sky calibration of a real camera (issue 15): ``calibrate sky`` on the 8 ESA frames.

Run: ``.venv/bin/python benchmarks/calibrate_sky.py [--quick] [--figures]``.

Frames: ``../shared/realsky/*.tiff`` (ESA tetra3 test data; FLIR Blackfly S,
35 mm lens, 1024x768 px of 6.9 um); nominal camera f = 35 mm, principal point
at the centre, no distortion.  Every thread pool is pinned to one thread
(BLAS/OpenMP, numba, tetra3rs's rayon), so one process is one core.

Compared, on the same ``find_stars`` centroids (IWCoG, the default):

* **today's chain** (the issue's baseline): identify with the nominal camera
  (default settings) -> matches -> ``calibrate onorbit --method batch
  --distortion --auto-sigma``, residual after a per-frame attitude fit;
* **tetra3rs 0.14** ``solve_from_centroids`` + ``calibrate_camera`` with its
  own Gaia database, at several database sizes (``max_fov_deg``, which sets
  its magnitude limit and so its star count) and both of its models;
* **calibrate sky** at several SNR limits (and once with Gaussian-fit
  centroids), its default being SNR >= 10.

Residual RMS is radial, ``sqrt(mean(dx^2 + dy^2))`` over the fitted stars, as
tetra3rs's ``rmse_after_px`` (the root of the mean squared pixel distance).
Times: median of 3 runs each (cold per-process caches are excluded by a
warm-up run: the catalog, the identification database and numba).  Results
go to ``benchmarks/results/calibrate_sky.md``; ``--figures`` also writes
``docs/images/calibrate_sky_*.png``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
             "RAYON_NUM_THREADS", "NUMEXPR_NUM_THREADS"):  # fmt: skip
    os.environ[_var] = "1"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from startrack.calibrate.sky import (  # noqa: E402
    SkyCalibrationConfig,
    calibrate_sky,
    load_sky_frames,
)
from startrack.calibrate.sky.frames import _keep_snr  # noqa: E402
from startrack.camera import Camera  # noqa: E402

HERE = Path(__file__).resolve().parent
FRAMES_DIR = HERE.parent.parent / "shared" / "realsky"
NOMINAL = Camera(width_px=1024, height_px=768, pitch_mm=0.0069, f_mm=35.0)
TETRA3_FOVS = (11.4, 12.0, 15.0, 20.0)
SNR_LIMITS = (5.0, 8.0, 10.0, 12.0, 15.0, 20.0)


def _centroids(paths, method="iwcog"):
    from startrack.centroid import find_stars
    from startrack.frames import read_frame

    return [find_stars(read_frame(p), method=method) for p in paths]


def todays_chain(stars) -> dict:
    """identify (nominal) -> matches -> onorbit batch --distortion --auto-sigma -> residual."""
    from startrack.attitude import wahba_svd
    from startrack.calibrate.onorbit import Matches, batch, noise_scale
    from startrack.calibrate.sky.frames import IDENTIFY_MAX_TIME_S
    from startrack.identify import IdentifyConfig, identify

    # Default settings but the wall-time guard: at load 15 the default 5 s cut the
    # search of every frame short (no frame identified); the work bound limits it.
    config = IdentifyConfig(max_time_s=IDENTIFY_MAX_TIME_S)
    t0, c0 = time.perf_counter(), time.process_time()
    ids = [identify(s, NOMINAL, config=config) for s in stars]
    matches = Matches.from_identifications(ids)
    scale = noise_scale(matches, NOMINAL)
    names = ("x0_mm", "y0_mm", "f_mm", "k1_per_mm2", "k2_per_mm4")
    cam = batch(matches.with_sigma_scale(scale), NOMINAL, names=names).camera
    seconds = time.perf_counter() - t0
    cpu_seconds = time.process_time() - c0
    r2 = []
    for k in matches.frame_ids:
        sel = matches.frame == k
        b = cam.pixel_to_vector(matches.x_px[sel], matches.y_px[sel])
        att = wahba_svd(b, matches.u_icrs[sel])
        x, y, _ = cam.vector_to_pixel(att.apply(matches.u_icrs[sel]))
        r2.append((matches.x_px[sel] - x) ** 2 + (matches.y_px[sel] - y) ** 2)
    r2 = np.concatenate(r2)
    return {
        "n": int(r2.size),
        "rms": math.sqrt(float(r2.mean())),
        "f": cam.f_mm,
        "sigma_scale": scale,
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
    }


def tetra3rs_runs(stars) -> tuple[list[dict], float]:
    import tetra3rs

    cents = [
        np.column_stack([np.asarray(s["x_px"]) - 511.5, np.asarray(s["y_px"]) - 383.5,
                         np.asarray(s["flux"])])
        for s in stars
    ]  # fmt: skip
    rows = []
    seconds = math.nan
    for fov in TETRA3_FOVS:
        db = tetra3rs.SolverDatabase.generate_from_gaia(max_fov_deg=fov)
        t0 = time.perf_counter()
        sols = [
            db.solve_from_centroids(c, fov_estimate_deg=11.4, image_width=1024, image_height=768)
            for c in cents
        ]
        t_solve = time.perf_counter() - t0
        for model in ("radial", "polynomial"):
            t1 = time.perf_counter()
            cal = db.calibrate_camera(sols, cents, image_width=1024, image_height=768, model=model)
            t_cal = time.perf_counter() - t1
            if fov == 15.0 and model == "radial":
                seconds = t_solve + t_cal
            rows.append(
                {
                    "fov": fov,
                    "mag": db.parameters["star_max_magnitude"],
                    "model": model,
                    "n": int(cal.n_inliers),
                    "rms": float(cal.rmse_after_px),
                    "f": cal.camera_model.focal_length_px * NOMINAL.pitch_mm,
                    "solved": sum(bool(s) for s in sols),
                }
            )
    return rows, seconds


def ours(frames0, snr: float, **config) -> dict:
    frames = [dataclasses.replace(f, result=_keep_snr(f.result, snr)) for f in frames0]
    t0 = time.perf_counter()
    cal = calibrate_sky(frames, NOMINAL, config=SkyCalibrationConfig(**config))
    seconds = time.perf_counter() - t0
    rms = cal.residual_rms_px()
    return {
        "snr": snr,
        "n": cal.n_stars,
        "rms": rms["radial"],
        "rms_x": rms["x"],
        "rms_y": rms["y"],
        "f": cal.camera.f_mm,
        "sf": cal.parameter_sigma()["f_mm"],
        "sk1": cal.parameter_sigma()["k1_per_mm2"],
        "seconds": seconds,
        "cal": cal,
    }


def end_to_end(paths) -> tuple[float, float]:
    """The default CLI path in-process: read, centroid, identify, calibrate (wall s, CPU s).

    With every thread pool pinned to one thread the process's CPU time is the
    wall time it would take on a core of its own: the figure to compare with
    the target when the machine is shared.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    frames = load_sky_frames(paths, NOMINAL)
    calibrate_sky(frames, NOMINAL)
    return time.perf_counter() - t0, time.process_time() - c0


def figures(frames0) -> list[str]:
    from startrack.calibrate.sky.plots import quiver_frames
    from startrack.figures import new_figure, save_figure

    out = HERE.parent / "docs" / "images"
    frames = [dataclasses.replace(f, result=_keep_snr(f.result, 10.0)) for f in frames0]
    written = []
    cals = {
        mode: calibrate_sky(frames, NOMINAL, config=SkyCalibrationConfig(refraction=mode))
        for mode in ("off", "absorb")
    }
    low = [k for k, p in enumerate(cals["off"].fitted) if "Alt40" in cals["off"].frames[p].name]
    fig = new_figure((13, 7.0))
    fig.set_layout_engine("constrained")
    top, bottom = fig.subfigures(2, 1)
    kw = {"frames": low, "cells": (4, 3), "cell_gain": 3.0}
    quiver_frames(top, cals["off"], **kw)
    quiver_frames(bottom, cals["absorb"], **kw)
    top.suptitle("refraction off: the 40 deg frames' residuals shrink vertically", fontsize=10)
    bottom.suptitle("refraction absorbed (two terms a frame): the pattern is gone", fontsize=10)
    path = out / "calibrate_sky_quiver.png"
    save_figure(fig, path)
    written.append(str(path))
    from startrack.calibrate.sky.plots import plot_residuals

    tmpdir = HERE / "results" / "calibrate_sky_plots"
    for p in plot_residuals(cals["absorb"], tmpdir):
        target = out / f"calibrate_sky_{p.stem}.png"
        target.write_bytes(p.read_bytes())
        p.unlink()
        written.append(str(target))
    tmpdir.rmdir()
    return written


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one timing repeat, fewer variants")
    p.add_argument("--figures", action="store_true", help="also write docs/images PNGs")
    args = p.parse_args()
    paths = sorted(FRAMES_DIR.glob("*.tiff"))
    if len(paths) != 8:
        raise SystemExit(f"benchmark needs the 8 ESA TIFFs in {FRAMES_DIR}")
    repeats = 1 if args.quick else 3
    end_to_end(paths)  # warm-up: catalog cache, identification database, numba
    t_ours = [end_to_end(paths) for _ in range(repeats)]
    stars = _centroids(paths)
    t_chain, c_chain, chain = [], [], None
    for _ in range(repeats):
        chain = todays_chain(stars)
        t_chain.append(chain["seconds"])
        c_chain.append(chain["cpu_seconds"])
    c_ours = [c for _, c in t_ours]
    t_ours = [t for t, _ in t_ours]
    t3, t3_seconds = tetra3rs_runs(stars)
    frames0 = load_sky_frames(paths, NOMINAL, min_snr=0.0)
    curve = [ours(frames0, snr) for snr in (SNR_LIMITS if not args.quick else (10.0, 15.0))]
    gauss0 = load_sky_frames(paths, NOMINAL, min_snr=0.0, centroid_options={"method": "gauss"})
    gauss = ours(gauss0, 10.0)
    default = next(r for r in curve if r["snr"] == 10.0)
    load = os.getloadavg()[0]
    med = statistics.median
    lines = [
        "## Night-sky calibration benchmark (8 ESA frames, ../shared/realsky)",
        "",
        f"FLIR Blackfly S frames (1024x768 px of 6.9 um, 35 mm lens); nominal camera f = 35 mm. "
        f"All thread pools pinned to one thread. {platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}; load average {load:.1f} during the run.",
        "",
        "### Time (target: `calibrate sky` on the 8 frames <= 10 s)",
        "",
        "| what | median wall s | median CPU s | runs |",
        "|---|---:|---:|---:|",
        f"| `calibrate sky` end to end (read, centroid, identify, re-match, fit) | "
        f"{med(t_ours):.2f} | {med(c_ours):.2f} | {len(t_ours)} |",
        f"| today's chain: identify + onorbit batch (centroids given) | {med(t_chain):.2f} | "
        f"{med(c_chain):.2f} | {len(t_chain)} |",
        f"| tetra3rs solve + calibrate_camera (centroids given, db 15 deg) | {t3_seconds:.2f} "
        "| | 1 |",
        "",
        f"- end to end: **{med(t_ours):.2f} s wall, {med(c_ours):.2f} s CPU** (target <= 10 s): "
        f"{'PASS' if med(c_ours) <= 10 else 'FAIL'} on CPU time (one thread: the wall time on "
        f"a core of its own), {'PASS' if med(t_ours) <= 10 else 'FAIL'} on this run's wall "
        f"time at load {load:.1f} on {os.cpu_count()} cores; the ratio to today's chain "
        f"({med(c_ours) / med(c_chain):.2f}x CPU, {med(t_ours) / med(t_chain):.2f}x wall; the "
        "chain does less: no centroiding, no faint re-matching) is the steadier figure.",
        "",
        "### Residual and star count (same centroids)",
        "",
        "| method | stars | radial RMS px | f mm |",
        "|---|---:|---:|---:|",
        f"| today's chain (issue: 248 stars, 0.110 px, 35.288 mm) | {chain['n']} | "
        f"{chain['rms']:.4f} | {chain['f']:.4f} |",
    ]
    for r in t3:
        lines.append(
            f"| tetra3rs {r['model']}, db {r['fov']:g} deg (G <= {r['mag']:.2f}) | {r['n']} | "
            f"{r['rms']:.4f} | {r['f']:.4f} |"
        )
    for r in curve:
        tag = " (default)" if r["snr"] == 10.0 else ""
        lines.append(
            f"| calibrate sky, SNR >= {r['snr']:g}{tag} | {r['n']} | {r['rms']:.4f} | "
            f"{r['f']:.4f} +- {r['sf']:.4f} |"
        )
    lines.append(
        f"| calibrate sky, SNR >= 10, Gaussian-fit centroids | {gauss['n']} | "
        f"{gauss['rms']:.4f} | {gauss['f']:.4f} +- {gauss['sf']:.4f} |"
    )
    ref = min((r for r in t3 if r["model"] == "radial"), key=lambda r: abs(r["n"] - default["n"]))
    ref_poly = next(r for r in t3 if r["fov"] == ref["fov"] and r["model"] == "polynomial")
    lines += [
        "",
        f"- default: **{default['n']} stars at {default['rms']:.4f} px** (target: >= 449 "
        f"stars below 0.120 px): {'PASS' if default['n'] >= 449 and default['rms'] < 0.12 else 'FAIL'}"
        f"; tetra3rs at the nearest star count: {ref['n']} stars at {ref['rms']:.4f} px "
        f"(radial), {ref_poly['n']} at {ref_poly['rms']:.4f} px (polynomial); the issue's "
        "449 stars at 0.120 px.",
        f"- f = {default['f']:.4f} +- {default['sf']:.4f} mm; tetra3rs {ref['f']:.4f} mm "
        f"(radial) and "
        f"{ref_poly['f']:.4f} mm "
        f"(polynomial): differences "
        f"{abs(default['f'] - ref['f']):.4f} mm (target <= 0.05 mm).",
        "- At equal star counts calibrate sky's residual is below tetra3rs's all along the "
        "curve; the residual grows with the star count because fainter stars are noisier, "
        "while the parameters' 1-sigma is the same from SNR 5 to 15 (sigma(f) column).",
        f"- Default run: per-axis {default['rms_x']:.4f} / {default['rms_y']:.4f} px; pixel "
        f"phase {default['cal'].bundle.pixel_phase_px[0]:+.3f}, "
        f"{default['cal'].bundle.pixel_phase_px[1]:+.3f} px; variance components s = "
        f"{default['cal'].bundle.sigma_scale:.2f}, sigma_model = "
        f"{default['cal'].bundle.model_sigma_px:.3f} px.",
    ]
    if args.figures:
        lines += ["", "Figures: " + ", ".join(f"`{Path(w).name}`" for w in figures(frames0))]
    text = "\n".join(lines) + "\n"
    (HERE / "results" / "calibrate_sky.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
