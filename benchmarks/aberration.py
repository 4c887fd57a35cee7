"""Benchmark of aberration in the truth and in the calibration (issue 13, apparent directions).

Speed (one thread; the baseline without an observer timed in the same run,
interleaved; medians and best of repeats):

* a default rendered frame (seed camera, Hp <= 8) with a frame time and a
  7.5 km/s orbit against the same frame without (issue 13: the render time
  with the environment within 1.2x of it off; this is the apparent-place part);
* the projector for 2000 frames in one call (``simulate_matches``' geometry),
  one observer state per frame against no observer.

Accuracy (one point-level run per case, seed sensor, 0.1 px, boresights within
60 deg of the apex, 2027-03-21 with 7.5 km/s across Earth's motion): the
batch estimate's x0, y0, f errors with the apparent directions and without,
against the Cramer-Rao bound; the full 20-run Monte Carlo is the slow test
``tests/calibrate_onorbit/test_onorbit_aberration.py``.

Usage: ``python benchmarks/aberration.py [--quick] [--no-write]``.  Results go
to ``benchmarks/results/aberration.md``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one worker = one core

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "aberration.md"
TIME = "2027-03-21T00:00:00"


def _interleaved(cases: dict, repeats: int) -> dict[str, list[float]]:
    """Wall times (ms) of each case, run in turn ``repeats`` times after one warm-up."""
    for fn in cases.values():
        fn()
    times = {name: [] for name in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
    return times


def _speed(repeats: int) -> list[str]:
    import astropy.units as u
    from astropy.time import Time

    from startrack.attitude import random_attitudes
    from startrack.camera import Camera
    from startrack.catalog import Catalog
    from startrack.render import Renderer
    from startrack.sky import Observer, field_radius_rad, project_stars

    cam = Camera.seed_default()
    renderer = Renderer(cam)
    att = (300.0, 10.0, 5.0)
    orbit = (0.0, 4.5, 6.0)

    def fresh_observer():  # a new frame time each call: its state is computed every time
        return Observer(time=TIME, gcrs_velocity_km_s=orbit)

    cat = Catalog.load(mag_limit=5.0)
    atts = random_attitudes(2000, rng=1)
    radius = field_radius_rad(cam)
    times = Time(TIME, scale="utc") + np.arange(2000) * 10.0 * u.s
    cases = {
        "render, no observer": lambda: renderer.render(att, rng=1),
        "render, time + 7.5 km/s": lambda: renderer.render(att, rng=1, observer=fresh_observer()),
        "project_stars 2000 frames, no observer": lambda: project_stars(
            cat, cam, atts, radius_rad=radius
        ),
        "project_stars 2000 frames, 2000 observer states": lambda: project_stars(
            cat,
            cam,
            atts,
            radius_rad=radius,
            observer=Observer(time=times, gcrs_velocity_km_s=orbit),
        ),
    }
    t = _interleaved(cases, repeats)
    med = {k: statistics.median(v) for k, v in t.items()}
    best = {k: min(v) for k, v in t.items()}
    lines = [
        "| case | median ms | best ms | ratio to its baseline (median) |",
        "|---|---:|---:|---:|",
    ]
    pairs = (
        ("render, no observer", "render, time + 7.5 km/s"),
        (
            "project_stars 2000 frames, no observer",
            "project_stars 2000 frames, 2000 observer states",
        ),
    )
    for base, on in pairs:
        lines.append(f"| {base} | {med[base]:.1f} | {best[base]:.1f} | 1.00x |")
        lines.append(f"| {on} | {med[on]:.1f} | {best[on]:.1f} | {med[on] / med[base]:.3f}x |")
    ratio = med[pairs[0][1]] / med[pairs[0][0]]
    lines += [
        "",
        f"- render with the apparent place on: **{ratio:.3f}x** the frame without "
        "(issue 13's whole-environment target: <= 1.2x).",
    ]
    return lines


def _accuracy(frames: int) -> list[str]:
    from scipy.spatial.transform import Rotation

    from startrack.calibrate.onorbit import batch, simulate_matches
    from startrack.calibrate.onorbit.crb import crb
    from startrack.camera import Camera
    from startrack.sky import Observer

    earth = Observer(time=TIME).state.velocity_bcrs_km_s
    across = np.cross(earth, [0.0, 0.0, 1.0])
    orbit = 7.5 * across / np.linalg.norm(across)
    observer = Observer(time=TIME, gcrs_velocity_km_s=orbit)
    v = observer.state.velocity_bcrs_km_s
    apex = v / np.linalg.norm(v)
    rng = np.random.default_rng(0)
    r = Rotation.random(6 * frames, rng=rng)
    attitudes = r[np.flatnonzero(r.as_matrix()[:, 2, :] @ apex > 0.5)[:frames]]
    truth, initial = Camera.seed_default(), Camera.seed_initial_guess()
    true = np.array([truth.x0_mm, truth.y0_mm, truth.f_mm])
    run = simulate_matches(frames, observer=observer, attitudes=attitudes, rng=rng)
    bound = np.sqrt(np.diag(crb(run.matches, truth)))
    e_app = batch(run.matches, initial).estimate - true
    e_cat = batch(run.matches.with_apparent(None), initial).estimate - true
    cos_theta = float(np.mean(attitudes.as_matrix()[:, 2, :] @ apex))
    first_order = -truth.f_mm * np.linalg.norm(v) / 299_792.458 * cos_theta
    return [
        f"{frames} frames, |v| = {np.linalg.norm(v):.2f} km/s, mean cos(boresight, apex) "
        f"{cos_theta:.3f}:",
        "",
        "| batch | x0 err mm | y0 err mm | f err mm |",
        "|---|---:|---:|---:|",
        f"| with u_app | {e_app[0]:.2e} | {e_app[1]:.2e} | {e_app[2]:.2e} |",
        f"| catalog vectors only | {e_cat[0]:.2e} | {e_cat[1]:.2e} | {e_cat[2]:.3e} |",
        f"| CRB (1 sigma) | {bound[0]:.2e} | {bound[1]:.2e} | {bound[2]:.2e} |",
        "",
        f"- first-order prediction of the uncorrected f bias, -f (v/c) <cos theta>: "
        f"{first_order:.3e} mm.",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and frames")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    repeats = 3 if args.quick else 9
    frames = 500 if args.quick else 2000
    load = os.getloadavg()[0]
    lines = [
        "# Aberration benchmark (`benchmarks/aberration.py`)",
        "",
        f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"numpy {np.__version__}; one thread; {repeats} interleaved repeats; load average "
        f"{load:.1f} at the start.",
        "",
        "## Speed: apparent directions on against off",
        "",
        *_speed(repeats),
        "",
        "## Point-level calibration, one run",
        "",
        *_accuracy(frames),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        RESULTS.write_text(text, encoding="utf-8")
        print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
