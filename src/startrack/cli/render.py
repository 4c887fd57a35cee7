"""``startrack render``: render one frame (plus JSON sidecar and optional preview)."""

from __future__ import annotations

import argparse
import time

from startrack.cli._common import (
    Commands,
    add_epoch_argument,
    add_observer_arguments,
    add_output_flags,
    add_vector_argument,
    finite_float,
    load_camera,
    non_negative_int,
    observer_from_args,
    print_json,
)

__all__ = ["register"]


def register(sub: Commands) -> None:
    p = sub.add_command(
        "render", _run, help="render a simulated star-tracker frame with exact truth"
    )
    p.add_argument("--ra-deg", type=finite_float, required=True, help="boresight RA, deg")
    p.add_argument("--dec-deg", type=finite_float, required=True, help="boresight Dec, deg")
    p.add_argument(
        "--roll-deg", type=finite_float, required=True, help="roll about boresight, deg"
    )
    p.add_argument(
        "--camera", metavar="FILE.toml", help="camera TOML (default: the seed paper's sensor)"
    )
    p.add_argument("--exposure-s", type=finite_float, default=0.1, help="exposure, s (0.1)")
    add_vector_argument(
        p,
        "--rate-deg-per-s",
        metavar=("WX", "WY", "WZ"),
        help="camera angular rate in the camera frame, deg/s (motion smear)",
    )
    p.add_argument(
        "--seed", type=non_negative_int, default=None, help="noise seed (default: random)"
    )
    p.add_argument(
        "--sensor-seed",
        type=non_negative_int,
        default=0,
        help="fixed-pattern (PRNU/DSNU) seed (0)",
    )
    p.add_argument("--noiseless", action="store_true", help="no noise and no fixed pattern")
    p.add_argument(
        "--mag-limit", type=finite_float, default=8.0, help="faintest magnitude drawn (8.0)"
    )
    add_epoch_argument(p, default="the --time's, else J2026.0")
    add_observer_arguments(
        p, what="sets the frame's timestamp and draws the stars at their apparent directions"
    )
    p.add_argument(
        "--psf",
        default="gaussian",
        metavar="gaussian|moffat|optical|FILE.fits",
        help="PSF: Gaussian (default), Moffat, the optical (diffraction) PSF of a defocused "
        "f/2 lens with field-dependent Seidel terms, or a PSF grid FITS file "
        "(e.g. from 'startrack psf fit')",
    )
    p.add_argument(
        "--psf-sigma-px",
        type=finite_float,
        default=1.0,
        help="Gaussian PSF sigma, px (1.0); a Moffat gets the FWHM of that Gaussian",
    )
    p.add_argument(
        "--no-bodies",
        action="store_true",
        help="with a frame time: no planets, Moon, Sun or Earth drawn",
    )
    p.add_argument(
        "--no-stray-light",
        action="store_true",
        help="with a frame time: no stray light from the Sun, Moon, Earth and planets",
    )
    p.add_argument(
        "--photometry",
        choices=("auto", "hp", "colour"),
        default=None,
        help="star electrons from Hp only ('hp'), or through the QE curve by B-V "
        "('colour'); 'auto' (default, or the camera file's [photometry] colour): "
        "colour when a frame time is given",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="FRAME",
        help="output image: .fits, .png, .tiff, .exr or .npz",
    )
    p.add_argument("--preview", metavar="PREVIEW.png", help="also write a labelled preview PNG")
    add_output_flags(p, json_help="print a JSON summary")


def _sensor_tables(args: argparse.Namespace) -> dict:
    """Photometry and environment from the camera file's tables and the flags."""
    from pathlib import Path

    from startrack.render.environment import Environment
    from startrack.render.photometry import Photometry
    from startrack.render.sensor_toml import read_render_tables

    is_file = bool(args.camera) and Path(args.camera).is_file()  # not a name like "seed"
    tables = read_render_tables(args.camera) if is_file else {}
    photometry = tables.get("photometry") or Photometry()
    environment = tables.get("environment") or Environment()
    if args.photometry is not None:
        mode = {"auto": "auto", "hp": False, "colour": True}[args.photometry]
        photometry = photometry.replace(colour=mode)
    if args.no_bodies:
        environment = environment.replace(bodies=False)
    if args.no_stray_light:
        environment = environment.replace(stray_light=False)
    return {"photometry": photometry, "environment": environment}


def _run(args: argparse.Namespace) -> int:
    """Render a frame of the sky at a boresight attitude through a camera model: Hipparcos stars,
    PSF, smear, detector noise.  Writes the image, a JSON sidecar with the truth (same stem,
    .json) and optionally a PNG preview.
    """
    from pathlib import Path

    from startrack.frames import resolve_frame_format, sidecar_path, write_frame
    from startrack.render import Detector, RenderConfig, Renderer, psf_from_spec, write_preview

    # Fail fast on bad output paths, before rendering.
    fmt = resolve_frame_format(args.out)
    out = Path(args.out)
    if not (out.parent if str(out.parent) else Path(".")).is_dir():
        from startrack.errors import FrameIOError

        raise FrameIOError(f"cannot write {out}: directory {out.parent} does not exist")
    camera = load_camera(args.camera)
    observer = observer_from_args(args)
    config = RenderConfig(
        exposure_s=args.exposure_s,
        mag_limit_mag=args.mag_limit,
        psf=psf_from_spec(args.psf, sigma_px=args.psf_sigma_px),
        detector=Detector(sensor_seed=args.sensor_seed),
        **_sensor_tables(args),
    )
    t0 = time.perf_counter()
    renderer = Renderer(camera, config)
    frame = renderer.render(
        (args.ra_deg, args.dec_deg, args.roll_deg),
        epoch_jyear=args.epoch_jyear,
        rate_deg_per_s=args.rate_deg_per_s,
        noiseless=args.noiseless,
        rng=args.seed,
        observer=observer,
    )
    render_ms = (time.perf_counter() - t0) * 1e3
    write_frame(frame, out, format=fmt)
    if args.preview:
        write_preview(frame, args.preview)
    stars = frame.stars
    summary = {
        "out": str(out),
        "sidecar": str(sidecar_path(out)),
        "preview": args.preview,
        "format": fmt,
        "shape": list(frame.image.shape),
        "dtype": frame.image.dtype.name,
        "units": frame.units,
        "n_stars": len(stars),
        "n_in_frame": int(stars["in_frame"].sum()),
        "n_saturated": int(stars["saturated"].sum()),
        "ra_deg": args.ra_deg,
        "dec_deg": args.dec_deg,
        "roll_deg": args.roll_deg,
        "exposure_s": frame.exposure_s,
        "epoch_jyear": frame.epoch_jyear,
        "timestamp": frame.timestamp,
        "aberration": frame.meta["aberration"],
        "observer_bcrs_velocity_km_s": frame.meta["observer_bcrs_velocity_km_s"],
        "noise_mode": frame.meta.get("noise_mode"),
        "psf": args.psf,
        "render_ms": render_ms,
    }
    if args.json:
        print_json(summary)
    else:
        print(
            f"wrote {out} ({fmt}, {summary['dtype']} {frame.units}) and {summary['sidecar']}: "
            f"{summary['n_in_frame']} stars in frame ({summary['n_stars']} touching it, "
            f"{summary['n_saturated']} saturated), rendered in {render_ms:.0f} ms"
        )
        if args.preview:
            print(f"preview: {args.preview}")
    return 0
