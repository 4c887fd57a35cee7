"""Sky background and noise: a local mesh of boxes and a global robust value.

The image is cut into boxes (default 64 x 64 px).  In each box a sigma-clipped
mean and standard deviation are computed from a regular sub-sample of its
pixels (every ``step_px``-th row and column): three order statistics
(15.87, 50, 84.13 %) of the sorted sample give a robust first guess, one
3-sigma clipping pass gives the mean and the standard deviation (divided by
0.9865, the standard deviation of a unit normal truncated at +-3).  Star
pixels are a small fraction of a box and fall outside the clip.  The box
values are median-filtered over 3 x 3 boxes (so that a bright star or a
nebula cannot pull one box away from its neighbours) and interpolated
bilinearly between box centres.  The global level and noise are the
sigma-clipped (:func:`astropy.stats.sigma_clipped_stats`) medians of the box
values.

Sub-sampling by 2 keeps ~1000 samples per box (~3 % error on the noise before
the median filter) and costs ~0.5 ms on a 1024 x 1024 frame; a full-frame
filter would cost 15-25 ms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from astropy.stats import sigma_clipped_stats
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from startrack.errors import ConfigError, FrameFormatError

__all__ = ["Background", "apply_dark_flat", "estimate_background"]

# Standard deviation of a unit normal truncated at +-3 sigma.
_TRUNCATED_STD_3SIGMA = 0.986_5


@dataclass(frozen=True, kw_only=True)
class Background:
    """Background level and noise of an image, global and on a mesh of boxes.

    Attributes
    ----------
    level_adu, noise_adu : float
        Global robust background level and per-pixel noise (image units).
    mesh_level_adu, mesh_noise_adu : ndarray, shape (ny, nx)
        Median-filtered box values.
    box_y_px, box_x_px : int
        Box size; box ``(j, i)`` covers rows ``[j*box_y_px, (j+1)*box_y_px)``
        (the last row/column of boxes also covers the remainder).
    shape : tuple of int
        Image shape ``(height, width)``.
    """

    level_adu: float
    noise_adu: float
    mesh_level_adu: NDArray[np.float64]
    mesh_noise_adu: NDArray[np.float64]
    box_y_px: int
    box_x_px: int
    shape: tuple[int, int]

    def _mesh_coordinates(
        self, x_px: NDArray[np.float64], y_px: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        # Fractional box index: box centre j sits at (j + 0.5) * box - 0.5.
        iy = (np.asarray(y_px, dtype=float) + 0.5) / self.box_y_px - 0.5
        ix = (np.asarray(x_px, dtype=float) + 0.5) / self.box_x_px - 0.5
        return np.stack([np.atleast_1d(iy), np.atleast_1d(ix)])

    def at(
        self, x_px: ArrayLike, y_px: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Bilinearly interpolated ``(level, noise)`` at pixel positions."""
        coords = self._mesh_coordinates(np.asarray(x_px), np.asarray(y_px))
        level = ndimage.map_coordinates(self.mesh_level_adu, coords, order=1, mode="nearest")
        noise = ndimage.map_coordinates(self.mesh_noise_adu, coords, order=1, mode="nearest")
        return level, noise

    def level_map(self) -> NDArray[np.float32]:
        """Full-size background level map (costs a full-frame interpolation)."""
        return self._full_map(self.mesh_level_adu)

    def noise_map(self) -> NDArray[np.float32]:
        """Full-size per-pixel noise map (costs a full-frame interpolation)."""
        return self._full_map(self.mesh_noise_adu)

    def _full_map(self, mesh: NDArray[np.float64]) -> NDArray[np.float32]:
        h, w = self.shape
        iy = (np.arange(h) + 0.5) / self.box_y_px - 0.5
        ix = (np.arange(w) + 0.5) / self.box_x_px - 0.5
        grid = np.meshgrid(iy, ix, indexing="ij")
        return ndimage.map_coordinates(mesh, grid, order=1, mode="nearest").astype(np.float32)


def _box_stats(
    image: NDArray, ny: int, nx: int, by: int, bx: int, step: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Clipped mean and standard deviation of each box from a sub-sample."""
    sub = image[: ny * by : step, : nx * bx : step]
    sy, sx = sub.shape[0] // ny, sub.shape[1] // nx
    blocks = (
        sub[: ny * sy, : nx * sx]
        .reshape(ny, sy, nx, sx)
        .transpose(0, 2, 1, 3)
        .reshape(ny, nx, sy * sx)
        .astype(np.float32)
    )
    n = blocks.shape[-1]
    k16, k50, k84 = round(0.1587 * (n - 1)), (n - 1) // 2, round(0.8413 * (n - 1))
    # A full SIMD sort is ~10x faster than a partition with three kth values.
    srt = np.sort(blocks, axis=-1)
    p16, p50, p84 = srt[..., k16], srt[..., k50], srt[..., k84]
    # Integer data with sub-ADU noise can have p16 == p84; keep a floor so the
    # clip still admits the central quantisation levels.
    sigma0 = np.maximum((p84 - p16) / 2.0, 0.5)
    centred = srt - p50[..., None]  # small values: float32 sums are exact enough
    keep = (np.abs(centred) <= (3.0 * sigma0)[..., None]).astype(np.float32)
    count = np.maximum(keep.sum(axis=-1, dtype=np.float64), 2.0)
    kc = keep * centred
    m1 = np.einsum("...i->...", kc, dtype=np.float64) / count
    m2 = np.einsum("...i,...i->...", kc, centred, dtype=np.float64) / count
    var = np.maximum(m2 - m1**2, 0.0) * count / (count - 1.0)
    mean = p50 + m1
    return mean, np.sqrt(var) / _TRUNCATED_STD_3SIGMA


def estimate_background(
    image: ArrayLike,
    *,
    box_px: int = 64,
    filter_boxes: int = 3,
    step_px: int = 2,
    noise_floor_adu: float | None = None,
) -> Background:
    """Estimate the background level and noise of a 2-D image.

    Parameters
    ----------
    image : array_like, shape (H, W)
        Finite pixel values (replace NaN before calling).
    box_px : int
        Mesh box size in pixels (clipped to the image size).
    filter_boxes : int
        Size of the median filter over the mesh, in boxes (1 = none).
    step_px : int
        Sub-sampling step inside each box (1 = every pixel).
    noise_floor_adu : float, optional
        Lower bound on the noise; default ``1/sqrt(12)`` (quantisation) for
        integer images and ``1e-6 * max(1, |level|)`` for float images.

    Returns
    -------
    Background
    """
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise FrameFormatError(f"background needs a non-empty 2-D image, got shape {img.shape}")
    if box_px < 1 or step_px < 1 or filter_boxes < 1:
        raise ConfigError("box_px, step_px and filter_boxes must be >= 1")
    h, w = img.shape
    ny, nx = max(1, h // box_px), max(1, w // box_px)
    by, bx = h // ny, w // nx
    step = max(1, min(step_px, by // 4, bx // 4))
    mean, std = _box_stats(img, ny, nx, by, bx, step)
    if filter_boxes > 1 and (ny > 1 or nx > 1):
        mean = ndimage.median_filter(mean, size=filter_boxes, mode="nearest")
        std = ndimage.median_filter(std, size=filter_boxes, mode="nearest")
    if mean.size >= 3:
        _, level, _ = sigma_clipped_stats(mean, sigma=3.0, maxiters=5)
        _, noise, _ = sigma_clipped_stats(std, sigma=3.0, maxiters=5)
    else:
        level, noise = float(np.median(mean)), float(np.median(std))
    if noise_floor_adu is None:
        if np.issubdtype(img.dtype, np.integer):
            noise_floor_adu = 1.0 / math.sqrt(12.0)
        else:
            noise_floor_adu = 1e-6 * max(1.0, abs(float(level)))
    std = np.maximum(std, noise_floor_adu)
    return Background(
        level_adu=float(level),
        noise_adu=float(max(noise, noise_floor_adu)),
        mesh_level_adu=mean.astype(np.float64),
        mesh_noise_adu=std.astype(np.float64),
        box_y_px=by,
        box_x_px=bx,
        shape=(h, w),
    )


def apply_dark_flat(
    image: ArrayLike, *, dark: ArrayLike | None = None, flat: ArrayLike | None = None
) -> NDArray[np.float32]:
    """Dark-subtract and flat-field an image: ``(image - dark) / (flat / median(flat))``.

    Parameters
    ----------
    image : array_like, shape (H, W)
    dark : array_like, shape (H, W), optional
        Dark frame (bias + dark current) in the image's units and exposure.
    flat : array_like, shape (H, W), optional
        Flat field (any scale; normalised by its median).  Pixels where the
        flat is not positive and finite become NaN (masked downstream).

    Returns
    -------
    ndarray of float32
    """
    out = np.asarray(image, dtype=np.float32)
    if out.ndim != 2:
        raise FrameFormatError(f"image must be 2-D, got shape {out.shape}")
    if dark is not None:
        d = np.asarray(dark, dtype=np.float32)
        if d.shape != out.shape:
            raise ConfigError(f"dark frame shape {d.shape} does not match image {out.shape}")
        out = out - d
    if flat is not None:
        f = np.asarray(flat, dtype=np.float32)
        if f.shape != out.shape:
            raise ConfigError(f"flat field shape {f.shape} does not match image {out.shape}")
        good = np.isfinite(f) & (f > 0)
        if not good.any():
            raise ConfigError("flat field has no positive finite pixel")
        norm = np.where(good, f / np.median(f[good]), np.nan).astype(np.float32)
        out = out / norm
    return np.array(out, dtype=np.float32, copy=True) if out is image else out
