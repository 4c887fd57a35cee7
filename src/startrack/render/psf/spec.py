"""PSFs named on the command line and in datasets: ``gaussian|moffat|optical|FILE.fits``."""

from __future__ import annotations

from pathlib import Path

from startrack.errors import ConfigError
from startrack.render.psf.analytic import GaussianPSF, MoffatPSF
from startrack.render.psf.base import PSF
from startrack.render.psf.grid_file import GridPSF, read_psf_fits
from startrack.render.psf.optical import OpticalPSF

__all__ = ["PSF_NAMES", "psf_from_spec"]

#: The named PSFs (any other value is a PSF grid file).
PSF_NAMES = ("gaussian", "moffat", "optical")


def psf_from_spec(
    spec: str,
    *,
    sigma_px: float = 1.0,
    field_slope_px_per_deg: float = 0.0,
    fwhm_px: float | None = None,
) -> PSF:
    """The PSF a name or file path stands for.

    Parameters
    ----------
    spec : str
        ``gaussian`` (:class:`GaussianPSF` of ``sigma_px``), ``moffat``
        (:class:`MoffatPSF`, FWHM ``fwhm_px`` or that of the Gaussian of
        ``sigma_px``), ``optical`` (:class:`OpticalPSF` defaults: a defocused
        f/2 star-tracker lens, field-dependent) or the path of a PSF grid FITS
        file (:class:`GridPSF`, read now to fail early).
    sigma_px, field_slope_px_per_deg : float
        Width and its growth with field angle (gaussian; moffat's FWHM slope).
    fwhm_px : float, optional
        Moffat FWHM, px.

    Raises
    ------
    ConfigError
        An unknown name, or a file that is missing or not a PSF grid.
    """
    name = str(spec).strip()
    key = name.lower()
    if key == "gaussian":
        return GaussianPSF(sigma_px=sigma_px, field_slope_px_per_deg=field_slope_px_per_deg)
    if key == "moffat":
        from startrack.render.psf.analytic import FWHM_PER_SIGMA

        fwhm = fwhm_px if fwhm_px is not None else sigma_px * FWHM_PER_SIGMA
        return MoffatPSF(fwhm_px=fwhm, field_slope_px_per_deg=field_slope_px_per_deg)
    if key == "optical":
        return OpticalPSF()
    path = Path(name)
    if not path.is_file():
        raise ConfigError(
            f"psf must be one of {', '.join(PSF_NAMES)} or a PSF grid FITS file; "
            f"{name!r} is neither (no such file)"
        )
    try:
        read_psf_fits(path, pitch_um=1.0)  # validates the layout (pitch only if PSFPITCH)
    except ConfigError as exc:
        raise ConfigError(f"psf file {name}: {exc}") from None
    return GridPSF(path=str(path))
