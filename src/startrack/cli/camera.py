"""``startrack camera``: show a camera model."""

from __future__ import annotations

import argparse

from startrack.cli._common import Commands, add_output_flags, load_camera, print_json

__all__ = ["register"]


def register(sub: Commands) -> None:
    csub = sub.add_actions("camera", help="camera models")
    show = csub.add_command("show", _show, help="print a camera model and its derived quantities")
    show.add_argument(
        "--camera",
        metavar="FILE.toml",
        help="camera TOML (default: the seed paper's sensor; 'seed-initial': its initial guess)",
    )
    add_output_flags(show)


def _show(args: argparse.Namespace) -> int:
    cam = load_camera(args.camera)
    derived = {
        "fov_deg": cam.fov_deg,
        "fov_y_deg": cam.fov_y_deg,
        "fov_diagonal_deg": cam.fov_diagonal_deg,
        "plate_scale_arcsec_per_px": cam.plate_scale_arcsec_per_px,
        "principal_point_px": list(cam.principal_point_px),
    }
    if args.json:
        print_json({"camera": cam.to_dict(), "derived": derived})
        return 0
    print(cam.to_toml_string(), end="")
    print(f"# horizontal FOV   {derived['fov_deg']:.4f} deg")
    print(f"# vertical FOV     {derived['fov_y_deg']:.4f} deg")
    print(f"# diagonal FOV     {derived['fov_diagonal_deg']:.4f} deg")
    print(f"# plate scale      {derived['plate_scale_arcsec_per_px']:.4f} arcsec/px")
    px, py = derived["principal_point_px"]
    print(f"# principal point  ({px:.4f}, {py:.4f}) px")
    return 0
