"""Point-spread functions: pixel-integrated, flux-normalised postage stamps.

* :mod:`~startrack.render.psf.base` -- the :class:`PSF` interface;
* :mod:`~startrack.render.psf.analytic` -- :class:`GaussianPSF`, :class:`MoffatPSF`;
* :mod:`~startrack.render.psf.kernels` -- the compiled drawing kernels.
"""

from startrack.pixel_gaussian import pixel_integrated_gaussian_1d
from startrack.render.psf.analytic import FWHM_PER_SIGMA, GaussianPSF, MoffatPSF
from startrack.render.psf.base import PSF, FieldPositions, field_positions

__all__ = [
    "FWHM_PER_SIGMA",
    "PSF",
    "FieldPositions",
    "GaussianPSF",
    "MoffatPSF",
    "field_positions",
    "pixel_integrated_gaussian_1d",
]
