"""``measure_stars``: centroids at given positions, without detection.

For tracking windows and tests: the stamps are cut around the given
positions and measured with the same method, uncertainty model and table as
:func:`~startrack.centroid.core.find_stars`.
"""

from __future__ import annotations

import numpy as np
from astropy.table import Table
from numpy.typing import ArrayLike

from startrack.centroid.background import Background, estimate_background
from startrack.centroid.deblend import close_pairs
from startrack.centroid.frame_input import check_image
from startrack.centroid.methods import MethodConfig
from startrack.centroid.stamps import extract_stamps, stamp_half_px
from startrack.centroid.table import final_flags_and_snr, star_table
from startrack.centroid.uncertainty import SigmaModel, honest_sigma
from startrack.errors import ConfigError

__all__ = ["DEFAULT_PSF_SIGMA_PX", "measure_stars"]

#: PSF sigma used when a frame has no star bright enough to measure it (px).
DEFAULT_PSF_SIGMA_PX = 1.0


def measure_stars(
    image: ArrayLike,
    x_px: ArrayLike,
    y_px: ArrayLike,
    *,
    method: str = "iwcog",
    psf_sigma_px: float = DEFAULT_PSF_SIGMA_PX,
    background: Background | None = None,
    gain_e_per_adu: float = 1.0,
    saturation_adu: float | None = None,
    cog_threshold_sigma: float = 3.0,
    prnu_rms: float = 0.0,
) -> Table:
    """Measure stars near given positions (no detection); table in input order.

    Parameters
    ----------
    image : array_like, shape (H, W)
    x_px, y_px : array_like
        Approximate positions (the stamp is centred on the nearest pixel).
    method : {"cog", "wcog", "iwcog", "gauss"}
    psf_sigma_px : float
        Gaussian PSF sigma before pixel integration.
    background : Background, optional
        Default: :func:`estimate_background` of the image.
    gain_e_per_adu : float
    saturation_adu : float, optional
    cog_threshold_sigma : float
    prnu_rms : float
        Fractional photo-response non-uniformity, for the uncertainties.

    Returns
    -------
    astropy.table.Table
        The columns of :func:`find_stars` (``peak_adu`` is the stamp maximum,
        ``area_px`` 0), in the order of the input positions.
    """
    config = MethodConfig(
        method=method,
        psf_sigma_px=psf_sigma_px,
        gain_e_per_adu=gain_e_per_adu,
        cog_threshold_sigma=cog_threshold_sigma,
    )
    img = check_image(image).astype(np.float32, copy=False)
    xs = np.atleast_1d(np.asarray(x_px, dtype=float))
    ys = np.atleast_1d(np.asarray(y_px, dtype=float))
    if xs.shape != ys.shape:
        raise ConfigError("x_px and y_px must have the same shape")
    if background is None:
        background = estimate_background(img)
    ok = np.isfinite(xs) & np.isfinite(ys)
    xi = np.where(ok, np.rint(np.nan_to_num(xs)), -(10**6)).astype(np.int64)
    yi = np.where(ok, np.rint(np.nan_to_num(ys)), -(10**6)).astype(np.int64)
    level, noise = background.at(
        np.clip(xi, 0, img.shape[1] - 1), np.clip(yi, 0, img.shape[0] - 1)
    )
    stamps = extract_stamps(
        img,
        xi,
        yi,
        stamp_half_px(psf_sigma_px),
        background_adu=level,
        noise_adu=noise,
        saturation_adu=saturation_adu,
    )
    res = config.run(stamps)
    pairs = close_pairs(stamps, psf_sigma_px)
    res = honest_sigma(stamps, res, config, SigmaModel(prnu_rms=prnu_rms), pairs=pairs)
    peak = np.where(stamps.valid, stamps.data + level[:, None, None], -np.inf).max(axis=(1, 2))
    flags, snr = final_flags_and_snr(res, stamps, 0, psf_sigma_px, gain_e_per_adu)
    return star_table(
        res,
        stamps,
        flags=flags,
        snr=snr,
        peak_adu=peak,
        area_px=np.zeros(xs.size, dtype=np.int64),
        sort_by_flux=False,
    )
