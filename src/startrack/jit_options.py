"""numba compile options that several kernel modules share.

:data:`NO_REFCOUNT` compiles a kernel without numba's reference counting (NRT).
Numba increments and decrements, atomically, the count of every array argument,
tuple element and view a compiled function touches; in the per-star centroid
kernels, called some fifteen times a star on 5-15 pixel stamps, that was
13-17 % of their time (perf, round 10). A kernel compiled this way may not
allocate: numba refuses to compile one that does, so the option cannot make a
kernel wrong, only fail to build. ``_nrt`` is numba's own underscored option;
with a numba that lacks it, the kernels compile with reference counting as
before (the results are the same either way).
"""

from __future__ import annotations

from typing import Any

__all__ = ["NO_REFCOUNT"]


def _no_refcount() -> dict[str, Any]:
    try:
        from numba.core.options import DefaultOptions
    except ImportError:  # pragma: no cover - a numba that moved its options
        return {}
    return {"_nrt": False} if hasattr(DefaultOptions, "_nrt") else {}


#: ``numba.njit`` keywords for kernels that allocate nothing (see the module docstring).
NO_REFCOUNT: dict[str, Any] = _no_refcount()
