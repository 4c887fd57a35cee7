"""Body-rate noise (jitter) and gyro noise of a scenario.

Jitter model
------------
Each body axis's jitter angle ``theta(t)`` is a first-order Gauss-Markov
(Ornstein-Uhlenbeck) process, ``dtheta/dt = -theta / tau + w(t)``, driven by
white rate noise ``w`` of one-sided power spectral density ``S``
((rad/s)^2/Hz, the scenario's ``jitter_rate_psd_rad2_per_s2_per_hz``) with
correlation time ``tau`` (``jitter_correlation_s``, the attitude control
loop's time constant).  Above ``1 / (2 pi tau)`` the body rate is white with
PSD ``S``; below it the control loop holds the attitude, so the angle stays
bounded with stationary variance ``sigma_theta^2 = S tau / 4`` (two-sided
PSD ``S/2``, ``sigma^2 = (S/2) / (2/tau)``).  It is sampled exactly
(``theta_k+1 = phi theta_k + sqrt(sigma^2 (1 - phi^2)) xi``, ``phi =
exp(-dt/tau)``) at the start, middle and end of every exposure: the middle
is the frame's attitude, ``(end - start) / exposure`` the jitter's mean rate
over the exposure (what smears the stars).

The true attitude is ``R_body_true = Rot(-theta) R_body_law``, so the true
body rate is the law's plus that mean jitter rate.  A gyro measures it with
white noise of ``gyro_noise_deg_per_s`` (1-sigma per axis per frame).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["exposure_jitter", "ou_samples"]


@numba.njit(cache=True)
def _ou_kernel(t: NDArray, sigma: float, tau: float, xi: NDArray) -> NDArray:  # pragma: no cover
    n, m = xi.shape
    out = np.empty((n, m))
    for j in range(m):
        out[0, j] = sigma * xi[0, j]
    for k in range(1, n):
        phi = math.exp(-(t[k] - t[k - 1]) / tau)
        scale = sigma * math.sqrt(max(1.0 - phi * phi, 0.0))
        for j in range(m):
            out[k, j] = phi * out[k - 1, j] + scale * xi[k, j]
    return out


def ou_samples(
    t_s: NDArray, *, sigma_rad: float, tau_s: float, rng: np.random.Generator, axes: int = 3
) -> NDArray[np.float64]:
    """A stationary OU process at increasing times ``t_s``, shape (T, axes), rad."""
    t = np.asarray(t_s, dtype=np.float64)
    xi = rng.standard_normal((t.size, axes))
    if sigma_rad == 0.0 or t.size == 0:
        return np.zeros((t.size, axes))
    return _ou_kernel(t, float(sigma_rad), float(tau_s), xi)


def exposure_jitter(
    t_s: NDArray,
    *,
    exposure_s: float,
    psd_rad2_per_s2_per_hz: float,
    correlation_s: float,
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Jitter angle at mid-exposure and its mean rate over each exposure.

    Parameters
    ----------
    t_s : ndarray, shape (T,)
        Mid-exposure times, increasing, s.
    exposure_s : float
        Exposure, s.
    psd_rad2_per_s2_per_hz : float
        One-sided PSD of the body-rate noise, (rad/s)^2/Hz.
    correlation_s : float
        Correlation time of the jitter angle, s.
    rng : Generator

    Returns
    -------
    theta_rad : ndarray, shape (T, 3)
        Jitter rotation vector (body axes) at mid-exposure, rad.
    rate_rad_s : ndarray, shape (T, 3)
        Mean jitter rate over each exposure (zero for a zero exposure), rad/s.
    """
    t = np.asarray(t_s, dtype=np.float64)
    sigma = math.sqrt(psd_rad2_per_s2_per_hz * correlation_s / 4.0)
    half = 0.5 * float(exposure_s)
    if half == 0.0:
        return ou_samples(t, sigma_rad=sigma, tau_s=correlation_s, rng=rng), np.zeros((t.size, 3))
    times = np.concatenate([t - half, t, t + half])
    order = np.argsort(times, kind="stable")
    samples = np.empty((times.size, 3))
    samples[order] = ou_samples(times[order], sigma_rad=sigma, tau_s=correlation_s, rng=rng)
    start, mid, end = np.split(samples, 3)
    return mid, (end - start) / (2.0 * half)
