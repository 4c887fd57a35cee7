"""``startrack calibrate``: on-orbit calibration from identified star pairs.

Subcommands: ``onorbit MATCHES`` (calibrate a camera from a matches file) and
``reproduce-paper`` (the seed paper's simulation, Monte Carlo, CRB); the
ground-calibration module adds ``ground`` through :func:`register_ground` and
the night-sky calibration of real frames ``sky`` through :func:`register_sky`.
"""

from __future__ import annotations

import argparse
import math

from startrack.cli._common import (
    Commands,
    add_output_flags,
    load_camera,
    non_negative_float,
    non_negative_int,
    positive_int,
    print_json,
    require_pinhole,
)
from startrack.cli.calibrate_ground import register_ground
from startrack.cli.calibrate_sky import register_sky

__all__ = ["estimator_name", "register"]


def estimator_name(text: str) -> str:
    """argparse type: a name of :data:`startrack.calibrate.onorbit.ESTIMATORS`.

    Checked when the command is parsed, not when the parser is built (the
    registry imports scipy, which ``startrack --help`` should not wait for).
    """
    from startrack.calibrate.onorbit.estimators import ESTIMATORS

    if text not in ESTIMATORS:
        raise argparse.ArgumentTypeError(
            f"unknown method {text!r}; allowed: "
            + "; ".join(f"{e.name} ({e.description})" for e in ESTIMATORS.values())
        )
    return text


def register(sub: Commands) -> None:
    csub = sub.add_actions("calibrate", help="calibrate the camera (on orbit, ground)")

    on = csub.add_command(
        "onorbit",
        _onorbit,
        help="estimate principal point and focal length from identified stars",
    )
    on.add_argument("matches", metavar="MATCHES", help="matches file (.ecsv or .csv)")
    on.add_argument(
        "--initial",
        metavar="F.toml",
        default="seed-initial",
        help="initial camera TOML (default: the seed paper's initial guess, 'seed-initial')",
    )
    on.add_argument(
        "--method",
        type=estimator_name,
        default="ekf",
        metavar="NAME",
        help="estimator of startrack.calibrate.onorbit.ESTIMATORS: ekf (improved, default), "
        "paper-ekf (eq. 8 as written), lse (per frame), batch (all frames)",
    )
    on.add_argument("--out", metavar="calibrated.toml", help="write the calibrated camera")
    on.add_argument("--plot", metavar="convergence.png", help="write a convergence plot (PNG)")
    on.add_argument(
        "--distortion",
        action="store_true",
        help="also estimate radial distortion k1, k2",
    )
    on.add_argument(
        "--process-noise-f-mm",
        type=non_negative_float,
        default=0.0,
        metavar="Q",
        help="ekf: random-walk sigma of f per frame, mm (follows slow drift; default 0)",
    )
    on.add_argument(
        "--no-gate", action="store_true", help="ekf/batch: no chi-square gating of outliers"
    )
    on.add_argument(
        "--auto-sigma",
        action="store_true",
        help="rescale the file's sigma_px to the scatter measured from the data "
        "(robust chi-square per dof) before calibrating",
    )
    on.add_argument("--truth", metavar="F.toml", help="true camera: also report the errors")
    add_output_flags(on, progress=True)

    rep = csub.add_command(
        "reproduce-paper",
        _reproduce,
        help="reproduce the seed paper's on-orbit simulation (Monte Carlo + CRB)",
    )
    rep.add_argument("--frames", type=positive_int, default=5000, help="frames per run (5000)")
    rep.add_argument("--runs", type=positive_int, default=50, help="independent runs (50)")
    rep.add_argument(
        "--level",
        choices=("point", "image"),
        default="point",
        help="point: projected stars + noise; image: render -> centroid -> identify",
    )
    rep.add_argument("--seed", type=non_negative_int, default=0, help="master random seed (0)")
    rep.add_argument("--out", metavar="DIR", help="write reproduce.json, table.md, PNG plots")
    rep.add_argument(
        "--methods",
        default=None,
        help="comma-separated estimators (default: all of them, lse,paper-ekf,ekf,batch)",
    )
    add_output_flags(rep, progress=True)

    register_ground(csub)
    register_sky(csub)


def _estimator_options(args: argparse.Namespace) -> dict:
    """The ``--method`` estimator's keyword options from the flags (registry-checked)."""
    from startrack.calibrate.onorbit.estimators import estimators_accepting, get_estimator
    from startrack.errors import ConfigError

    estimator = get_estimator(args.method)
    names = ["x0_mm", "y0_mm", "f_mm"]
    if args.distortion:
        names += ["k1_per_mm2", "k2_per_mm4"]
    options: dict = {"names": names}
    flagged = {}
    if args.no_gate:
        flagged["gate_probability"] = ("--no-gate", None)
    if args.process_noise_f_mm > 0:
        flagged["process_noise"] = ("--process-noise-f-mm", {"f_mm": args.process_noise_f_mm})
    for option, (flag, value) in flagged.items():
        if option not in estimator.options:
            raise ConfigError(
                f"{flag} needs --method {' or '.join(estimators_accepting(option))} "
                f"(not {args.method})"
            )
        options[option] = value
    if "progress" in estimator.options:
        options["progress"] = not args.no_progress
    return options


def _onorbit(args: argparse.Namespace) -> int:
    """Estimate x0, y0, f (optionally k1, k2) from the inter-star angles of identified stars in
    many frames (seed paper eqs. 5-10). MATCHES is an ECSV/CSV table with columns frame, hip,
    x_px, y_px, sigma_px, ux_icrs, uy_icrs, uz_icrs.
    """
    from startrack.calibrate.onorbit import Matches, run_method

    options = _estimator_options(args)  # flag misuse fails before any file is read
    initial = require_pinhole(
        load_camera(args.initial, default="seed-initial"),
        what="calibrate onorbit --initial (it estimates f_mm, x0_mm, y0_mm)",
        spec=args.initial,
    )
    truth = None
    if args.truth:
        truth = require_pinhole(
            load_camera(args.truth),
            what="calibrate onorbit --truth (the errors are of f_mm, x0_mm, y0_mm)",
            spec=args.truth,
        )
    matches = Matches.read(args.matches)
    sigma_scale = 1.0
    if args.auto_sigma:
        from startrack.calibrate.onorbit import noise_scale

        sigma_scale = noise_scale(matches, initial)
        matches = matches.with_sigma_scale(sigma_scale)
    result = run_method(args.method, matches, initial, **options)
    if args.out:
        result.camera.to_toml(args.out)
    if args.plot:
        from startrack.calibrate.onorbit.plots import plot_convergence

        plot_convergence(result, truth, args.plot)
    out = result.to_dict()
    out["initial"] = initial.to_dict()
    out["n_matches"] = len(matches)
    # Apparent directions (ux_app...) are fitted when the matches carry them.
    out["directions"] = "apparent" if matches.has_apparent else "catalog"
    out["sigma_scale"] = sigma_scale
    if truth is not None:
        out["errors"] = result.errors(truth)
    if args.json:
        print_json(out)
        return 0
    pitch = result.camera.pitch_mm
    print(
        f"method {result.method}: {out['frames']} frames, {len(matches)} stars, "
        f"{out['directions']} directions"
    )
    for name, value, sig in zip(result.names, result.estimate, result.sigma, strict=True):
        if name in ("x0_mm", "y0_mm"):
            print(f"  {name:<11} {value: .6f} +- {sig:.6f}  ({sig / pitch:.4f} px)")
        else:
            print(f"  {name:<11} {value: .8g} +- {sig:.3g}")
    if args.truth:
        errs = ", ".join(f"{k} {v:.3g}" for k, v in out["errors"].items() if math.isfinite(v))
        print(f"  errors: {errs}")
    if result.rejected_rows.size or result.rejected_frames.size:
        print(
            f"  rejected: {result.rejected_rows.size} stars, {result.rejected_frames.size} frames"
        )
    print(f"  {result.seconds:.2f} s")
    if args.out:
        print(f"wrote {args.out}")
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    """Seed paper section 5: 20x20 deg, 1024^2 px of 15 um, Hp <= 5 stars, truth x0 75 um,
    y0 45 um, f 43.3 mm, initial 45 um, 15 um, 41 mm, 0.1 px noise. Runs LSE, the paper's EKF,
    the improved EKF and batch least squares over independent runs and compares with the paper
    and the Cramer-Rao bound.
    """
    from startrack.calibrate.onorbit import METHODS
    from startrack.calibrate.onorbit.reproduce import format_markdown, reproduce_paper

    methods = (
        METHODS
        if args.methods is None
        else tuple(m.strip() for m in args.methods.split(",") if m.strip())
    )
    result = reproduce_paper(
        frames=args.frames,
        runs=args.runs,
        level=args.level,
        seed=args.seed,
        out_dir=args.out,
        methods=methods,
        progress=not args.no_progress,
    )
    if args.json:
        print_json(result)
    else:
        print(format_markdown(result), end="")
        if args.out:
            print(
                f"wrote {args.out}/reproduce.json, table.md, fig4_estimates.png, fig5_errors.png"
            )
    return 0
