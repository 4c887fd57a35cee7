"""Published star counts and the Hipparcos survey's completeness (for :mod:`startrack.twin.faint`).

* **Star counts**: the number of stars brighter than each magnitude over the
  whole sky in the combined Tycho-2 and UCAC4 catalogues (HNSKY's
  star-count table, hnsky.com/star_count.htm; Tycho-2 is 99 % complete to
  V = 11), :func:`all_sky_counts_per_deg2`.  Its shape (x 2.9-3.1 per
  magnitude at V = 6-9) is used at every galactic latitude, scaled to the
  field by the catalog's own count: Hipparcos's complete counts show no
  latitude dependence of that slope (d log N / dV at V = 6-7 is 0.47-0.51 in
  every 5-30 deg band of |b|, 0.49 over the sky;
  ``tests/twin/test_twin_starcounts.py``), whereas the published model with
  latitude that reaches these magnitudes, the Bahcall & Soneira (1980, ApJS
  44, 73) approximation eq. (B1), valid at |b| >= 20 deg only, gives 0.41
  and under-counts Hipparcos at |b| > 60 deg by 1.8x at V < 7 (it is built
  for faint stars): so it is not used (docs/twin.md).
* **Hipparcos's completeness**: the Hipparcos Input Catalogue's survey is
  complete to ``V = 7.9 + 1.1 sin|b|`` for spectral types earlier than G5
  and ``V = 7.3 + 1.1 sin|b|`` for G5 and later (ESA 1997, *The Hipparcos
  and Tycho Catalogues*, vol. 1, sect. 1.2; Turon et al. 1992),
  :func:`survey_limit_v_mag`.  Hipparcos-2 carries Hp and B-V but no
  spectral type, so G5 is taken as B-V = 0.68 (a G5 V star); V comes from
  Hp and B-V through Bessell (2000), PASP 112, 961, table 2 (``V - Hp``
  against ``BT - VT``, with ``B - V = (BT - VT) + del(B - V)``), held at its
  last value redward of B-V = 1.03 (Aldebaran, B-V = 1.54, V = 0.86, has
  Hp = 1.00: ``V - Hp = -0.14``, the table's -0.16).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "ALL_SKY_COUNTS",
    "G5_BV_MAG",
    "all_sky_counts_per_deg2",
    "survey_limit_v_mag",
    "v_minus_hp_mag",
]

#: (V, number of stars brighter over the whole sky): Tycho-2 + UCAC4 (HNSKY).
ALL_SKY_COUNTS = (
    (3.0, 191.0),
    (4.0, 558.0),
    (5.0, 1744.0),
    (6.0, 5326.0),
    (7.0, 16503.0),
    (8.0, 48559.0),
    (9.0, 139375.0),
    (10.0, 382925.0),
    (11.0, 1048084.0),
    (12.0, 2955951.0),
    (13.0, 7346735.0),
    (14.0, 17214116.0),
    (15.0, 39387795.0),
    (16.0, 88896114.0),
)
#: Spectral type G5 as a B-V colour (main sequence), mag.
G5_BV_MAG = 0.68
_SKY_DEG2 = 4.0 * math.pi * (180.0 / math.pi) ** 2

# Bessell (2000) table 2, rows (BT-VT, del(B-V) = (B-V) - (BT-VT), V-Hp), mag.
_BESSELL_TABLE2 = np.array(
    [
        (-0.25, +0.031, +0.066),
        (-0.20, +0.021, +0.051),
        (-0.15, +0.011, +0.036),
        (-0.10, +0.005, +0.021),
        (-0.05, +0.002, +0.006),
        (-0.00, -0.005, -0.011),
        (+0.05, -0.010, -0.025),
        (+0.10, -0.017, -0.038),
        (+0.15, -0.020, -0.048),
        (+0.20, -0.021, -0.058),
        (+0.25, -0.023, -0.069),
        (+0.30, -0.025, -0.079),
        (+0.35, -0.025, -0.087),
        (+0.40, -0.026, -0.094),
        (+0.45, -0.030, -0.101),
        (+0.50, -0.035, -0.108),
        (+0.55, -0.045, -0.114),
        (+0.60, -0.051, -0.120),
        (+0.65, -0.060, -0.127),
        (+0.70, -0.068, -0.131),
        (+0.75, -0.076, -0.134),
        (+0.80, -0.085, -0.137),
        (+0.85, -0.094, -0.142),
        (+0.90, -0.104, -0.147),
        (+0.95, -0.113, -0.151),
        (+1.00, -0.122, -0.155),
        (+1.05, -0.131, -0.158),
        (+1.10, -0.142, -0.157),
        (+1.15, -0.154, -0.160),
        (+1.20, -0.166, -0.162),
    ]
)
_BESSELL_BV = _BESSELL_TABLE2[:, 0] + _BESSELL_TABLE2[:, 1]


def v_minus_hp_mag(bv_mag: ArrayLike) -> NDArray[np.float64]:
    """``V - Hp`` for a B-V colour (Bessell 2000, table 2; clamped at its ends), mag."""
    bv = np.asarray(bv_mag, dtype=float)
    return np.interp(bv, _BESSELL_BV, _BESSELL_TABLE2[:, 2])


def survey_limit_v_mag(b_deg: float, bv_mag: ArrayLike) -> NDArray[np.float64]:
    """V to which the Hipparcos survey is complete at latitude ``b_deg`` for colour ``bv_mag``."""
    base = np.where(np.asarray(bv_mag, dtype=float) < G5_BV_MAG, 7.9, 7.3)
    return base + 1.1 * abs(math.sin(math.radians(b_deg)))


def _all_sky_cumulative(v_mag: ArrayLike) -> NDArray[np.float64]:
    """Whole-sky number of stars brighter than ``v_mag`` (log-linear in the table)."""
    m, n = np.array(ALL_SKY_COUNTS).T
    return 10.0 ** np.interp(v_mag, m, np.log10(n))


def all_sky_counts_per_deg2(v_mag: ArrayLike) -> NDArray[np.float64]:
    """Mean stars per square degree brighter than ``v_mag`` over the whole sky (Tycho-2 + UCAC4).

    Parameters
    ----------
    v_mag : array_like
        Limiting magnitudes, V (3-16, the table's range; log-linear between its rows).

    Returns
    -------
    ndarray
        Cumulative counts, stars per square degree.
    """
    return _all_sky_cumulative(v_mag) / _SKY_DEG2
