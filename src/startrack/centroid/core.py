"""``find_stars``: background, detection, PSF width, sharpness rejection and centroids.

The entry point every later stage calls on every frame, so it touches the
full frame only a few times (one float conversion, one 3 x 3 binomial filter,
one comparison, one labelling) and does everything else on the detected
pixels and on small stamps.  :func:`find_stars` is a sequence of named
steps, each a function of its own:

1. :func:`_prepare_pixels` -- dark/flat, non-finite pixels masked and replaced;
2. background -- :func:`~startrack.centroid.background.estimate_background`,
   and :func:`_remove_readout_pattern` (row and column offsets, when significant:
   :mod:`~startrack.centroid.pattern`);
3. detection -- :func:`~startrack.centroid.detect.detect_sources`;
4. :func:`_psf_width` -- measured on bright isolated stars unless given;
5. :func:`_reject_sharp` -- hot pixels and cosmic rays;
6. per-star measurement -- :func:`_cut_stamps` and :meth:`MethodConfig.run`;
7. deblending -- :func:`~startrack.centroid.deblend.deblend_neighbours`, then
   :func:`_add_residual_stars` (faint companions found in the residuals);
8. flags and SNR -- :func:`~startrack.centroid.table.final_flags_and_snr`;
9. table assembly -- :func:`~startrack.centroid.table.star_table`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from astropy.table import Table
from numpy.typing import ArrayLike, NDArray

from startrack.centroid.background import Background, apply_dark_flat, estimate_background
from startrack.centroid.deblend import (
    append_candidates,
    close_pairs,
    deblend_neighbours,
    residual_candidates,
    residual_detections,
    residual_round,
    undo_dropped,
)
from startrack.centroid.deblend_kernels import kept_pairs
from startrack.centroid.detect import Detections, detect_sources, selection_indices
from startrack.centroid.flags import FLAG_BLENDED, FLAG_SHARP
from startrack.centroid.frame_input import check_image, frame_defaults, to_luminance
from startrack.centroid.measure import DEFAULT_PSF_SIGMA_PX, measure_stars
from startrack.centroid.methods import MethodConfig, check_method
from startrack.centroid.moments import adaptive_width
from startrack.centroid.pattern import remove_pattern, row_column_pattern
from startrack.centroid.sharpness import classify_sharp, psf_neighbour_ratio, sharp_mask
from startrack.centroid.stamps import MethodResult, Stamps, extract_stamps, stamp_half_px
from startrack.centroid.table import (
    COLUMNS,
    empty_table,
    final_flags_and_snr,
    optimal_snr,
    star_table,
)
from startrack.centroid.uncertainty import SigmaModel, honest_sigma
from startrack.errors import ConfigError
from startrack.medians import median

__all__ = ["COLUMNS", "empty_table", "find_stars", "measure_stars", "to_luminance"]

# Width (px) against which sharpness is judged when the PSF cannot be measured.
_SHARP_FALLBACK_SIGMA_PX = 0.5
_PSF_MIN_SNR = 30.0
_PSF_MAX_STARS = 60
_PSF_MIN_STARS = 3
_PSF_HALF_PX = 7


@dataclass(frozen=True)
class _Pixels:
    """The frame as :func:`find_stars` measures it.

    ``img``: dark/flat-corrected pixels with non-finite ones replaced by the
    median; ``raw``: the pixels as given (saturation is a property of these);
    ``invalid``: the replaced pixels (masked in the measurement), or None.
    """

    img: NDArray
    raw: NDArray
    invalid: NDArray[np.bool_] | None
    gain: float
    saturation_adu: float | None

    @property
    def repaired(self) -> bool:
        return self.img is not self.raw


@dataclass(frozen=True)
class _Candidates:
    """Detections with the flags and peak masks that travel with them."""

    det: Detections
    extra_flags: NDArray[np.int64]
    mask_peak: NDArray[np.bool_]

    def __len__(self) -> int:
        return len(self.det)

    def select(self, keep: NDArray[np.bool_] | slice) -> _Candidates:
        keep = selection_indices(keep, len(self))
        return _Candidates(self.det.select(keep), self.extra_flags[keep], self.mask_peak[keep])


def _positive(name: str, value: Any) -> None:
    if not (value > 0 and math.isfinite(value)):
        raise ConfigError(f"{name} must be positive and finite, got {value!r}")


def _prepare_pixels(
    img: NDArray,
    *,
    dark: ArrayLike | None,
    flat: ArrayLike | None,
    gain: float,
    saturation: float | None,
) -> tuple[_Pixels | None, str]:
    """Dark/flat correction and the replacement of non-finite pixels.

    Returns the pixels, or None and the reason the table is empty.
    """
    if img.shape[0] < 3 or img.shape[1] < 3:
        return None, f"image too small ({img.shape[0]}x{img.shape[1]} px; need >= 3x3)"
    raw = img
    if dark is not None or flat is not None:
        img = apply_dark_flat(img, dark=dark, flat=flat)
    invalid = None
    if np.issubdtype(img.dtype, np.floating):
        finite = np.isfinite(img)
        if not finite.all():
            if not finite.any():
                return None, "no finite pixel"
            invalid = ~finite
            # The median partitions its own copy of the finite pixels in place.
            fill = np.float32(np.median(img[finite], overwrite_input=True))
            img = np.where(finite, img, fill)
            img = img.astype(np.float32, copy=False)  # a float32 frame is not copied twice
    return _Pixels(img, raw, invalid, gain, saturation), ""


def _remove_readout_pattern(
    pix: _Pixels, bkg: Background, box_px: int
) -> tuple[_Pixels, Background, list[float]]:
    """Significant row and column offsets removed, the background measured again.

    Returns the pixels, their background and the ``[row, column]`` RMS removed.
    """
    pattern = row_column_pattern(pix.img, bkg)
    if not pattern.found:
        return pix, bkg, [0.0, 0.0]
    img = remove_pattern(pix.img, pattern)
    bkg = estimate_background(img, box_px=box_px)
    return dataclasses.replace(pix, img=img), bkg, list(pattern.rms_adu())


def _psf_width(
    pix: _Pixels, det: Detections, bkg: Background, psf_sigma_px: float | None
) -> tuple[float, str]:
    """The PSF sigma (px) and where it came from: "given", "measured" or "default".

    Measured by adaptive moments on up to 60 bright (filtered SNR > 30),
    isolated, unsaturated candidates away from the edge; the median of at
    least three (one or two may be a blend or carry a hot pixel).
    """
    if psf_sigma_px is not None:
        return float(psf_sigma_px), "given"
    h, w = pix.img.shape
    r_axis_min, _ = psf_neighbour_ratio(0.4)
    m = _PSF_HALF_PX
    good = (
        (det.filtered_snr > _PSF_MIN_SNR)
        & ~det.blended
        & (det.ratio_axis > 0.5 * r_axis_min)
        & (det.x_px >= m)
        & (det.x_px < w - m)
        & (det.y_px >= m)
        & (det.y_px < h - m)
    )
    if pix.saturation_adu is not None:
        good &= det.peak_adu < pix.saturation_adu
    idx = np.flatnonzero(good)[:_PSF_MAX_STARS]
    if idx.size == 0:
        return DEFAULT_PSF_SIGMA_PX, "default"
    level, noise = bkg.at(det.x_px[idx], det.y_px[idx])
    stamps = extract_stamps(
        pix.img, det.x_px[idx], det.y_px[idx], m, background_adu=level, noise_adu=noise
    )
    widths = adaptive_width(stamps)
    widths = widths[np.isfinite(widths) & (widths > 0.3)]
    if widths.size < _PSF_MIN_STARS:
        return DEFAULT_PSF_SIGMA_PX, "default"
    return median(widths), "measured"


def _reject_sharp(
    pix: _Pixels,
    cand: _Candidates,
    bkg: Background,
    psf_sigma_px: float,
    psf_source: str,
    *,
    keep_sharp: bool,
) -> tuple[_Candidates, int]:
    """Candidates sharper than the PSF (hot pixels, cosmic rays) dropped or flagged.

    Stars with a hot pixel on top are kept with that pixel masked.  Returns
    the candidates and the number of sharp ones.
    """
    det = cand.det
    # With an unmeasured PSF, judge sharpness against the narrowest plausible
    # optics: real undersampled stars must not be mistaken for hot pixels.
    sharp_sigma_px = (
        min(psf_sigma_px, _SHARP_FALLBACK_SIGMA_PX) if psf_source == "default" else psf_sigma_px
    )
    sharp, mask_peak = classify_sharp(
        pix.img,
        det,
        bkg,
        sharp_sigma_px,
        saturation_adu=pix.saturation_adu,
        gain_e_per_adu=pix.gain,
    )
    if pix.invalid is not None:
        # A masked (NaN) pixel next to the peak fakes sharpness: no verdict there.
        h, w = pix.img.shape
        near = np.zeros(len(det), dtype=bool)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                yy = np.clip(det.peak_y_px + dy, 0, h - 1)
                xx = np.clip(det.peak_x_px + dx, 0, w - 1)
                near |= pix.invalid[yy, xx]
        sharp &= ~near
    cand = _Candidates(det, cand.extra_flags, mask_peak)
    if keep_sharp:
        cand.extra_flags[sharp] |= FLAG_SHARP
        return cand, int(sharp.sum())
    return cand.select(~sharp), int(sharp.sum())


def _cut_stamps(pix: _Pixels, bkg: Background, cand: _Candidates, half_px: int) -> Stamps:
    """Background-subtracted stamps of the candidates, with saturated and masked pixels."""
    det = cand.det
    level, noise = bkg.at(det.x_px, det.y_px)
    sat = pix.saturation_adu
    stamps = extract_stamps(
        pix.img,
        det.x_px,
        det.y_px,
        half_px,
        background_adu=level,
        noise_adu=noise,
        invalid=pix.invalid,
        saturation_adu=None if pix.repaired else sat,
    )
    if pix.repaired and sat is not None:
        # Saturation is a property of the raw pixels, before dark/flat/NaN repair.
        raw = extract_stamps(
            pix.raw,
            det.x_px,
            det.y_px,
            half_px,
            background_adu=level,
            noise_adu=noise,
            saturation_adu=sat,
        )
        stamps = dataclasses.replace(stamps, saturated=raw.saturated & stamps.valid)
    if cand.mask_peak.any():
        # The hot peak pixel of a star under a hot pixel is left out (in place:
        # the stamps were cut here, nobody else holds them).
        k = np.flatnonzero(cand.mask_peak)
        h = stamps.half_px
        iy = det.peak_y_px[k] - det.y_px[k] + h
        ix = det.peak_x_px[k] - det.x_px[k] + h
        stamps.valid[k, iy, ix] = False
        stamps.data[k, iy, ix] = 0.0
    return stamps


def _add_residual_stars(
    pix: _Pixels,
    bkg: Background,
    config: MethodConfig,
    cand: _Candidates,
    stamps: Stamps,
    res: MethodResult,
    threshold_sigma: float,
    pairs: NDArray[np.int64],
) -> tuple[_Candidates, Stamps, MethodResult, int, NDArray[np.int64]]:
    """Faint neighbours found in the residuals added, and everything measured again.

    A residual candidate is kept only if it stays a significant star on its
    own pixel once everything is deblended.  Returns the candidates, stamps
    and results, the number of residual stars kept and the close pairs
    (:func:`~startrack.centroid.deblend.close_pairs`) of the stamps returned.
    """
    psf, gain = config.psf_sigma_px, config.gain_e_per_adu
    new_x, new_y, parents = residual_candidates(
        stamps, res, psf, gain, threshold_sigma, pairs=pairs
    )
    if new_x.size == 0:
        return cand, stamps, res, 0, pairs
    n_new = new_x.size
    det = residual_detections(cand.det, new_x, new_y, pix.img, bkg, gain)
    new_cand = _Candidates(
        det, np.full(n_new, FLAG_BLENDED, dtype=np.int64), np.zeros(n_new, dtype=bool)
    )
    # Only the new candidates are measured, and only they and their close
    # pairs deblended again (the others' results stay; the new ones start
    # unsubtracted).
    new_stamps = _cut_stamps(pix, bkg, new_cand, stamps.half_px)
    all_pairs = close_pairs(stamps, psf, added=new_stamps)
    rnd = residual_round(stamps, res, new_stamps, config.run(new_stamps), all_pairs)
    local = rnd.deblend(config)
    # The new candidates' verdicts.
    new, noise = rnd.new, new_stamps.noise_adu
    snr = optimal_snr(local.flux_adu[new], np.full(n_new, psf), noise, gain)
    peak_excess = det.peak_adu - new_stamps.background_adu
    sharp = sharp_mask(det, psf, saturation_adu=pix.saturation_adu)
    significant = (
        (snr >= threshold_sigma)
        & (np.hypot(local.dx_px[new], local.dy_px[new]) <= 1.0)
        & (peak_excess >= 2.0 * noise)
    )
    drop = sharp | ~significant
    kept = np.flatnonzero(~drop)
    back = np.zeros(0, dtype=np.int64)  # stars back to their state before the round
    if kept.size < n_new:
        drop_all = np.concatenate([np.zeros(rnd.old.size, dtype=bool), drop])
        local, back = undo_dropped(config, rnd, local, drop_all)
        all_pairs = kept_pairs(all_pairs, np.concatenate([np.ones(len(stamps), bool), ~drop]))
    extra = np.concatenate([cand.extra_flags, np.full(kept.size, FLAG_BLENDED, dtype=np.int64)])
    extra[parents] |= FLAG_BLENDED
    cand = _Candidates(
        append_candidates(cand.det, det, kept),
        extra,
        np.concatenate([cand.mask_peak, np.zeros(kept.size, dtype=bool)]),
    )
    res = rnd.result(res, local, kept, back)
    return cand, stamps.concat(new_stamps, other_rows=kept), res, int(kept.size), all_pairs


def find_stars(
    image: ArrayLike,
    *,
    method: str = "iwcog",
    threshold_sigma: float = 5.0,
    dark: ArrayLike | None = None,
    flat: ArrayLike | None = None,
    saturation_adu: float | None = None,
    gain_e_per_adu: float | None = None,
    psf_sigma_px: float | None = None,
    min_area_px: int = 2,
    max_area_px: int | None = None,
    max_stars: int | None = None,
    reject_sharp: bool = True,
    keep_sharp: bool = False,
    deblend_sigma: float = 3.0,
    deblend_residuals: bool = True,
    box_px: int = 64,
    cog_threshold_sigma: float = 3.0,
    prnu_rms: float | None = None,
) -> Table:
    """Detect the stars of an image and measure their sub-pixel centroids.

    Parameters
    ----------
    image : array_like (H, W) or (H, W, 3), or startrack.frames.Frame
        Pixels (ADU or electrons); RGB is converted to luminance.  A Frame
        also supplies its gain (for ADU images) and ``meta['saturation_adu']``.
    method : {"cog", "wcog", "iwcog", "gauss"}
        Centroid method (see :mod:`startrack.centroid.methods`).
    threshold_sigma : float
        Detection threshold in noise units of the matched-filtered image.
    dark, flat : array_like (H, W), optional
        Dark frame to subtract and flat field to divide by (median-normalised).
    saturation_adu : float, optional
        Saturation level; default the integer dtype's maximum (none for floats).
    gain_e_per_adu : float, optional
        Gain for the shot-noise part of the uncertainties; default 1 (or the Frame's).
    psf_sigma_px : float, optional
        Gaussian PSF sigma before pixel integration; default measured on the
        frame's bright stars by adaptive moments (1 px if there is none).
    min_area_px, max_area_px : int, optional
        Area limits of a detection region above threshold.
    max_stars : int, optional
        Measure only the ``max_stars`` brightest candidates.
    reject_sharp : bool
        Drop candidates sharper than the PSF (hot pixels, cosmic rays).
    keep_sharp : bool
        Keep them instead, flagged ``FLAG_SHARP``.
    deblend_sigma : float
        Saddle depth (filtered-noise units) that splits a region into two stars.
    deblend_residuals : bool
        After a first measurement, look for faint neighbours hidden in bright
        stars' wings: peaks of the residual (stamp minus the PSF models of the
        measured stars) above ``threshold_sigma``; they are added and everything
        is measured again.  (Skipped with ``max_stars``.)
    box_px : int
        Background mesh box size.
    cog_threshold_sigma : float
        Pixel threshold of the ``cog`` method (noise units above background).
    prnu_rms : float, optional
        Fractional photo-response non-uniformity left in the pixels, for the
        uncertainties (:mod:`~startrack.centroid.uncertainty`); default the
        Frame's detector ``prnu_rms`` unless a ``flat`` is given, else 0.

    Returns
    -------
    astropy.table.Table
        Sorted by flux (brightest first), columns :data:`COLUMNS` plus
        ``sigma_x_px, sigma_y_px, n_iter``; positions in pixels (x = column),
        flux and background in image units, ``sigma_px`` the 1-sigma
        uncertainty per axis.  ``meta`` holds the background, noise, PSF
        sigma, counts, ``time_ms`` and ``reason`` (why the table is empty).
    """
    t0 = time.perf_counter()
    check_method(method)
    _positive("threshold_sigma", threshold_sigma)
    if max_stars is not None and max_stars < 0:
        raise ConfigError(f"max_stars must be >= 0, got {max_stars}")
    if psf_sigma_px is not None:
        _positive("psf_sigma_px", psf_sigma_px)
    pixels, frame_info = frame_defaults(image)
    if prnu_rms is None:
        prnu_rms = 0.0 if flat is not None else frame_info.get("prnu_rms", 0.0)
    sigma_model = SigmaModel(prnu_rms=prnu_rms)
    img = check_image(pixels)
    gain = gain_e_per_adu if gain_e_per_adu is not None else frame_info.get("gain_e_per_adu", 1.0)
    _positive("gain_e_per_adu", gain)
    if saturation_adu is None:
        saturation_adu = frame_info.get("saturation_adu")
    if saturation_adu is None and np.issubdtype(img.dtype, np.integer):
        saturation_adu = float(np.iinfo(img.dtype).max)
    meta: dict[str, Any] = {
        "method": method,
        "threshold_sigma": float(threshold_sigma),
        "gain_e_per_adu": float(gain),
        "saturation_adu": saturation_adu,
    }

    def done(table: Table) -> Table:
        table.meta.update(meta)
        table.meta["time_ms"] = (time.perf_counter() - t0) * 1e3
        return table

    pix, reason = _prepare_pixels(img, dark=dark, flat=flat, gain=gain, saturation=saturation_adu)
    if pix is None:
        return done(empty_table(reason))
    bkg = estimate_background(pix.img, box_px=box_px)
    pix, bkg, meta["pattern_rms_adu"] = _remove_readout_pattern(pix, bkg, box_px)
    meta.update(background_adu=bkg.level_adu, noise_adu=bkg.noise_adu)
    det = detect_sources(
        pix.img,
        bkg,
        threshold_sigma=threshold_sigma,
        min_area_px=min_area_px,
        max_area_px=max_area_px,
        deblend_sigma=deblend_sigma,
        gain_e_per_adu=gain,
    )
    meta["n_candidates"] = len(det)
    psf_sigma_px, psf_source = _psf_width(pix, det, bkg, psf_sigma_px)
    meta.update(psf_sigma_px=psf_sigma_px, psf_sigma_source=psf_source)
    cand = _Candidates(
        det,
        np.where(det.blended, FLAG_BLENDED, 0).astype(np.int64),
        np.zeros(len(det), dtype=bool),
    )
    meta["n_sharp"] = 0
    if reject_sharp and len(cand):
        cand, meta["n_sharp"] = _reject_sharp(
            pix, cand, bkg, psf_sigma_px, psf_source, keep_sharp=keep_sharp
        )
    if max_stars is not None and len(cand) > max_stars:
        cand = cand.select(np.arange(len(cand)) < max_stars)  # sorted brightest peak first
    if len(cand) == 0:
        reason = (
            "no pixel above threshold"
            if meta["n_candidates"] == 0
            else "all candidates rejected (sharper than the PSF or outside the area limits)"
        )
        return done(empty_table(reason))
    config = MethodConfig(
        method=method,
        psf_sigma_px=psf_sigma_px,
        gain_e_per_adu=gain,
        cog_threshold_sigma=cog_threshold_sigma,
    )
    stamps = _cut_stamps(pix, bkg, cand, stamp_half_px(psf_sigma_px))
    res = config.run(stamps)
    pairs = close_pairs(stamps, psf_sigma_px)
    res = deblend_neighbours(res, stamps, config, pairs=pairs)
    if deblend_residuals and max_stars is None:
        cand, stamps, res, meta["n_residual_stars"], pairs = _add_residual_stars(
            pix, bkg, config, cand, stamps, res, threshold_sigma, pairs
        )
    clean = (cand.extra_flags & FLAG_BLENDED) == 0
    res = honest_sigma(stamps, res, config, sigma_model, pairs=pairs, reference=clean)
    flags, snr = final_flags_and_snr(res, stamps, cand.extra_flags, psf_sigma_px, gain)
    table = star_table(
        res,
        stamps,
        flags=flags,
        snr=snr,
        peak_adu=cand.det.peak_adu,
        area_px=cand.det.area_px,
        sort_by_flux=True,
    )
    table.meta["reason"] = ""
    return done(table)
