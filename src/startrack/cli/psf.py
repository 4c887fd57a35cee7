"""``startrack psf fit``: an empirical PSF from the stars of frames, as a PSF grid FITS file."""

from __future__ import annotations

import argparse

from startrack.cli._common import positive_float, positive_int, print_json

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "psf",
        help="build PSFs from frames (empirical PSF)",
        description="PSF tools: 'fit' builds an empirical PSF from the stars of frames.",
    )
    psub = p.add_subparsers(dest="psf_command", metavar="SUBCOMMAND", required=True)
    fit = psub.add_parser(
        "fit",
        help="fit an empirical (effective) PSF to the isolated stars of frames",
        description=(
            "Detect the stars of each FRAME, keep the clean, bright, isolated ones and "
            "build their effective (pixel-integrated, oversampled) PSF; with "
            "--grid-nodes N, one PSF per zone of an N x N grid over the detector. "
            "Writes the PSF grid FITS layout that 'startrack render --psf FILE.fits' reads."
        ),
    )
    fit.add_argument("frames", nargs="+", metavar="FRAME", help="frames of one camera")
    fit.add_argument("--out", required=True, metavar="psf.fits", help="output PSF grid file")
    fit.add_argument("--oversampling", type=positive_int, default=4, help="samples per pixel (4)")
    fit.add_argument(
        "--grid-nodes", type=positive_int, default=1, help="zones per axis of the grid (1)"
    )
    fit.add_argument(
        "--size-px", type=positive_int, default=None, help="cutout size, px (from the width)"
    )
    fit.add_argument(
        "--min-snr", type=positive_float, default=30.0, help="least star SNR used (30)"
    )
    fit.add_argument(
        "--min-stars", type=positive_int, default=10, help="least stars per zone (10)"
    )
    fit.add_argument(
        "--builder",
        choices=("lsq", "epsfbuilder"),
        default="lsq",
        help="least-squares B-spline ePSF (default) or photutils' EPSFBuilder",
    )
    fit.add_argument("--no-progress", action="store_true", help="no progress bar")
    fit.add_argument("--json", action="store_true", help="print a JSON summary")
    fit.set_defaults(func=_run_fit)


def _run_fit(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from startrack.centroid import read_image
    from startrack.errors import ConfigError, FrameIOError
    from startrack.fileio import check_writable_dir
    from startrack.pipeline._cluster import progress_enabled
    from startrack.render.psf.empirical import fit_empirical_psf
    from startrack.render.psf.grid_file import write_psf_fits

    out = Path(args.out)
    if out.suffix.lower() not in (".fits", ".fit", ".fts"):
        raise ConfigError(f"--out must be a .fits file, got {args.out!r}")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise FrameIOError(f"cannot write {out}: directory {parent} does not exist")
    check_writable_dir(parent)
    frames = [read_image(path) for path in args.frames]  # every file read before the fit
    show = progress_enabled(False if args.no_progress else None)
    with tqdm(total=len(frames), unit="frame", desc="psf fit", disable=not show) as bar:
        result = fit_empirical_psf(
            frames,
            oversampling=args.oversampling,
            grid_nodes=args.grid_nodes,
            size_px=args.size_px,
            min_snr=args.min_snr,
            min_stars=args.min_stars,
            builder=args.builder,
            progress=bar.update,
        )
    header = {"NFRAMES": result.n_frames, "NSTARS": int(result.n_stars.sum())}
    write_psf_fits(result.psf, out, header=header)
    summary = {
        "out": str(out),
        "n_frames": result.n_frames,
        "n_stars": result.n_stars.tolist(),
        "grid_nodes": args.grid_nodes,
        "oversampling": args.oversampling,
        "size_px": result.size_px,
        "builder": args.builder,
        "chi2_per_pixel": result.chi2_per_pixel.tolist(),
        "width_px": [float(w) for w in result.psf.node_width_px],
    }
    if args.json:
        print_json(summary)
    else:
        print(
            f"wrote {out}: {args.grid_nodes}x{args.grid_nodes} empirical PSF(s) from "
            f"{int(result.n_stars.sum())} stars in {result.n_frames} frame(s), "
            f"{result.size_px} px cutouts at {args.oversampling}/px"
        )
    return 0
