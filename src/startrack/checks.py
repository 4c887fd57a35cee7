"""One check for numeric options (finite, optionally bounded below) and one for named choices.

Every stage validates its numeric settings the same way and says so in one
line: what was wrong with which option, and what is allowed (``f_mm must be
finite and > 0, got -1.0``).  The error class is the caller's (a
``ConfigError`` for a setting, a ``CameraError`` for a camera field ...).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from startrack.errors import ConfigError

__all__ = ["check_choice", "check_finite"]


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
    what: str, value: Any, allowed: Iterable[str], *, error: type[Exception] = ConfigError
) -> Any:
    """``value`` if it is one of ``allowed``, else raises ``error``.

    The message is ``unknown {what} 'x'; allowed: a, b``, ``what`` naming the
    option as the user wrote it (``--model``, ``world axes`` ...).
    """
    allowed = tuple(allowed)
    if value not in allowed:
        raise error(f"unknown {what} {value!r}; allowed: {', '.join(allowed)}")
    return value
