"""The one compiled median (:mod:`startrack.medians`) against ``numpy.median``.

numpy's median is the independent reference: the middle element of an odd
sample, the mean ``(a + b) / 2`` of the two middle ones of an even one.  The
values must be equal to the bit, through every function the stages call:
``median``/``row_medians`` and ``median_of`` (also inside a compiled
kernel, as identification calls it).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from startrack.medians import median, median_of, median_of_sorted, row_medians


@numba.njit(cache=False)
def _inside_a_kernel(a):
    # How identification calls it: from compiled code, on a slice.
    return median_of(a[1:])


@pytest.mark.parametrize("n", [1, 2, 3, 4, 9, 10, 40, 41, 256, 257])
def test_every_median_equals_numpy(n):
    rng = np.random.default_rng(100 + n)
    # Offset and spread so that the even-sample mean rounds (a + b is not exact).
    a = 1e3 + rng.normal(scale=7.3, size=n)
    ref = float(np.median(a))
    assert median_of(a) == ref
    assert median(a) == ref
    assert median_of_sorted(np.sort(a)) == ref
    b = np.concatenate([[np.inf], a])
    assert _inside_a_kernel(b) == ref
    # Ties and an input left as it was.
    c = np.round(a, 0)
    before = c.copy()
    assert median_of(c) == float(np.median(c))
    np.testing.assert_array_equal(c, before)


def test_even_sample_is_the_mean_of_the_two_middle_values():
    # Analytic: {1, 2, 4, 100} -> (2 + 4) / 2 = 3, not 2, 4, nor the mean 26.75.
    a = np.array([100.0, 2.0, 1.0, 4.0])
    assert median_of(a) == 3.0 == float(np.median(a))


def test_rows_nan_and_empty():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(4, 12))
    a[2, 3] = np.nan
    got = row_medians(a)
    ref = np.median(a, axis=1)
    assert math.isnan(got[2]) and math.isnan(ref[2])
    np.testing.assert_array_equal(got[[0, 1, 3]], ref[[0, 1, 3]])
    assert math.isnan(median_of(np.zeros(0)))
    assert math.isnan(median(np.zeros(0)))
