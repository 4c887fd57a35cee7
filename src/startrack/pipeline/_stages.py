"""Thin, uniform calls into the stages (render, centroid, identify, calibrate).

The pipeline talks to each stage only through these functions, so a change of
a stage's signature is absorbed in one place.  Expensive per-process state
(the identification database) is cached per worker process.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from startrack.camera import Camera
from startrack.errors import ConfigError

__all__ = [
    "calibrate",
    "find_stars",
    "identification_database",
    "identify",
    "render_config",
    "render_frame",
    "render_setting_names",
]


# ---------------------------------------------------------------------- render
# Flat render settings (JSON scalars) -> where they live in RenderConfig.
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
    """Flat names of the render settings that ``--vary`` and ``render=`` may set.

    ``exposure_s, mag_limit_mag, smear_step_px``; ``psf_sigma_px,
    psf_field_slope_px_per_deg`` (Gaussian PSF); ``rate_{x,y,z}_deg_per_s``
    (smear); ``epoch_jyear``; ``noiseless``; and every numeric field of
    :class:`startrack.render.detector.Detector` (``read_noise_e``,
    ``sky_e_per_px_per_s``...) and :class:`startrack.render.photometry.Photometry`
    (``f_number``, ``quantum_efficiency``...).
    """
    from startrack.render.detector import Detector
    from startrack.render.photometry import Photometry

    return _RENDER_TOP + _RENDER_EXTRA + _numeric_fields(Detector) + _numeric_fields(Photometry)


def render_config(camera: Camera, settings: Mapping[str, Any] | None, *, sensor_seed: int = 0):
    """Build ``(RenderConfig, render keywords)`` from flat settings (see above)."""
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


def render_frame(
    camera: Camera,
    attitude: Rotation,
    *,
    rng: np.random.Generator,
    sensor_seed: int = 0,
    settings: Mapping[str, Any] | None = None,
):
    """Render one frame (``startrack.render.render_frame``) from flat settings."""
    from startrack.render.renderer import render_frame as _render_frame

    config, keywords = render_config(camera, settings, sensor_seed=sensor_seed)
    return _render_frame(camera, attitude, config=config, rng=rng, **keywords)


# ---------------------------------------------------------------------- centroid
def find_stars(frame_or_image: Any, **options: Any):
    """Centroids of a frame (``startrack.centroid.find_stars``), brightest first.

    A :class:`~startrack.frames.Frame` is passed whole: the centroider takes
    its gain (shot noise in the uncertainties) and saturation level from it.
    """
    from startrack.centroid import find_stars as _find_stars

    return _find_stars(frame_or_image, **options)


# ---------------------------------------------------------------------- identify
def identification_database(camera: Camera) -> Any:
    """The pair database for a camera (kept in memory per process by the stage)."""
    from startrack.identify import default_database

    return default_database(camera)


def identify(stars: Any, camera: Camera, **options: Any):
    """Identify centroids (``startrack.identify.identify``)."""
    from startrack.identify import identify as _identify

    return _identify(stars, camera, **options)


# ---------------------------------------------------------------------- calibrate
def calibrate(matches: Any, initial: Camera, *, method: str = "ekf", **options: Any):
    """On-orbit calibration (``startrack.calibrate.onorbit``) of ``matches``.

    ``method`` is ``ekf`` (the improved recursive estimator), ``batch``
    (least squares over all frames), ``paper-ekf`` or ``lse``.  Returns the
    stage's ``CalibrationResult``.
    """
    if method == "ekf":
        from startrack.calibrate.onorbit.ekf import ekf as estimator
    elif method == "paper-ekf":
        from startrack.calibrate.onorbit.ekf import paper_ekf as estimator
    elif method == "batch":
        from startrack.calibrate.onorbit.batch import batch as estimator
    elif method == "lse":
        from startrack.calibrate.onorbit.lse import lse as estimator
    else:
        raise ConfigError(
            f"unknown calibration method {method!r}; allowed: ekf, batch, paper-ekf, lse"
        )
    return estimator(matches, initial, **options)
