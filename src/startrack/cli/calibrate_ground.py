"""``startrack calibrate ground METHOD``: simulate the seed paper's ground calibration.

The on-orbit calibration CLI (``cli/calibrate.py``) owns ``startrack calibrate``
and calls :func:`register_ground` with its subparsers.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from startrack.cli._common import (
    Commands,
    LazyChoices,
    add_output_flags,
    args_for,
    finite_float,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    print_json,
)

__all__ = ["register_ground"]

#: The procedures: :data:`startrack.calibrate.ground.sequence.METHODS`.
_METHODS = LazyChoices("startrack.calibrate.ground.sequence", "METHODS")


def register_ground(calibrate_subparsers: Commands) -> argparse.ArgumentParser:
    """Add ``ground METHOD [options] [--out DIR] [--json]`` to ``startrack calibrate``."""
    p = calibrate_subparsers.add_command(
        "ground",
        _ground,
        help="simulate ground calibration (turntable, star simulator, night sky)",
    )
    p.add_argument("method", metavar="METHOD", choices=_METHODS, help="one of: %(choices)s")
    p.add_argument(
        "--truth-camera",
        metavar="F.toml",
        help="simulated sensor (default: the seed camera with k1 giving 2 px at the "
        "corner; 'seed' for the undistorted seed camera)",
    )
    p.add_argument(
        "--noise-px",
        type=non_negative_float,
        default=0.1,
        help="per-frame centroid noise of the point-level sensor, px (default 0.1)",
    )
    p.add_argument(
        "--frames",
        type=positive_int,
        default=10,
        help="frames averaged per position/pointing (default 10)",
    )
    p.add_argument(
        "--positions",
        type=positive_int,
        default=36,
        help="roll positions per 360 deg revolution (default 36)",
    )
    p.add_argument(
        "--cone-angle-deg",
        type=positive_float,
        nargs="+",
        default=None,
        help="star-simulator angle(s) from the roll axis for the circle fit, deg "
        "(default 5; two or more extrapolate to zero radius)",
    )
    p.add_argument(
        "--grid",
        type=positive_int,
        default=15,
        help="coefficient method: grid positions per axis (default 15)",
    )
    p.add_argument(
        "--order",
        type=positive_int,
        default=2,
        help="coefficient method: polynomial order (default 2, 12 coefficients)",
    )
    p.add_argument(
        "--surface",
        choices=("direction", "tangent"),
        default="direction",
        help="coefficient method: eq. (2) on direction cosines (default) or on the tangent plane",
    )
    p.add_argument(
        "--fov-deg",
        type=positive_float,
        default=None,
        help="set the truth camera's horizontal field of view (changes f only), deg",
    )
    p.add_argument(
        "--pointings",
        type=positive_int,
        default=100,
        help="night-sky pointings for focal length / distortion (default 100)",
    )
    p.add_argument(
        "--mag-limit",
        type=finite_float,
        default=6.5,
        help="faintest catalog star on the night sky, mag (default 6.5)",
    )
    p.add_argument(
        "--angle-error-arcsec",
        type=non_negative_float,
        default=1.0,
        help="turntable positioning error per axis, arcsec 1-sigma (default 1)",
    )
    p.add_argument(
        "--clock-jitter-s",
        type=non_negative_float,
        default=0.01,
        help="field method: timestamp jitter, s 1-sigma (default 0.01)",
    )
    p.add_argument(
        "--clock-offset-s",
        type=finite_float,
        default=0.0,
        help="field method: constant timestamp error, s (default 0)",
    )
    p.add_argument(
        "--image-level",
        action="store_true",
        help="render and centroid frames instead of point-level centroid noise",
    )
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    p.add_argument("--out", metavar="DIR", help="write camera.toml, report.md, steps.json, PNGs")
    add_output_flags(p, progress=True)
    return p


def _truth_camera(path: str | None):
    from startrack.calibrate.ground.equipment import seed_truth_camera
    from startrack.cli._common import load_camera, require_pinhole

    if path is None:
        return seed_truth_camera()
    return require_pinhole(
        load_camera(path),
        what="calibrate ground --truth-camera (the simulated sensor: f_mm, principal point, "
        "distortion, tilt)",
        spec=path,
    )


# Flags that are GroundConfig fields of the same name.
_SAME_NAMES = (
    "image_level",
    "order",
    "surface",
    "mag_limit",
    "angle_error_arcsec",
    "clock_jitter_s",
    "clock_offset_s",
    "seed",
)


def _ground(args: argparse.Namespace) -> int:
    """Simulate the seed paper's ground calibration of a star sensor and print the estimate beside
    the truth. METHOD 'all' runs principal point, focal length, tilt and distortion in the
    paper's order.
    """
    from startrack.calibrate.ground.sequence import GroundConfig, run_method

    truth = _truth_camera(args.truth_camera)
    if args.fov_deg is not None:
        from startrack.camera import Camera

        fov = Camera.from_fov(
            fov_deg=args.fov_deg,
            width_px=truth.width_px,
            height_px=truth.height_px,
            pitch_mm=truth.pitch_mm,
        )
        truth = truth.replace(f_mm=fov.f_mm)
    cfg = GroundConfig(
        truth=truth,
        sigma_px=args.noise_px,
        n_positions=args.positions,
        n_frames=args.frames,
        cone_angles_deg=tuple(args.cone_angle_deg) if args.cone_angle_deg else (5.0,),
        n_grid=args.grid,
        n_pointings=args.pointings,
        progress=not args.no_progress,
        **args_for(args, _SAME_NAMES),
    )
    steps, model = run_method(cfg, args.method)
    keys = model.toml_keys() if model is not None else {}
    payload = {"steps": [s.to_dict() for s in steps], "camera": keys}
    if args.out:
        from startrack.calibrate.ground.outputs import write_outputs

        write_outputs(
            Path(args.out),
            steps=steps,
            model=model,
            truth=truth,
            payload=payload,
        )
    if args.json:
        print_json(payload)
        return 0
    _print_table(steps)
    if keys:
        print()
        print("calibrated camera:")
        for k, v in keys.items():
            if isinstance(v, list):
                v = "[" + ", ".join(f"{x:.6g}" for x in v) + "]"
            print(f"  {k} = {v}")
    if args.out:
        print(f"\nwrote {args.out}/ (camera.toml, report.md, steps.json, PNG plots)")
    return 0


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan"
        return f"{v:.6g}"
    return str(v)


def _print_table(steps) -> None:
    from startrack.calibrate.ground.outputs import comparison_rows

    rows = comparison_rows(steps)
    print(f"{'method':<16} {'quantity':<26} {'estimate':>14} {'truth':>14} {'error':>12}")
    for method, name, est, truth, err in rows:
        print(f"{method:<16} {name:<26} {_fmt(est):>14} {_fmt(truth):>14} {_fmt(err):>12}")
