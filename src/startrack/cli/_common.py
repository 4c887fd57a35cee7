"""Helpers shared by the CLI modules: parser and sub-commands, JSON output, camera, checks."""

from __future__ import annotations

import argparse
import importlib
import inspect
import sys
from collections.abc import Callable, Iterable
from typing import Any

from startrack.checks import check_finite
from startrack.fileio import dumps_json

__all__ = [
    "ArgumentParser",
    "Commands",
    "LazyChoices",
    "add_centroid_method",
    "add_cluster_arguments",
    "add_epoch_argument",
    "add_observer_arguments",
    "add_output_flags",
    "add_vector_argument",
    "args_for",
    "finite_float",
    "load_camera",
    "non_negative_float",
    "non_negative_int",
    "observer_from_args",
    "positive_float",
    "positive_int",
    "print_json",
    "probability",
    "progress_option",
    "require_pinhole",
]


class LazyChoices:
    """A library's list of names as argparse ``choices``, imported when first needed.

    argparse only iterates ``choices`` (help, an invalid choice) and tests
    ``in`` (a given value), so a parser of every command can be built without
    importing the packages that own the lists (``startrack.centroid`` takes
    seconds to import): each name lives once, in its library.
    """

    def __init__(self, module: str, name: str) -> None:
        self.module, self.name = module, name

    def names(self) -> tuple[str, ...]:
        """The list itself (``module.name``)."""
        return tuple(getattr(importlib.import_module(self.module), self.name))

    def __iter__(self):
        return iter(self.names())

    def __contains__(self, value: object) -> bool:
        return value in self.names()


#: ``--method`` / ``--centroid-method`` choices: :data:`startrack.centroid.METHODS`.
_CENTROID_CHOICES = LazyChoices("startrack.centroid.methods", "METHODS")


def print_json(obj: Any) -> None:
    """Machine-readable output on stdout (strict JSON: NaN becomes null)."""
    sys.stdout.write(dumps_json(obj))


def finite_float(text: str) -> float:
    """argparse type: a finite float."""
    return _float_at_least(text)


def _float_at_least(text: str, low: float | None = None, *, strict: bool = False) -> float:
    # The library's one number check, with argparse's error class (exit 2, one line).
    return check_finite("value", text, low=low, strict=strict, error=argparse.ArgumentTypeError)


def _int_at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _int_at_least(text, 1)


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0 (seeds)."""
    return _int_at_least(text, 0)


def non_negative_float(text: str) -> float:
    """argparse type: a finite float >= 0."""
    return _float_at_least(text, 0.0)


def positive_float(text: str) -> float:
    """argparse type: a finite float > 0."""
    return _float_at_least(text, 0.0, strict=True)


def probability(text: str) -> float:
    """argparse type: a probability in [0, 1]."""
    value = finite_float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1], got {text!r}")
    return value


def load_camera(path: str | None, *, default: str = "seed"):
    """A ``--camera`` value: a TOML file of any model, or a name (``seed``, ``seed-initial``).

    See :func:`startrack.camera.load_camera`.
    """
    from startrack.camera import load_camera as _load

    return _load(path, default=default)


def require_pinhole(camera, *, what: str, spec: str | None = None):
    """``camera`` if it is a ``Camera`` (pinhole-radial), else a one-line error (exit 2).

    ``what`` names the command, flag and why (``"calibrate onorbit --initial
    (it estimates f_mm, x0_mm, y0_mm)"``); ``spec`` is the value given.
    """
    from startrack.camera import require_model

    return require_model(camera, what=what, source=spec)


class ArgumentParser(argparse.ArgumentParser):
    """``argparse`` with a one-line error and exit code 2 (no usage dump).

    Its ``add_subparsers`` returns :class:`Commands`.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.register("action", "parsers", Commands)

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


class Commands(argparse._SubParsersAction):
    """The sub-commands of an :class:`ArgumentParser`: what ``register(sub)`` adds to."""

    def add_command(
        self, name: str, run: Callable[[argparse.Namespace], int], *, help: str
    ) -> ArgumentParser:
        """``... NAME``: a parser whose ``args.func`` is ``run``.

        ``help`` is the one line of the parent's listing; the docstring of
        ``run`` (what the command does) is the ``--help`` description, so that
        the text lives once, beside the code it describes.
        """
        p = self.add_parser(name, help=help, description=inspect.getdoc(run))
        p.set_defaults(func=run)
        return p

    def add_actions(self, name: str, *, help: str, description: str | None = None) -> Commands:
        """``... NAME ACTION ...``: a command made of actions, one of which is required.

        Returns the sub-commands to add the actions to; the action's name
        lands in ``args.<name>_command``.
        """
        p = self.add_parser(name, help=help, description=description)
        return p.add_subparsers(dest=f"{name}_command", metavar="ACTION", required=True)


def add_output_flags(
    p: argparse.ArgumentParser,
    *,
    json_help: str = "machine-readable output",
    progress: bool = False,
) -> None:
    """``--no-progress`` (when the command shows ``progress``) and ``--json``.

    Read ``--no-progress`` with :func:`progress_option`.
    """
    if progress:
        p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help=json_help)


def progress_option(args: argparse.Namespace) -> bool | None:
    """The library's ``progress=``: False with ``--no-progress``, else None.

    None is automatic: a bar when stderr is a terminal.
    """
    return False if args.no_progress else None


def add_vector_argument(
    p: argparse._ActionsContainer, flag: str, *, metavar: tuple[str, ...], help: str
) -> None:
    """``FLAG X Y Z``: one finite float per name in ``metavar`` (a vector option)."""
    p.add_argument(flag, type=finite_float, nargs=len(metavar), metavar=metavar, help=help)


def add_centroid_method(p: argparse.ArgumentParser, flag: str, *, help: str | None) -> None:
    """``--method`` / ``--centroid-method``: one of :data:`startrack.centroid.METHODS`, default
    iwcog."""
    # A metavar, so that building the parser does not list (import) the choices.
    help = f"{help}; " if help else ""
    p.add_argument(
        flag,
        choices=_CENTROID_CHOICES,
        default="iwcog",
        metavar="METHOD",
        help=f"{help}one of: %(choices)s (default: %(default)s)",
    )


def add_epoch_argument(p: argparse.ArgumentParser, *, default: str) -> None:
    """``--epoch-jyear``: the catalog's (proper-motion) epoch; ``default`` says which if absent."""
    p.add_argument(
        "--epoch-jyear",
        type=finite_float,
        default=None,
        help=f"catalog (proper-motion) epoch, Julian year (default: {default})",
    )


def args_for(args: argparse.Namespace, names: Iterable[str]) -> dict[str, Any]:
    """``{name: args.name}``: the flags of ``names`` as keywords of the call they configure."""
    return {name: getattr(args, name) for name in names}


def add_observer_arguments(parser: argparse.ArgumentParser, *, what: str) -> None:
    """``--time``, ``--observer-velocity-km-s``, ``--observer-position-km`` (apparent sky).

    ``what`` completes the help of ``--time`` ("draws stars at their apparent
    directions", "matches against apparent directions"...).
    """
    parser.add_argument(
        "--time",
        metavar="ISO_UTC",
        help=(
            f"mid-exposure time, ISO 8601 UTC (e.g. 2027-03-21T00:00:00): {what} "
            "(parallax, the Sun's light deflection, aberration for Earth's velocity plus "
            "the spacecraft's)"
        ),
    )
    for flag, metavar, what, unit in (
        ("--observer-velocity-km-s", ("VX", "VY", "VZ"), "velocity", "km/s"),
        ("--observer-position-km", ("X", "Y", "Z"), "position", "km"),
    ):
        add_vector_argument(
            parser,
            flag,
            metavar=metavar,
            help=f"spacecraft {what} relative to Earth's centre, GCRS axes, {unit} (needs --time)",
        )


def observer_from_args(args: argparse.Namespace):
    """The :class:`startrack.sky.Observer` of :func:`add_observer_arguments`' flags, or None.

    None when no flag is given (the caller may then read the observer from
    the frame's metadata); an observer without a time means no aberration.
    A velocity or position without ``--time`` is an error (exit 2).
    """
    from startrack.errors import ConfigError
    from startrack.sky import Observer

    time = getattr(args, "time", None)
    velocity = getattr(args, "observer_velocity_km_s", None)
    position = getattr(args, "observer_position_km", None)
    if time is None:
        if velocity is not None or position is not None:
            raise ConfigError(
                "--observer-velocity-km-s and --observer-position-km need --time (Earth's "
                "motion at that time is most of the aberration)"
            )
        return None
    return Observer(time=time, gcrs_position_km=position, gcrs_velocity_km_s=velocity)


def add_cluster_arguments(p: argparse.ArgumentParser, *, scheduler_note: str = "") -> None:
    """``--workers K`` | ``--scheduler ADDR`` (mutually exclusive) of the Dask commands."""
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        metavar="K",
        help="worker processes (K > 1 starts a local Dask cluster; default 1: this process)",
    )
    g.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="use a running Dask scheduler" + (f" ({scheduler_note})" if scheduler_note else ""),
    )
