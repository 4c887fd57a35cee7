"""``startrack run`` (end-to-end pipeline) and ``startrack dataset`` (labelled datasets)."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from startrack.cli._common import (
    Commands,
    add_centroid_method,
    add_cluster_arguments,
    add_epoch_argument,
    add_observer_arguments,
    add_output_flags,
    non_negative_int,
    observer_from_args,
    positive_float,
    positive_int,
    print_json,
    progress_option,
)

__all__ = ["register"]

_SEE_OUT = "its workers must see --out at the same path"


def register(sub: Commands) -> None:
    # ------------------------------------------------------------------ run
    run = sub.add_command(
        "run",
        _run,
        help="end-to-end run: source -> centroid -> identify -> (calibrate) -> report",
    )
    run.add_argument(
        "--source",
        default="sim",
        metavar="SPEC",
        help="sim[?key=value&...] (options in docs/hardware.md: profile, ra_deg, rate_deg_per_s, "
        "render settings...) | dir:PATH | serial:DEVICE[?baud=B] | scenario:FILE.toml "
        "(docs/scenario.md) (default sim: random attitudes)",
    )
    run.add_argument("--frames", type=positive_int, required=True, metavar="N")
    run.add_argument(
        "--camera",
        metavar="F.toml",
        help="camera used to identify (and the calibration's start); 'seed-initial' for the "
        "seed's uncalibrated guess (default: the simulated camera, or each frame's own)",
    )
    run.add_argument(
        "--true-camera",
        metavar="F.toml",
        help="camera the 'sim' source renders with (default: the seed sensor)",
    )
    from startrack.cli.calibrate import estimator_name

    run.add_argument(
        "--calibrate",
        type=estimator_name,
        metavar="METHOD",
        help="on-orbit calibration after identification: ekf, batch, paper-ekf or lse "
        "(startrack.calibrate.onorbit.ESTIMATORS)",
    )
    run.add_argument("--seed", type=non_negative_int, default=0, help="seed of simulated frames")
    add_centroid_method(run, "--centroid-method", help=None)
    run.add_argument(
        "--tracking",
        choices=("auto", "on", "off"),
        default="auto",
        help="track each frame from the previous attitude (first frame of each chunk "
        "lost-in-space); auto: on for scenario: sources and sim slews or fixed attitudes",
    )
    run.add_argument(
        "--chunk-frames",
        type=positive_int,
        metavar="N",
        help="frames per tracking chunk, each starting lost-in-space (default: the "
        "scenario's, else 100); fixed chunks make the result independent of --workers",
    )
    run.add_argument("--out", required=True, metavar="DIR", help="report directory")
    add_cluster_arguments(run, scheduler_note=_SEE_OUT)
    add_output_flags(run, json_help="print the report summary as JSON", progress=True)

    # ------------------------------------------------------------------ dataset
    ds = sub.add_command(
        "dataset",
        _dataset,
        help="labelled image datasets (deterministic, resumable, Dask-distributed)",
    )
    ds.add_argument("--frames", type=positive_int, metavar="N")
    ds.add_argument("--out", metavar="DIR")
    ds.add_argument("--format", default="fits", choices=("fits", "png", "tiff", "exr"))
    add_cluster_arguments(ds, scheduler_note=_SEE_OUT)
    ds.add_argument(
        "--attitudes",
        default="random",
        metavar="random|FILE",
        help="uniform random attitudes, or a CSV/ECSV/JSON file of ra_deg, dec_deg, roll_deg",
    )
    ds.add_argument(
        "--vary",
        action="extend",
        nargs="+",
        default=[],
        metavar="NAME=LO:HI",
        help="draw a camera field (f_mm, x0_mm, k1_per_mm2...) or render setting "
        "(exposure_s, psf_sigma_px, read_noise_e...) uniformly per frame",
    )
    ds.add_argument(
        "--set",
        action="extend",
        nargs="+",
        default=[],
        metavar="NAME=VALUE",
        help="fix an option of the simulated frames for every frame: a render setting "
        "(exposure_s=0.2, noiseless=true) or the attitude profile (profile=slew, "
        "rate_deg_per_s=0,0,0.5, ra_deg=10, interval_s=0.5); see docs/hardware.md",
    )
    ds.add_argument("--camera", metavar="F.toml", help="camera (default: the seed sensor)")
    ds.add_argument("--seed", type=non_negative_int, default=0, help="master seed (default 0)")
    add_output_flags(ds, progress=True)
    dsub = ds.add_subparsers(dest="dataset_command", metavar="ACTION")
    ver = dsub.add_command(
        "verify", _verify, help="check every file of a dataset against its manifest"
    )
    ver.add_argument("dir", metavar="DIR")
    add_output_flags(ver)

    # ------------------------------------------------------------------ matches
    mt = sub.add_command(
        "matches",
        _matches,
        help="identification JSON files -> the calibration matches table (ECSV)",
    )
    mt.add_argument("ids", nargs="+", metavar="ID.json", help="identification files, frame order")
    mt.add_argument(
        "--stars",
        nargs="+",
        metavar="STARS.ecsv",
        help="the stars file of each identification (same order) for sigma_px",
    )
    mt.add_argument(
        "--sigma-px", type=positive_float, default=0.1, help="sigma_px without stars files (0.1)"
    )
    add_epoch_argument(mt, default="the frames' time, else J2026.0")
    mt.add_argument(
        "--sidecars",
        nargs="+",
        metavar="FRAME",
        help=(
            "the frame of each identification (its .json sidecar or the image beside it, "
            "same order), for its time and observer"
        ),
    )
    add_observer_arguments(
        mt, what="one time (and observer) for every frame, overriding what the files record"
    )
    mt.add_argument("--out", required=True, metavar="matches.ecsv")
    add_output_flags(mt)


# ---------------------------------------------------------------------- handlers
def _run(args: argparse.Namespace) -> int:
    """Process frames from a source through centroid and identify (and optionally on-orbit
    calibration) and write report.md, report.json and PNG plots to --out.
    """
    from startrack.cli._common import load_camera, require_pinhole
    from startrack.pipeline.report import write_report
    from startrack.pipeline.run import RunConfig, run_pipeline

    camera = None if args.camera is None else load_camera(args.camera)
    true_camera = load_camera(args.true_camera)
    if args.calibrate:
        # On-orbit calibration estimates the pinhole's f, x0, y0 from its start
        # (--camera, else the simulated camera) and reports errors against the truth.
        start = camera if camera is not None else true_camera
        spec = args.camera if camera is not None else args.true_camera
        require_pinhole(start, what="run --calibrate (it estimates f_mm, x0_mm, y0_mm)", spec=spec)
        require_pinhole(
            true_camera,
            what="run --calibrate (errors against the --true-camera's f_mm, x0_mm, y0_mm)",
            spec=args.true_camera,
        )
    config = RunConfig(
        source=args.source,
        n_frames=args.frames,
        camera=camera,
        sim_camera=true_camera,
        calibrate=args.calibrate,
        seed=args.seed,
        centroid={"method": args.centroid_method},
        tracking=args.tracking,
        chunk_frames=args.chunk_frames,
    )
    from startrack.fileio import check_writable_dir

    out = check_writable_dir(args.out)
    result = run_pipeline(
        config,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=progress_option(args),
    )
    report = write_report(result, out)
    summary = result.summary()
    if args.json:
        print_json({"summary": summary, "files": [str(p) for p in report.files]})
        return 0
    print(report.text_summary)
    return 0


def _parse_set(items: list[str]) -> dict:
    """``NAME=VALUE`` strings -> options (values are converted by the configuration)."""
    from startrack.errors import ConfigError

    out: dict = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"--set expects NAME=VALUE, got {item!r}")
        out[name.strip()] = value.strip()
    return out


def _dataset(args: argparse.Namespace) -> int:
    """Render N frames with JSON truth sidecars and a dataset.json manifest ('startrack dataset
    --frames N --out DIR'), or check one ('startrack dataset verify DIR').
    """
    from startrack.camera import Camera
    from startrack.cli._common import load_camera, require_pinhole
    from startrack.errors import ConfigError
    from startrack.pipeline.dataset import (
        DatasetConfig,
        generate_dataset,
        load_attitudes,
        parse_vary,
    )

    if args.frames is None or args.out is None:
        raise ConfigError(
            "dataset needs --frames N and --out DIR (or 'startrack dataset verify DIR')"
        )
    render = _parse_set(args.set)
    table = None
    if args.attitudes != "random":
        table = load_attitudes(args.attitudes)
    camera = load_camera(args.camera)
    vary = parse_vary(args.vary)
    pinhole_fields = {f.name for f in dataclasses.fields(Camera)}
    for name, _, _ in vary:
        if name in pinhole_fields:
            require_pinhole(
                camera,
                what=f"dataset --vary {name} (a pinhole-radial parameter)",
                spec=args.camera,
            )
    config = DatasetConfig(
        n_frames=args.frames,
        seed=args.seed,
        format=args.format,
        camera=camera,
        attitudes=args.attitudes,
        attitude_table=table,
        vary=vary,
        render=render,
    )
    result = generate_dataset(
        config,
        args.out,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=progress_option(args),
    )
    info = {
        "out": str(result.out_dir),
        "frames": result.n_frames,
        "rendered": result.n_rendered,
        "skipped": result.n_skipped,
        "seconds": result.seconds,
        "frames_per_s": result.frames_per_s,
        "workers": result.workers,
    }
    if args.json:
        print_json(info)
    else:
        print(
            f"dataset {result.out_dir}: {result.n_frames} frames "
            f"({result.n_rendered} rendered, {result.n_skipped} already complete) in "
            f"{result.seconds:.2f} s, {result.frames_per_s:.1f} frames/s with "
            f"{result.workers} worker(s); manifest {result.out_dir / 'dataset.json'}"
        )
    return 0


def _verify(args: argparse.Namespace) -> int:
    from startrack.pipeline.dataset import verify_dataset

    result = verify_dataset(args.dir)
    if args.json:
        print_json(
            {
                "ok": result.ok,
                "n_files": result.n_files,
                "bad": [{"file": n, "reason": r} for n, r in result.bad],
            }
        )
    elif result.ok:
        print(f"OK: all {result.n_files} files of {args.dir} match its manifest")
    if not result.ok:
        name, reason = result.bad[0]
        more = f" (and {len(result.bad) - 1} more)" if len(result.bad) > 1 else ""
        print(f"startrack: error: {args.dir}: {name}: {reason}{more}", file=sys.stderr)
        return 1
    return 0


def _matches(args: argparse.Namespace) -> int:
    """Join per-frame identifications (startrack identify --out id.json) into the matches table
    that 'startrack calibrate onorbit' reads: frame, hip, x_px, y_px, sigma_px, ux_icrs,
    uy_icrs, uz_icrs. ICRS vectors come from the catalog by HIP (at the identification epoch,
    J2026.0, or the frames' time), sigma_px from the stars files. When the frame times are known
    (--sidecars, the identification files, or --time), it adds ux_app, uy_app, uz_app: the
    apparent directions (aberration), which on-orbit calibration then fits.
    """
    from startrack.pipeline.stage_calls import matches_from_files

    m = matches_from_files(
        args.ids,
        stars=args.stars,
        default_sigma_px=args.sigma_px,
        epoch_jyear=args.epoch_jyear,
        sidecars=args.sidecars,
        observer=observer_from_args(args),
        out_path=args.out,
    )
    info = {
        "out": args.out,
        "n_matches": len(m),
        "n_frames": m.n_frames,
        "apparent": m.has_apparent,
    }
    if args.json:
        print_json(info)
    else:
        directions = (
            "catalog and apparent directions"
            if m.has_apparent
            else "catalog directions only (no frame time: aberration not corrected)"
        )
        print(f"wrote {len(m)} matched stars of {m.n_frames} frames to {args.out}: {directions}")
    return 0
