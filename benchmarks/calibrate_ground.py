"""Benchmark of the ground-calibration procedures (seed paper sections 2-3).

Run:  .venv/bin/python benchmarks/calibrate_ground.py [--quick]

Monte Carlo with fixed seeds over the point-level sensor (and a small
image-level run).  Prints tables (medians / RMS over trials, ratios to a
baseline measured in the same run) and writes them with PNG plots to
``benchmarks/results/calibrate_ground.md`` and ``calibrate_ground_*.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

from startrack.calibrate.ground.campaign import (
    expected_centre_sigma_px,
    focal_length_campaign,
    principal_point_campaign,
)
from startrack.calibrate.ground.coefficient import fit_coefficients
from startrack.calibrate.ground.distortion import fit_distortion
from startrack.calibrate.ground.equipment import (
    ImageMeasure,
    LabSetup,
    Mounting,
    PointMeasure,
    seed_truth_camera,
)
from startrack.calibrate.ground.field import FieldSite, field_calibration, observe_field
from startrack.calibrate.ground.principal_point import principal_point_circle
from startrack.calibrate.ground.report import plot_residual_profile, plot_series
from startrack.calibrate.ground.sequence import GroundConfig, run_all
from startrack.calibrate.ground.sky import observe_night_sky
from startrack.calibrate.ground.tilt import tilt_from_star_pair
from startrack.camera import Camera
from startrack.catalog import Catalog

RESULTS = Path(__file__).resolve().parent / "results"


def table(
    headers: list[str], rows: list[list], title: str, out: list[str], *, digits: int = 4
) -> None:
    def fmt(v):
        if isinstance(v, float):
            return "nan" if not math.isfinite(v) else f"{v:.{digits}g}"
        return str(v)

    print(f"\n## {title}")
    widths = [max(len(h), *(len(fmt(r[i])) for r in rows)) for i, h in enumerate(headers)]
    print("  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True)))
    for r in rows:
        print("  ".join(fmt(v).rjust(w) for v, w in zip(r, widths, strict=True)))
    out += [f"### {title}", "", "| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    out.append("")


def bench_principal_point(cfg, quick, md):
    trials = 10 if quick else 40
    rows_mc = principal_point_campaign(
        cfg,
        n_positions=(8, 12, 36, 72),
        n_frames=(1, 10) if quick else (1, 3, 10, 30),
        trials=trials,
    )
    base = next(
        r
        for r in rows_mc
        if r["method"] == "circle" and r["positions"] == 36 and r["frames"] == 10
    )
    rows = [
        [
            r["method"],
            r["positions"],
            r["frames"],
            int(r["images"]),
            r["rms_error_px"],
            r["predicted_px"],
            r["rms_error_px"] / base["rms_error_px"],
        ]
        for r in rows_mc
    ]
    table(
        [
            "method",
            "positions",
            "frames",
            "images",
            "rms err px",
            "predicted px",
            "ratio to circle 36x10",
        ],
        rows,
        f"Principal point: radial RMS error over {trials} trials (sigma 0.1 px/frame)",
        md,
    )
    frames = sorted({r["frames"] for r in rows_mc})
    series = {}
    for m in ("circle", "shrinking"):
        for n in sorted({r["positions"] for r in rows_mc if r["method"] == m}):
            sel = [r for r in rows_mc if r["method"] == m and r["positions"] == n]
            series[f"{m} {n} pos"] = [r["rms_error_px"] for r in sel]
    plot_series(
        frames,
        series,
        RESULTS / "calibrate_ground_principal_point.png",
        xlabel="frames per position",
        ylabel="radial RMS error (px)",
        title="principal point accuracy vs campaign size",
    )
    # Image level (few trials): rendered + centroided frames.
    errs, times = [], []
    for s in range(3 if quick else 8):
        rng = np.random.default_rng(100 + s)
        setup = LabSetup(
            measure=ImageMeasure(camera=cfg.truth),
            mounting=Mounting.random(misalignment_arcsec=0.5, rng=rng),
        )
        t0 = time.perf_counter()
        r = principal_point_circle(setup, n_positions=36, n_frames=10 if not quick else 3, rng=rng)
        times.append(time.perf_counter() - t0)
        px, py = cfg.truth.principal_point_px
        errs.append(math.hypot(r.x_px - px, r.y_px - py))
    t0 = time.perf_counter()
    principal_point_circle(cfg.lab(np.random.default_rng(1)), rng=1)
    t_point = time.perf_counter() - t0
    k = 10 if not quick else 3
    table(
        ["sensor", "positions x frames", "rms err px", "median time s", "time ratio"],
        [
            ["point level", "36 x 10", base["rms_error_px"], t_point, 1.0],
            [
                "image level (mag 4)",
                f"36 x {k}",
                float(np.sqrt(np.mean(np.square(errs)))),
                float(np.median(times)),
                float(np.median(times)) / t_point,
            ],
        ],
        "Principal point, point level vs image level (render + centroid)",
        md,
    )


def bench_turntable(cfg, quick, md):
    trials = 10 if quick else 30
    rows = []
    for err in (1.0, 5.0, 20.0):
        c = dataclasses.replace(cfg, angle_error_arcsec=err, wobble_arcsec=err / 2)
        for r in principal_point_campaign(c, n_positions=(36,), n_frames=(10,), trials=trials):
            rows.append([err, r["method"], r["rms_error_px"], r["predicted_px"]])
    table(
        ["turntable error arcsec", "method", "rms err px", "predicted px"],
        rows,
        f"Principal point against turntable accuracy (wobble = half the angle error; "
        f"{trials} trials)",
        md,
    )


def bench_coefficient(quick, md):
    rows, profiles = [], []
    k1 = seed_truth_camera().k1_per_mm2
    for fov in (10.0, 20.0, 40.0):
        cam = Camera.from_fov(
            fov_deg=fov,
            width_px=1024,
            height_px=1024,
            pitch_mm=0.015,
            x0_mm=0.075,
            y0_mm=0.045,
            k1_per_mm2=k1,
        )
        setup = LabSetup(measure=PointMeasure(camera=cam), mounting=Mounting.random(rng=1))
        for surface in ("direction", "tangent"):
            first = None
            for order in (2, 3, 4, 5):
                r = fit_coefficients(
                    setup,
                    order=order,
                    surface=surface,
                    rng=2,
                    observation=None if first is None else first.observation,
                )
                first = first or r
                rows.append(
                    [
                        fov,
                        surface,
                        order,
                        r.central_rms_px,
                        r.edge_rms_px,
                        r.validation_rms_px,
                        r.edge_rms_px / first.edge_rms_px,
                    ]
                )
                if fov == 20.0 and surface == "direction":
                    profiles.append(r)
    table(
        [
            "FOV deg",
            "surface",
            "order",
            "central rms px",
            "edge rms px",
            "model err px",
            "edge ratio to order 2",
        ],
        rows,
        "Coefficient method (eq. 2), 15x15 grid x 10 frames, k1 = 2 px at the seed corner; "
        "central: r <= 0.5, edge: r > 0.75 of the half-diagonal; 2-D residual "
        "(noise floor ~0.048 px)",
        md,
    )
    plot_residual_profile(
        profiles,
        RESULTS / "calibrate_ground_coefficient.png",
        title="eq. (2) residual vs radius, 20 deg FOV",
    )


def bench_sky(cfg, quick, md):
    trials = 4 if quick else 8
    rows_mc = focal_length_campaign(
        cfg, n_pointings=(10, 25, 50, 100), n_frames=(1, 10), trials=trials
    )
    base = rows_mc[-1]["rms_error_mm"]
    table(
        ["pointings", "frames", "rms err mm", "mean err mm", "median sigma mm", "ratio to 100x10"],
        [
            [
                r["pointings"],
                r["frames"],
                r["rms_error_mm"],
                r["mean_error_mm"],
                r["median_sigma_mm"],
                r["rms_error_mm"] / base,
            ]
            for r in rows_mc
        ],
        f"Focal length from night-sky pairs within 100 px of the principal point "
        f"({trials} trials; uncorrected k1 biases f by ~ -0.002 mm)",
        md,
    )
    cat = Catalog.load(mag_limit=cfg.mag_limit)
    truth = cfg.truth.replace(k2_per_mm4=1.5 * cfg.truth.pitch_mm / 10.86**5)
    rows = []
    for refine in (False, True):
        k1e, k2e = [], []
        for s in range(trials):
            obs = observe_night_sky(PointMeasure(camera=truth), cat, n_pointings=100, rng=300 + s)
            start = truth.replace(
                k1_per_mm2=0, k2_per_mm4=0, f_mm=truth.f_mm + (0.002 if refine else 0)
            )
            r = fit_distortion(obs, camera=start, fit_focal_length=refine)
            k1e.append(r.k1_per_mm2 / truth.k1_per_mm2 - 1)
            k2e.append(r.k2_per_mm4 / truth.k2_per_mm4 - 1)
        rows.append(
            [
                "f known" if not refine else "f refined (start +2 um)",
                100 * float(np.sqrt(np.mean(np.square(k1e)))),
                100 * float(np.sqrt(np.mean(np.square(k2e)))),
            ]
        )
    table(
        ["case", "k1 rms err %", "k2 rms err %"],
        rows,
        f"Distortion (eq. 7) from 100 pointings x 10 frames, k1 2 px + k2 1.5 px at the "
        f"corner ({trials} trials)",
        md,
    )


def bench_tilt(quick, md):
    trials = 5 if quick else 20
    rows = []
    for az in (30.0, 200.0):
        truth = seed_truth_camera().replace(
            tilt_rad=math.radians(0.5), tilt_azimuth_rad=math.radians(az)
        )
        mag, dirn = [], []
        for s in range(trials):
            r = tilt_from_star_pair(
                PointMeasure(camera=truth), camera=truth.replace(tilt_rad=0), rng=s
            )
            mag.append(math.degrees(r.tilt_rad) / 0.5 - 1)
            dirn.append((math.degrees(r.tilt_azimuth_rad) - az + 180) % 360 - 180)
        rows.append(
            [
                "ii (star pair)",
                az,
                100 * float(np.sqrt(np.mean(np.square(mag)))),
                float(np.sqrt(np.mean(np.square(dirn)))),
            ]
        )
    table(
        ["method", "true azimuth deg", "magnitude rms err %", "direction rms err deg"],
        rows,
        f"Tilt 0.5 deg, method ii, 36 positions x 10 frames ({trials} trials)",
        md,
    )


def bench_field(cfg, quick, md):
    cat = Catalog.load(mag_limit=6.0)
    truth = cfg.truth
    meas = PointMeasure(camera=truth)
    vac = field_calibration(
        observe_field(meas, cat, site=FieldSite(pressure_hpa=0), rng=7),
        truth=truth,
        model_refraction=False,
    )
    obs = observe_field(meas, cat, rng=7)
    ign = field_calibration(obs, truth=truth, model_refraction=False)
    mod = field_calibration(obs, truth=truth, model_refraction=True)
    table(
        ["case", "model error rms px", "ratio to vacuum", "fit rms px"],
        [
            ["vacuum (no atmosphere)", vac.error_rms_px, 1.0, vac.fit_rms_px],
            [
                "refraction ignored",
                ign.error_rms_px,
                ign.error_rms_px / vac.error_rms_px,
                ign.fit_rms_px,
            ],
            [
                "refraction modelled",
                mod.error_rms_px,
                mod.error_rms_px / vac.error_rms_px,
                mod.fit_rms_px,
            ],
        ],
        "Field observation, Beijing zenith, 30 min at 60 s cadence, order-3 eq. (2); "
        "1013 hPa, 10 C, 50 % RH, 0.6 um",
        md,
    )
    rows = []
    jitters = (0.0, 0.1, 0.5, 2.0) if quick else (0.0, 0.01, 0.1, 0.5, 1.0, 2.0)
    for jit in jitters:
        for off in (0.0, 5.0):
            r = field_calibration(
                observe_field(meas, cat, clock_jitter_s=jit, clock_offset_s=off, rng=8),
                truth=truth,
            )
            rows.append([jit, off, r.error_rms_px, r.fit_rms_px])
    table(
        ["clock jitter s", "clock offset s", "model error rms px", "fit rms px"],
        rows,
        "Field observation accuracy against clock error (refraction modelled; a constant "
        "offset only rotates the frame, which the error metric removes)",
        md,
    )
    plot_series(
        [max(j, 1e-3) for j in jitters],
        {
            "model error": [r[2] for r in rows if r[1] == 0.0],
            "fit rms": [r[3] for r in rows if r[1] == 0.0],
        },
        RESULTS / "calibrate_ground_field_clock.png",
        xlabel="clock jitter (s)",
        ylabel="px",
        title="field observation vs clock jitter",
    )


def bench_all(cfg, md):
    t0 = time.perf_counter()
    steps, cam = run_all(cfg)
    t_all = time.perf_counter() - t0
    truth = cfg.truth
    pp = steps[0].estimate
    rows = [
        ["principal point x px", pp["x_px"], truth.principal_point_px[0]],
        ["principal point y px", pp["y_px"], truth.principal_point_px[1]],
        ["f mm (3.2.2)", steps[1].estimate["f_mm"], truth.f_mm],
        ["f mm (refined)", cam.f_mm, truth.f_mm],
        ["k1 per mm2", cam.k1_per_mm2, truth.k1_per_mm2],
        ["k2 per mm4", cam.k2_per_mm4, truth.k2_per_mm4],
        ["tilt deg", steps[2].estimate["tilt_deg"], 0.0],
        ["run time s", t_all, math.nan],
    ]
    table(
        ["quantity", "estimate", "truth"],
        rows,
        "`calibrate ground all` (default truth: seed camera, k1 = 2 px at the corner)",
        md,
        digits=7,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer trials")
    args = ap.parse_args(argv)
    RESULTS.mkdir(parents=True, exist_ok=True)
    cfg = GroundConfig()
    md = [
        "# Ground calibration benchmark (`benchmarks/calibrate_ground.py`)",
        "",
        f"Mode: {'quick' if args.quick else 'full'}; fixed seeds; point-level sensor with "
        "0.1 px/frame centroid noise unless stated; turntable 1 arcsec + 0.5 arcsec wobble; "
        "mounting misalignment 0.5 arcsec/axis.",
        "",
    ]
    t0 = time.perf_counter()
    bench_all(cfg, md)
    bench_principal_point(cfg, args.quick, md)
    bench_turntable(cfg, args.quick, md)
    bench_coefficient(args.quick, md)
    bench_sky(cfg, args.quick, md)
    bench_tilt(args.quick, md)
    bench_field(cfg, args.quick, md)
    md += [
        f"Expected circle-centre error per axis for 36 x 10: "
        f"{expected_centre_sigma_px(cfg, n_positions=36, n_frames=10):.4f} px.",
        "",
        "Plots: `calibrate_ground_principal_point.png`, `calibrate_ground_coefficient.png`, "
        "`calibrate_ground_field_clock.png`.",
        "",
        f"Total benchmark time {time.perf_counter() - t0:.1f} s.",
    ]
    (RESULTS / "calibrate_ground.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    print(f"\nwrote {RESULTS / 'calibrate_ground.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
