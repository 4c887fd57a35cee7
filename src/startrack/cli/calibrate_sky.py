"""``startrack calibrate sky FRAME...``: calibrate a real camera from its night-sky frames.

The on-orbit calibration CLI (``cli/calibrate.py``) owns ``startrack calibrate``
and calls :func:`register_sky` with its subparsers.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from startrack.cli._common import (
    Commands,
    add_centroid_method,
    add_output_flags,
    args_for,
    finite_float,
    non_negative_float,
    positive_float,
    positive_int,
    print_json,
    probability,
)

__all__ = ["register_sky"]


def register_sky(calibrate_subparsers: Commands) -> argparse.ArgumentParser:
    """Add ``sky FRAME... --camera F.toml --out CALIBRATED.toml`` to ``startrack calibrate``."""
    p = calibrate_subparsers.add_command(
        "sky",
        _sky,
        help="calibrate a real camera from night-sky frames (bundle adjustment)",
    )
    p.add_argument("frames", metavar="FRAME", nargs="+", help="image files (FITS, TIFF, PNG...)")
    p.add_argument(
        "--camera", metavar="NOMINAL.toml", required=True, help="nominal camera (TOML or a name)"
    )
    p.add_argument("--out", metavar="CALIBRATED.toml", required=True, help="calibrated camera")
    p.add_argument(
        "--site",
        nargs=3,
        type=finite_float,
        metavar=("LAT_DEG", "LON_DEG", "HEIGHT_M"),
        help="observing site (geodetic latitude, east longitude, deg; height, m)",
    )
    p.add_argument(
        "--time",
        nargs="+",
        metavar="ISO",
        help="UTC mid-exposure time: one for all frames or one per frame "
        "(default: FITS DATE-OBS, the sidecar, or EXIF)",
    )
    p.add_argument(
        "--pressure-hpa",
        type=non_negative_float,
        help="air pressure at the site, hPa (default: standard atmosphere at its height)",
    )
    p.add_argument(
        "--temperature-c", type=finite_float, default=10.0, help="air temperature, C (10)"
    )
    p.add_argument("--relative-humidity", type=probability, default=0.5, help="0-1 (0.5)")
    p.add_argument(
        "--wavelength-um", type=positive_float, default=0.6, help="effective wavelength (0.6)"
    )
    p.add_argument(
        "--refraction",
        choices=("auto", "model", "absorb", "off"),
        default="auto",
        help="auto (default): model it with a site and times, else absorb it per frame",
    )
    p.add_argument(
        "--model",
        choices=("radial", "brown"),
        default="radial",
        help="distortion: radial k1, k2 (default) or brown (k1, k2, p1, p2)",
    )
    p.add_argument(
        "--min-snr",
        type=non_negative_float,
        default=None,
        help="use centroids of at least this SNR (default 10)",
    )
    p.add_argument(
        "--mag-limit",
        type=finite_float,
        default=math.inf,
        help="faintest catalog star to match, mag (default: the whole catalog)",
    )
    p.add_argument(
        "--no-pixel-phase",
        action="store_true",
        help="do not fit the centroider's pixel-phase bias (undersampled stars)",
    )
    add_centroid_method(
        p,
        "--centroid-method",
        help="centroid method (gauss is slower, better on undersampled stars)",
    )
    p.add_argument("--passes", type=positive_int, default=1, help="fit -> re-match passes (1)")
    p.add_argument("--wcs-out", metavar="DIR", help="write each frame's TAN-SIP WCS header here")
    p.add_argument("--plot", metavar="DIR", help="write the residual plots (PNG) here")
    p.add_argument(
        "--stars-out", metavar="stars.ecsv", help="write every fitted star and its residual"
    )
    add_output_flags(p, progress=True)
    return p


def _site(args: argparse.Namespace):
    from startrack.calibrate.ground.field import FieldSite

    if args.site is None:
        if args.pressure_hpa is not None:
            from startrack.errors import ConfigError

            raise ConfigError("--pressure-hpa needs --site (refraction is modelled at a site)")
        return None
    lat, lon, height = args.site
    pressure = args.pressure_hpa
    if pressure is None:
        pressure = FieldSite.standard_pressure_hpa(height)
    return FieldSite(
        latitude_deg=lat,
        longitude_deg=lon,
        height_m=height,
        pressure_hpa=pressure,
        **args_for(args, ("temperature_c", "relative_humidity", "wavelength_um")),
    )


def _sky(args: argparse.Namespace) -> int:
    """Identify every frame with the nominal camera (focal length searched), match every catalog
    star the frames show, and fit one camera (f, principal point, distortion) with every frame's
    attitude by a robust bundle adjustment. Refraction is modelled from the site and times when
    both are known, else its first-order effect is absorbed per frame. See
    docs/calibrate-sky.md.
    """
    from startrack.calibrate.sky import SkyCalibrationConfig, calibrate_sky, load_sky_frames
    from startrack.calibrate.sky.frames import DEFAULT_MIN_SNR
    from startrack.cli._common import load_camera, require_pinhole
    from startrack.fileio import check_writable_dir

    config = SkyCalibrationConfig(
        model=args.model,
        refraction=args.refraction,
        pixel_phase=not args.no_pixel_phase,
        mag_limit=args.mag_limit,
        passes=args.passes,
    )
    camera = require_pinhole(
        load_camera(args.camera),
        what="calibrate sky --camera (it fits f_mm, x0_mm, y0_mm and distortion)",
        spec=args.camera,
    )
    site = _site(args)
    missing = [f for f in args.frames if not Path(f).is_file()]
    if missing:
        from startrack.errors import FrameIOError

        raise FrameIOError(f"frame not found: {missing[0]}")
    # Fail on unwritable outputs before the work, not after it.
    for d in (args.wcs_out, args.plot):
        if d:
            check_writable_dir(d)
    for f in (args.out, args.stars_out):
        if f:
            check_writable_dir(Path(f).resolve().parent)
    frames = load_sky_frames(
        args.frames,
        camera,
        times=args.time,
        site=site,
        min_snr=DEFAULT_MIN_SNR if args.min_snr is None else args.min_snr,
        centroid_options={"method": args.centroid_method},
        progress=not args.no_progress,
    )
    cal = calibrate_sky(frames, camera, config=config)
    cal.camera.to_toml(args.out)
    written = [args.out]
    if args.wcs_out:
        written += [str(p) for p in cal.write_wcs(args.wcs_out)]
    if args.plot:
        from startrack.calibrate.sky.plots import plot_residuals

        written += [str(p) for p in plot_residuals(cal, args.plot)]
    if args.stars_out:
        from startrack.fileio import atomic_path

        with atomic_path(args.stars_out) as tmp:
            cal.stars_table().write(tmp, format="ascii.ecsv", overwrite=True)
        written.append(args.stars_out)
    if args.json:
        out = cal.to_dict()
        out["written"] = written
        print_json(out)
        return 0
    print(cal.summary())
    for path in written:
        print(f"wrote {path}")
    return 0
