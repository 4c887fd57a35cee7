"""The on-orbit estimators by name: one registry for the CLI, the pipeline and the studies.

Every estimator has the signature ``estimator(matches, initial, **options) ->
CalibrationResult``; :data:`ESTIMATORS` maps its name (``lse``, ``paper-ekf``,
``ekf``, ``batch``) to an :class:`Estimator` record holding the function, a
one-line description and the keyword options it accepts (read from its
signature, so the registry cannot drift from the code).  :func:`run_method`
runs one by name and rejects an option the estimator does not take, naming
the estimators that do.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from startrack.camera import Camera
from startrack.checks import check_choice
from startrack.errors import ConfigError

from .batch import batch
from .ekf import ekf, paper_ekf
from .lse import lse
from .matches import Matches
from .result import CalibrationResult

__all__ = [
    "ESTIMATORS",
    "METHODS",
    "Estimator",
    "estimators_accepting",
    "get_estimator",
    "run_method",
]


@dataclass(frozen=True)
class Estimator:
    """One on-orbit estimator.

    Attributes
    ----------
    name : str
        Registry name (the CLI's ``--method``).
    function : callable
        ``function(matches, initial, **options) -> CalibrationResult``.
    description : str
        One line for help texts and reports.
    options : tuple of str
        Keyword options ``function`` accepts (from its signature).
    """

    name: str
    function: Callable[..., CalibrationResult]
    description: str
    options: tuple[str, ...]

    def __call__(self, matches: Matches, initial: Camera, **options: Any) -> CalibrationResult:
        unknown = sorted(set(options) - set(self.options))
        if unknown:
            takers = estimators_accepting(unknown[0])
            where = f" ({unknown[0]} is an option of {', '.join(takers)})" if takers else ""
            raise ConfigError(
                f"estimator {self.name!r} takes no option(s) {', '.join(unknown)}{where}; "
                f"allowed: {', '.join(self.options)}"
            )
        return self.function(matches, initial, **options)


def _estimator(name: str, function: Callable[..., CalibrationResult], description: str):
    params = inspect.signature(function).parameters.values()
    options = tuple(p.name for p in params if p.kind is inspect.Parameter.KEYWORD_ONLY)
    return Estimator(name=name, function=function, description=description, options=options)


#: Name -> :class:`Estimator`, in the order the paper's comparison lists them.
ESTIMATORS: Mapping[str, Estimator] = MappingProxyType(
    {
        e.name: e
        for e in (
            _estimator("lse", lse, "per-frame least squares (the paper's baseline)"),
            _estimator("paper-ekf", paper_ekf, "the paper's EKF (eq. 8) as written"),
            _estimator(
                "ekf", ekf, "improved recursive filter: correlated pair noise, gating, drift"
            ),
            _estimator("batch", batch, "robust least squares over all frames at once"),
        )
    }
)
#: Estimator names.
METHODS: tuple[str, ...] = tuple(ESTIMATORS)


def get_estimator(name: str) -> Estimator:
    """The :class:`Estimator` called ``name``.

    Raises
    ------
    ConfigError
        For an unknown name (the message lists the known ones).
    """
    return ESTIMATORS[check_choice("calibration method", name, METHODS)]


def estimators_accepting(option: str) -> tuple[str, ...]:
    """Names of the estimators that take keyword option ``option``."""
    return tuple(name for name, e in ESTIMATORS.items() if option in e.options)


def run_method(
    method: str, matches: Matches, initial: Camera, **options: Any
) -> CalibrationResult:
    """Run the estimator called ``method`` (``lse``, ``paper-ekf``, ``ekf``, ``batch``).

    Parameters
    ----------
    method : str
    matches : Matches
        Identified stars of every frame.
    initial : Camera
        Initial camera (parameters not estimated stay at its values).
    **options
        Keyword options of that estimator (see ``ESTIMATORS[method].options``).

    Raises
    ------
    ConfigError
        Unknown method, or an option that estimator does not take.
    """
    return get_estimator(method)(matches, initial, **options)
