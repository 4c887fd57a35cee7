"""Centroid noise of point-level simulations: what a centroider adds to a true position.

Zero-mean Gaussian noise per axis, independent between axes, stars and
frames; averaged over ``n_frames`` frames (the ground procedures image a
static scene K times and average, which divides the sigma by sqrt(K)).  The
draws are one ``(n_frames, 2, N)`` block from the given generator, so a run
is reproducible from its seed.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError

__all__ = ["noisy_centroids"]


def noisy_centroids(
    x_px: ArrayLike,
    y_px: ArrayLike,
    *,
    sigma_px: ArrayLike,
    n_frames: int = 1,
    rng: np.random.Generator | int | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Measured centroids: the true positions plus Gaussian noise, averaged over frames.

    Parameters
    ----------
    x_px, y_px : array_like, shape (N,)
        True (noise-free) positions, px.
    sigma_px : float or array_like of shape (N,)
        Per-frame, per-axis standard deviation, px (>= 0).
    n_frames : int
        Frames averaged (>= 1): the result's scatter is ``sigma_px / sqrt(n_frames)``.
    rng : Generator, int or None
        Random source.

    Returns
    -------
    x_px, y_px : ndarray, shape (N,)
        Measured positions, px.
    """
    x = np.asarray(x_px, dtype=float).ravel()
    y = np.asarray(y_px, dtype=float).ravel()
    if x.shape != y.shape:
        raise ConfigError(f"x_px and y_px differ in length ({x.size} and {y.size})")
    sigma = np.asarray(sigma_px, dtype=float)
    if sigma.ndim > 1 or sigma.size not in (1, x.size) or not np.all(sigma >= 0):
        raise ConfigError(f"sigma_px must be >= 0, a scalar or one per star; got {sigma_px!r}")
    if isinstance(n_frames, bool) or int(n_frames) != n_frames or n_frames < 1:
        raise ConfigError(f"n_frames must be a positive integer, got {n_frames!r}")
    rng = np.random.default_rng(rng)
    noise = rng.normal(0.0, sigma, size=(int(n_frames), 2, x.size)).mean(axis=0)
    return x + noise[0], y + noise[1]
