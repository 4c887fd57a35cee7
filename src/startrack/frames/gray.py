"""Colour to one channel: the single conversion every image reader uses."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["to_gray"]


def to_gray(image: ArrayLike) -> NDArray:
    """One channel from a grey or colour image.

    ``(H, W)`` passes through unchanged (dtype kept); grey + alpha
    ``(H, W, 1|2)`` gives its first channel; colour ``(H, W, 3|4)`` (or
    channels-first ``(3|4, H, W)``, as some TIFFs store it) gives the
    ITU-R BT.709 luminance ``Y = 0.2125 R + 0.7154 G + 0.0721 B``
    (:func:`skimage.color.rgb2gray`), alpha ignored, as float32.

    Why these weights and not the plain mean of R, G, B: camera JPEGs and
    most colour TIFFs are sRGB, whose primaries are BT.709's, so this is the
    luminance (luma for gamma-encoded pixels) that every image tool means by
    grey; and it puts 72 % of the weight on green, which a Bayer sensor
    samples twice as densely as red or blue, so it is the least interpolated
    and least noisy channel, where the mean gives the sparse, usually
    noisiest blue channel a third.  The weights sum to 1, so a grey image
    stored as three equal channels comes back unchanged.  The result is
    float32 because a weighted sum of integers is not one: rounding it would
    add 0.29 ADU rms of quantisation to faint 8-bit star profiles.

    Parameters
    ----------
    image : array_like
        ``(H, W)``, ``(H, W, C)`` or ``(C, H, W)`` pixels, C in 1-4.

    Returns
    -------
    ndarray, shape (H, W)
        Other shapes are returned unchanged, for the caller to reject.
    """
    img = np.asarray(image)
    if img.ndim != 3:
        return img
    if img.shape[-1] in (3, 4):
        from skimage.color import rgb2gray

        # Float input: rgb2gray keeps the ADU scale (integers it would rescale to [0, 1]).
        return rgb2gray(img[..., :3].astype(np.float32)).astype(np.float32, copy=False)
    if img.shape[-1] in (1, 2):
        return img[..., 0]
    if img.shape[0] in (3, 4):
        return to_gray(np.moveaxis(img, 0, -1))
    return img
