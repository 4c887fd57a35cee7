"""The sensor's render tables in its camera TOML: ``[photometry]`` and ``[environment]``.

A camera file may carry, beside its ``[camera]`` table (which the camera
loader reads and which ignores the others), the optics' photometry with the
detector's QE curve and the sensor's exclusion angles and baffle PST::

    [camera]
    f_mm = 43.3
    ...

    [photometry]
    f_number = 2.0
    quantum_efficiency = 0.6      # band average: the scale of an A0 star
    colour = "auto"               # or true / false (Hp-only)

    [photometry.qe_curve]
    wavelength_nm = [400, 500, 600, 700, 800, 900]
    qe = [0.28, 0.55, 0.53, 0.38, 0.22, 0.09]

    [environment]
    bodies = true
    stray_light = true
    earth_albedo = 0.3

    [environment.exclusion]
    sun_deg = 45.0
    earth_limb_deg = 25.0
    moon_deg = 15.0

    [environment.pst]
    off_axis_deg = [10, 20, 30, 45, 90, 120]
    pst = [1e-3, 1e-5, 1e-7, 1e-9, 1e-10, 1e-12]

The camera keys must then sit in the ``[camera]`` table (a file with its
camera keys at the top level reads every other table as an unknown camera
key).  Missing tables keep the defaults (:class:`~startrack.render.photometry.Photometry`,
:class:`~startrack.render.environment.Environment`).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from startrack.errors import ConfigError
from startrack.render.colour import QuantumEfficiency
from startrack.render.environment import Environment
from startrack.render.photometry import Photometry
from startrack.sky.exclusion import ExclusionAngles
from startrack.sky.stray_light import PointSourceTransmittance

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["environment_from_mapping", "photometry_from_mapping", "read_render_tables"]


def _check_keys(data: Any, allowed: tuple[str, ...], source: str) -> Mapping[str, Any]:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source} must be a table")
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise ConfigError(
            f"{source}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(allowed)}"
        )
    return data


def photometry_from_mapping(data: Any, *, source: str = "[photometry]") -> Photometry:
    """A :class:`Photometry` from a ``[photometry]`` table (keys as its fields;
    ``qe_curve`` a table of ``wavelength_nm`` and ``qe`` lists)."""
    numbers = ("zero_point_photons_per_s_m2", "f_number", "quantum_efficiency", "transmission")
    data = _check_keys(data, (*numbers, "colour", "qe_curve"), source)
    kw: dict[str, Any] = {k: data[k] for k in (*numbers, "colour") if k in data}
    if "qe_curve" in data:
        curve = data["qe_curve"]
        if not isinstance(curve, Mapping) or set(curve) != {"wavelength_nm", "qe"}:
            raise ConfigError(
                f"{source}: qe_curve must be a table with exactly wavelength_nm and qe lists"
            )
        kw["qe_curve"] = QuantumEfficiency(tuple(curve["wavelength_nm"]), tuple(curve["qe"]))
    try:
        return Photometry(**kw)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: {exc}") from None


def environment_from_mapping(data: Any, *, source: str = "[environment]") -> Environment:
    """An :class:`Environment` from an ``[environment]`` table.

    Keys: ``bodies``, ``stray_light``, ``earth_albedo``, ``earthshine``,
    ``ephemeris``; sub-tables ``exclusion`` (``sun_deg``, ``earth_limb_deg``,
    ``moon_deg``, ``earth_limb_altitude_km``) and ``pst`` (``off_axis_deg``
    and ``pst`` lists).
    """
    scalars = ("bodies", "stray_light", "earth_albedo", "earthshine", "ephemeris")
    data = _check_keys(data, (*scalars, "exclusion", "pst"), source)
    kw: dict[str, Any] = {k: data[k] for k in scalars if k in data}
    try:
        if "exclusion" in data:
            kw["exclusion"] = ExclusionAngles(**dict(data["exclusion"]))
        if "pst" in data:
            table = _check_keys(data["pst"], ("off_axis_deg", "pst"), f"{source} pst")
            kw["pst"] = PointSourceTransmittance(tuple(table["off_axis_deg"]), tuple(table["pst"]))
        return Environment(**kw)
    except (TypeError, KeyError, ValueError) as exc:
        raise ConfigError(f"{source}: {exc}") from None


def read_render_tables(path: str | Path) -> dict[str, Any]:
    """``{"photometry": Photometry | None, "environment": Environment | None}`` of a TOML file.

    Raises
    ------
    ConfigError
        Unreadable or malformed file, or bad values in the tables.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"malformed TOML in {path}: {exc}") from None
    out: dict[str, Any] = {"photometry": None, "environment": None}
    if "photometry" in data:
        out["photometry"] = photometry_from_mapping(
            data["photometry"], source=f"{path} [photometry]"
        )
    if "environment" in data:
        out["environment"] = environment_from_mapping(
            data["environment"], source=f"{path} [environment]"
        )
    return out
