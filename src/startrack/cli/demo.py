"""``startrack demo``: render, identify with an uncalibrated camera, calibrate, report."""

from __future__ import annotations

import argparse

from startrack.cli._common import (
    Commands,
    add_output_flags,
    non_negative_int,
    positive_int,
    print_json,
    progress_option,
)

__all__ = ["register"]


def register(sub: Commands) -> None:
    p = sub.add_command(
        "demo",
        _demo,
        help="the seed paper's on-orbit calibration end to end (what 'make demo' runs)",
    )
    p.add_argument("--frames", type=positive_int, default=300, help="frames (default 300)")
    p.add_argument("--seed", type=non_negative_int, default=2026, help="seed (default 2026)")
    p.add_argument(
        "--workers", type=positive_int, default=None, help="worker processes (default 2)"
    )
    p.add_argument("--out", default="demo-output", metavar="DIR", help="default demo-output/")
    add_output_flags(p, json_help="machine-readable summary", progress=True)


def _demo(args: argparse.Namespace) -> int:
    """Render frames of the seed sensor with the true camera, identify them with the seed's initial
    (uncalibrated) camera, calibrate f, x0, y0 on orbit (EKF and batch), and write a report with
    plots. Takes about 1-3 minutes on 2 cores.
    """
    from startrack.pipeline.demo import DemoConfig, format_demo, run_demo

    config = DemoConfig(
        frames=args.frames, seed=args.seed, workers=args.workers or 0, out_dir=args.out
    )
    if not args.json:
        print(
            f"startrack demo: rendering {config.frames} frames on "
            f"{config.resolved_workers()} worker(s)...",
            flush=True,
        )
    result = run_demo(config, progress=progress_option(args))
    if args.json:
        print_json(
            {
                "summary": result.run.summary(),
                "paper_comparison": result.table,
                "steps_s": result.steps_s,
                "seconds": result.seconds,
                "files": [str(f) for f in result.report.files],
            }
        )
        return 0
    print(format_demo(result))
    return 0
