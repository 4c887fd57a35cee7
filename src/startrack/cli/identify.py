"""``startrack identify`` (centroid list -> stars, attitude) and ``startrack solve`` (image)."""

from __future__ import annotations

import argparse
from pathlib import Path

from startrack.cli._common import (
    Commands,
    add_observer_arguments,
    add_output_flags,
    add_vector_argument,
    finite_float,
    observer_from_args,
    print_json,
)
from startrack.fileio import atomic_write_text

__all__ = ["register"]


def _add_camera_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--camera", metavar="F.toml", help="camera model TOML (or 'seed', 'seed-initial')"
    )
    g.add_argument(
        "--fov-deg",
        type=finite_float,
        help="horizontal field of view, deg: square pixels, principal point at the image centre "
        "(about: the plate scale is searched within +-25 %%)",
    )
    add_vector_argument(
        g,
        "--fov-range-deg",
        metavar=("LO", "HI"),
        help="blind solve: the horizontal field of view lies somewhere in [LO, HI] deg "
        "(square pixels, principal point at the centre; a pattern database over the range "
        "is built once and cached)",
    )
    p.add_argument(
        "--mag-limit", type=finite_float, default=None, help="database magnitude limit (auto)"
    )
    add_output_flags(p)
    add_observer_arguments(
        p,
        what="matches against the stars' apparent directions and reports the attitude in "
        "ICRS (default: the frame's or table's own time and observer, if it records them)",
    )


def register(sub: Commands) -> None:
    p = sub.add_command(
        "identify",
        _identify,
        help="identify catalog stars in a centroid list and solve the attitude",
    )
    p.add_argument("stars", metavar="STARS.ecsv", help="centroid table (x_px, y_px[, flux, ...])")
    _add_camera_flags(p)
    p.add_argument("--width-px", type=int, default=None, help="image width (with --fov-deg)")
    p.add_argument("--height-px", type=int, default=None, help="image height (with --fov-deg)")
    p.add_argument("--prior-ra-deg", type=finite_float, help="prior boresight RA, deg (tracking)")
    p.add_argument("--prior-dec-deg", type=finite_float, help="prior boresight Dec, deg")
    p.add_argument("--prior-roll-deg", type=finite_float, default=0.0, help="prior roll, deg")
    p.add_argument(
        "--prior-sigma-deg", type=finite_float, default=1.0, help="prior uncertainty, deg (1)"
    )
    p.add_argument("--out", metavar="id.json", help="write the result as JSON here")

    s = sub.add_command("solve", _solve, help="centroid and identify images (plate solve)")
    s.add_argument(
        "frame",
        metavar="FRAME",
        nargs="+",
        help="image file(s) (FITS, NPZ, PNG, TIFF, JPEG, EXR); several share one process "
        "(JSON: a list, one object per frame)",
    )
    _add_camera_flags(s)
    s.add_argument("--threshold-sigma", type=finite_float, default=5.0, help="detection (5)")
    s.add_argument("--out", metavar="id.json", help="write the result as JSON here")


def _camera_for(args: argparse.Namespace, width_px: int | None, height_px: int | None, fallback):
    from startrack.camera import Camera
    from startrack.cli._common import load_camera
    from startrack.errors import ConfigError

    if args.camera is not None:
        return load_camera(args.camera)
    if args.fov_deg is not None:
        if not width_px or not height_px:
            raise ConfigError(
                "--fov-deg needs the image size: give --width-px and --height-px "
                "(or width_px/height_px in the table metadata)"
            )
        # Unknown pixel pitch: 1 unit per pixel, f (in the same unit) from the FOV.
        return Camera.from_fov(
            fov_deg=args.fov_deg, width_px=width_px, height_px=height_px, pitch_mm=1.0
        )
    if fallback is not None:
        return fallback
    raise ConfigError("give the camera: --camera F.toml, --fov-deg D or --fov-range-deg LO HI")


# "About 11.4 deg": the triangles assume 0.5 %, the pattern stage +-25 %.
_FOV_ABOUT_TIGHT = 0.005
_FOV_ABOUT_WIDE = 0.25


def _config(args: argparse.Namespace):
    """Settings: a camera known only by its FOV gets a fitted plate scale."""
    from startrack.identify import IdentifyConfig

    if args.fov_deg is not None:
        return IdentifyConfig(
            focal_uncertainty=_FOV_ABOUT_TIGHT,
            fallback_focal_uncertainty=_FOV_ABOUT_WIDE,
            fit_focal=True,
        )
    return IdentifyConfig()


def _fov_range(args: argparse.Namespace) -> tuple[float, float]:
    from startrack.errors import ConfigError

    lo, hi = args.fov_range_deg
    if not 0.5 <= lo <= hi <= 90.0:
        raise ConfigError(
            f"--fov-range-deg LO HI must satisfy 0.5 <= LO <= HI <= 90 deg, got {lo:g} {hi:g}"
        )
    return lo, hi


def _observer(given, record):
    """The command line's observer ``given``, else the one ``record`` (frame/table meta) holds."""
    from startrack.sky import Observer

    if given is None and record and record.get("aberration"):
        return Observer.from_sidecar(record)
    return given


def _solve_blind(
    stars, args: argparse.Namespace, width_px: int | None, height_px: int | None, observer
):
    from startrack.errors import ConfigError
    from startrack.identify import identify_blind

    lo, hi = _fov_range(args)
    if not width_px or not height_px:
        raise ConfigError(
            "--fov-range-deg needs the image size: give --width-px and --height-px "
            "(or width_px/height_px in the table metadata)"
        )
    return identify_blind(
        stars, width_px=width_px, height_px=height_px, fov_range_deg=(lo, hi), observer=observer
    )


def _prior(args: argparse.Namespace):
    from startrack.attitude import from_radec_roll
    from startrack.errors import ConfigError

    if args.prior_ra_deg is None and args.prior_dec_deg is None:
        return None
    if args.prior_ra_deg is None or args.prior_dec_deg is None:
        raise ConfigError("--prior-ra-deg and --prior-dec-deg must be given together")
    if not -90.0 <= args.prior_dec_deg <= 90.0:
        raise ConfigError(f"--prior-dec-deg must be within [-90, 90], got {args.prior_dec_deg:g}")
    if not args.prior_sigma_deg > 0:
        raise ConfigError(f"--prior-sigma-deg must be > 0, got {args.prior_sigma_deg:g}")
    return from_radec_roll(args.prior_ra_deg, args.prior_dec_deg, args.prior_roll_deg)


def _write_json(path: str, text: str) -> None:
    atomic_write_text(path, text + "\n", mkdir=True)


def _summary_line(result) -> str:
    if not result.identified:
        return f"{result.status}: {result.message}"
    return (
        f"identified {result.n_matches} of {result.n_centroids} stars: "
        f"ra {result.ra_deg:.5f} dec {result.dec_deg:.5f} roll {result.roll_deg:.4f} deg, "
        f"fov {result.fov_deg:.3f} deg (focal scale {result.focal_scale:.4f}), "
        f"P_false {result.false_match_probability:.1e}, {result.time_ms:.1f} ms"
    )


def _report(result, args: argparse.Namespace) -> int:
    if args.out:
        _write_json(args.out, result.to_json())
    if args.json:
        print_json(result.to_dict())
    else:
        print(_summary_line(result))
    return 0 if result.identified else 1


def _report_frames(results: list, args: argparse.Namespace) -> int:
    """Several frames: one line each, or a JSON list whose objects add the key ``frame``."""
    from startrack.fileio import dumps_json

    records = [{"frame": str(name), **res.to_dict()} for name, res in results]
    if args.out:
        _write_json(args.out, dumps_json(records))
    if args.json:
        print_json(records)
    else:
        for name, res in results:
            print(f"{name}: {_summary_line(res)}")
    return 0 if all(res.identified for _, res in results) else 1


def _identify(args: argparse.Namespace) -> int:
    from astropy.table import Table

    from startrack.errors import IdentificationError
    from startrack.identify import identify

    path = Path(args.stars)
    if not path.is_file():
        raise IdentificationError(f"centroid table not found: {path}")
    try:
        table = Table.read(path, format="ascii.ecsv" if path.suffix == ".ecsv" else None)
    except Exception as exc:  # astropy raises many types for bad text
        raise IdentificationError(f"cannot read centroid table {path}: {exc}") from None
    meta = table.meta or {}
    width = args.width_px or meta.get("width_px")
    height = args.height_px or meta.get("height_px")
    observer = _observer(observer_from_args(args), meta)
    if args.fov_range_deg is not None:
        return _report(_solve_blind(table, args, width, height, observer), args)
    camera = _camera_for(args, width, height, None)
    prior = _prior(args)
    result = identify(
        table,
        camera,
        prior=prior,
        prior_sigma_deg=args.prior_sigma_deg if prior is not None else None,
        mag_limit=args.mag_limit,
        config=_config(args),
        observer=observer,
    )
    return _report(result, args)


def _solve(args: argparse.Namespace) -> int:
    from startrack.centroid import find_stars
    from startrack.frames import read_frame
    from startrack.identify import identify

    if args.fov_range_deg is not None:
        _fov_range(args)  # a bad range fails before any centroiding
    given = observer_from_args(args)  # bad observer flags fail before any centroiding too
    results = []
    for path in args.frame:
        frame = read_frame(path)
        height, width = frame.image.shape[:2]
        observer = _observer(given, {**frame.meta, "timestamp": frame.timestamp})
        if args.fov_range_deg is not None:
            stars = find_stars(frame, threshold_sigma=args.threshold_sigma)
            result = _solve_blind(stars, args, width, height, observer)
        else:
            camera = _camera_for(args, width, height, frame.camera)
            stars = find_stars(frame, threshold_sigma=args.threshold_sigma)
            result = identify(
                stars, camera, mag_limit=args.mag_limit, config=_config(args), observer=observer
            )
        results.append((path, result))
    if len(results) == 1:
        return _report(results[0][1], args)
    return _report_frames(results, args)
