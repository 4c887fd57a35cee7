"""Benchmark of on-orbit calibration (issue 6): speed, accuracy vs the seed paper and the CRB.

Run:  .venv/bin/python benchmarks/calibrate_onorbit.py [--quick] [--runs N]

Prints tables and writes benchmarks/results/calibrate_onorbit.md.  Fixed seeds.
Speed: medians of repeated runs on 5000 point-level frames (about 14 stars a
frame, all pairs), with ratios to the seed paper's EKF measured in the same run.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from startrack.calibrate.onorbit import (
    FrameStack,
    ParameterSpace,
    batch,
    ekf,
    linearize,
    lse,
    paper_ekf,
    reproduce_paper,
    simulate_matches,
)
from startrack.calibrate.onorbit.reproduce import format_markdown
from startrack.calibrate.onorbit.studies import (
    study_distortion,
    study_drift,
    study_misidentification,
)
from startrack.camera import Camera

RESULTS = Path(__file__).resolve().parent / "results" / "calibrate_onorbit.md"


def _median_time(fn, repeat: int) -> tuple[float, float]:
    """Median wall and CPU seconds (CPU is robust to a loaded machine)."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def speed(repeat: int) -> list[tuple[str, tuple[float, float]]]:
    init, truth = Camera.seed_initial_guess(), Camera.seed_default()
    m = simulate_matches(5000, rng=0).matches
    stack = FrameStack.build(m, truth)
    space = ParameterSpace(truth)
    rows = [
        ("simulate 5000 frames", _median_time(lambda: simulate_matches(5000, rng=0), repeat)),
        (
            "linearise 5000 frames (correlated)",
            _median_time(lambda: linearize(stack.groups, space.vector(), space), repeat),
        ),
        ("paper-ekf (eq. 8, diagonal R)", _median_time(lambda: paper_ekf(m, init), repeat)),
        ("ekf (correlated, gated)", _median_time(lambda: ekf(m, init), repeat)),
        ("lse (5000 per-frame fits)", _median_time(lambda: lse(m, init), repeat)),
        ("batch (least_squares, Huber, gated)", _median_time(lambda: batch(m, init), repeat)),
    ]
    return rows


def image_section(path: Path) -> list[str]:
    """Calibrate saved image-level matches with every estimator."""
    from startrack.calibrate.onorbit import Matches, crb, noise_scale

    truth, init = Camera.seed_default(), Camera.seed_initial_guess()
    m = Matches.read(path)
    scale = noise_scale(m, init)
    bound = np.sqrt(np.diag(crb(m.with_sigma_scale(scale), truth)))
    out = [
        "",
        f"## Image level: {m.n_frames} rendered frames ({len(m) / m.n_frames:.1f} identified "
        f"stars/frame, median centroid sigma_px {np.median(m.sigma_px):.3f}, data say "
        f"x{scale:.2f} of that)",
        "",
        "| estimator | x0 err (px) | y0 err (px) | f err (mm) | target |",
        "|---|---|---|---|---|",
        f"| CRB (rescaled sigma) | {bound[0] / truth.pitch_mm:.3g} | "
        f"{bound[1] / truth.pitch_mm:.3g} | {bound[2]:.3g} | |",
    ]
    for name, fn in (("lse", lse), ("paper-ekf", paper_ekf), ("ekf", ekf), ("batch", batch)):
        e = fn(m, init).errors(truth)
        out.append(
            f"| {name} | {e['x0_err_px']:.3g} | {e['y0_err_px']:.3g} | {e['f_err_mm']:.3g} "
            "| pp < 0.5 px, f < 0.005 mm |"
        )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs (about 2 min)")
    ap.add_argument(
        "--runs", type=int, default=None, help="Monte Carlo runs (default 50; 5 quick)"
    )
    ap.add_argument(
        "--study-runs", type=int, default=None, help="runs of the studies (10; 3 quick)"
    )
    ap.add_argument(
        "--reproduce-json",
        metavar="PATH",
        help="reuse a saved `startrack calibrate reproduce-paper --out DIR` reproduce.json",
    )
    ap.add_argument(
        "--image-matches",
        metavar="PATH",
        help="image-level matches ECSV (render -> centroid -> identify, e.g. from "
        "startrack.calibrate.onorbit.image_level.simulate_image_matches) to calibrate",
    )
    args = ap.parse_args()
    runs = args.runs or (5 if args.quick else 50)
    study_runs = args.study_runs or (3 if args.quick else 10)
    repeat = 1 if args.quick else 3

    rows = speed(repeat)
    base = dict(rows)["paper-ekf (eq. 8, diagonal R)"][1]
    lines = ["## Speed (5000 frames, ~14 stars/frame, all pairs)", ""]
    lines += [
        "| step | median wall s | median CPU s | CPU / paper-ekf | target |",
        "|---|---|---|---|---|",
    ]
    targets = {
        "ekf (correlated, gated)": "<= 2 s",
        "batch (least_squares, Huber, gated)": "<= 5 s",
    }
    for name, (wall, cpu) in rows:
        lines.append(
            f"| {name} | {wall:.3f} | {cpu:.3f} | {cpu / base:.2f} | {targets.get(name, '')} |"
        )
    print("\n".join(lines), flush=True)
    speed_end = len(lines)

    mis = study_misidentification(frames=5000, runs=study_runs, seed=1)
    lines += [
        "",
        f"## 1 % misidentified matches ({study_runs} runs x 5000 frames, MC RMS)",
        "",
        "| estimator | x0 (px) | y0 (px) | f (mm) |",
        "|---|---|---|---|",
    ]
    for key in (
        "ekf_clean",
        "ekf_gated",
        "ekf_ungated",
        "paper_ekf",
        "batch_clean",
        "batch_gated",
    ):
        d = mis[key]
        lines.append(f"| {key} | {d['x0_px']:.4g} | {d['y0_px']:.4g} | {d['f_mm']:.3g} |")
    lines.append(
        f"\nGated EKF rejected {100 * mis['gated_stars_caught_fraction']:.1f} % of the "
        f"{mis['injected']} injected misidentifications."
    )
    print("\n".join(lines[-10:]), flush=True)

    dis = study_distortion(frames=5000, runs=study_runs, seed=2)
    lines += [
        "",
        f"## Radial distortion, k1 = {dis['k1_true_per_mm2']:.4g} mm^-2 (1 px at the corner), "
        f"{study_runs} runs x 5000 frames",
        "",
        "| | x0 (mm) | y0 (mm) | f (mm) | k1 (mm^-2) | k2 (mm^-4) |",
        "|---|---|---|---|---|---|",
        "| CRB | " + " | ".join(f"{v:.3g}" for v in dis["crb"]) + " |",
        "| ekf RMS / CRB | " + " | ".join(f"{v:.2f}" for v in dis["ekf_rms_over_crb"]) + " |",
        "| batch RMS / CRB | " + " | ".join(f"{v:.2f}" for v in dis["batch_rms_over_crb"]) + " |",
        "",
        f"Without k1, k2 in the model: f bias {dis['no_distortion_bias_f_mm']:.4f} mm, "
        f"x0 bias {dis['no_distortion_bias_x0_px']:.3f} px.",
    ]
    print("\n".join(lines[-9:]), flush=True)

    dr = study_drift(frames=2000, drift_mm=0.01, seed=3)
    lines += [
        "",
        "## Focal-length drift of 0.01 mm over 2000 frames",
        "",
        f"EKF with process noise q_f = {dr['process_noise_f_mm']:g} mm/frame: "
        f"{100 * dr['within_3sigma_fraction']:.1f} % of frames (after 200) within 3 sigma, "
        f"median sigma {dr['median_sigma_mm']:.2g} mm, max |error| {dr['max_abs_err_mm']:.2g} mm. "
        f"Without process noise: {100 * dr['no_q_within_3sigma_fraction']:.1f} % within 3 sigma, "
        f"final error {dr['no_q_final_err_mm']:.4f} mm.",
    ]
    print(lines[-1], flush=True)
    if args.reproduce_json:
        import json

        rep = json.loads(Path(args.reproduce_json).read_text(encoding="utf-8"))
    else:
        rep = reproduce_paper(frames=5000, runs=runs, seed=0, progress=False)
    speed_lines, study_lines = lines[:speed_end], lines[speed_end:]
    lines = [*speed_lines, "", "## Paper reproduction (point level)", "", format_markdown(rep)]
    if args.reproduce_json:
        lines.append(
            "(Loaded from a saved `startrack calibrate reproduce-paper --runs 50` run; its "
            "per-run wall times were taken under that run's machine load; the speed table "
            "above is the reference.)"
        )
    lines += study_lines
    print(format_markdown(rep), flush=True)

    if args.image_matches:
        lines += image_section(Path(args.image_matches))
        print("\n".join(lines[-10:]), flush=True)

    header = [
        "# On-orbit calibration benchmark (`benchmarks/calibrate_onorbit.py`"
        + (" --quick" if args.quick else "")
        + ")",
        "",
        f"Machine load affects the timings; CPU count {__import__('os').cpu_count()}.",
        "",
    ]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    tmp = RESULTS.with_suffix(".md.tmp")
    tmp.write_text("\n".join(header + lines) + "\n", encoding="utf-8")
    tmp.replace(RESULTS)
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
