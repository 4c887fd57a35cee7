"""Entry point of the ``startrack`` command.

Each stage module in this package exposes ``register(sub)``, which adds its
subcommand(s) to ``sub`` (:class:`startrack.cli._common.Commands`) with
``sub.add_command(name, func, help=...)``: ``func`` is ``args -> int`` (the
exit code) and its docstring the command's description.  Heavy imports
happen inside the handlers so that ``startrack --help`` stays fast.

Errors a user can cause (bad flags, files, values) end the process with exit
code 2 and one line on stderr, never a traceback.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

from startrack._version import __version__
from startrack.cli import (
    calibrate,
    camera,
    catalog,
    centroid,
    demo,
    hardware,
    identify,
    pipeline,
    psf,
    render,
    scenario,
    twin,
    warmup,
)
from startrack.cli._common import ArgumentParser
from startrack.errors import StartrackError

__all__ = ["ArgumentParser", "build_parser", "main"]

# Stage modules, in the order they appear in --help.
_COMMAND_MODULES = (
    camera,
    catalog,
    render,
    psf,
    centroid,
    identify,
    calibrate,
    hardware,
    pipeline,
    scenario,
    demo,
    twin,
    warmup,
)


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(
        prog="startrack",
        description="Image-level star tracker simulator and calibration pipeline.",
    )
    parser.add_argument("--version", action="version", version=f"startrack {__version__}")
    sub = parser.add_subparsers(
        dest="command", metavar="COMMAND", parser_class=ArgumentParser, required=True
    )
    for module in _COMMAND_MODULES:
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns (and exits with) the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = args.func(args)
    except KeyboardInterrupt:
        print("startrack: interrupted", file=sys.stderr)
        code = 130
    except BrokenPipeError:
        # Output piped into e.g. `head`: stop quietly, as Unix tools do.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        code = 141
    except (StartrackError, OSError) as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"startrack: error: {message}", file=sys.stderr)
        code = 2
    return int(code or 0)


def _entry() -> None:  # pragma: no cover
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    _entry()
