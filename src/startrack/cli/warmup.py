"""``startrack warmup``: compile the numba kernels (cached on disk) and report the time."""

from __future__ import annotations

import argparse
import sys

from startrack.cli._common import Commands, add_output_flags, print_json

__all__ = ["register"]


def register(sub: Commands) -> None:
    p = sub.add_command(
        "warmup",
        _warmup,
        help="compile the compiled kernels once (cached on disk) and report the time",
    )
    p.add_argument(
        "--fresh",
        action="store_true",
        help="delete startrack's cached kernels first and compile them all again (after "
        "editing a kernel module, or an upgrade over an old install: numba keys each "
        "cached kernel to its own source file only)",
    )
    add_output_flags(p, json_help="seconds per stage on stdout, as JSON")


def _warmup(args: argparse.Namespace) -> int:
    """Compile every numba kernel on small synthetic frames, or load it from numba's on-disk cache
    when it was compiled before; the time goes to stderr. The first run after an install pays
    the compilation; later runs take well under a second.
    """
    from startrack.warmup import clear_kernel_cache, warm_up

    if args.fresh:
        n = clear_kernel_cache()
        print(f"startrack: deleted {n} cached kernel files", file=sys.stderr)
    seconds = warm_up()
    parts = ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items())
    print(
        f"startrack: compiled kernels ready in {sum(seconds.values()):.1f} s ({parts}; "
        "compiled once, then loaded from the disk cache)",
        file=sys.stderr,
    )
    if args.json:
        print_json({"seconds": seconds, "total_s": sum(seconds.values())})
    return 0
