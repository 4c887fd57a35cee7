"""Camera calibration: on orbit (inter-star angles) and on the ground.

On-orbit names (:mod:`startrack.calibrate.onorbit`) are exported here
directly.  Ground-calibration names (:mod:`startrack.calibrate.ground`) are
exported lazily, on first access, so that importing one side never needs the
other; where both define a name (``run_method``), the on-orbit one is kept
here and the ground one stays in :mod:`startrack.calibrate.ground`.
"""

from __future__ import annotations

import importlib
from typing import Any

from startrack.calibrate.onorbit import *  # noqa: F403
from startrack.calibrate.onorbit import __all__ as _onorbit_all

__all__ = list(_onorbit_all)


def _ground_module():
    return importlib.import_module("startrack.calibrate.ground")


def __getattr__(name: str) -> Any:
    if not name.startswith("_"):
        ground = _ground_module()
        if name in ground.__all__:
            return getattr(ground, name)
    raise AttributeError(f"module 'startrack.calibrate' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(__all__) | set(_ground_module().__all__) | set(globals()))
