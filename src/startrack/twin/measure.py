"""What a frame shows: stars, identification, zero point and colour term, PSF, background.

:func:`measure_frame` runs the same steps on the real frame and on its twin,
so that every comparison is between two measurements by one procedure:

1. centroids by :func:`startrack.centroid.find_stars` (its default
   threshold), with the gain for the shot-noise part of the uncertainties.
   Its PSF width comes from stars of filtered SNR > 30; on a frame with
   fewer than three of those (a bright sky) it falls back to 1 px, which
   misjudges faint stars (on the ESA frames toward azimuth -45 deg it loses
   a third of them), so there the frame is centroided again with the median
   width of the first pass's stars of SNR >= 20.  The twin is centroided
   with the width used on the real frame;
2. identification with the calibrated camera (lost in space, plate scale
   searched as ``calibrate sky`` does), then every star to the catalog's
   faint limit matched by tracking from that attitude
   (:func:`startrack.calibrate.sky.frames.faint_database`);
3. the photometric zero point and colour term from the identified stars,
   ``m_inst - Hp = -ZP + c (B-V)`` with ``m_inst = -2.5 log10(F / V)``, ``F``
   the centroider's flux (ADU) and ``V`` the vignetting at the star
   (:mod:`startrack.twin.sensor`), fitted by least squares with 3-sigma
   clipping on unflagged stars of SNR >= 10 with a B-V: a star of ``Hp = ZP``
   and B-V = 0 gives 1 ADU on the optical axis;
4. the PSF: FWHM ``2 sqrt(2 ln 2) width_px`` of unflagged stars of SNR >= 20
   (the centroider's Gaussian sigma before pixel integration), its median
   and its trend over the field;
5. the background: :func:`startrack.centroid.estimate_background`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.camera import Camera
from startrack.centroid import Background
from startrack.errors import IdentificationError
from startrack.render.psf.analytic import FWHM_PER_SIGMA  # re-exported: 2 sqrt(2 ln 2)

__all__ = [
    "FWHM_PER_SIGMA",
    "FrameMeasurement",
    "ZeroPoint",
    "fit_zero_point",
    "illumination_at",
    "measure_frame",
    "photometric_offset_mag",
]

#: Stars used for the zero point and for the PSF width: SNR at least these.
ZERO_POINT_MIN_SNR = 10.0
PSF_MIN_SNR = 20.0
# Uncertainty of the prior attitude when re-matching faint stars, deg.
_PRIOR_SIGMA_DEG = 0.05


@dataclass(frozen=True, kw_only=True)
class ZeroPoint:
    """Photometric zero point and colour term (see the module docstring).

    Attributes
    ----------
    zero_point_mag, zero_point_sigma_mag : float
        ``ZP`` and its 1-sigma, mag.
    colour_term, colour_term_sigma : float
        ``c`` (mag per mag of B-V) and its 1-sigma.
    rms_mag : float
        RMS of the kept stars about the fit, mag.
    n_stars, n_rejected : int
    """

    zero_point_mag: float
    zero_point_sigma_mag: float
    colour_term: float
    colour_term_sigma: float
    rms_mag: float
    n_stars: int
    n_rejected: int


def fit_zero_point(
    flux_adu: NDArray, hp_mag: NDArray, bv_mag: NDArray, *, clip_sigma: float = 3.0
) -> ZeroPoint:
    """Fit ``-2.5 log10(F) - Hp = -ZP + c (B-V)`` by least squares with sigma clipping."""
    f = np.asarray(flux_adu, float)
    ok = (f > 0) & np.isfinite(hp_mag) & np.isfinite(bv_mag)
    if np.count_nonzero(ok) < 5:
        raise IdentificationError(
            f"a zero point needs at least 5 identified unflagged stars, got {np.count_nonzero(ok)}"
        )
    y = -2.5 * np.log10(f[ok]) - np.asarray(hp_mag, float)[ok]
    design = np.column_stack([-np.ones(y.size), np.asarray(bv_mag, float)[ok]])
    keep = np.ones(y.size, bool)
    for _ in range(10):
        coef, *_ = np.linalg.lstsq(design[keep], y[keep], rcond=None)
        resid = y - design @ coef
        scale = 1.4826 * float(np.median(np.abs(resid[keep])))
        new = np.abs(resid) <= clip_sigma * max(scale, 1e-3)
        if np.array_equal(new, keep) or np.count_nonzero(new) < 5:
            break
        keep = new
    dof = max(int(keep.sum()) - 2, 1)
    rms = math.sqrt(float(np.sum(resid[keep] ** 2)) / dof)
    cov = rms**2 * np.linalg.inv(design[keep].T @ design[keep])
    return ZeroPoint(
        zero_point_mag=float(coef[0]),
        zero_point_sigma_mag=math.sqrt(cov[0, 0]),
        colour_term=float(coef[1]),
        colour_term_sigma=math.sqrt(cov[1, 1]),
        rms_mag=rms,
        n_stars=int(keep.sum()),
        n_rejected=int(y.size - keep.sum()),
    )


@dataclass(frozen=True, kw_only=True, eq=False)
class FrameMeasurement:
    """One frame measured (see the module docstring).

    Attributes
    ----------
    stars : astropy.table.Table
        Every centroid.
    identification : startrack.identify.Identification
        The faint re-match (every identified star).
    attitude : Rotation
        ``R_cam_from_icrs`` of the frame.
    focal_scale : float
        Plate scale the lost-in-space search found (1: none searched).
    hp_mag, bv_mag : ndarray
        Catalog magnitude and colour of each identified star (rows of ``identification``).
    flux_adu : ndarray
        The centroider's flux of each identified star, divided by the vignetting.
    zero_point : ZeroPoint
    fwhm_px : ndarray
        FWHM of the PSF-width stars (rows ``psf_rows`` of ``stars``), px.
    psf_rows : ndarray of int
    background : Background
    photometry_rows : ndarray of bool
        Which identified stars the zero point could use (unflagged, SNR >= 10).
    """

    stars: Any
    identification: Any
    attitude: Rotation
    focal_scale: float
    hp_mag: NDArray
    bv_mag: NDArray
    flux_adu: NDArray
    zero_point: ZeroPoint
    fwhm_px: NDArray
    psf_rows: NDArray
    background: Background
    photometry_rows: NDArray

    @property
    def n_detected(self) -> int:
        return len(self.stars)

    @property
    def n_identified(self) -> int:
        return int(self.identification.n_matches)

    @property
    def median_fwhm_px(self) -> float:
        return float(np.median(self.fwhm_px)) if self.fwhm_px.size else math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (no arrays)."""
        zp = self.zero_point
        return {
            "n_detected": self.n_detected,
            "n_identified": self.n_identified,
            "zero_point_mag": zp.zero_point_mag,
            "zero_point_sigma_mag": zp.zero_point_sigma_mag,
            "colour_term": zp.colour_term,
            "colour_term_sigma": zp.colour_term_sigma,
            "photometry_rms_mag": zp.rms_mag,
            "photometry_n_stars": zp.n_stars,
            "fwhm_px": self.median_fwhm_px,
            "n_psf_stars": int(self.fwhm_px.size),
            "background_adu": self.background.level_adu,
            "noise_adu": self.background.noise_adu,
        }


def illumination_at(
    shape: tuple[int, int], vignetting: tuple[float, ...], x_px: NDArray, y_px: NDArray
) -> NDArray[np.float64]:
    """The relative illumination (vignetting) at the pixels nearest ``(x_px, y_px)``; 1 without."""
    from startrack.render.fixed_pattern import relative_illumination

    x, y = np.asarray(x_px, float), np.asarray(y_px, float)
    if not any(a != 0.0 for a in vignetting):
        return np.ones(x.shape)
    v = relative_illumination(tuple(shape), tuple(vignetting))
    iy = np.clip(np.round(y).astype(np.int64), 0, shape[0] - 1)
    ix = np.clip(np.round(x).astype(np.int64), 0, shape[1] - 1)
    return v[iy, ix].astype(float)


def _flag_mask(stars: Any) -> NDArray[np.bool_]:
    """Centroids the centroider trusts (no saturated, edge, failed or sharp flag)."""
    from startrack.centroid import FLAG_EDGE, FLAG_FAILED, FLAG_SATURATED, FLAG_SHARP

    bad = FLAG_EDGE | FLAG_FAILED | FLAG_SATURATED | FLAG_SHARP
    return (np.asarray(stars["flags"], np.int64) & bad) == 0


def _centroids(frame: Any, options: dict, psf_sigma_px: float | None) -> Any:
    """Centroids, again with a measured PSF width when the first pass had to assume one."""
    from startrack.centroid import find_stars

    stars = find_stars(frame, psf_sigma_px=psf_sigma_px, **options)
    if psf_sigma_px is not None or stars.meta.get("psf_sigma_source") != "default":
        return stars
    sel = _flag_mask(stars) & (np.asarray(stars["snr"], float) >= PSF_MIN_SNR)
    widths = np.asarray(stars["width_px"], float)[sel]
    widths = widths[np.isfinite(widths)]
    if widths.size < 3:
        return stars
    return find_stars(frame, psf_sigma_px=float(np.median(widths)), **options)


def _identify(stars: Any, camera: Camera, attitude: Rotation | None, epoch_jyear: float):
    """Lost in space (unless ``attitude`` is given), then the faint re-match from it."""
    from startrack.attitude import boresight_icrs
    from startrack.calibrate.sky.frames import (
        IDENTIFY_FOCAL_UNCERTAINTY,
        IDENTIFY_MAX_TIME_S,
        faint_database,
    )
    from startrack.identify import IdentifyConfig, identify

    scale = 1.0
    if attitude is None:
        config = IdentifyConfig(
            focal_uncertainty=IDENTIFY_FOCAL_UNCERTAINTY,
            fit_focal=True,
            max_time_s=IDENTIFY_MAX_TIME_S,
        )
        first = identify(stars, camera, config=config)
        if not first.identified:
            raise IdentificationError(
                f"the frame was not identified ({first.status}: {first.message}); "
                "check --camera (a calibrated camera of this frame's sensor and lens)"
            )
        attitude, scale = first.attitude, float(first.focal_scale)
    radius_deg = 0.5 * camera.fov_diagonal_deg * 1.1 + 0.5
    database = faint_database(
        boresight_icrs(attitude)[None, :], radius_deg, epoch_jyear=epoch_jyear
    )
    ident = identify(
        stars, camera, prior=attitude, prior_sigma_deg=_PRIOR_SIGMA_DEG, database=database
    )
    if not ident.identified:
        raise IdentificationError(f"re-matching from the solved attitude failed ({ident.status})")
    return ident, scale


def measure_frame(
    frame: Any,
    camera: Camera,
    *,
    gain_e_per_adu: float,
    epoch_jyear: float,
    vignetting: tuple[float, ...] = (),
    attitude: Rotation | None = None,
    psf_sigma_px: float | None = None,
    centroid_options: dict | None = None,
) -> FrameMeasurement:
    """Measure one frame (see the module docstring).

    Parameters
    ----------
    frame : startrack.frames.Frame
    camera : Camera
        The calibrated camera.
    gain_e_per_adu : float
        Gain for the centroids' shot noise, e-/ADU.
    epoch_jyear : float
        Epoch of the catalog positions (the frame's time).
    vignetting : tuple of float
        Relative illumination coefficients the fluxes are divided by.
    attitude : Rotation, optional
        Known ``R_cam_from_icrs`` (the twin's): skips the lost-in-space search.
    psf_sigma_px : float, optional
        The centroider's PSF width (default: measured, see step 1).
    centroid_options : dict, optional
        More :func:`startrack.centroid.find_stars` options.

    Raises
    ------
    IdentificationError
        The frame is not identified, or too few stars for a zero point.
    """
    from startrack.calibrate.sky.frames import catalog_at_epoch
    from startrack.centroid import estimate_background

    options = {"gain_e_per_adu": gain_e_per_adu, **(centroid_options or {})}
    stars = _centroids(frame, options, psf_sigma_px)
    ident, scale = _identify(stars, camera, attitude, epoch_jyear)
    catalog = catalog_at_epoch(epoch_jyear)
    rows = catalog.index_of(ident.hip)
    hp, bv = catalog.mag[rows], catalog.bv_mag[rows]
    idx = np.asarray(ident.centroid_index, np.int64)
    flux = np.asarray(stars["flux"], float)[idx]
    image = np.asarray(frame.image, float)
    flux = flux / illumination_at(image.shape, vignetting, ident.x_px, ident.y_px)
    good = _flag_mask(stars)
    snr = np.asarray(stars["snr"], float)
    use = good[idx] & (snr[idx] >= ZERO_POINT_MIN_SNR)
    zp = fit_zero_point(flux[use], hp[use], bv[use])
    psf_rows = np.flatnonzero(good & (snr >= PSF_MIN_SNR))
    fwhm = FWHM_PER_SIGMA * np.asarray(stars["width_px"], float)[psf_rows]
    finite = np.isfinite(fwhm)
    return FrameMeasurement(
        stars=stars,
        identification=ident,
        attitude=ident.attitude,
        focal_scale=scale,
        hp_mag=hp,
        bv_mag=bv,
        flux_adu=flux,
        zero_point=zp,
        fwhm_px=fwhm[finite],
        psf_rows=psf_rows[finite],
        photometry_rows=use,
        background=estimate_background(image),
    )


def photometric_offset_mag(measurement: FrameMeasurement, zero_point: ZeroPoint) -> float:
    """How much brighter a frame's stars measure than ``zero_point``'s relation predicts, mag.

    The median over the zero point's stars (unflagged, SNR >= 10, with a
    B-V) of ``(Hp - ZP + c (B-V)) - m_inst``: the difference of zero points
    at the frame's measured colour term held at ``zero_point``'s, as
    ``fit_zero_point`` would give it (``ZP_frame - ZP``) without the noise
    of fitting the colour term again (on 20-40 stars a colour term good to
    +-0.05 moves the zero point at B-V = 0 by that times the stars' mean
    B-V, ~0.8).  NaN without such stars.
    """
    m = measurement
    ok = m.photometry_rows & (m.flux_adu > 0) & np.isfinite(m.hp_mag) & np.isfinite(m.bv_mag)
    if not np.any(ok):
        return math.nan
    m_inst = -2.5 * np.log10(m.flux_adu[ok])
    predicted = m.hp_mag[ok] - zero_point.zero_point_mag + zero_point.colour_term * m.bv_mag[ok]
    return float(np.median(predicted - m_inst))
