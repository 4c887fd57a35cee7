"""Benchmark of mission scenarios (issue 14): point-level rate, the 24-hour SSO run, image level.

Run:  .venv/bin/python benchmarks/scenario.py [--quick] [--repeat N] [--skip-day]

Fixed seeds; every thread pool pinned to one thread (``OMP_NUM_THREADS``,
``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS``, ``STARTRACK_RENDER_THREADS``)
so one worker is one core (``NUMBA_NUM_THREADS`` too).  The machine is shared: each case reports the
median over repeats of the wall time *and* of the process CPU time (the
rate one free core would give), and ratios are between cases timed
interleaved in the same run.

Cases (the issue's minimal scenario: 550 km SSO, nadir, seed sensor 30 deg
off zenith, Hp <= 5.5, 0.1 px centroid noise):

* point level on one core, tracking on (the scenario's chunks of 500 frames,
  each starting lost-in-space), against the same frames identified
  lost-in-space every frame (``[tracking] enabled = false``), the baseline;
  with the split of one frame's CPU time into the timeline (orbit, Sun/Moon,
  attitude law, exclusion; vectorised over all frames) and the frame loop
  (projection, noise, identification);
* the 24-hour sun-synchronous scenario at 1 Hz (86,400 frames, point level)
  on 2 workers (a local Dask cluster of single-threaded processes), target
  <= 2 minutes;
* image level (render + centroid + identification with tracking, one core)
  against ``startrack run --source sim`` (render + pipeline of random
  attitudes, lost-in-space) on the same camera in the same run.

Writes ``benchmarks/results/scenario.md``.  ``--day-only`` runs the full
86,400-frame day on 2 workers end to end (what ``startrack scenario run
--workers 2`` does: Dask start-up, the truth, the frames, the report's
numbers) and prints its wall time against the 120 s target, without
touching the results file.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("STARTRACK_RENDER_THREADS", "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import tomllib  # noqa: E402

from startrack.scenario import Scenario, run_scenario  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "scenario.md"
MINIMAL = tomllib.loads(
    (Path(__file__).resolve().parents[1] / "examples" / "scenario_minimal.toml").read_text()
)


def scenario(**tables) -> Scenario:
    data = copy.deepcopy(MINIMAL)
    for name, values in tables.items():
        data.setdefault(name, {}).update(values)
    return Scenario.from_dict(data)


def timed(fn):
    """``(result, wall_s, cpu_s)`` of ``fn()`` (CPU: this process only)."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def point_level(n_frames: int, repeat: int) -> tuple[list[list[str]], dict]:
    cases = {
        "tracking (chunks of 500)": scenario(),
        "tracking, no aberration": scenario(environment={"aberration": False}),
        "lost-in-space every frame (baseline)": scenario(tracking={"enabled": False}),
    }
    run_scenario(cases["tracking (chunks of 500)"], n_frames=50, progress=False)  # warm caches
    walls: dict[str, list[float]] = {k: [] for k in cases}
    cpus: dict[str, list[float]] = {k: [] for k in cases}
    summaries: dict[str, dict] = {}
    for _ in range(repeat):
        for name, sc in cases.items():
            res, wall, cpu = timed(
                lambda sc=sc: run_scenario(sc, n_frames=n_frames, progress=False)
            )
            walls[name].append(wall)
            cpus[name].append(cpu)
            summaries[name] = res.summary()
    rows = []
    base_cpu = statistics.median(cpus["lost-in-space every frame (baseline)"])
    for name in cases:
        s = summaries[name]
        w, c = statistics.median(walls[name]), statistics.median(cpus[name])
        ident = s["timing"]["identify_ms"]
        rows.append(
            [
                name,
                f"{n_frames / w:.0f}",
                f"{n_frames / c:.0f}",
                f"{1e3 * s['timing']['timeline_s'] / n_frames:.3f}",
                f"{ident['tracking']['identify_median_ms']:.2f}",
                f"{ident['lost_in_space']['identify_median_ms']:.2f}",
                f"{s['tracking_frames']} / {s['lost_in_space_frames']}",
                f"{base_cpu / c:.2f}x",
            ]
        )
    track = summaries["tracking (chunks of 500)"]
    info = {
        "cpu_fps": n_frames / statistics.median(cpus["tracking (chunks of 500)"]),
        "wall_fps": n_frames / statistics.median(walls["tracking (chunks of 500)"]),
        "wrong": track["wrong_stars"],
        "availability": track["availability"],
    }
    return rows, info


def day_run(n_frames: int, workers: int) -> dict:
    sc = scenario(time={"duration_s": float(n_frames)})
    res, wall, cpu = timed(
        lambda: run_scenario(sc, workers=workers, n_frames=n_frames, progress=False)
    )
    s = res.summary()
    return {
        "frames": s["frames"],
        "wall_s": wall,
        "frames_s": s["timing"]["frames_s"],
        "timeline_s": s["timing"]["timeline_s"],
        "availability": s["availability"],
        "tracking": s["tracking_frames"],
        "lis": s["lost_in_space_frames"],
        "wrong": s["wrong_stars"],
        "excluded": s["unavailable_frames"]["excluded"],
        "driver_cpu_s": cpu,
        # Dask start-up, task shipping, joining and the report's numbers.
        "overhead_s": wall - s["timing"]["frames_s"] - s["timing"]["timeline_s"],
    }


def image_level(n_frames: int, repeat: int) -> list[list[str]]:
    """Frame-loop rates (warm, steady state) of the scenario's image level and ``startrack run``."""
    import contextlib
    import io
    import json

    from startrack.cli.main import main
    from startrack.pipeline.run import RunConfig, run_pipeline

    sc = scenario()
    run_scenario(sc, level="image", n_frames=3, progress=False)  # warm
    img, run, img_cpu, run_cpu = [], [], [], []
    tmp = Path(tempfile.mkdtemp(prefix="bench-scenario-"))
    argv = ["run", "--source", "sim", "--frames", str(n_frames), "--no-progress", "--json"]
    for k in range(repeat):
        res, _, cpu = timed(
            lambda: run_scenario(sc, level="image", n_frames=n_frames, progress=False)
        )
        img.append(res.summary()["timing"]["frames_per_s"])
        img_cpu.append(1e3 * cpu / n_frames)
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            main([*argv, "--out", str(tmp / f"run{k}")])
        run.append(json.loads(buf.getvalue())["summary"]["frames_per_s"])
        # CPU: the run's own call (warm-up frame included; not the CLI's report and plots).
        _, _, cpu = timed(lambda: run_pipeline(RunConfig(n_frames=n_frames), progress=False))
        run_cpu.append(1e3 * cpu / n_frames)
    base, base_cpu = statistics.median(run), statistics.median(run_cpu)
    return [
        [
            name,
            f"{statistics.median(v):.2f}",
            f"{statistics.median(v) / base:.2f}x",
            f"{statistics.median(c):.1f}",
            f"{base_cpu / statistics.median(c):.2f}x",
        ]
        for name, v, c in (
            ("scenario, image level (render, centroid, tracking identification)", img, img_cpu),
            (
                "startrack run --source sim (render, centroid, lost-in-space; baseline)",
                run,
                run_cpu,
            ),
        )
    ]


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames (a smoke run)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--point-frames", type=int, default=3000, help="frames of the point-level case"
    )
    ap.add_argument("--skip-day", action="store_true", help="skip the 24-hour run")
    ap.add_argument(
        "--image-only",
        action="store_true",
        help="only the image-level case, printed; no results file (A/B runs)",
    )
    ap.add_argument(
        "--day-only",
        action="store_true",
        help="only the 24-hour run (86,400 frames, 2 workers), printed; no results file",
    )
    ap.add_argument(
        "--day-frames",
        type=int,
        default=86_400,
        help="frames of the day run (fewer: its first hours, the time scaled to 86,400)",
    )
    args = ap.parse_args()
    n_point = 600 if args.quick else args.point_frames
    n_day = 3600 if args.quick else args.day_frames
    n_image = 5 if args.quick else 20
    load0 = os.getloadavg()[0]
    if args.day_only:
        day = day_run(n_day, workers=2)
        print(
            f"24-hour SSO scenario, {day['frames']} frames, point level, 2 workers: "
            f"{day['wall_s']:.1f} s wall (target <= 120 s for 86,400): frame loop "
            f"{day['frames_s']:.1f} s, truth {day['timeline_s']:.1f} s, start-up and the rest "
            f"{day['overhead_s']:.1f} s; availability {day['availability']:.4f}, "
            f"tracking / LIS {day['tracking']} / {day['lis']}, wrong stars {day['wrong']}; "
            f"load {0.5 * (load0 + os.getloadavg()[0]):.1f}"
        )
        return
    if args.image_only:
        header = ["case", "frames/s (wall)", "ratio", "CPU ms per frame", "ratio (CPU)"]
        print("\n".join(table(header, image_level(n_image, max(1, args.repeat - 1)))))
        return
    rows, info = point_level(n_point, args.repeat)
    print("point level:", info)
    day = None if args.skip_day else day_run(n_day, workers=2)
    print("day:", day)
    img_rows = image_level(n_image, max(1, args.repeat - 1))
    load = 0.5 * (load0 + os.getloadavg()[0])
    lines = [
        "# Scenario benchmark (`benchmarks/scenario.py`)",
        "",
        f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"numpy {np.__version__}; thread pools pinned to one thread; {args.repeat} interleaved "
        f"repeats, medians; load average {load:.1f} during the run (the machine is shared: "
        "CPU-time rates are what one free core gives, wall rates what this run got).",
        "",
        f"## Point level, one core: {n_point} frames of the issue's minimal scenario",
        "",
        "Target: >= 2,000 frames/s (orbit, attitude, environment, projection, tracking "
        "identification).",
        "",
        *table(
            [
                "case",
                "frames/s (wall)",
                "frames/s (CPU)",
                "timeline ms/frame",
                "identify median ms (tracking)",
                "identify median ms (lost-in-space)",
                "frames tracking / LIS",
                "speed-up vs baseline (CPU)",
            ],
            rows,
        ),
        "",
        f"Availability {info['availability']:.4f}, wrong stars {info['wrong']}.",
        "",
    ]
    if day is not None:
        lines += [
            f"## 24-hour sun-synchronous scenario, 1 Hz ({day['frames']} frames, point level), "
            "2 workers",
            "",
            "Target: <= 120 s for 86,400 frames."
            + (
                ""
                if day["frames"] == 86_400
                else f" Run on the first {day['frames']} frames; scaled to 86,400 (the chunks "
                f"are independent, so the time is linear in frames): "
                f"{day['wall_s'] * 86_400 / day['frames']:.0f} s wall; from the one-core "
                f"CPU rate above, {86_400 / info['cpu_fps'] / 2:.0f} s on two free cores."
            ),
            "",
            *table(
                [
                    "wall s",
                    "frame loop s",
                    "timeline s",
                    "start-up and the rest s",
                    "frames/s (wall)",
                    "availability",
                    "tracking / LIS frames",
                    "excluded frames",
                    "wrong stars",
                ],
                [
                    [
                        f"{day['wall_s']:.1f}",
                        f"{day['frames_s']:.1f}",
                        f"{day['timeline_s']:.1f}",
                        f"{day['overhead_s']:.1f}",
                        f"{day['frames'] / day['wall_s']:.0f}",
                        f"{day['availability']:.4f}",
                        f"{day['tracking']} / {day['lis']}",
                        f"{day['excluded']}",
                        f"{day['wrong']}",
                    ]
                ],
            ),
            "",
        ]
    lines += [
        f"## Image level, one core: {n_image} frames",
        "",
        *table(
            [
                "case",
                "frames/s (wall, frame loop)",
                "ratio to baseline",
                "CPU ms per frame (the whole call: truth or warm-up frame included)",
                "rate ratio to baseline (CPU)",
            ],
            img_rows,
        ),
        "",
    ]
    RESULTS.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
