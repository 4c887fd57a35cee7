"""Benchmark of star identification (issues 5, 15, 16): speed, success and wrong rates, vs tetra3rs.

Run ``python benchmarks/identify.py`` (``--quick`` for 100 attitudes per
case, ``--n 2000`` for the issue's full runs).  The script runs its cases
twice, in child processes: once pinned to one core (every thread pool at 1,
CPU affinity one core) and once with all threads, and writes
``benchmarks/results/identify.md``.  Every case gives the same centroid lists
(fixed seeds) to startrack and to tetra3rs (``pip install tetra3rs``), timed
interleaved in the same process, so the ratios come from the same run.
tetra3rs runs twice: with its defaults, and tuned for the data (a grid over
its solver and database settings, chosen on separate attitudes: most correct,
then fastest).  Times include the Python overhead of both (input tables,
result objects; startrack's ``ra_deg`` is read from the result).  The first
call of each solver is timed apart (compile / load), and the numba compile
time is measured in a fresh cache.

Correct = identified, every reported HIP right and the boresight within
1 arcmin (plus the boresight shift a wrong principal point implies, for the
initial-guess camera); wrong = identified but not correct.  Of the wrong
results with every HIP right ("attitude only"), those whose boresight error is
beyond the 99.9 % quantile of its Cramer-Rao covariance
(:func:`startrack.identify.simulate.boresight_chi2`) are counted apart: the
others are noise (at 1 px, 71 arcsec, an efficient estimator puts ~1 % of
fields with 8-14 stars beyond 1 arcmin).  tetra3rs reports
Gaia-based ids, so it is scored on the boresight alone.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _identify_t3 import angle_arcsec, score_t3, t3_databases, t3_model, t3_solve, tune_t3

__all__ = ["main"]

RESULTS = Path(__file__).resolve().parent / "results" / "identify.md"
REALSKY = Path(__file__).resolve().parents[2] / "shared" / "realsky"
_THREAD_VARS = (
    "NUMBA_NUM_THREADS",
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "RAYON_NUM_THREADS",
    "STARTRACK_RENDER_THREADS",
)
# 99.9 % quantile of chi-square with 2 degrees of freedom: -2 ln(0.001).
_CHI2_2_999 = -2.0 * math.log(1e-3)


def _cases():
    from startrack.identify.simulate import FieldConfig

    return {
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


def _simulated_samples(cat, cam, fcfg, prior_deg, n, seed):
    from scipy.spatial.transform import Rotation

    from startrack.attitude import boresight_icrs, random_attitudes
    from startrack.identify.simulate import simulate_field

    rots = random_attitudes(n, rng=seed)
    rng = np.random.default_rng(seed + 1)
    out = []
    for i in range(n):
        f = simulate_field(cat, cam, rots[i], config=fcfg, rng=rng)
        prior = None
        if prior_deg is not None:
            axis = rng.normal(size=3)
            prior = Rotation.from_rotvec(math.radians(prior_deg) * axis / np.linalg.norm(axis))
            prior = prior * rots[i]
        out.append((np.column_stack([f.x_px, f.y_px, f.flux]), prior, boresight_icrs(rots[i])))
    return out


# --------------------------------------------------------------------------- cases
def run_cases(n: int, *, with_tetra3: bool, n_tune: int, only: str | None = None) -> dict:
    from scipy.spatial.transform import Rotation

    from startrack.attitude import boresight_icrs, random_attitudes
    from startrack.camera import Camera
    from startrack.catalog import Catalog
    from startrack.identify import PairDatabase, identify
    from startrack.identify.simulate import boresight_chi2, score_identification, simulate_field

    cat = Catalog.load()
    cam = Camera.seed_default()
    f_px = cam.f_mm / cam.pitch_mm
    initial = Camera.seed_initial_guess()
    db = PairDatabase.for_camera(cam, mag_limit=5.5, catalog=cat)
    t3dbs = t3_databases(with_tetra3)
    out = {"cases": {}, "t3_build_s": {str(k): v[1] for k, v in t3dbs.items()}}
    dpp_px = math.hypot(cam.x0_mm - initial.x0_mm, cam.y0_mm - initial.y0_mm) / cam.pitch_mm
    for ci, (name, (fcfg, which, prior_deg)) in enumerate(_cases().items()):
        if only is not None and only not in name:
            continue
        id_cam = cam if which == "true" else initial
        limit = 60.0 if which == "true" else 60.0 + dpp_px * cam.plate_scale_arcsec_per_px
        tuned = None
        if t3dbs:
            samples = _simulated_samples(cat, cam, fcfg, prior_deg, n_tune, 50_000 + ci)
            tuned = tune_t3(t3dbs, samples, id_cam, limit)
        rots = random_attitudes(n, rng=10_000 + ci)
        rng = np.random.default_rng(20_000 + ci)
        model = t3_model(id_cam) if t3dbs else None
        solvers = ["ours"] + (["t3_default", "t3_tuned"] if t3dbs else [])
        counts = {
            s: {
                "correct": 0,
                "wrong": 0,
                "failed": 0,
                "attitude_only": 0,
                "attitude_beyond_crb": 0,
            }
            for s in solvers
        }
        times = {s: [] for s in solvers}
        cpu = {s: [] for s in solvers}
        first = {}
        for i in range(n):
            field = simulate_field(cat, cam, rots[i], config=fcfg, rng=rng)
            prior = None
            if prior_deg is not None:
                axis = rng.normal(size=3)
                axis /= np.linalg.norm(axis)
                prior = Rotation.from_rotvec(math.radians(prior_deg) * axis) * rots[i]
            table = field.to_table()
            # Both solvers get the prior as a matrix made outside their timing.
            prior_m = None if prior is None else prior.as_matrix()
            t0, c0 = time.perf_counter(), time.process_time()
            res = identify(table, id_cam, database=db, prior=prior_m, prior_sigma_deg=prior_deg)
            _ = res.ra_deg  # the result as a user reads it
            ms = (time.perf_counter() - t0) * 1e3
            cpu["ours"].append((time.process_time() - c0) * 1e3)
            if i == 0:
                first["ours"] = ms
            times["ours"].append(ms)
            score = score_identification(res, field, max_error_arcsec=limit)
            counts["ours"][score] += 1
            if score == "wrong" and np.all(field.hip[res.centroid_index] == res.hip):
                counts["ours"]["attitude_only"] += 1
                if which == "true":
                    # Right stars, boresight > 1': noise (chi2 within its 99.9 % quantile)
                    # or a pull beyond the Cramer-Rao bound of the matched stars.
                    chi2 = boresight_chi2(res, field.attitude, sigma_px=fcfg.sigma_px, f_px=f_px)
                    counts["ours"]["attitude_beyond_crb"] += chi2 > _CHI2_2_999
            if t3dbs:
                xyf = np.column_stack([field.x_px, field.y_px, field.flux])
                truth_b = boresight_icrs(rots[i])
                for s, (dbk, settings) in (
                    ("t3_default", (0.001, {})),
                    ("t3_tuned", (tuned[0], tuned[1])),
                ):
                    c0 = time.process_time()
                    b, ms = t3_solve(t3dbs[dbk][0], xyf, id_cam, model, prior_m, settings)
                    cpu[s].append((time.process_time() - c0) * 1e3)
                    if i == 0:
                        first[s] = ms
                    times[s].append(ms)
                    counts[s][score_t3(b, truth_b, limit)] += 1
        out["cases"][name] = {
            "n": n,
            "counts": counts,
            "median_ms": {s: float(np.median(times[s])) for s in solvers},
            "p99_ms": {s: float(np.percentile(times[s], 99)) for s in solvers},
            "cpu_median_ms": {s: float(np.median(cpu[s])) for s in solvers},
            "first_ms": first,
            "tuned": None if tuned is None else {"pattern_max_error": tuned[0], **tuned[1]},
        }
        print(name, json.dumps(out["cases"][name]["median_ms"]), file=sys.stderr, flush=True)
    return out


def run_rendered(n_frames: int, repeats: int, *, with_tetra3: bool) -> dict:
    """Lost-in-space on the 40 brightest centroids of rendered seed frames (known camera)."""
    from startrack.attitude import boresight_icrs, random_attitudes
    from startrack.camera import Camera
    from startrack.centroid import find_stars
    from startrack.identify import default_database, identify
    from startrack.render import render_frame

    cam = Camera.seed_default()
    db = default_database(cam)

    def brightest(seed: int, n: int):
        rots = random_attitudes(n, rng=seed)
        out = []
        for i in range(n):
            st = find_stars(render_frame(cam, rots[i], rng=seed + 1 + i))
            out.append(st[np.argsort(-np.asarray(st["flux"]), kind="stable")[:40]])
        return rots, out

    rots, lists = brightest(2026, n_frames)
    t3dbs = t3_databases(with_tetra3)
    tuned = None
    if t3dbs:
        # Tuned on other frames of the same kind.
        t_rots, t_lists = brightest(4052, n_frames)
        samples = [
            (np.column_stack([st["x_px"], st["y_px"], st["flux"]]).astype(float), None,
             boresight_icrs(t_rots[i]))
            for i, st in enumerate(t_lists)
        ]  # fmt: skip
        tuned = tune_t3(t3dbs, samples, cam, 60.0)
    solvers = ["ours"] + (["t3_default", "t3_tuned"] if t3dbs else [])
    times = {s: [] for s in solvers}
    ok = dict.fromkeys(solvers, 0)
    model = t3_model(cam) if t3dbs else None
    for i, st in enumerate(lists):
        xyf = np.column_stack([st["x_px"], st["y_px"], st["flux"]]).astype(np.float64)
        truth_b = boresight_icrs(rots[i])
        for rep in range(repeats + 1):
            t0 = time.perf_counter()
            res = identify(st, cam, database=db)
            _ = res.ra_deg
            ms = (time.perf_counter() - t0) * 1e3
            if rep:
                times["ours"].append(ms)
            elif res.identified:
                b = boresight_icrs(res.attitude)
                ok["ours"] += angle_arcsec(b, truth_b) <= 60.0
            for s, (dbk, settings) in (
                (("t3_default", (0.001, {})), ("t3_tuned", tuned)) if t3dbs else ()
            ):
                b, ms = t3_solve(t3dbs[dbk][0], xyf, cam, model, None, settings)
                if rep:
                    times[s].append(ms)
                elif b is not None:
                    ok[s] += angle_arcsec(b, truth_b) <= 60.0
    return {
        "n_frames": n_frames,
        "correct": ok,
        "median_ms": {s: float(np.median(times[s])) for s in solvers},
        "tuned": None if tuned is None else {"pattern_max_error": tuned[0], **tuned[1]},
    }


def run_unidentifiable(n: int) -> dict:
    """2,000 random centroids (no star field): time to ``no_match``."""
    from startrack.camera import Camera
    from startrack.identify import default_database, identify

    cam = Camera.seed_default()
    db = default_database(cam)
    rng = np.random.default_rng(15)
    times, cpu, statuses = [], [], {}
    for _ in range(n + 1):
        xy = rng.uniform(0, 1023, (2000, 2))
        table = {"x_px": xy[:, 0], "y_px": xy[:, 1], "flux": rng.exponential(100.0, 2000)}
        t0, c0 = time.perf_counter(), time.process_time()
        r = identify(table, cam, database=db)
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        statuses[r.status] = statuses.get(r.status, 0) + 1
    return {
        "median_ms": float(np.median(times[1:])),
        "max_ms": max(times[1:]),
        "cpu_median_ms": float(np.median(cpu[1:])),
        "status": statuses,
    }


def run_realsky(repeats: int) -> dict:
    """Blind ``--fov-range-deg 5 30`` solves of the real frames against the known-FOV solve."""
    from startrack.camera import Camera
    from startrack.centroid import find_stars
    from startrack.frames import read_frame
    from startrack.identify import (
        IdentifyConfig,
        default_pattern_database,
        identify,
        identify_blind,
    )

    if not REALSKY.is_dir():
        return {}
    # What `solve --fov-deg D` assumes (startrack.cli.identify).
    about = IdentifyConfig(
        focal_uncertainty=0.005, fallback_focal_uncertainty=0.25, fit_focal=True
    )
    t0 = time.perf_counter()
    pdb = default_pattern_database(5.0, 30.0)
    load_s = time.perf_counter() - t0
    rows = []
    for path in sorted(p for p in REALSKY.iterdir() if p.suffix in (".tiff", ".jpg")):
        t0 = time.perf_counter()
        frame = read_frame(path)
        stars = find_stars(frame)
        centroid_ms = (time.perf_counter() - t0) * 1e3
        h, w = frame.image.shape[:2]
        fov = 11.4 if path.suffix == ".tiff" else 10.0
        known = Camera.from_fov(fov_deg=fov, width_px=w, height_px=h, pitch_mm=1.0)
        ref = identify(stars, known, config=about)
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            r = identify_blind(stars, width_px=w, height_px=h, fov_range_deg=(5, 30), patterns=pdb)
            ts.append((time.perf_counter() - t0) * 1e3)
        rows.append(
            {
                "frame": path.name,
                "status": r.status,
                "n_centroids": len(stars),
                "n_matches": r.n_matches,
                "fov_blind_deg": r.fov_deg,
                "fov_known_deg": ref.fov_deg,
                "blind_ms": float(np.median(ts)),
                "centroid_ms": centroid_ms,
            }
        )
    # --fov-deg off by 9, 12 and 20 % on one ESA frame (was 3-4 s at 9 %, failed at 12 %).
    path = sorted(REALSKY.glob("*.tiff"))[0]
    frame = read_frame(path)
    stars = find_stars(frame)
    h, w = frame.image.shape[:2]
    off = []
    for rel in (0.09, 0.12, 0.20):
        cam = Camera.from_fov(fov_deg=11.4 * (1 + rel), width_px=w, height_px=h, pitch_mm=1.0)
        cfg = about
        identify(stars, cam, config=cfg)  # the pattern database of this range: built / loaded
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            r = identify(stars, cam, config=cfg)
            ts.append((time.perf_counter() - t0) * 1e3)
        off.append(
            {"rel": rel, "status": r.status, "fov_deg": r.fov_deg, "ms": float(np.median(ts))}
        )
    # The command line, a fresh process per frame (imports, numba cache load, database load).
    cli = []
    for name in (path.name, "pleiades.jpg"):
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "startrack", "solve", str(REALSKY / name), "--fov-range-deg",
             "5", "30", "--json"], capture_output=True, text=True, check=False,
        )  # fmt: skip
        wall = time.perf_counter() - t0
        d = json.loads(proc.stdout) if proc.stdout.strip() else {}
        cli.append({"frame": name, "wall_s": wall, "identify_ms": d.get("time_ms")})
    t0 = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-c",
            "import startrack.cli.main, startrack.centroid, startrack.identify",
        ],
        check=True,
    )
    import_s = time.perf_counter() - t0
    return {
        "rows": rows,
        "db": pdb.summary(),
        "db_load_s": load_s,
        "db_build_s": pdb.build_time_s,
        "fov_off": off,
        "cli": cli,
        "import_s": import_s,
    }


def time_pair_database() -> dict:
    """Build (fresh cache) and load (from that cache) of the seed sensor's pair database."""
    from startrack.camera import Camera
    from startrack.catalog import Catalog
    from startrack.identify import PairDatabase

    cat = Catalog.load()
    cam = Camera.seed_default()
    old = os.environ.get("STARTRACK_CACHE_DIR")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["STARTRACK_CACHE_DIR"] = tmp
        try:
            t0 = time.perf_counter()
            db = PairDatabase.for_camera(cam, catalog=cat)
            build_s = time.perf_counter() - t0
            loads = []
            for _ in range(5):
                t0 = time.perf_counter()
                PairDatabase.for_camera(cam, catalog=cat)
                loads.append(time.perf_counter() - t0)
        finally:
            if old is None:
                os.environ.pop("STARTRACK_CACHE_DIR", None)
            else:
                os.environ["STARTRACK_CACHE_DIR"] = old
    return {
        "build_s": build_s,
        "load_s": float(np.median(loads)),
        "n_stars": db.n_stars,
        "n_pairs": db.n_pairs,
        "mag_limit": db.mag_limit,
    }


def run_worker(args) -> dict:
    if args.threads == "1":
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    from startrack.identify import warmup

    t0 = time.perf_counter()
    warm_s = warmup()
    out = {"threads": args.threads, "warmup_s": warm_s, "import_and_warmup_s": 0.0}
    out["import_and_warmup_s"] = time.perf_counter() - t0
    if args.cases is not None:
        out.update(
            run_cases(args.n, with_tetra3=not args.no_tetra3, n_tune=args.n_tune, only=args.cases)
        )
        out["load"] = os.getloadavg()[0]
        return out
    out["pair_db"] = time_pair_database()
    out.update(run_cases(args.n, with_tetra3=not args.no_tetra3, n_tune=args.n_tune))
    out["rendered"] = run_rendered(6, args.repeats, with_tetra3=not args.no_tetra3)
    out["unidentifiable"] = run_unidentifiable(20)
    out["realsky"] = run_realsky(5)
    out["load"] = os.getloadavg()[0]
    return out


# --------------------------------------------------------------------------- driver
def _child_env(threads: str, cache: str | None = None) -> dict:
    env = dict(os.environ)
    for var in _THREAD_VARS:
        if threads == "1":
            env[var] = "1"
        else:
            env.pop(var, None)
    if cache is not None:
        env["NUMBA_CACHE_DIR"] = cache
    return env


def compile_times() -> dict:
    """Numba compile time (fresh cache) and cache-load time of every identify kernel."""
    code = (
        "import time; t = time.perf_counter(); from startrack.identify import warmup; "
        "warmup(); print(time.perf_counter() - t)"
    )
    with tempfile.TemporaryDirectory() as tmp:
        res = {}
        for label in ("compile_s", "load_s"):
            p = subprocess.run(
                [sys.executable, "-c", code], env=_child_env("1", tmp), capture_output=True,
                text=True, check=True,
            )  # fmt: skip
            res[label] = float(p.stdout.strip().splitlines()[-1])
    return res


def _cases_only(args) -> int:
    """``--cases``: the chosen cases in a one-thread child, prepended to the results file."""
    from _identify_report import case_table

    cmd = [sys.executable, __file__, "--threads", "1", "--n", str(args.n), "--n-tune",
           str(args.n_tune), "--cases", args.cases]  # fmt: skip
    if args.no_tetra3:
        cmd.append("--no-tetra3")
    proc = subprocess.run(cmd, env=_child_env("1"), capture_output=True, text=True, check=True)
    run = json.loads(proc.stdout.strip().splitlines()[-1])
    argv = " ".join(a for a in sys.argv[1:])
    text = "\n".join(
        [
            f"## Cases matching {args.cases!r} (`benchmarks/identify.py {argv}`)",
            "",
            f"One thread, pinned to one core; {args.n} attitudes per case, the full run's seeds; "
            "wall-clock medians per call, Python overhead included (tables, result objects, "
            "`ra_deg` read), CPU medians beside them; ratios = startrack / tetra3rs wall medians "
            f"in the same run; load {run['load']:.1f}.",
            "",
            *case_table(run),
        ]
    )
    print(text)
    from startrack.fileio import atomic_write_text

    title = "# Identification benchmark (`benchmarks/identify.py`)\n\n"
    old = RESULTS.read_text() if RESULTS.exists() else title
    rest = old[len(title) :] if old.startswith(title) else old
    atomic_write_text(RESULTS, title + text + "\n\n" + rest, mkdir=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="100 attitudes per case")
    p.add_argument("--n", type=int, default=500, help="attitudes per case (500)")
    p.add_argument("--n-tune", type=int, default=60, help="attitudes per tetra3rs tuning run")
    p.add_argument("--repeats", type=int, default=30, help="repeats per rendered frame")
    p.add_argument("--no-tetra3", action="store_true", help="skip the tetra3rs comparison")
    p.add_argument(
        "--cases",
        metavar="TEXT",
        help="only the point-level cases whose name contains TEXT (e.g. tracking), one "
        "thread; the section goes on top of the results file, the full run's kept below",
    )
    p.add_argument("--threads", choices=("1", "all"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.n, args.n_tune, args.repeats = 100, 30, 10
    if args.threads:
        print(json.dumps(run_worker(args)))
        return 0
    if args.cases is not None:
        return _cases_only(args)
    comp = compile_times()
    runs = {}
    for th in ("1", "all"):
        cmd = [sys.executable, __file__, "--threads", th, "--n", str(args.n),
               "--n-tune", str(args.n_tune), "--repeats", str(args.repeats)]  # fmt: skip
        if args.no_tetra3:
            cmd.append("--no-tetra3")
        proc = subprocess.run(cmd, env=_child_env(th), capture_output=True, text=True, check=True)
        runs[th] = json.loads(proc.stdout.strip().splitlines()[-1])
    from _identify_report import render_markdown

    text = render_markdown(runs, comp)
    print(text)
    from startrack.fileio import atomic_write_text

    body = "# Identification benchmark (`benchmarks/identify.py`)\n\n" + text + "\n"
    atomic_write_text(RESULTS, body, mkdir=True)
    atomic_write_text(RESULTS.with_suffix(".json"), json.dumps(runs, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
