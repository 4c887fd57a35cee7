"""``startrack scenario run|sweep``: mission scenarios and their performance reports."""

from __future__ import annotations

import argparse

from startrack.cli._common import (
    Commands,
    add_cluster_arguments,
    add_output_flags,
    args_for,
    positive_int,
    print_json,
    progress_option,
)

__all__ = ["register"]


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE.toml", help="scenario file (docs/scenario.md)")
    p.add_argument("--out", required=True, metavar="DIR", help="report directory")
    p.add_argument(
        "--level",
        choices=("point", "image"),
        help="point: truth centroids + noise (fast); image: rendered frames through the "
        "pipeline (default: the file's level, else point)",
    )
    p.add_argument(
        "--frames", type=positive_int, metavar="N", help="only the first N frames (a quick look)"
    )
    add_cluster_arguments(p)
    add_output_flags(p, json_help="print the report as JSON", progress=True)


def register(sub: Commands) -> None:
    ssub = sub.add_actions(
        "scenario",
        help="mission scenarios: orbit, attitude law, sensor mount -> performance report",
        description=(
            "Simulate a star tracker along a mission scenario (orbit, attitude law, mount, "
            "frame rate; docs/scenario.md) and report its accuracy (ECSS-E-ST-60-20C bias, "
            "low-frequency error and noise per axis) and availability."
        ),
    )
    run = ssub.add_command(
        "run",
        _run,
        help="run a scenario and write report.md, report.json, attitude.ecsv and plots",
    )
    _common(run)
    from startrack.cli.calibrate import estimator_name

    run.add_argument(
        "--calibrate",
        type=estimator_name,
        metavar="METHOD",
        help="on-orbit calibration after the frames, scored against the drifting truth: "
        "ekf, batch, paper-ekf or lse",
    )
    sw = ssub.add_command(
        "sweep",
        _sweep,
        help="run a scenario per value of one or more keys; plot availability and NEA",
    )
    _common(sw)
    sw.add_argument(
        "--vary",
        action="append",
        required=True,
        metavar="TABLE.KEY=V1,V2,...",
        help="a scalar key of the scenario file and its values, e.g. "
        "attitude.rate_deg_per_s=0,0.5,1,2 or sensor.centroid_noise_px=0.05:0.2:4",
    )


def _run_options(args: argparse.Namespace) -> dict:
    """The keywords of run_scenario and run_sweep that the flags of :func:`_common` set."""
    return {
        **args_for(args, ("level", "workers", "scheduler")),
        "n_frames": args.frames,
        "progress": progress_option(args),
    }


def _run(args: argparse.Namespace) -> int:
    """Run a scenario and write its performance report to --out."""
    from startrack.fileio import check_writable_dir
    from startrack.scenario import load_scenario, run_scenario, write_report

    scenario = load_scenario(args.file)
    out = check_writable_dir(args.out)
    result = run_scenario(scenario, calibrate=args.calibrate, **_run_options(args))
    report = write_report(result, out)
    if args.json:
        print_json(report.data)
    else:
        print(report.text_summary)
    return 0


def _sweep(args: argparse.Namespace) -> int:
    """Run the scenario once per value of --vary TABLE.KEY=V1,V2,... (or LO:HI:N); several --vary
    make a grid. Each run gets its own report in --out.
    """
    from startrack.scenario import load_scenario, parse_vary, run_sweep

    scenario = load_scenario(args.file)
    vary = parse_vary(args.vary)
    data = run_sweep(scenario, vary, args.out, **_run_options(args))
    if args.json:
        print_json(data)
    else:
        for p in data["points"]:
            values = ", ".join(f"{k}={v}" for k, v in p["values"].items())
            nea = p["cross_boresight_arcsec"]["noise"]
            print(
                f"{values}: availability {p['availability']:.4f}, cross-boresight NEA "
                f"{'n/a' if nea is None else format(nea, '.3g')} arcsec ({p['report']})"
            )
        print(f"sweep: {args.out}/sweep.md")
    return 0
