"""Render physical star-tracker frames with exact truth.

Main entry points: :func:`render_frame` (one call) and :class:`Renderer` with
a frozen :class:`RenderConfig`; the parts are :class:`GaussianPSF` /
:class:`MoffatPSF`, :class:`OpticalPSF`, :class:`GridPSF` (a FITS
PSF grid; :func:`psf_from_spec` for ``gaussian|moffat|optical|FILE.fits``),
:class:`Detector`, :class:`Photometry`, the scene and smear
helpers, and :func:`write_preview`.  See ``docs/render.md``.
"""

from startrack.render.detector import Detector, FixedPattern, ReadoutResult
from startrack.render.photometry import ZERO_POINT_PHOTONS_PER_S_M2, Photometry
from startrack.render.preview import preview_image, write_preview
from startrack.render.psf import (
    PSF,
    GaussianPSF,
    GridPSF,
    MoffatPSF,
    OpticalPSF,
    SampledPSF,
    pixel_integrated_gaussian_1d,
    psf_from_spec,
)
from startrack.render.renderer import (
    DEFAULT_MAG_LIMIT_MAG,
    RenderConfig,
    Renderer,
    as_attitude,
    default_catalog,
    render_frame,
)
from startrack.render.scene import SceneStars, field_radius_rad, select_stars
from startrack.render.smear import (
    as_rate_rad_per_s,
    attitude_at,
    path_vectors,
    sample_times_s,
    smear_angle_rad,
)

__all__ = [
    "DEFAULT_MAG_LIMIT_MAG",
    "PSF",
    "ZERO_POINT_PHOTONS_PER_S_M2",
    "Detector",
    "FixedPattern",
    "GaussianPSF",
    "GridPSF",
    "MoffatPSF",
    "OpticalPSF",
    "Photometry",
    "ReadoutResult",
    "RenderConfig",
    "Renderer",
    "SampledPSF",
    "SceneStars",
    "as_attitude",
    "as_rate_rad_per_s",
    "attitude_at",
    "default_catalog",
    "field_radius_rad",
    "path_vectors",
    "pixel_integrated_gaussian_1d",
    "preview_image",
    "psf_from_spec",
    "render_frame",
    "sample_times_s",
    "select_stars",
    "smear_angle_rad",
    "write_preview",
]
