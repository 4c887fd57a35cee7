"""The option set of simulated frames: ``sim?key=value`` specs, ``--set``, ``--vary``.

One set of names configures :class:`~startrack.hardware.simulated.SimulatedSource`
wherever it is built (``startrack run --source sim?...``, ``startrack dataset
--set/--vary``, ``startrack hardware emulate --source sim?...``, Python):

* how the boresight moves: ``profile, ra_deg, dec_deg, roll_deg,
  rate_deg_per_s=WX,WY,WZ, attitudes=FILE, interval_s``;
* the sequence: ``count, seed``;
* the observer (apparent directions, :class:`startrack.sky.Observer`):
  ``time`` (ISO 8601 UTC of frame 0; frame ``i`` is at ``time + i *
  interval_s``), ``observer_velocity_km_s=VX,VY,VZ`` and
  ``observer_position_km=X,Y,Z`` (the spacecraft relative to Earth's centre,
  GCRS axes; they need ``time``).  Without ``time`` frames have catalog
  directions (no aberration), as before;
* flat render settings (JSON scalars, :func:`render_setting_names`):
  ``exposure_s, mag_limit_mag, smear_step_px, psf_sigma_px,
  psf_field_slope_px_per_deg, rate_{x,y,z}_deg_per_s, epoch_jyear, noiseless``
  and every numeric field of :class:`startrack.render.detector.Detector` and
  :class:`startrack.render.photometry.Photometry`.

:func:`render_config` turns flat settings into a
:class:`startrack.render.RenderConfig` and the render keywords.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

from startrack.errors import ConfigError
from startrack.hardware.source import opt_bool, opt_float, opt_floats, opt_int, take_options

__all__ = [
    "OBSERVER_OPTIONS",
    "PROFILE_OPTIONS",
    "SEQUENCE_OPTIONS",
    "camera_field_names",
    "check_vary",
    "convert_sim_options",
    "render_config",
    "render_setting_names",
    "sim_option_names",
]

# Flat render settings -> where they live in RenderConfig.
_RENDER_TOP = ("exposure_s", "mag_limit_mag", "smear_step_px")
_RENDER_EXTRA = (
    "psf_sigma_px",
    "psf_field_slope_px_per_deg",
    "rate_x_deg_per_s",
    "rate_y_deg_per_s",
    "rate_z_deg_per_s",
    "epoch_jyear",
    "noiseless",
)
#: Options that say how the boresight moves (converter of each).
PROFILE_OPTIONS: Mapping[str, Callable[[Any], Any]] = {
    "profile": str,
    "ra_deg": opt_float,
    "dec_deg": opt_float,
    "roll_deg": opt_float,
    "rate_deg_per_s": opt_floats(3),
    "attitudes": str,
    "interval_s": opt_float,
}
#: Options of the frame sequence rather than of a frame.
SEQUENCE_OPTIONS: Mapping[str, Callable[[Any], Any]] = {"count": opt_int, "seed": opt_int}


def _opt_time(value: Any) -> str:
    """An ISO 8601 UTC time, canonical (``2027-03-21T00:00:00.000Z``)."""
    from startrack.sky import Observer

    if not isinstance(value, str):
        raise ValueError("expected an ISO 8601 UTC time such as 2027-03-21T00:00:00")
    return Observer(time=value).iso_utc


#: Options of the observer: frame 0's time and the spacecraft's geocentric state.
OBSERVER_OPTIONS: Mapping[str, Callable[[Any], Any]] = {
    "time": _opt_time,
    "observer_velocity_km_s": opt_floats(3),
    "observer_position_km": opt_floats(3),
}


def _numeric_fields(cls: type) -> tuple[str, ...]:
    out = []
    for f in dataclasses.fields(cls):
        if not f.init or f.name in ("sensor_seed", "pitch_mm"):
            continue
        default = f.default
        if isinstance(default, bool) or not isinstance(default, (int, float, type(None))):
            continue
        out.append(f.name)
    return tuple(out)


def render_setting_names() -> tuple[str, ...]:
    """Flat names of the render settings (``sim?NAME=``, ``--set``, ``--vary``).

    ``exposure_s, mag_limit_mag, smear_step_px``; ``psf_sigma_px,
    psf_field_slope_px_per_deg`` (Gaussian PSF); ``rate_{x,y,z}_deg_per_s``
    (smear without attitude motion); ``epoch_jyear``; ``noiseless``; and every
    numeric field of :class:`startrack.render.detector.Detector`
    (``read_noise_e``, ``sky_e_per_px_per_s``...) and
    :class:`startrack.render.photometry.Photometry` (``f_number``,
    ``quantum_efficiency``...).
    """
    from startrack.render.detector import Detector
    from startrack.render.photometry import Photometry

    return _RENDER_TOP + _RENDER_EXTRA + _numeric_fields(Detector) + _numeric_fields(Photometry)


def sim_option_names() -> tuple[str, ...]:
    """Every option a ``sim`` spec takes: profile, sequence, observer and render settings."""
    return (*PROFILE_OPTIONS, *SEQUENCE_OPTIONS, *OBSERVER_OPTIONS, *render_setting_names())


def _check_observer(options: Mapping[str, Any], where: str) -> None:
    """Refuse an observer velocity or position without ``time``."""
    given = [k for k in ("observer_velocity_km_s", "observer_position_km") if k in options]
    if given and "time" not in options:
        raise ConfigError(
            f"{where}: {given[0]} needs time=ISO_UTC (Earth's motion at that time is most "
            "of the aberration)"
        )


def convert_sim_options(
    options: Mapping[str, Any], *, where: str = "sim", allow_sequence: bool = True
) -> dict[str, Any]:
    """Convert option values (strings from a spec, or Python/JSON values) and check names.

    Parameters
    ----------
    options : mapping
        Option name -> value.
    where : str
        What the options belong to, for the error message (``sim``, ``--set``).
    allow_sequence : bool
        Whether ``count`` and ``seed`` are allowed (a dataset has its own).

    Returns
    -------
    dict
        Canonical values: floats, bools, strings and 3-tuples.

    Raises
    ------
    ConfigError
        An unknown name (the message lists the allowed ones) or a bad value.
    """
    render = render_setting_names()
    schema: dict[str, Callable[[Any], Any]] = {**PROFILE_OPTIONS, **OBSERVER_OPTIONS}
    if allow_sequence:
        schema.update(SEQUENCE_OPTIONS)
    schema.update({n: (opt_bool if n == "noiseless" else opt_float) for n in render})
    own = sorted(set(schema) - set(render))
    allowed = f"{', '.join(own)}, or a render setting ({', '.join(sorted(render))})"
    out = take_options(where, options, schema, allowed=allowed)
    _check_observer(out, where)
    return out


def camera_field_names(camera: Any) -> tuple[str, ...]:
    """Numeric fields of ``camera`` that ``--vary`` may draw (not the detector size)."""
    return tuple(
        f.name
        for f in dataclasses.fields(camera)
        if f.init
        and f.name not in ("width_px", "height_px")
        and isinstance(getattr(camera, f.name), (int, float))
        and not isinstance(getattr(camera, f.name), bool)
    )


def check_vary(vary: Any, camera: Any) -> tuple[tuple[str, float, float], ...]:
    """Validate ``(name, lo, hi)`` triples: a camera field or a render setting, ``lo <= hi``."""
    import math

    out = tuple((str(n), float(lo), float(hi)) for n, lo, hi in vary)
    cam_fields = camera_field_names(camera)
    render = render_setting_names()
    for name, lo, hi in out:
        if name not in cam_fields and (name not in render or name == "noiseless"):
            raise ConfigError(
                f"--vary {name}: unknown parameter; allowed: camera fields "
                f"({', '.join(cam_fields)}) or render settings "
                f"({', '.join(n for n in render if n != 'noiseless')})"
            )
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise ConfigError(f"--vary {name}: need finite LO <= HI, got {lo:g}:{hi:g}")
    names = [n for n, _, _ in out]
    if len(set(names)) != len(names):
        raise ConfigError(f"--vary names a parameter twice: {', '.join(names)}")
    return out


def render_config(camera: Any, settings: Mapping[str, Any] | None, *, sensor_seed: int = 0):
    """``(RenderConfig, render keywords)`` from flat settings (see :func:`render_setting_names`).

    The detector's pixel pitch is the camera's; ``sensor_seed`` picks the
    fixed pattern (PRNU, DSNU, hot pixels), i.e. which physical sensor.
    The keywords are ``rate_deg_per_s`` (smear), ``epoch_jyear`` and ``noiseless``.
    """
    from startrack.render.detector import Detector
    from startrack.render.photometry import Photometry
    from startrack.render.psf import GaussianPSF
    from startrack.render.renderer import RenderConfig

    settings = dict(settings or {})
    allowed = set(render_setting_names())
    unknown = sorted(set(settings) - allowed)
    if unknown:
        raise ConfigError(
            f"unknown render setting(s) {', '.join(unknown)}; "
            f"allowed: {', '.join(sorted(allowed))}"
        )
    det_names, phot_names = set(_numeric_fields(Detector)), set(_numeric_fields(Photometry))
    det_kw = {k: v for k, v in settings.items() if k in det_names}
    if det_kw.get("adc_bits") is not None:
        det_kw["adc_bits"] = round(det_kw["adc_bits"])
    detector = Detector(pitch_mm=camera.pitch_mm, sensor_seed=int(sensor_seed), **det_kw)
    photometry = Photometry(**{k: v for k, v in settings.items() if k in phot_names})
    psf = GaussianPSF(
        sigma_px=settings.get("psf_sigma_px", 1.0),
        field_slope_px_per_deg=settings.get("psf_field_slope_px_per_deg", 0.0),
    )
    config = RenderConfig(
        psf=psf,
        detector=detector,
        photometry=photometry,
        **{k: settings[k] for k in _RENDER_TOP if k in settings},
    )
    rate = [settings.get(f"rate_{a}_deg_per_s", 0.0) for a in "xyz"]
    keywords = {
        "rate_deg_per_s": rate if any(rate) else None,
        "epoch_jyear": settings.get("epoch_jyear"),
        "noiseless": bool(settings.get("noiseless", False)),
    }
    return config, keywords
