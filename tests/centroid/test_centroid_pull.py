"""Honest uncertainties (issue 15): pulls of every matched star on default frames.

On seeded default frames of the seed sensor (full detector model, Hipparcos
to Hp 8) every centroid is matched to the truth and its pull
``error / sigma_px`` per axis is pooled in 1-mag bins of the truth
magnitude, blended stars included.  An honest ``sigma_px`` gives a pull
standard deviation of 1: the issue's band is 0.8-1.25 in every bin with at
least 100 stars, and only stars flagged edge, saturated or failed are
excused (at most 5 % of the matched stars).

Truth stars closer than half the PSF's pixel-integrated sigma (0.52 px) are
one star image (a double closer than that differs from one star by at most
``s_e^2 / 16`` in its second moments; Hipparcos holds a few dozen such pairs
in these fields) and are matched as their photocentre
(:func:`~startrack.centroid.match.merge_unresolved`).

The reference is the truth, and the band's width is the sampling scatter of
a standard deviation from 200-50,000 pulls of a heavy-tailed population
(blends): the terms of :mod:`startrack.centroid.uncertainty` taken out, the
bins at Hp 4-5 and 5-6 come out at 2.2 and 1.23-1.26
(``benchmarks/results/centroid_pull.md``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.centroid import (
    FLAG_EDGE,
    FLAG_FAILED,
    FLAG_SATURATED,
    find_stars,
    match_to_truth,
)
from startrack.centroid.match import merge_unresolved, pull_bins

N_FRAMES = 100
SEED = 1515
MATCH_RADIUS_PX = 1.5
MERGE_RADIUS_PX = 0.5 * math.sqrt(1.0**2 + 1.0 / 12.0)  # default PSF sigma 1 px
MIN_BIN_STARS = 100
PULL_BAND = (0.8, 1.25)
MAX_EXCUSED = 0.05


@pytest.mark.slow
def test_pull_std_per_magnitude_bin(render_frames):
    mags, errs, sigs, excused = [], [], [], []
    for fr in render_frames(N_FRAMES, seed=SEED):
        stars = find_stars(fr)
        truth = merge_unresolved(fr.stars, MERGE_RADIUS_PX)
        mt = match_to_truth(stars, truth, MATCH_RADIUS_PX)
        ci = np.asarray(mt.pairs["centroid_index"], int)
        ti = np.asarray(mt.pairs["truth_index"], int)
        mags.append(np.asarray(truth["mag"], float)[ti])
        errs.append(np.column_stack([mt.pairs["dx_px"], mt.pairs["dy_px"]]))
        sigs.append(np.column_stack([stars["sigma_x_px"], stars["sigma_y_px"]])[ci])
        flags = np.asarray(stars["flags"], int)[ci]
        excused.append((flags & (FLAG_EDGE | FLAG_SATURATED | FLAG_FAILED)) != 0)
    excused = np.concatenate(excused)
    rows = pull_bins(
        np.concatenate(mags), np.concatenate(errs), np.concatenate(sigs), excused=excused
    )
    checked = [r for r in rows if r["n"] >= MIN_BIN_STARS]
    # Hp 2-8 all hold >= 100 stars in 100 frames (~380 stars each).
    assert len(checked) >= 5, rows
    assert excused.mean() <= MAX_EXCUSED
    table = {f"{r['mag_lo']:.0f}-{r['mag_hi']:.0f}": round(r["pull_std"], 3) for r in checked}
    for r in checked:
        assert PULL_BAND[0] <= r["pull_std"] <= PULL_BAND[1], table
