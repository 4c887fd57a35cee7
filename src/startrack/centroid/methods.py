"""Sub-pixel centroid methods on postage stamps: the registry and the dispatch.

Every method takes :class:`~startrack.centroid.stamps.Stamps` (background
already subtracted) and returns a :class:`~startrack.centroid.stamps.MethodResult`
of positions relative to each stamp's centre pixel, flux, fitted width,
per-star 1-sigma position uncertainty and flags.  They are vectorised over
stars and live in one module each:

* ``cog``, ``wcog`` -- :mod:`startrack.centroid.moments`;
* ``iwcog`` -- :mod:`startrack.centroid.iwcog`;
* ``gauss`` -- :mod:`startrack.centroid.gaussfit`.

Notation: ``S_i`` the background-subtracted pixel values, ``u_i, v_i`` pixel
offsets (x, y) from the stamp centre, ``n`` the background noise per pixel,
``g`` the gain (e-/ADU), ``P_i`` the unit-flux pixel-integrated Gaussian
``E(u) E(v)`` of :mod:`startrack.pixel_gaussian`.  The per-pixel variance
model is ``n^2 + max(F P_i, 0) / g``.

:class:`MethodConfig` holds the settings a measurement needs (method, PSF
width, gain, CoG threshold) and runs the method with them: the one dispatch
that :func:`~startrack.centroid.core.find_stars`, the deblending and
:func:`~startrack.centroid.measure.measure_stars` share.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from startrack.centroid.gaussfit import measure_gauss
from startrack.centroid.iwcog import iwcog_positions, measure_iwcog
from startrack.centroid.moments import adaptive_width, measure_cog, measure_wcog
from startrack.centroid.stamps import MethodResult, Stamps, extract_stamps
from startrack.errors import ConfigError

__all__ = [
    "METHODS",
    "MethodConfig",
    "MethodResult",
    "Stamps",
    "adaptive_width",
    "check_method",
    "extract_stamps",
    "iwcog_positions",
    "measure_cog",
    "measure_gauss",
    "measure_iwcog",
    "measure_wcog",
]

METHODS = ("cog", "wcog", "iwcog", "gauss")


def check_method(method: str) -> None:
    """Raise :class:`~startrack.errors.ConfigError` unless ``method`` is one of :data:`METHODS`."""
    if method not in METHODS:
        raise ConfigError(f"unknown centroid method {method!r}; allowed: {', '.join(METHODS)}")


@dataclass(frozen=True, kw_only=True)
class MethodConfig:
    """How to measure stars: the method and the frame's settings.

    Parameters
    ----------
    method : {"cog", "wcog", "iwcog", "gauss"}
    psf_sigma_px : float
        Gaussian PSF sigma before pixel integration, px.
    gain_e_per_adu : float
        Gain for the shot-noise part of the variance model (1 for electrons).
    cog_threshold_sigma : float
        Pixel threshold of the ``cog`` method (noise units above background).
    """

    method: str = "iwcog"
    psf_sigma_px: float = 1.0
    gain_e_per_adu: float = 1.0
    cog_threshold_sigma: float = 3.0

    def __post_init__(self) -> None:
        check_method(self.method)
        for name in ("psf_sigma_px", "gain_e_per_adu"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ConfigError(f"{name} must be positive and finite, got {value!r}")

    def run(self, stamps: Stamps, start: MethodResult | None = None) -> MethodResult:
        """Measure the stars of ``stamps``, from ``start`` when given.

        ``iwcog`` starts from ``start``'s positions; ``gauss`` fits from
        ``start`` (default: an IWCoG measurement); ``cog`` and ``wcog`` ignore it.
        """
        psf, gain = self.psf_sigma_px, self.gain_e_per_adu
        if self.method == "cog":
            return measure_cog(
                stamps, threshold_sigma=self.cog_threshold_sigma, gain_e_per_adu=gain
            )
        if self.method == "wcog":
            return measure_wcog(
                stamps,
                psf_sigma_px=psf,
                gain_e_per_adu=gain,
                cog_threshold_sigma=self.cog_threshold_sigma,
            )
        if self.method == "gauss" and start is not None:
            return measure_gauss(stamps, psf_sigma_px=psf, start=start, gain_e_per_adu=gain)
        first = None if start is None else (start.dx_px, start.dy_px)
        iw = measure_iwcog(stamps, psf_sigma_px=psf, gain_e_per_adu=gain, start=first)
        if self.method == "iwcog":
            return iw
        return measure_gauss(stamps, psf_sigma_px=psf, start=iw, gain_e_per_adu=gain)
