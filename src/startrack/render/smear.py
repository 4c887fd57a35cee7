"""Motion smear: star paths across the focal plane during an exposure.

The camera turns with a constant angular velocity ``omega`` (rad/s, expressed
in the camera frame) during the exposure.  Its attitude at time ``t`` from
mid-exposure is ``R(t) = Rot(-omega t) R(0)``, so a fixed star's camera-frame
direction moves as ``s(t) = Rot(-omega t) s(0)`` (``ds/dt = -omega x s``).
The attitude and the truth position of a frame refer to mid-exposure
(``t = 0``).

The exposure is split into ``K`` equal sub-intervals and the star is drawn at
each interval's midpoint with flux ``1/K`` (midpoint rule): for a straight
path the centroid of the drawn streak is exactly the mid-exposure point.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from startrack.errors import ConfigError

__all__ = [
    "as_rate_rad_per_s",
    "attitude_at",
    "path_vectors",
    "sample_times_s",
    "smear_angle_rad",
]


def as_rate_rad_per_s(rate_deg_per_s: ArrayLike | None) -> NDArray[np.float64]:
    """Validate an angular rate (deg/s, camera frame) and convert it to rad/s."""
    if rate_deg_per_s is None:
        return np.zeros(3)
    rate = np.asarray(rate_deg_per_s, dtype=float)
    if rate.shape != (3,) or not np.all(np.isfinite(rate)):
        raise ConfigError(
            "rate_deg_per_s must be 3 finite numbers (wx, wy, wz) in deg/s, "
            f"got {rate_deg_per_s!r}"
        )
    return np.radians(rate)


def sample_times_s(exposure_s: float, n_samples: int) -> NDArray[np.float64]:
    """Midpoints of ``n_samples`` equal sub-intervals of the exposure, s from mid-exposure."""
    if n_samples < 1:
        raise ConfigError(f"n_samples must be >= 1, got {n_samples}")
    k = np.arange(n_samples)
    return ((k + 0.5) / n_samples - 0.5) * float(exposure_s)


def path_vectors(
    s_cam: ArrayLike, rate_rad_per_s: ArrayLike, times_s: ArrayLike
) -> NDArray[np.float64]:
    """Camera-frame directions of stars at the given times.

    Parameters
    ----------
    s_cam : array_like, shape (N, 3)
        Directions at mid-exposure.
    rate_rad_per_s : array_like, shape (3,)
        Camera angular velocity in the camera frame, rad/s.
    times_s : array_like, shape (K,)
        Times from mid-exposure, s.

    Returns
    -------
    ndarray, shape (N, K, 3)
    """
    s = np.atleast_2d(np.asarray(s_cam, float))
    w = np.asarray(rate_rad_per_s, float)
    t = np.atleast_1d(np.asarray(times_s, float))
    rots = Rotation.from_rotvec(-t[:, None] * w[None, :])  # K rotations
    m = rots.as_matrix()  # (K, 3, 3)
    return np.einsum("kij,nj->nki", m, s)


def attitude_at(attitude: Rotation, rate_rad_per_s: ArrayLike, t_s: float) -> Rotation:
    """``R_cam_from_icrs`` at ``t_s`` seconds from mid-exposure."""
    w = np.asarray(rate_rad_per_s, float)
    return Rotation.from_rotvec(-float(t_s) * w) * attitude


def smear_angle_rad(rate_rad_per_s: ArrayLike, exposure_s: float) -> float:
    """Total angle the camera turns during the exposure, rad."""
    return float(np.linalg.norm(np.asarray(rate_rad_per_s, float))) * float(exposure_s)
