"""``startrack catalog``: query the star catalog."""

from __future__ import annotations

import argparse

import numpy as np

from startrack.cli._common import Commands, add_output_flags, finite_float, print_json

__all__ = ["register"]


def register(sub: Commands) -> None:
    csub = sub.add_actions("catalog", help="query the Hipparcos-2 catalog")
    cone = csub.add_command(
        "cone", _cone, help="stars within a radius of a direction, brightest first"
    )
    cone.add_argument("--ra-deg", type=finite_float, required=True, help="cone centre RA, deg")
    cone.add_argument("--dec-deg", type=finite_float, required=True, help="cone centre Dec, deg")
    cone.add_argument("--radius-deg", type=finite_float, required=True, help="cone radius, deg")
    cone.add_argument("--mag-limit", type=finite_float, default=6.0, help="faintest Hp (6.0)")
    cone.add_argument(
        "--epoch", type=finite_float, default=None, help="Julian year of positions (2026.0)"
    )
    cone.add_argument("--limit", type=int, default=None, help="print at most this many stars")
    add_output_flags(cone)


def _cone(args: argparse.Namespace) -> int:
    from startrack.catalog import Catalog, _epoch_to_jyear
    from startrack.errors import CatalogError

    if not -90.0 <= args.dec_deg <= 90.0:
        raise CatalogError(f"--dec-deg must be within [-90, 90], got {args.dec_deg:g}")
    if not 0.0 <= args.radius_deg <= 180.0:
        raise CatalogError(f"--radius-deg must be within [0, 180], got {args.radius_deg:g}")
    epoch = _epoch_to_jyear(args.epoch)
    cat = Catalog.load(mag_limit=args.mag_limit, epoch_jyear=epoch)
    found = cat.cone(ra_deg=args.ra_deg, dec_deg=args.dec_deg, radius_deg=args.radius_deg)
    n_total = len(found)
    if args.limit is not None:
        found = found[np.arange(min(args.limit, len(found)))]
    stars = [
        {
            "hip": int(h),
            "ra_deg": float(np.degrees(r)),
            "dec_deg": float(np.degrees(d)),
            "mag": float(m),
        }
        for h, r, d, m in zip(found.hip, found.ra_rad, found.dec_rad, found.mag, strict=True)
    ]
    if args.json:
        print_json(
            {
                "ra_deg": args.ra_deg,
                "dec_deg": args.dec_deg,
                "radius_deg": args.radius_deg,
                "mag_limit": args.mag_limit,
                "epoch_jyear": epoch,
                "n_stars": n_total,
                "stars": stars,
            }
        )
        return 0
    print(
        f"# {n_total} stars with Hp <= {args.mag_limit:g} within {args.radius_deg:g} deg of "
        f"(ra {args.ra_deg:g}, dec {args.dec_deg:g}) deg at J{epoch:g}"
    )
    print(f"{'hip':>7} {'ra_deg':>11} {'dec_deg':>11} {'mag':>6}")
    for s in stars:
        print(f"{s['hip']:>7d} {s['ra_deg']:>11.6f} {s['dec_deg']:>11.6f} {s['mag']:>6.2f}")
    return 0
