"""Compile (or load from numba's disk cache) every identification kernel once, and time it."""

from __future__ import annotations

import math
import time

import numpy as np

__all__ = ["warmup"]


def warmup() -> float:
    """Run each compiled kernel of identification once on a tiny synthetic problem.

    The first call after installation compiles them (numba, ``cache=True``:
    the machine code is written to disk), later processes only load them.

    Returns
    -------
    float
        Wall time, s: the compile time on the first run, the load time after.
    """
    from startrack.camera import Camera
    from startrack.catalog import Catalog
    from startrack.identify.blind import identify_blind
    from startrack.identify.config import IdentifyConfig
    from startrack.identify.core import identify
    from startrack.identify.database import PairDatabase
    from startrack.identify.patterns import PatternDatabase

    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    n = 400
    z = rng.uniform(-1.0, 1.0, n)
    phi = rng.uniform(0.0, 2.0 * math.pi, n)
    cat = Catalog.from_arrays(
        hip=np.arange(1, n + 1), ra_rad=phi, dec_rad=np.arcsin(z), mag=np.linspace(1.0, 6.0, n)
    )
    camera = Camera.from_fov(fov_deg=40.0, width_px=256, height_px=256, pitch_mm=0.01)
    pairs = PairDatabase.build(cat, mag_limit=6.0, max_separation_deg=60.0)
    pats = PatternDatabase.build(cat, min_fov_deg=36.0, max_fov_deg=44.0, mag_limit=6.0)
    xy = rng.uniform(0.0, 255.0, (12, 2))
    table = {"x_px": xy[:, 0], "y_px": xy[:, 1], "flux": np.arange(12.0, 0.0, -1.0)}
    cfg = IdentifyConfig(max_hypotheses=50)
    identify(table, camera, database=pairs, patterns=pats, config=cfg)
    from scipy.spatial.transform import Rotation

    identify(table, camera, database=pairs, patterns=pats, config=cfg, prior=Rotation.identity())
    identify_blind(
        table, width_px=256, height_px=256, fov_range_deg=(36, 44), patterns=pats, config=cfg
    )
    # The full-field re-match runs only after a success: compile it directly.
    from startrack.identify.centroid_field import CentroidField
    from startrack.identify.solution import camera_geometry, image_context
    from startrack.identify.verify import finalize_kernel

    field = CentroidField.from_input(table, default_sigma_px=0.5)
    img = image_context(field, camera, camera_geometry(camera))
    empty = np.zeros(0, dtype=np.int64)
    settings = np.array([0.5, 3.0, 2.5, 0.5])
    finalize_kernel(
        pairs.kernel_arrays[1], img, np.eye(3), 1.0, 1.0, empty, empty, True, settings, np.inf
    )
    pairs.range_indices(0.1, 0.2)
    # The small rotation kernels a tracked sequence calls per frame.
    from startrack.identify.numerics import matrix_quat, matrix_rotvec, rotvec_matrix

    matrix_quat(rotvec_matrix(matrix_rotvec(np.eye(3)) + 1e-3))
    return time.perf_counter() - t0
