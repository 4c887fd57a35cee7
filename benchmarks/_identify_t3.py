"""tetra3rs beside startrack in ``benchmarks/identify.py``: its camera, databases, tuning, scoring.

tetra3rs (``pip install tetra3rs``) gets the same centroid lists; it is run
with its defaults and tuned for the data (a grid over its database
``pattern_max_error`` and solver settings, chosen on separate attitudes: most
correct, then fastest).
"""

from __future__ import annotations

import math
import time

import numpy as np

__all__ = [
    "T3_DB_ERRORS",
    "angle_arcsec",
    "score_t3",
    "t3_databases",
    "t3_model",
    "t3_solve",
    "tune_t3",
]

# tetra3rs tuning grid: database pattern error x solver settings.
T3_DB_ERRORS = (0.001, 0.003)
_T3_GRID = [
    {"match_radius": r, "pattern_checking_stars": s}
    for r in (0.003, 0.006, 0.01)
    for s in (12, 24)
]


def t3_model(camera):
    import tetra3rs

    return tetra3rs.CameraModel(
        focal_length_px=camera.f_mm / camera.pitch_mm,
        image_width=camera.width_px,
        image_height=camera.height_px,
        crpix=[camera.x0_mm / camera.pitch_mm, camera.y0_mm / camera.pitch_mm],
    )


def t3_solve(t3db, xy_flux, camera, model, prior, settings):
    """tetra3rs on one centroid list: (boresight ICRS vector or None, ms)."""
    from startrack.catalog import radec_to_vectors

    cx, cy = camera.centre_px
    arr = np.column_stack([xy_flux[:, 0] - cx, xy_flux[:, 1] - cy, xy_flux[:, 2]])
    kwargs = dict(settings)
    if prior is not None:
        # tetra3rs's camera frame is ours turned 180 deg about the boresight
        # (+x right, +y down): R_t3 = diag(-1, -1, 1) R_ours.
        kwargs["attitude_hint"] = np.diag([-1.0, -1.0, 1.0]) @ np.asarray(
            prior.as_matrix() if hasattr(prior, "as_matrix") else prior
        )
        kwargs["hint_uncertainty_deg"] = 1.0
    t0 = time.perf_counter()
    res = t3db.solve_from_centroids(arr, camera_model=model, **kwargs)
    b = radec_to_vectors(math.radians(res.ra_deg), math.radians(res.dec_deg)) if res else None
    return b, (time.perf_counter() - t0) * 1e3


def t3_databases(with_tetra3: bool) -> dict:
    if not with_tetra3:
        return {}
    try:
        import tetra3rs
    except ImportError:
        return {}
    out = {}
    for err in T3_DB_ERRORS:
        t0 = time.perf_counter()
        db = tetra3rs.SolverDatabase.generate_from_gaia(
            max_fov_deg=21.5, min_fov_deg=19.0, pattern_max_error=err
        )
        out[err] = (db, time.perf_counter() - t0)
    return out


def angle_arcsec(a, b) -> float:
    return math.degrees(math.acos(min(1.0, float(a @ b)))) * 3600.0


def tune_t3(t3dbs, samples, id_cam, limit):
    """The tetra3rs database and settings with most correct, then least median time.

    ``samples`` are ``(centroids (N, 3) x, y, flux, prior or None, true boresight)``
    drawn apart from the evaluation.
    """
    model = t3_model(id_cam)
    best = None
    for err, (db, _) in t3dbs.items():
        for settings in _T3_GRID:
            ok, ts = 0, []
            for xyf, prior, truth_b in samples:
                b, ms = t3_solve(db, xyf, id_cam, model, prior, settings)
                ts.append(ms)
                ok += b is not None and angle_arcsec(b, truth_b) <= limit
            score = (ok, -float(np.median(ts)))
            if best is None or score > best[0]:
                best = (score, err, settings)
    return best[1], best[2]


def score_t3(b, truth_b, limit) -> str:
    if b is None:
        return "failed"
    return "correct" if angle_arcsec(b, truth_b) <= limit else "wrong"
