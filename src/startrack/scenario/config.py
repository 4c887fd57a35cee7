"""A mission scenario: the TOML file, checked into one frozen :class:`Scenario`.

:func:`load_scenario` reads a file; :meth:`Scenario.from_dict` a dict (a
path base for relative file names); :meth:`Scenario.with_value` changes one
scalar key (``"attitude.rate_deg_per_s"``), the step of a sweep.  The keys
are a contract (``docs/scenario.md``): names are added, never renamed.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from startrack.errors import ConfigError
from startrack.pipeline.run.tracking import TrackingConfig
from startrack.scenario.orbit import (
    EARTH_RADIUS_KM,
    KEPLERIAN_ELEMENTS,
    KeplerianOrbit,
    TleOrbit,
)
from startrack.scenario.tables import (
    AttitudeConfig,
    CalibrationConfig,
    EnvironmentConfig,
    ReportConfig,
    SensorConfig,
    TableReader,
    ThermalConfig,
    TimeConfig,
)

__all__ = ["LEVELS", "RATE_SOURCES", "Scenario", "load_scenario"]

#: Simulation levels of a scenario run.
LEVELS = ("point", "image")
#: What propagates the tracking prior: the gyro's measured rate, the law's commanded one, or none.
RATE_SOURCES = ("measured", "commanded", "none")
_TABLES = (
    "time",
    "orbit",
    "attitude",
    "sensor",
    "thermal",
    "tracking",
    "report",
    "calibration",
    "environment",
)
_TOP = ("name", "seed", "level", *_TABLES)
# [orbit]: the elements (or altitude_km for the semi-major axis), their epoch and J2.
_KEPLER_KEYS = ("altitude_km", *KEPLERIAN_ELEMENTS, "epoch_utc", "j2")
_TRACKING_KEYS = (
    "enabled",
    "chunk_frames",
    "prior_sigma_deg",
    "rate_sigma_deg_per_s",
    "max_gap_s",
    "rate_source",
    "gyro_noise_deg_per_s",
    "fault_frames",
    "fault_prior_error_deg",
)


@dataclass(frozen=True, kw_only=True, eq=False)
class Scenario:
    """Everything that determines a scenario run (immutable).

    Attributes
    ----------
    name : str
    seed : int
        Master seed: jitter, gyro and centroid noise, pixel noise.
    level : str
        Default simulation level (``point`` or ``image``).
    time, attitude, sensor, thermal, report, calibration, environment
        The tables (:mod:`startrack.scenario.tables`).
    orbit : KeplerianOrbit or TleOrbit
    orbit_offset_s : float
        Seconds from the Keplerian elements' epoch to the scenario start.
    tracking : TrackingConfig
    rate_source : str
        ``measured`` (gyro), ``commanded`` (the law) or ``none``.
    gyro_noise_deg_per_s : float
        Gyro white noise, 1-sigma per axis per frame.
    raw : dict
        The file's content (for sweeps and the report).
    base_dir : Path
        Directory relative file names are read from.
    """

    name: str
    seed: int
    level: str
    time: TimeConfig
    orbit: Any
    orbit_offset_s: float
    attitude: AttitudeConfig
    sensor: SensorConfig
    thermal: ThermalConfig
    tracking: TrackingConfig
    rate_source: str
    gyro_noise_deg_per_s: float
    report: ReportConfig
    calibration: CalibrationConfig
    environment: EnvironmentConfig
    raw: Mapping[str, Any] = field(repr=False)
    base_dir: Path = field(default_factory=Path.cwd, repr=False)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, base_dir: str | os.PathLike = ".") -> Scenario:
        """Check a scenario's tables (file names relative to ``base_dir``).

        Raises
        ------
        ConfigError
            A missing table or key, an unknown key, or a bad value (one line
            naming the table, the key and what is allowed).
        """
        base = Path(base_dir)
        top = TableReader("scenario", data, _TOP)
        for name in ("time", "orbit", "attitude", "sensor"):
            if name not in top.data:
                raise ConfigError(f"scenario: missing table [{name}]")
        time_cfg = TimeConfig.read(top.data["time"])
        orbit, offset = _read_orbit(top.data["orbit"], time_cfg.start_utc)
        sensor = SensorConfig.read(top.data["sensor"], base_dir=base)
        thermal = ThermalConfig.read(top.data.get("thermal"))
        if thermal.active:
            from startrack.camera import require_model

            require_model(sensor.camera, what="[thermal] (it changes f_mm, x0_mm, y0_mm)")
        tracking, rate_source, gyro = _read_tracking(top.data.get("tracking"))
        attitude = AttitudeConfig.read(
            top.data["attitude"], base_dir=base, start_utc=time_cfg.start_utc
        )
        law = attitude.law
        if hasattr(law, "covers") and not law.covers(time_cfg.t_s()):
            raise ConfigError(
                f"[attitude] file {law.path}: its times ({law.t_s[0]:g} to {law.t_s[-1]:g} s "
                f"from the start) do not cover the frames (0 to {time_cfg.t_s()[-1]:g} s)"
            )
        return cls(
            name=top.text("name", "scenario"),
            seed=top.integer("seed", 0),
            level=top.text("level", "point", choices=LEVELS),
            time=time_cfg,
            orbit=orbit,
            orbit_offset_s=offset,
            attitude=attitude,
            sensor=sensor,
            thermal=thermal,
            tracking=tracking,
            rate_source=rate_source,
            gyro_noise_deg_per_s=gyro,
            report=ReportConfig.read(top.data.get("report")),
            calibration=CalibrationConfig.read(top.data.get("calibration")),
            environment=EnvironmentConfig.read(top.data.get("environment")),
            raw=copy.deepcopy(dict(data)),
            base_dir=base,
        )

    # ------------------------------------------------------------------ derived
    @property
    def n_frames(self) -> int:
        return self.time.n_frames

    @property
    def orbit_period_s(self) -> float:
        return float(self.orbit.period_s)

    def with_value(self, key: str, value: Any) -> Scenario:
        """A copy with one key changed: ``"table.key"`` (``"seed"`` at the top).

        Raises
        ------
        ConfigError
            An unknown table, or a value the table refuses.
        """
        raw = copy.deepcopy(dict(self.raw))
        table, sep, name = key.partition(".")
        if not sep:
            if table not in _TOP or table in _TABLES:
                raise ConfigError(f"cannot vary {key!r}: name a key as TABLE.KEY ({_hint()})")
            raw[table] = value
        else:
            if table not in _TABLES or not name:
                raise ConfigError(f"cannot vary {key!r}: unknown table {table!r} ({_hint()})")
            sub = dict(raw.get(table) or {})
            sub[name] = value
            raw[table] = sub
        return Scenario.from_dict(raw, base_dir=self.base_dir)

    def to_dict(self) -> dict[str, Any]:
        """The scenario's keys as given (JSON-ready)."""
        return copy.deepcopy(dict(self.raw))


def _hint() -> str:
    return "e.g. attitude.rate_deg_per_s, sensor.centroid_noise_px, time.rate_hz"


def _read_orbit(data: Any, start_utc: str) -> tuple[Any, float]:
    """``(orbit, seconds from the elements' epoch to the start)`` from ``[orbit]``."""
    if isinstance(data, Mapping) and "tle" in data:
        r = TableReader("[orbit] (tle)", data, ("tle",))
        lines = r.data["tle"]
        if (
            not isinstance(lines, (list, tuple))
            or len(lines) != 2
            or not all(isinstance(x, str) for x in lines)
        ):
            raise ConfigError('[orbit] tle must be two strings ["1 ...", "2 ..."]')
        return TleOrbit(*lines), 0.0
    r = TableReader("[orbit]", data, _KEPLER_KEYS)
    if r.has("altitude_km") == r.has("semi_major_axis_km"):
        raise ConfigError(
            "[orbit]: give altitude_km (above 6378.137 km) or semi_major_axis_km, not both; "
            'or replace the Keplerian keys by tle = ["1 ...", "2 ..."]'
        )
    a = (
        EARTH_RADIUS_KM + r.number("altitude_km", positive=True)
        if r.has("altitude_km")
        else r.number("semi_major_axis_km", positive=True)
    )
    orbit = KeplerianOrbit(
        semi_major_axis_km=a,
        eccentricity=r.number("eccentricity", 0.0, low=0.0, high=0.99),
        inclination_deg=r.number("inclination_deg", low=0.0, high=180.0),
        raan_deg=r.number("raan_deg", 0.0),
        arg_perigee_deg=r.number("arg_perigee_deg", 0.0),
        true_anomaly_deg=r.number("true_anomaly_deg", 0.0),
        j2=r.flag("j2", True),
    )
    offset = 0.0
    if r.has("epoch_utc"):
        from startrack.sky.timescale import as_time

        offset = float((as_time(start_utc) - as_time(r.text("epoch_utc"))).sec)
        if not math.isfinite(offset):
            raise ConfigError("[orbit]: epoch_utc is not a date")
    return orbit, offset


def _read_tracking(data: Any) -> tuple[TrackingConfig, str, float]:
    r = TableReader("[tracking]", data, _TRACKING_KEYS)
    cfg = TrackingConfig(
        enabled=r.flag("enabled", True),
        chunk_frames=r.integer("chunk_frames", 500, low=1),
        prior_sigma_deg=r.number("prior_sigma_deg", 0.1, positive=True),
        rate_sigma_deg_per_s=r.number("rate_sigma_deg_per_s", 0.01, low=0.0),
        max_gap_s=r.number("max_gap_s", 60.0, low=0.0),
        fault_frames=r.int_list("fault_frames", ()),
        fault_prior_error_deg=r.number("fault_prior_error_deg", 10.0, positive=True),
    )
    return (
        cfg,
        r.text("rate_source", "measured", choices=RATE_SOURCES),
        r.number("gyro_noise_deg_per_s", 0.001, low=0.0),
    )


def load_scenario(path: str | os.PathLike) -> Scenario:
    """Read and check a scenario TOML file (relative paths from its directory).

    Raises
    ------
    ConfigError
        Missing or malformed file, or a bad key (see :meth:`Scenario.from_dict`).
    """
    import sys

    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"scenario file not found: {p}")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read scenario {p}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"scenario {p} is not valid TOML: {exc}") from None
    try:
        return Scenario.from_dict(data, base_dir=p.resolve().parent)
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None
