"""The tables of a scenario file, each read and checked into a frozen dataclass.

One small reader (:class:`TableReader`) checks names and values so that every
table says, in one line, which key was wrong and what is allowed.  The
tables: ``[time]`` :class:`TimeConfig`, ``[orbit]`` (:func:`read_orbit`),
``[attitude]`` :class:`AttitudeConfig`, ``[sensor]`` :class:`SensorConfig`,
``[thermal]`` :class:`ThermalConfig`, ``[tracking]`` (the pipeline's
:class:`~startrack.pipeline.run.tracking.TrackingConfig` plus the gyro),
``[report]``, ``[calibration]`` and ``[environment]``.  ``docs/scenario.md``
lists every key.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from startrack.errors import ConfigError

__all__ = [
    "AttitudeConfig",
    "CalibrationConfig",
    "EnvironmentConfig",
    "ReportConfig",
    "SensorConfig",
    "TableReader",
    "ThermalConfig",
    "TimeConfig",
]

_MISSING = object()


class TableReader:
    """Typed access to one TOML table; unknown keys are refused up front.

    Parameters
    ----------
    where : str
        The table's name for messages (``[sensor]``).
    data : mapping
        The table.
    allowed : iterable of str
        Every key the table may hold.
    """

    def __init__(self, where: str, data: Any, allowed: Any) -> None:
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise ConfigError(f"{where} must be a table of keys, got {data!r}")
        self.where = where
        self.data = dict(data)
        self.allowed = tuple(allowed)
        unknown = sorted(set(self.data) - set(self.allowed))
        if unknown:
            raise ConfigError(
                f"{where}: unknown key(s) {', '.join(unknown)}; allowed: "
                f"{', '.join(sorted(self.allowed))}"
            )

    def has(self, key: str) -> bool:
        return key in self.data

    def _get(self, key: str, default: Any) -> Any:
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise ConfigError(f"{self.where}: missing key {key}")
        return default

    def number(
        self,
        key: str,
        default: Any = _MISSING,
        *,
        low: float | None = None,
        high: float | None = None,
        positive: bool = False,
    ) -> float:
        value = self._get(key, default)
        if value is None:
            return None  # type: ignore[return-value]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{self.where}: {key} must be a number, got {value!r}")
        value = float(value)
        bad = (
            not math.isfinite(value)
            or (positive and value <= 0)
            or (low is not None and value < low)
            or (high is not None and value > high)
        )
        if bad:
            rng = "> 0" if positive else ""
            if low is not None or high is not None:
                rng = f"within [{'-inf' if low is None else f'{low:g}'}, "
                rng += f"{'inf' if high is None else f'{high:g}'}]"
            raise ConfigError(
                f"{self.where}: {key} must be finite{' ' + rng if rng else ''}, got {value!r}"
            )
        return value

    def integer(self, key: str, default: Any = _MISSING, *, low: int = 0) -> int:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ConfigError(f"{self.where}: {key} must be an integer >= {low}, got {value!r}")
        return int(value)

    def text(self, key: str, default: Any = _MISSING, *, choices: Any = None) -> str:
        value = self._get(key, default)
        if value is None:
            return None  # type: ignore[return-value]
        if not isinstance(value, str):
            raise ConfigError(f"{self.where}: {key} must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise ConfigError(
                f"{self.where}: {key} = {value!r} unknown; allowed: {', '.join(choices)}"
            )
        return value

    def flag(self, key: str, default: Any = _MISSING) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            raise ConfigError(f"{self.where}: {key} must be true or false, got {value!r}")
        return value

    def vector(self, key: str, default: Any = _MISSING, *, n: int = 3) -> tuple[float, ...]:
        value = self._get(key, default)
        if value is None:
            return None  # type: ignore[return-value]
        ok = isinstance(value, (list, tuple)) and len(value) == n
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        if not ok or not all(math.isfinite(float(v)) for v in value):
            raise ConfigError(f"{self.where}: {key} must be {n} finite numbers, got {value!r}")
        return tuple(float(v) for v in value)

    def int_list(self, key: str, default: Any = _MISSING) -> tuple[int, ...]:
        value = self._get(key, default)
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value
        ):
            raise ConfigError(
                f"{self.where}: {key} must be a list of frame indices, got {value!r}"
            )
        return tuple(int(v) for v in value)


# ---------------------------------------------------------------------- [time]
@dataclass(frozen=True, kw_only=True)
class TimeConfig:
    """``[time]``: when the sequence starts, how long it lasts, its frame rate.

    Frames are at ``t_s = k / rate_hz`` for ``k = 0 .. n_frames - 1`` (mid-exposure),
    ``n_frames = floor(duration_s * rate_hz)``, on a uniform (TAI) clock from
    ``start_utc``.
    """

    start_utc: str
    duration_s: float
    rate_hz: float

    @classmethod
    def read(cls, data: Any) -> TimeConfig:
        r = TableReader("[time]", data, ("start_utc", "duration_s", "rate_hz"))
        start = r.text("start_utc")
        from startrack.sky.timescale import as_time

        as_time(start)  # an unreadable date fails here
        cfg = cls(
            start_utc=start,
            duration_s=r.number("duration_s", positive=True),
            rate_hz=r.number("rate_hz", positive=True),
        )
        if cfg.n_frames < 1:
            raise ConfigError(
                f"[time]: duration_s * rate_hz = {cfg.duration_s * cfg.rate_hz:g} gives no frame"
            )
        return cfg

    @property
    def n_frames(self) -> int:
        return math.floor(self.duration_s * self.rate_hz + 1e-9)

    @property
    def interval_s(self) -> float:
        return 1.0 / self.rate_hz

    def t_s(self) -> np.ndarray:
        """Frame times from the start, s."""
        return np.arange(self.n_frames, dtype=np.float64) / self.rate_hz


# ---------------------------------------------------------------------- [attitude]
_LAW_KEYS = {
    "inertial": ("ra_deg", "dec_deg", "roll_deg", "frame"),
    "nadir": (),
    "sun-pointing": ("sun_axis_body", "secondary_axis_body", "secondary_target"),
    "slew": (
        "ra_deg",
        "dec_deg",
        "roll_deg",
        "frame",
        "rate_deg_per_s",
        "start_s",
        "axis",
        "to_ra_deg",
        "to_dec_deg",
        "to_roll_deg",
    ),
    "spin": ("ra_deg", "dec_deg", "roll_deg", "frame", "axis", "rate_deg_per_s"),
    "file": ("file", "frame"),
}
_JITTER_KEYS = ("jitter_rate_psd_rad2_per_s2_per_hz", "jitter_correlation_s")


@dataclass(frozen=True, kw_only=True)
class AttitudeConfig:
    """``[attitude]``: the law (see :mod:`startrack.scenario.laws`) and the jitter."""

    law: Any
    jitter_rate_psd_rad2_per_s2_per_hz: float = 0.0
    jitter_correlation_s: float = 10.0

    @classmethod
    def read(cls, data: Any, *, base_dir: Path, start_utc: str) -> AttitudeConfig:
        from startrack.scenario import laws

        data = {} if data is None else data
        name = data.get("law") if isinstance(data, Mapping) else None
        if name not in laws.LAWS:
            raise ConfigError(
                f"[attitude]: law = {name!r} unknown; allowed: {', '.join(laws.LAWS)}"
            )
        keys = _LAW_KEYS[name]
        r = TableReader(f"[attitude] law {name!r}", data, ("law", *keys, *_JITTER_KEYS))
        kw: dict[str, Any] = {}
        for key in keys:
            if not r.has(key):
                continue
            if key in ("frame", "secondary_target"):
                kw[key] = r.text(key)
            elif key in ("axis", "sun_axis_body", "secondary_axis_body"):
                kw[key] = r.vector(key)
            elif key == "file":
                continue
            else:
                kw[key] = r.number(key)
        classes = {
            "inertial": laws.InertialLaw,
            "nadir": laws.NadirLaw,
            "sun-pointing": laws.SunPointingLaw,
            "slew": laws.SlewLaw,
            "spin": laws.SpinLaw,
        }
        if name == "file":
            law = _read_attitude_file(
                r.text("file"), base_dir, frame=kw.get("frame", "sensor"), start_utc=start_utc
            )
        else:
            law = classes[name](**kw)
        return cls(
            law=law,
            jitter_rate_psd_rad2_per_s2_per_hz=r.number(
                "jitter_rate_psd_rad2_per_s2_per_hz", 0.0, low=0.0
            ),
            jitter_correlation_s=r.number("jitter_correlation_s", 10.0, positive=True),
        )


def _read_attitude_file(name: str, base_dir: Path, *, frame: str, start_utc: str):
    """A ``file`` law from a CSV/ECSV of ``t_s`` (or ``time_utc``) and ``qx, qy, qz, qw``."""
    from astropy.table import Table

    from startrack.scenario.laws import FileLaw

    path = Path(name) if Path(name).is_absolute() else base_dir / name
    if not path.is_file():
        raise ConfigError(f"[attitude] file: not found: {path}")
    fmt = "ascii.ecsv" if path.suffix.lower() == ".ecsv" else "ascii.csv"
    try:
        table = Table.read(path, format=fmt)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"[attitude] file {path}: unreadable ({exc})") from None
    names = set(table.colnames)
    if not {"qx", "qy", "qz", "qw"} <= names or not names & {"t_s", "time_utc"}:
        raise ConfigError(
            f"[attitude] file {path}: needs columns t_s (or time_utc) and qx, qy, qz, qw; "
            f"found {', '.join(table.colnames)}"
        )
    q = np.stack([np.asarray(table[c], float) for c in ("qx", "qy", "qz", "qw")], -1)
    if "t_s" in names:
        t = np.asarray(table["t_s"], float)
    else:
        from astropy.time import Time

        try:
            times = Time([str(v) for v in table["time_utc"]], scale="utc")
        except ValueError as exc:
            raise ConfigError(f"[attitude] file {path}: bad time_utc ({exc})") from None
        t = np.asarray((times - Time(start_utc, scale="utc")).sec, dtype=np.float64)
    return FileLaw(t_s=tuple(t), q_xyzw=tuple(map(tuple, q)), frame=frame, path=str(path))


# ---------------------------------------------------------------------- [sensor]
_SENSOR_KEYS = (
    "camera",
    "mount_euler_deg",
    "mount_misalignment_deg",
    "exposure_s",
    "centroid_noise_px",
    "psf_sigma_px",
    "mag_limit",
    "sun_exclusion_deg",
    "earth_exclusion_deg",
    "moon_exclusion_deg",
    "earth_limb_altitude_km",
    "max_rate_deg_per_s",
    "render",
)


@dataclass(frozen=True, kw_only=True, eq=False)
class SensorConfig:
    """``[sensor]``: the star tracker, its mount and its limits.

    Attributes
    ----------
    camera : CameraModel
        The true camera (``"seed"``, ``"seed-initial"`` or a camera TOML).
    mount_euler_deg : (3,) floats
        Intrinsic x-y-z angles, deg:
        ``R_body_from_sensor = Rotation.from_euler("XYZ", angles, degrees=True)``.
    mount_misalignment_deg : (3,) floats
        The real sensor's rotation from its nominal mount, a rotation vector in
        sensor axes, deg: the estimate differs from the nominal truth by this
        rotation (``R_est R_true^T``), so it appears as the attitude bias.
    exposure_s, centroid_noise_px, psf_sigma_px, mag_limit : float
    exclusion : ExclusionAngles
    max_rate_deg_per_s : float
        Above this body rate the sensor gives no attitude (cause ``rate``).
    render : dict
        Flat render settings of the image level (``docs/hardware.md``).
    """

    camera: Any
    mount_euler_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mount_misalignment_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    exposure_s: float = 0.1
    centroid_noise_px: float = 0.1
    psf_sigma_px: float = 1.0
    mag_limit: float = 5.5
    exclusion: Any = None
    max_rate_deg_per_s: float = 2.0
    render: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def read(cls, data: Any, *, base_dir: Path) -> SensorConfig:
        from startrack.camera import load_camera
        from startrack.hardware.sim_options import render_config
        from startrack.sky.exclusion import ExclusionAngles

        r = TableReader("[sensor]", data, _SENSOR_KEYS)
        spec = r.text("camera", "seed")
        if spec not in ("seed", "seed-default", "seed-initial", "seed-initial-guess"):
            path = Path(spec)
            spec = str(path if path.is_absolute() else base_dir / path)
        camera = load_camera(spec)
        render = r.data.get("render", {})
        if not isinstance(render, Mapping):
            raise ConfigError(
                f"[sensor] render must be a table of render settings, got {render!r}"
            )
        for key in ("exposure_s", "psf_sigma_px", "mag_limit_mag", "epoch_jyear"):
            if key in render:
                raise ConfigError(
                    f"[sensor.render] {key}: set by the scenario "
                    "([sensor] exposure_s, psf_sigma_px, the time)"
                )
        render_config(camera, render)  # unknown settings fail here
        ex = ExclusionAngles(
            sun_deg=r.number("sun_exclusion_deg", 45.0, low=0.0, high=180.0),
            earth_limb_deg=r.number("earth_exclusion_deg", 25.0, low=0.0, high=180.0),
            moon_deg=r.number("moon_exclusion_deg", 15.0, low=0.0, high=180.0),
            earth_limb_altitude_km=r.number("earth_limb_altitude_km", 100.0, low=0.0),
        )
        return cls(
            camera=camera,
            mount_euler_deg=r.vector("mount_euler_deg", (0.0, 0.0, 0.0)),
            mount_misalignment_deg=r.vector("mount_misalignment_deg", (0.0, 0.0, 0.0)),
            exposure_s=r.number("exposure_s", 0.1, low=0.0),
            centroid_noise_px=r.number("centroid_noise_px", 0.1, low=0.0),
            psf_sigma_px=r.number("psf_sigma_px", 1.0, positive=True),
            mag_limit=r.number("mag_limit", 5.5),
            exclusion=ex,
            max_rate_deg_per_s=r.number("max_rate_deg_per_s", 2.0, positive=True),
            render=dict(render),
        )

    @property
    def r_body_from_sensor(self):
        """The nominal mount (scipy Rotation)."""
        from scipy.spatial.transform import Rotation

        return Rotation.from_euler("XYZ", self.mount_euler_deg, degrees=True)

    @property
    def misalignment(self):
        """``R_real_from_nominal`` of the sensor frame (scipy Rotation)."""
        from scipy.spatial.transform import Rotation

        return Rotation.from_rotvec(np.radians(self.mount_misalignment_deg))


# ---------------------------------------------------------------------- [thermal]
_THERMAL_KEYS = {
    "linear": ("f_mm_per_orbit", "x0_mm_per_orbit", "y0_mm_per_orbit"),
    "sinusoid": ("f_amplitude_mm", "x0_amplitude_mm", "y0_amplitude_mm", "period_s", "phase_deg"),
}


@dataclass(frozen=True, kw_only=True)
class ThermalConfig:
    """``[thermal]``: drift of ``f_mm, x0_mm, y0_mm`` during the sequence.

    ``linear``: ``p(t) = p0 + rate * t / T_orbit`` (``*_mm_per_orbit``);
    ``sinusoid``: ``p(t) = p0 + A sin(2 pi t / period_s + phase)`` (``*_amplitude_mm``,
    ``period_s`` default the orbital period, ``phase_deg`` default 0).
    """

    profile: str = "none"
    f_mm: float = 0.0
    x0_mm: float = 0.0
    y0_mm: float = 0.0
    period_s: float | None = None
    phase_deg: float = 0.0

    @classmethod
    def read(cls, data: Any) -> ThermalConfig:
        if not data:
            return cls()
        profile = data.get("profile") if isinstance(data, Mapping) else None
        if profile not in _THERMAL_KEYS:
            raise ConfigError(
                f"[thermal]: profile = {profile!r} unknown; allowed: {', '.join(_THERMAL_KEYS)}"
            )
        r = TableReader(
            f"[thermal] profile {profile!r}", data, ("profile", *_THERMAL_KEYS[profile])
        )
        if profile == "linear":
            return cls(
                profile=profile,
                f_mm=r.number("f_mm_per_orbit", 0.0),
                x0_mm=r.number("x0_mm_per_orbit", 0.0),
                y0_mm=r.number("y0_mm_per_orbit", 0.0),
            )
        return cls(
            profile=profile,
            f_mm=r.number("f_amplitude_mm", 0.0),
            x0_mm=r.number("x0_amplitude_mm", 0.0),
            y0_mm=r.number("y0_amplitude_mm", 0.0),
            period_s=r.number("period_s", None, positive=True),
            phase_deg=r.number("phase_deg", 0.0),
        )

    @property
    def active(self) -> bool:
        return self.profile != "none" and any((self.f_mm, self.x0_mm, self.y0_mm))

    def offsets_mm(self, t_s: np.ndarray, *, orbit_period_s: float) -> dict[str, np.ndarray]:
        """``{"f_mm", "x0_mm", "y0_mm"}`` -> change from the nominal at ``t_s``, mm."""
        t = np.asarray(t_s, dtype=np.float64)
        if not self.active:
            shape = np.zeros_like(t)
        elif self.profile == "linear":
            shape = t / orbit_period_s
        else:
            period = self.period_s or orbit_period_s
            shape = np.sin(2.0 * np.pi * t / period + math.radians(self.phase_deg))
        return {
            "f_mm": self.f_mm * shape,
            "x0_mm": self.x0_mm * shape,
            "y0_mm": self.y0_mm * shape,
        }

    def max_rate_mm_per_s(self, *, orbit_period_s: float) -> dict[str, float]:
        """Largest rate of change of each parameter, mm/s."""
        if not self.active:
            return {"f_mm": 0.0, "x0_mm": 0.0, "y0_mm": 0.0}
        if self.profile == "linear":
            k = 1.0 / orbit_period_s
        else:
            k = 2.0 * math.pi / (self.period_s or orbit_period_s)
        return {n: abs(getattr(self, n)) * k for n in ("f_mm", "x0_mm", "y0_mm")}


# ---------------------------------------------------------------------- small tables
@dataclass(frozen=True, kw_only=True)
class ReportConfig:
    """``[report]``: ``low_pass_s``, the low-frequency error's cut (default 60 s)."""

    low_pass_s: float = 60.0

    @classmethod
    def read(cls, data: Any) -> ReportConfig:
        r = TableReader("[report]", data, ("low_pass_s",))
        return cls(low_pass_s=r.number("low_pass_s", 60.0, positive=True))


@dataclass(frozen=True, kw_only=True)
class CalibrationConfig:
    """``[calibration]``: the on-orbit calibration ``--calibrate`` runs.

    ``method`` (default ``ekf``), ``initial_camera`` (``"nominal"``: the
    sensor's camera at the start, before drift; ``seed-initial`` or a camera
    TOML), ``process_noise``: ``"auto"`` (random walk sized to the thermal
    profile's rate, see ``docs/scenario.md``) or a table ``{f_mm = ..., x0_mm = ...}``
    of per-frame 1-sigma steps, mm.
    """

    method: str = "ekf"
    initial_camera: str = "nominal"
    process_noise: Any = "auto"

    @classmethod
    def read(cls, data: Any) -> CalibrationConfig:
        from startrack.calibrate.onorbit import METHODS

        r = TableReader("[calibration]", data, ("method", "initial_camera", "process_noise"))
        noise = r.data.get("process_noise", "auto")
        if noise != "auto":
            sub = TableReader("[calibration] process_noise", noise, ("f_mm", "x0_mm", "y0_mm"))
            noise = {k: sub.number(k, low=0.0) for k in sub.data}
        return cls(
            method=r.text("method", "ekf", choices=METHODS),
            initial_camera=r.text("initial_camera", "nominal"),
            process_noise=noise,
        )


@dataclass(frozen=True, kw_only=True)
class EnvironmentConfig:
    """``[environment]``: ``stray_light`` (default true; image level) and ``aberration``.

    ``aberration`` (default true): the frames see the apparent sky of the
    spacecraft (parallax, the Sun's light deflection, aberration for Earth's
    plus the orbital velocity) and identification corrects it with the same
    observer; false: both use catalog directions.
    """

    stray_light: bool = True
    aberration: bool = True

    @classmethod
    def read(cls, data: Any) -> EnvironmentConfig:
        r = TableReader("[environment]", data, ("stray_light", "aberration"))
        return cls(stray_light=r.flag("stray_light", True), aberration=r.flag("aberration", True))
