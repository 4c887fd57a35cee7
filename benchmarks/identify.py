"""Benchmark of star identification (issue 5): speed, success and wrong rates, vs tetra3rs.

Run ``.venv/bin/python benchmarks/identify.py`` (``--quick`` for 100 attitudes
per case, ``--n 2000`` for the issue's full runs).  Every case gives the same
simulated centroid lists (fixed seeds) to startrack and, when installed, to
tetra3rs (``pip install tetra3rs``) with a database generated in this run
from its bundled Gaia catalog.  Writes ``benchmarks/results/identify.md``.

Correct = identified, every reported HIP right and the boresight within
1 arcmin (plus the boresight shift a wrong principal point implies, for the
initial-guess camera); wrong = identified but not correct.  tetra3rs reports
Gaia-based ids, so it is scored on the boresight alone.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from startrack.attitude import boresight_icrs, random_attitudes
from startrack.camera import Camera
from startrack.catalog import Catalog
from startrack.identify import PairDatabase, identify
from startrack.identify.simulate import FieldConfig, score_identification, simulate_field

RESULTS = Path(__file__).resolve().parent / "results" / "identify.md"

CASES = {
    "clean (0.1 px)": (FieldConfig(sigma_px=0.1), "true", None),
    "3 false, 10% drop, 0.3 mag": (
        FieldConfig(sigma_px=0.1, n_false=3, drop_fraction=0.1, mag_sigma_mag=0.3),
        "true",
        None,
    ),
    "harsh (1 px, 8 false, 20% drop)": (
        FieldConfig(sigma_px=1.0, n_false=8, drop_fraction=0.2, mag_sigma_mag=0.3),
        "true",
        None,
    ),
    "initial-guess camera (f 41 mm)": (FieldConfig(sigma_px=0.1), "initial", None),
    "tracking, 1 deg prior error": (FieldConfig(sigma_px=0.1), "true", 1.0),
}


@dataclass
class Stats:
    correct: int = 0
    wrong: int = 0
    failed: int = 0
    wrong_attitude_only: int = 0

    def rate(self, n: int, what: str) -> str:
        return f"{100.0 * getattr(self, what) / n:.2f}%"


def _tetra3_db(max_fov_deg: float, min_fov_deg: float):
    try:
        import tetra3rs
    except ImportError:
        return None, math.nan
    t0 = time.perf_counter()
    db = tetra3rs.SolverDatabase.generate_from_gaia(
        max_fov_deg=max_fov_deg, min_fov_deg=min_fov_deg
    )
    return db, time.perf_counter() - t0


def _tetra3_solve(t3db, field, camera, prior):
    import tetra3rs

    cx, cy = camera.centre_px
    arr = np.column_stack([field.x_px - cx, field.y_px - cy, field.flux])
    model = tetra3rs.CameraModel(
        focal_length_px=camera.f_mm / camera.pitch_mm,
        image_width=camera.width_px,
        image_height=camera.height_px,
        crpix=[camera.x0_mm / camera.pitch_mm, camera.y0_mm / camera.pitch_mm],
    )
    kwargs = {}
    if prior is not None:
        # tetra3rs's camera frame is ours turned 180 deg about the boresight
        # (+x right, +y down): R_t3 = diag(-1, -1, 1) R_ours.
        m = np.diag([-1.0, -1.0, 1.0]) @ prior.as_matrix()
        kwargs = {"attitude_hint": m, "hint_uncertainty_deg": 1.0}
    t0 = time.perf_counter()
    res = t3db.solve_from_centroids(arr, camera_model=model, **kwargs)
    ms = (time.perf_counter() - t0) * 1e3
    if not res:
        return None, ms
    from startrack.catalog import radec_to_vectors

    return radec_to_vectors(math.radians(res.ra_deg), math.radians(res.dec_deg)), ms


def run(n: int, *, with_tetra3: bool = True) -> str:
    cat = Catalog.load()
    cam = Camera.seed_default()
    initial = Camera.seed_initial_guess()
    lines = []
    # ---------------------------------------------------------------- database
    with tempfile.TemporaryDirectory() as tmp:
        old = os.environ.get("STARTRACK_CACHE_DIR")
        os.environ["STARTRACK_CACHE_DIR"] = tmp
        try:
            t0 = time.perf_counter()
            db = PairDatabase.for_camera(cam, mag_limit=5.5, catalog=cat)
            build_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            PairDatabase.for_camera(cam, mag_limit=5.5, catalog=cat)
            load_s = time.perf_counter() - t0
        finally:
            if old is None:
                os.environ.pop("STARTRACK_CACHE_DIR", None)
            else:
                os.environ["STARTRACK_CACHE_DIR"] = old
    t3db, t3_build_s = (None, math.nan)
    if with_tetra3:
        t3db, t3_build_s = _tetra3_db(21.0, 19.0)
    lines.append(f"Seed sensor (1024^2, 15 um, f 43.3 mm, 20.1 deg), stars to Hp 5.5, {n} random")
    lines.append(
        "attitudes per case (fixed seeds); times are wall-clock per call on this machine."
    )
    lines.append("")
    lines.append("| database | build s | load s | stars | pairs | size MB |")
    lines.append("|---|---|---|---|---|---|")
    lines.append(
        f"| startrack pairs + k-vector | {build_s:.2f} | {load_s:.3f} | {db.n_stars} | "
        f"{db.n_pairs} | {db.size_bytes / 1e6:.1f} |"
    )
    if t3db is not None:
        lines.append(
            f"| tetra3rs (Gaia, 19-21 deg) | {t3_build_s:.2f} | - | {t3db.num_stars} | "
            f"{t3db.num_patterns} patterns | - |"
        )
    lines.append("")
    lines.append(
        "| case | startrack correct | wrong | median ms | p99 ms | tetra3rs correct | "
        "wrong | median ms | p99 ms | speed ratio (median) |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    dpp_px = math.hypot(cam.x0_mm - initial.x0_mm, cam.y0_mm - initial.y0_mm) / cam.pitch_mm
    for ci, (name, (fcfg, which, prior_deg)) in enumerate(CASES.items()):
        rots = random_attitudes(n, rng=10_000 + ci)
        rng = np.random.default_rng(20_000 + ci)
        id_cam = cam if which == "true" else initial
        limit = 60.0 if which == "true" else 60.0 + dpp_px * cam.plate_scale_arcsec_per_px
        ours, theirs = Stats(), Stats()
        t_ours, t_theirs = [], []
        for i in range(n):
            field = simulate_field(cat, cam, rots[i], config=fcfg, rng=rng)
            prior = None
            if prior_deg is not None:
                axis = rng.normal(size=3)
                axis /= np.linalg.norm(axis)
                prior = Rotation.from_rotvec(math.radians(prior_deg) * axis) * rots[i]
            table = field.to_table()
            t0 = time.perf_counter()
            res = identify(table, id_cam, database=db, prior=prior, prior_sigma_deg=prior_deg)
            t_ours.append((time.perf_counter() - t0) * 1e3)
            score = score_identification(res, field, max_error_arcsec=limit)
            setattr(ours, score, getattr(ours, score) + 1)
            if score == "wrong" and np.all(field.hip[res.centroid_index] == res.hip):
                ours.wrong_attitude_only += 1
            if t3db is not None:
                b, ms = _tetra3_solve(t3db, field, id_cam, prior)
                t_theirs.append(ms)
                if b is None:
                    theirs.failed += 1
                else:
                    truth = boresight_icrs(rots[i])
                    err = math.degrees(math.acos(min(1.0, float(b @ truth)))) * 3600
                    if err <= limit:
                        theirs.correct += 1
                    else:
                        theirs.wrong += 1
        to, tt = np.array(t_ours), np.array(t_theirs)
        t3 = (
            f"{theirs.rate(n, 'correct')} | {theirs.rate(n, 'wrong')} | {np.median(tt):.2f} | "
            f"{np.percentile(tt, 99):.2f} | {np.median(to) / np.median(tt):.1f}x"
            if t3db is not None
            else "- | - | - | - | -"
        )
        wrong_note = (
            f" ({ours.wrong_attitude_only} attitude only)" if ours.wrong_attitude_only else ""
        )
        lines.append(
            f"| {name} | {ours.rate(n, 'correct')} | {ours.rate(n, 'wrong')}{wrong_note} | "
            f"{np.median(to):.2f} | {np.percentile(to, 99):.2f} | {t3} |"
        )
        print(lines[-1], flush=True)
    lines.append("")
    lines.append(
        "Speed ratio = startrack median / tetra3rs median. 'attitude only': all HIPs right but "
        'the boresight error above 1 arcmin (at 1 px noise this is noise, sigma ~ 71"/sqrt(N)).'
    )
    lines.append(f"Load average during the run: {os.getloadavg()[0]:.1f} (2 cores).")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="100 attitudes per case")
    p.add_argument("--n", type=int, default=500, help="attitudes per case (500)")
    p.add_argument("--no-tetra3", action="store_true", help="skip the tetra3rs comparison")
    args = p.parse_args(argv)
    n = 100 if args.quick else args.n
    text = run(n, with_tetra3=not args.no_tetra3)
    print(text)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    body = "# Identification benchmark (`benchmarks/identify.py`)\n\n" + text + "\n"
    fd, tmp = tempfile.mkstemp(dir=RESULTS.parent, suffix=".md.tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(body)
    os.replace(tmp, RESULTS)
    return 0


if __name__ == "__main__":
    sys.exit(main())
