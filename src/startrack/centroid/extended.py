"""Bright extended bodies (the Moon, the Earth's limb) found and masked before centroiding.

A star tracker that sees the Moon or the sunlit Earth gets a large saturated
region whose edge, blurred by the PSF and lit unevenly (terminator,
earthshine, Lambertian limb), would otherwise give a crowd of false "stars"
and bias the background mesh around it.  On a real frame there is no truth
geometry, so the region is detected from the pixels:

1. **cores**: 8-connected regions of saturated pixels (``>= saturation_adu``)
   with at least ``min_saturated_area_px`` pixels.  A point source saturates
   a disk of radius ``sigma sqrt(2 ln(peak / saturation))``: Venus in a
   0.1 s seed-sensor frame (peak 170x saturation) covers ~32 px at sigma =
   1 px, and even 10^4 x saturation covers 58 px, so the default
   ``pi (6 sigma)^2`` (113 px at sigma = 1 px; at least 100) keeps every
   planet and star a point source and catches the Moon (a disk of ~530 px at
   full phase through a 70 arcsec pixel) and any sunlit Earth;
2. **grown** into every pixel connected to a core that stands above the
   background by ``grow_sigma`` noise units (the unsaturated earthshine,
   terminator and limb), then by ``margin_px`` (the PSF wings; default
   ``3 sigma + 2`` px).

:func:`find_stars_outside_extended` runs :func:`startrack.centroid.find_stars`
on the frame with the masked pixels replaced by background-like noise (the
median and robust noise of the unmasked pixels, from a fixed ``rng`` so a
frame always gives the same stars), so its background mesh is not pulled up
by the body, and drops any detection inside the mask.  A crescent Moon thinner
than ``min_saturated_area_px`` stays a single false detection, which
identification tolerates as it does a planet.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from startrack.centroid.frame_input import frame_defaults
from startrack.errors import ConfigError

__all__ = ["ExtendedRegions", "extended_regions", "find_stars_outside_extended", "mask_regions"]

_EIGHT = np.ones((3, 3), bool)


@dataclass(frozen=True)
class ExtendedRegions:
    """Large saturated regions of an image and the mask that covers them.

    Attributes
    ----------
    mask : ndarray of bool, shape (H, W)
        True on the regions, grown by their unsaturated edge and the margin.
    x_px, y_px : ndarray
        Centroid of each region's saturated core, px.
    saturated_area_px, area_px : ndarray of int
        Saturated pixels of each core; masked pixels of each region.
    """

    mask: NDArray[np.bool_]
    x_px: NDArray[np.float64]
    y_px: NDArray[np.float64]
    saturated_area_px: NDArray[np.int64]
    area_px: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.x_px.shape[0])

    def records(self) -> list[dict[str, float]]:
        """One dict per region (``x_px, y_px, saturated_area_px, area_px``)."""
        return [
            {
                "x_px": float(self.x_px[i]),
                "y_px": float(self.y_px[i]),
                "saturated_area_px": int(self.saturated_area_px[i]),
                "area_px": int(self.area_px[i]),
            }
            for i in range(len(self))
        ]


def _robust_level_noise(img: NDArray, keep: NDArray[np.bool_]) -> tuple[float, float]:
    sample = img[keep][:: max(1, int(keep.sum()) // 200_000)]
    if sample.size == 0:
        return 0.0, 0.0
    med = float(np.median(sample))
    mad = float(np.median(np.abs(sample - med)))
    return med, 1.4826 * mad


def extended_regions(
    image: Any,
    *,
    saturation_adu: float | None = None,
    psf_sigma_px: float = 1.0,
    min_saturated_area_px: int | None = None,
    grow_sigma: float = 5.0,
    margin_px: int | None = None,
) -> ExtendedRegions:
    """Find the large saturated regions of an image (see the module docstring).

    Parameters
    ----------
    image : array_like (H, W) or startrack.frames.Frame
        Pixels (a Frame also supplies its saturation level).
    saturation_adu : float, optional
        Saturation level; default the Frame's, else an integer dtype's maximum.
        A float image without one has no saturated pixels.
    psf_sigma_px : float
        PSF sigma, px (sets the default area and margin).
    min_saturated_area_px : int, optional
        Smallest saturated core of an extended body (default
        ``max(100, pi (6 sigma)^2)``).
    grow_sigma : float
        Growth threshold above the background, robust noise units.
    margin_px : int, optional
        Final dilation, px (default ``ceil(3 sigma) + 2``).

    Returns
    -------
    ExtendedRegions
    """
    pixels, info = frame_defaults(image)
    img = np.asarray(pixels)
    if img.ndim != 2:
        raise ConfigError(f"image must be 2-D (H, W), got shape {img.shape}")
    if not (math.isfinite(psf_sigma_px) and psf_sigma_px > 0):
        raise ConfigError(f"psf_sigma_px must be > 0, got {psf_sigma_px!r}")
    if saturation_adu is None:
        saturation_adu = info.get("saturation_adu")
    if saturation_adu is None and np.issubdtype(img.dtype, np.integer):
        saturation_adu = float(np.iinfo(img.dtype).max)
    if min_saturated_area_px is None:
        min_saturated_area_px = max(100, math.ceil(math.pi * (6.0 * psf_sigma_px) ** 2))
    if margin_px is None:
        margin_px = math.ceil(3.0 * psf_sigma_px) + 2
    empty = ExtendedRegions(
        mask=np.zeros(img.shape, bool),
        x_px=np.zeros(0),
        y_px=np.zeros(0),
        saturated_area_px=np.zeros(0, np.int64),
        area_px=np.zeros(0, np.int64),
    )
    if saturation_adu is None:
        return empty
    saturated = img >= saturation_adu
    if int(saturated.sum()) < min_saturated_area_px:
        return empty
    labels, n = ndimage.label(saturated, structure=_EIGHT)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    big = np.flatnonzero(sizes >= min_saturated_area_px)
    big = big[big > 0]
    if big.size == 0:
        return empty
    cores = np.isin(labels, big)
    level, noise = _robust_level_noise(img.astype(np.float64, copy=False), ~saturated)
    above = img > level + grow_sigma * max(noise, 1e-12)
    grown_labels, _ = ndimage.label(above | cores, structure=_EIGHT)
    keep = np.unique(grown_labels[cores])
    keep = keep[keep > 0]
    region = np.isin(grown_labels, keep)
    mask = ndimage.maximum_filter(region, size=2 * int(margin_px) + 1)
    # Per region: core centroid and sizes (regions that merged when grown count once).
    ids = np.unique(grown_labels[cores])
    ids = ids[ids > 0]
    cy, cx = np.nonzero(cores)
    owner = grown_labels[cy, cx]
    x = np.array([cx[owner == i].mean() for i in ids], float)
    y = np.array([cy[owner == i].mean() for i in ids], float)
    sat_area = np.array([(owner == i).sum() for i in ids], np.int64)
    area = np.array([(grown_labels == i).sum() for i in ids], np.int64)
    return ExtendedRegions(mask=mask, x_px=x, y_px=y, saturated_area_px=sat_area, area_px=area)


def mask_regions(
    image: NDArray, mask: NDArray[np.bool_], *, rng: np.random.Generator | int | None = 0
) -> NDArray:
    """A copy of ``image`` with the masked pixels replaced by background-like noise.

    Median plus robust noise of the unmasked pixels (same dtype; integer
    images are rounded and clipped to the dtype's range).
    """
    img = np.asarray(image)
    if mask.shape != img.shape:
        raise ConfigError(f"mask shape {mask.shape} differs from the image's {img.shape}")
    out = img.copy()
    if not mask.any():
        return out
    level, noise = _robust_level_noise(img.astype(np.float64, copy=False), ~mask)
    gen = np.random.default_rng(rng)
    fill = level + noise * gen.standard_normal(int(mask.sum()))
    if np.issubdtype(img.dtype, np.integer):
        info = np.iinfo(img.dtype)
        fill = np.clip(np.rint(fill), info.min, info.max)
    out[mask] = fill.astype(img.dtype)
    return out


def find_stars_outside_extended(
    image: Any,
    *,
    psf_sigma_px: float | None = None,
    saturation_adu: float | None = None,
    min_saturated_area_px: int | None = None,
    **find_stars_options: Any,
):
    """:func:`startrack.centroid.find_stars` with large saturated bodies masked first.

    Parameters
    ----------
    image : array_like (H, W) or startrack.frames.Frame
    psf_sigma_px : float, optional
        PSF sigma for the mask's default sizes (1 px if not given) and passed
        on to ``find_stars``.
    saturation_adu, min_saturated_area_px
        As for :func:`extended_regions` (``saturation_adu`` also goes to ``find_stars``).
    **find_stars_options
        Any other ``find_stars`` keyword.

    Returns
    -------
    astropy.table.Table
        ``find_stars``' table without detections inside the mask; ``meta``
        adds ``extended_regions`` (list of dicts) and ``n_masked_px``.
    """
    from startrack.centroid.core import find_stars

    regions = extended_regions(
        image,
        saturation_adu=saturation_adu,
        psf_sigma_px=1.0 if psf_sigma_px is None else psf_sigma_px,
        min_saturated_area_px=min_saturated_area_px,
    )
    opts = dict(find_stars_options, psf_sigma_px=psf_sigma_px, saturation_adu=saturation_adu)
    target = image
    if len(regions):
        pixels, _ = frame_defaults(image)
        filled = mask_regions(np.asarray(pixels), regions.mask)
        is_frame = hasattr(image, "image") and hasattr(image, "units")
        target = dataclasses.replace(image, image=filled) if is_frame else filled
    table = find_stars(target, **opts)
    if len(regions) and len(table):
        h, w = regions.mask.shape
        r = np.clip(np.rint(np.asarray(table["y_px"], float)), 0, h - 1).astype(np.intp)
        c = np.clip(np.rint(np.asarray(table["x_px"], float)), 0, w - 1).astype(np.intp)
        table = table[~regions.mask[r, c]]
    table.meta["extended_regions"] = regions.records()
    table.meta["n_masked_px"] = int(regions.mask.sum())
    return table
