"""Point-spread functions: pixel-integrated, flux-normalised postage stamps.

* :mod:`~startrack.render.psf.base` -- the :class:`PSF` interface, :class:`FieldPositions`;
* :mod:`~startrack.render.psf.analytic` -- :class:`GaussianPSF`, :class:`MoffatPSF`;
* :mod:`~startrack.render.psf.optical` -- :class:`OpticalPSF` (pupil, obstruction,
  Seidel terms, band), computed by :mod:`~startrack.render.psf.diffraction`;
* :mod:`~startrack.render.psf.sampled` -- :class:`SampledPSF`, oversampled
  effective-PSF stamps over a grid of field positions;
* :mod:`~startrack.render.psf.grid_file` -- the FITS layout, :class:`GridPSF`;
* :mod:`~startrack.render.psf.spec` -- ``gaussian|moffat|optical|FILE.fits``;
* :mod:`~startrack.render.psf.kernels` -- the compiled drawing kernels.

The empirical PSF (:mod:`startrack.render.psf.empirical`) and the general-PSF
Cramer-Rao bound (:mod:`startrack.render.psf.crb`) are imported on use.
"""

from startrack.pixel_gaussian import pixel_integrated_gaussian_1d
from startrack.render.psf.analytic import FWHM_PER_SIGMA, GaussianPSF, MoffatPSF
from startrack.render.psf.base import PSF, FieldPositions, field_positions
from startrack.render.psf.grid_file import GridPSF, read_psf_fits, write_psf_fits
from startrack.render.psf.optical import OpticalPSF
from startrack.render.psf.sampled import SampledPSF
from startrack.render.psf.spec import PSF_NAMES, psf_from_spec

__all__ = [
    "FWHM_PER_SIGMA",
    "PSF",
    "PSF_NAMES",
    "FieldPositions",
    "GaussianPSF",
    "GridPSF",
    "MoffatPSF",
    "OpticalPSF",
    "SampledPSF",
    "field_positions",
    "pixel_integrated_gaussian_1d",
    "psf_from_spec",
    "read_psf_fits",
    "write_psf_fits",
]
