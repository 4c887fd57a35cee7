"""``startrack centroid``: detect the stars of a frame and measure their centroids."""

from __future__ import annotations

import argparse

from startrack.cli._common import (
    Commands,
    add_centroid_method,
    add_output_flags,
    positive_float,
    print_json,
)

__all__ = ["register"]


def register(sub: Commands) -> None:
    p = sub.add_command(
        "centroid", _run, help="detect stars in a frame and measure sub-pixel centroids"
    )
    p.add_argument("frame", metavar="FRAME", help="image file")
    add_centroid_method(p, "--method", help="centroid method")
    p.add_argument(
        "--threshold-sigma",
        type=positive_float,
        default=5.0,
        metavar="K",
        help="detection threshold in noise units of the filtered image (default: 5)",
    )
    p.add_argument("--dark", metavar="F", help="dark frame to subtract (same size)")
    p.add_argument("--flat", metavar="F", help="flat field to divide by (same size)")
    p.add_argument("--max-stars", type=int, metavar="N", help="measure only the N brightest")
    p.add_argument(
        "--out", metavar="stars.ecsv", help="write the star table (.ecsv, .csv or .fits)"
    )
    add_output_flags(p)


def _pixels(path: str):
    from startrack.centroid import read_image

    img = read_image(path)
    return getattr(img, "image", img)


def _run(args: argparse.Namespace) -> int:
    """Detect the stars of FRAME (FITS/PNG/TIFF/JPEG/EXR/NPZ; RGB is converted to luminance) and
    measure their centroids.
    """
    import time

    from startrack.centroid import find_stars, flag_names, read_image, write_stars
    from startrack.errors import ConfigError

    if args.threshold_sigma <= 0:
        raise ConfigError(f"--threshold-sigma must be > 0, got {args.threshold_sigma}")
    if args.max_stars is not None and args.max_stars < 0:
        raise ConfigError(f"--max-stars must be >= 0, got {args.max_stars}")
    frame = read_image(args.frame)
    dark = _pixels(args.dark) if args.dark else None
    flat = _pixels(args.flat) if args.flat else None
    t0 = time.perf_counter()
    table = find_stars(
        frame,
        method=args.method,
        threshold_sigma=args.threshold_sigma,
        dark=dark,
        flat=flat,
        max_stars=args.max_stars,
    )
    time_ms = (time.perf_counter() - t0) * 1e3
    if args.out:
        write_stars(table, args.out)
    if args.json:
        keys = ("x_px", "y_px", "flux", "snr", "sigma_px", "flags", "width_px", "background")
        stars = [
            {k: (int(row[k]) if k == "flags" else float(row[k])) for k in keys} for row in table
        ]
        print_json(
            {
                "stars": stars,
                "n_stars": len(table),
                "time_ms": time_ms,
                "method": args.method,
                "psf_sigma_px": table.meta.get("psf_sigma_px"),
                "background_adu": table.meta.get("background_adu"),
                "noise_adu": table.meta.get("noise_adu"),
                "reason": table.meta.get("reason", ""),
                "out": args.out,
            }
        )
        return 0
    print(
        f"{len(table)} stars ({args.method}, threshold {args.threshold_sigma:g} sigma) "
        f"in {time_ms:.1f} ms" + (f"; {table.meta['reason']}" if table.meta.get("reason") else "")
    )
    if len(table):
        print(f"{'#':>4} {'x_px':>9} {'y_px':>9} {'flux':>10} {'snr':>7} {'sigma_px':>8}  flags")
        for i, row in enumerate(table[:20]):
            names = ",".join(flag_names(int(row["flags"]))) or "-"
            print(
                f"{i:>4} {row['x_px']:9.3f} {row['y_px']:9.3f} {row['flux']:10.1f} "
                f"{row['snr']:7.1f} {row['sigma_px']:8.4f}  {names}"
            )
        if len(table) > 20:
            print(f"... {len(table) - 20} more" + (f" in {args.out}" if args.out else ""))
    if args.out:
        print(f"wrote {args.out}")
    return 0
