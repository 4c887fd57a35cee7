"""Centroid noise: Gaussian per axis, independent, averaged over K frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.errors import ConfigError
from startrack.sky import noisy_centroids

N = 20_000


@pytest.mark.parametrize("n_frames", [1, 10])
def test_scatter_is_sigma_over_root_k_per_axis_and_unbiased(n_frames):
    x0 = np.linspace(0.0, 1000.0, N)
    y0 = np.linspace(500.0, 20.0, N)
    x, y = noisy_centroids(x0, y0, sigma_px=0.3, n_frames=n_frames, rng=5)
    expected = 0.3 / math.sqrt(n_frames)
    for d in (x - x0, y - y0):
        # Sample std of N normals: relative standard error 1/sqrt(2N) = 0.5 %; 4 sigma.
        assert np.std(d) == pytest.approx(expected, rel=4 / math.sqrt(2 * N))
        # Mean: standard error expected / sqrt(N); 4 sigma.
        assert abs(np.mean(d)) < 4 * expected / math.sqrt(N)
    # The axes are independent: correlation coefficient ~ N(0, 1/sqrt(N)).
    assert abs(np.corrcoef(x - x0, y - y0)[0, 1]) < 4 / math.sqrt(N)
    # Gaussian, not uniform or Laplacian: the kurtosis of a normal is 3 (s.e. sqrt(24/N)).
    d = (x - x0) / np.std(x - x0)
    assert np.mean(d**4) == pytest.approx(3.0, abs=4 * math.sqrt(24 / N))


def test_per_star_sigma_and_reproducibility():
    sigma = np.where(np.arange(N) % 2 == 0, 0.05, 0.5)
    x, y = noisy_centroids(np.zeros(N), np.zeros(N), sigma_px=sigma, rng=9)
    for s in (0.05, 0.5):
        rows = sigma == s
        # N/2 stars per sigma: relative standard error 1/sqrt(N); 4 sigma.
        assert np.std(x[rows]) == pytest.approx(s, rel=4 / math.sqrt(N))
        assert np.std(y[rows]) == pytest.approx(s, rel=4 / math.sqrt(N))
    again = noisy_centroids(np.zeros(N), np.zeros(N), sigma_px=sigma, rng=9)
    np.testing.assert_array_equal(again[0], x)
    zero = noisy_centroids([1.5, 2.5], [3.0, 4.0], sigma_px=0.0, rng=1)
    np.testing.assert_array_equal(zero[0], [1.5, 2.5])


def test_bad_input_is_refused():
    with pytest.raises(ConfigError, match="sigma_px must be >= 0"):
        noisy_centroids([1.0], [1.0], sigma_px=-0.1, rng=0)
    with pytest.raises(ConfigError, match="one per star"):
        noisy_centroids([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], sigma_px=[0.1, 0.2], rng=0)
    with pytest.raises(ConfigError, match="n_frames"):
        noisy_centroids([1.0], [1.0], sigma_px=0.1, n_frames=0, rng=0)
    with pytest.raises(ConfigError, match="differ in length"):
        noisy_centroids([1.0, 2.0], [1.0], sigma_px=0.1, rng=0)
