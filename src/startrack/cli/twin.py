"""``startrack twin FRAME --camera CALIBRATED.toml --out DIR``: a real frame's digital twin."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from startrack.cli._common import non_negative_float, non_negative_int, positive_float, print_json

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "twin",
        help="render the digital twin of a real frame and compare them",
        description=(
            "Solve a real frame with its calibrated camera, measure its background, noise, "
            "photometric zero point, colour term and PSF, render the same field at the solved "
            "attitude with those parameters to DIR/twin.fits, and write the comparison "
            "(DIR/comparison.png, DIR/comparison.json). See docs/twin.md."
        ),
    )
    p.add_argument("frame", metavar="FRAME", help="the real frame (FITS, TIFF, PNG...)")
    p.add_argument(
        "--camera", metavar="CALIBRATED.toml", required=True, help="its calibrated camera"
    )
    p.add_argument("--out", metavar="DIR", required=True, help="output directory")
    p.add_argument(
        "--psf",
        default="gaussian",
        metavar="gaussian|moffat|FILE.fits",
        help="PSF of the twin: gaussian (default) or moffat, fitted to the frame's stars, or "
        "a PSF grid file rendered as it is (e.g. from 'startrack psf fit FRAME')",
    )
    p.add_argument(
        "--moffat-beta", type=positive_float, default=3.0, help="Moffat wing exponent (3)"
    )
    p.add_argument("--gain-e-per-adu", type=positive_float, help="detector gain, e-/ADU")
    p.add_argument(
        "--photon-transfer",
        nargs="+",
        metavar="FRAME",
        help="frames of the same camera at different background levels: the gain from "
        "their photon transfer (when --gain-e-per-adu is not given)",
    )
    p.add_argument(
        "--bias-adu",
        type=non_negative_float,
        help="bias (black level), ADU (default: the smallest the background allows)",
    )
    p.add_argument(
        "--exposure-s", type=positive_float, help="exposure, s (default: the frame's, else 1)"
    )
    p.add_argument("--time", metavar="ISO", help="UTC mid-exposure time (catalog epoch)")
    p.add_argument(
        "--faint-stars",
        choices=("frame", "model"),
        default=None,
        help="the stars beyond the catalog: frame (default), the frame's own detections that "
        "match no catalog star, at their positions and measured brightness; model, stars "
        "fainter than the catalog's completeness from the field's star counts",
    )
    p.add_argument(
        "--no-faint-stars",
        action="store_true",
        help="render the catalog only (no stars beyond it)",
    )
    p.add_argument(
        "--iterations",
        type=non_negative_int,
        default=2,
        help="re-renders tuning the PSF width and zero point to the frame's (2)",
    )
    p.add_argument("--seed", type=non_negative_int, default=0, help="noise and faint-star seed")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_twin)


def _twin(args: argparse.Namespace) -> int:
    from startrack.calibrate.sky.frames import frame_time
    from startrack.cli._common import load_camera
    from startrack.errors import ConfigError, FrameIOError
    from startrack.fileio import atomic_write_json, check_writable_dir, to_jsonable
    from startrack.frames import read_frame, write_frame
    from startrack.twin import TwinConfig, digital_twin, photon_transfer_of_images
    from startrack.twin.build import PSF_MODELS
    from startrack.twin.plots import plot_twin

    psf_file = _psf_file(args.psf, PSF_MODELS)
    for path in [args.frame, *(args.photon_transfer or [])]:
        if not Path(path).is_file():
            raise FrameIOError(f"frame not found: {path}")
    camera = load_camera(args.camera)
    out = check_writable_dir(args.out)
    frame = read_frame(args.frame)
    time_utc = args.time
    if time_utc is None:
        time_utc, _ = frame_time(args.frame, frame)
    elif not _is_iso(time_utc):
        raise ConfigError(
            f"--time {time_utc!r} is not an ISO 8601 time (e.g. 2019-07-29T18:47:26)"
        )
    ptc = None
    if args.gain_e_per_adu is None and args.photon_transfer:
        images = [read_frame(p).image for p in args.photon_transfer]
        ptc = photon_transfer_of_images(images)
    config = TwinConfig(
        gain_e_per_adu=args.gain_e_per_adu,
        bias_adu=args.bias_adu,
        exposure_s=args.exposure_s,
        psf=psf_file,
        psf_model="gaussian" if psf_file is not None else args.psf,
        moffat_beta=args.moffat_beta,
        iterations=args.iterations,
        faint_stars=not args.no_faint_stars,
        **({} if args.faint_stars is None else {"faint_source": args.faint_stars}),
        seed=args.seed,
    )
    twin = digital_twin(
        frame,
        camera,
        config=config,
        photon_transfer=ptc,
        time_utc=time_utc,
        name=Path(args.frame).name,
    )
    from startrack.frames.sidecar import sidecar_path

    image_path = write_frame(twin.twin_frame, out / "twin.fits")
    written = [str(image_path), str(sidecar_path(image_path))]
    written.append(str(plot_twin(twin, out / "comparison.png", camera=camera)))
    record = twin.to_dict()
    record["written"] = [*written, str(out / "comparison.json")]
    atomic_write_json(out / "comparison.json", to_jsonable(record))
    if args.json:
        print_json(record)
        return 0
    _print_summary(twin, record["written"])
    return 0


def _psf_file(spec: str, models: tuple[str, ...]):
    """The :class:`~startrack.render.GridPSF` of ``--psf FILE.fits``; None for a named model."""
    from startrack.errors import ConfigError
    from startrack.render.psf.spec import psf_from_spec

    if spec in models:
        return None
    if Path(spec).suffix.lower() not in (".fits", ".fit", ".fts"):
        raise ConfigError(
            f"--psf must be one of {', '.join(models)} or a PSF grid .fits file, got {spec!r}"
        )
    if not Path(spec).is_file():
        raise ConfigError(f"--psf {spec}: no such PSF grid file")
    return psf_from_spec(spec)  # read now: a malformed file fails here, in one line


def _is_iso(text: str) -> bool:
    from astropy.time import Time

    try:
        Time(text, scale="utc")
    except ValueError:
        return False
    return True


def _print_summary(twin, written: list[str]) -> None:
    d = twin.to_dict()
    s = d["sensor"]
    print(
        f"{twin.name}: identified {twin.real.n_identified} of {twin.real.n_detected} stars; "
        f"gain {s['gain_e_per_adu']:.4g} e-/ADU ({s['gain_source']}), bias "
        f"{s['bias_adu']:.1f} ADU ({s['bias_source']}), read noise {s['read_noise_e']:.2f} e-"
    )
    print(f"  {'':16s} {'real':>10s} {'twin':>10s} {'difference':>11s}")
    for key, row in d["comparison"].items():
        diff = row.get("relative", row.get("difference"))
        unit = "%" if "relative" in row else "mag" if key == "zero_point_mag" else ""
        shown = f"{100 * diff:+.1f} %" if unit == "%" else f"{diff:+.3f} {unit}".rstrip()
        print(f"  {key:16s} {row['real']:10.4g} {row['twin']:10.4g} {shown:>11s}")
    print(
        f"  stars added beyond the catalog: {twin.n_faint_stars} ({twin.faint_source}); "
        f"{twin.seconds:.1f} s",
        file=sys.stdout,
    )
    for path in written:
        print(f"wrote {path}")
