"""Image level: rendered frames -> centroid -> identify (issue 5: >= 99 % of frames).

The fast tests resolve the 99 % claim against a solver 15 times worse (34
frames, at most 2 failures: ``binomial_design``); the slow ones against one 3
times worse (595 frames, at most 12).
"""

from __future__ import annotations

import numpy as np
import pytest

from startrack.attitude import attitude_error, random_attitudes
from startrack.centroid import find_stars
from startrack.identify import identify
from startrack.render import render_frame

#: Claimed failure rate of image-level identification.
FAIL_RATE = 0.01


def _run(seed_camera, n, seed, id_camera=None, max_cross_arcsec=60.0):
    id_camera = seed_camera if id_camera is None else id_camera
    rots = random_attitudes(n, rng=seed)
    correct = 0
    for i in range(n):
        frame = render_frame(seed_camera, rots[i], rng=seed + i)
        stars = find_stars(frame)
        r = identify(stars, id_camera)
        if not r.identified:
            continue
        # Truth: the rendered star nearest each matched centroid (within 1.5 px).
        t = frame.stars
        tx, ty, thip = (np.asarray(t[c]) for c in ("x_px", "y_px", "hip"))
        d = np.hypot(tx[None, :] - r.x_px[:, None], ty[None, :] - r.y_px[:, None])
        near = thip[np.argmin(d, axis=1)]
        ok_pairs = (np.min(d, axis=1) < 1.5) & (near == r.hip)
        cross, _ = attitude_error(rots[i], r.attitude)
        correct += bool(np.all(ok_pairs) and cross < max_cross_arcsec)
    return correct


def test_rendered_frames(seed_camera, design):
    n, k = design(FAIL_RATE, 15)
    assert n - _run(seed_camera, n, 900) <= k


@pytest.mark.slow
def test_rendered_frames_resolved(seed_camera, design):
    n, k = design(FAIL_RATE, 3)
    assert n - _run(seed_camera, n, 9000) <= k


def _uncalibrated(seed_camera, seed_initial_camera, n, seed):
    # Every centroid of a real frame (hundreds, to Hp 8) with the seed's initial
    # camera (f 41 mm: 5.3 % scale error; principal point 2.8 px off, which
    # shifts the boresight by up to 2.8 px * 71.5 arcsec/px = 200 arcsec).
    return _run(seed_camera, n, seed, id_camera=seed_initial_camera, max_cross_arcsec=260.0)


def test_rendered_frames_with_uncalibrated_camera(seed_camera, seed_initial_camera, design):
    n, k = design(FAIL_RATE, 15)
    assert n - _uncalibrated(seed_camera, seed_initial_camera, n, 4200) <= k


@pytest.mark.slow
def test_rendered_frames_with_uncalibrated_camera_resolved(
    seed_camera, seed_initial_camera, design
):
    n, k = design(FAIL_RATE, 3)
    assert n - _uncalibrated(seed_camera, seed_initial_camera, n, 42000) <= k
