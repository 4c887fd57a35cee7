"""Mission scenarios: orbit, attitude law, sensor mount, frame sequence, performance report.

A scenario file (TOML, ``docs/scenario.md``) says when (``[time]``), where
(``[orbit]``: Keplerian elements with J2 secular drift, or a TLE through
``sgp4``), how the spacecraft points (``[attitude]``: inertial, nadir,
sun-pointing, slew, spin or a file, plus jitter), what the star tracker is
and how it is mounted (``[sensor]``), how its camera drifts (``[thermal]``)
and how the sequence is tracked (``[tracking]``).  :func:`load_scenario`
reads it, :func:`run_scenario` simulates it (point level: truth centroids
plus noise; image level: rendered frames through the pipeline) and
:func:`write_report` writes the performance report in the terms of
ECSS-E-ST-60-20C (bias, low-frequency error, temporal noise per axis;
availability by cause).  :class:`ScenarioSource` is the scenario's frames as
a frame source (``--source scenario:FILE.toml``).
"""

from startrack.scenario.config import LEVELS, Scenario, load_scenario
from startrack.scenario.metrics import analytic_nea_arcsec, error_terms
from startrack.scenario.orbit import KeplerianOrbit, TleOrbit, sun_synchronous_inclination_deg
from startrack.scenario.report import write_report
from startrack.scenario.runner import ScenarioResult, run_scenario, run_scenarios
from startrack.scenario.source import ScenarioSource
from startrack.scenario.sweep import parse_vary, run_sweep
from startrack.scenario.timeline import Timeline, build_timeline

__all__ = [
    "LEVELS",
    "KeplerianOrbit",
    "Scenario",
    "ScenarioResult",
    "ScenarioSource",
    "Timeline",
    "TleOrbit",
    "analytic_nea_arcsec",
    "build_timeline",
    "error_terms",
    "load_scenario",
    "parse_vary",
    "run_scenario",
    "run_scenarios",
    "run_sweep",
    "sun_synchronous_inclination_deg",
    "write_report",
]
