"""One check per kind of option: finite numbers, named choices, lookup tables.

Every stage validates its settings the same way and says so in one line:
what was wrong with which option, and what is allowed (``f_mm must be finite
and > 0, got -1.0``; ``unknown tracking 'yes'; allowed: auto, on, off``).
The error class is the caller's (a ``ConfigError`` for a setting, a
``CameraError`` for a camera field ...).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from startrack.errors import ConfigError

__all__ = ["check_choice", "check_finite", "check_table"]


def check_finite(
    name: str,
    value: Any,
    *,
    low: float | None = None,
    strict: bool = False,
    array: bool = False,
    error: type[Exception] = ConfigError,
) -> Any:
    """``value`` if it is finite and, with ``low``, ``>= low`` (``> low`` if ``strict``).

    A number comes back as a ``float``; with ``array``, any array-like comes
    back as a float64 array checked element by element.  Otherwise raises
    ``error`` naming ``name`` (also for a value that is not a number at all).
    """
    try:
        arr: NDArray[np.float64] | None = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or value is None or (arr.ndim > 0 and not array):
        raise error(f"{name} must be a number, got {value!r}")
    ok = np.isfinite(arr)
    if low is not None:
        ok &= arr > low if strict else arr >= low
    if not np.all(ok):
        bound = "" if low is None else f" and {'>' if strict else '>='} {low:g}"
        got = f", got {value!r}" if arr.ndim == 0 else ""
        raise error(f"{name} must be finite{bound}{got}")
    return float(arr) if arr.ndim == 0 else arr


def check_choice(
    what: str, value: Any, allowed: Iterable[Any], *, error: type[Exception] = ConfigError
) -> Any:
    """``value`` if it is one of ``allowed``, else raises ``error``.

    The message is ``unknown {what} 'x'; allowed: a, b``, ``what`` naming the
    option as the user wrote it (``--model``, ``world axes`` ...).
    """
    allowed = tuple(allowed)
    if value not in allowed:
        raise error(f"unknown {what} {value!r}; allowed: {', '.join(map(str, allowed))}")
    return value


def check_table(
    x_name: str,
    x: Iterable[Any],
    y_name: str,
    y: Iterable[Any],
    *,
    x_low: float,
    x_high: float | None = None,
    strict: bool = False,
    unit: str = "",
    error: type[Exception] = ConfigError,
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """A lookup table ``y(x)`` as two float tuples of one length >= 2, ``x`` increasing.

    ``x`` must stay ``>= x_low`` (``> x_low`` if ``strict``) and, with
    ``x_high``, ``<= x_high``; ``unit`` ends the message's range (``" deg"``).
    The caller checks the range of ``y``, which depends on what it is.
    """
    xs = tuple(float(v) for v in x)
    ys = tuple(float(v) for v in y)
    if len(xs) < 2 or len(xs) != len(ys):
        raise error(f"{x_name} and {y_name} must be two tables of the same length >= 2")
    below = xs[0] <= x_low if strict else xs[0] < x_low
    above = x_high is not None and xs[-1] > x_high
    if below or above or any(b <= a for a, b in itertools.pairwise(xs)):
        if x_high is None:
            allowed = f"increase and be {'>' if strict else '>='} {x_low:g}{unit}"
        else:
            allowed = f"increase within [{x_low:g}, {x_high:g}]{unit}"
        raise error(f"{x_name} must {allowed}, got {xs}")
    return xs, ys
