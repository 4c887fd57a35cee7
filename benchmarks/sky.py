"""Benchmark of the one projector, ``startrack.sky.project_stars`` (design issue).

Run:  .venv/bin/python benchmarks/sky.py [--quick] [--repeat N]

Fixed seeds; thread pools pinned to one thread (the projector is
single-threaded numpy).  Every case is timed interleaved with its baselines in
the same run, and medians are compared.  The baselines are the algorithms the
simulators used before the projector existed, written out here:

* *dense*: every star of the catalog rotated into every frame in chunks of
  500 frames (``einsum``), kept where ``s_z > cos(fov_diag / 2 + 1 deg)``,
  then projected (the on-orbit simulator's path); with a drifting focal
  length one ``Camera.replace`` + ``vector_to_pixel`` per frame;
* *loop*: per frame, ``Catalog.cone_indices`` about the boresight, the
  sub-catalog propagated to the epoch, rotated and projected (the renderer's,
  the identification and the night-sky simulators' path).

Writes ``benchmarks/results/sky.md``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from startrack.attitude import random_attitudes  # noqa: E402
from startrack.calibrate.onorbit import simulate_matches  # noqa: E402
from startrack.camera import Camera  # noqa: E402
from startrack.catalog import CATALOG_EPOCH_JYEAR, Catalog  # noqa: E402
from startrack.render.scene import select_stars  # noqa: E402
from startrack.sky import field_radius_rad, project_stars  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "sky.md"


def dense_reference(cat: Catalog, cams: list[Camera] | Camera, mats: np.ndarray) -> int:
    """The on-orbit simulator's former path; returns the number of stars in frame."""
    cam0 = cams if isinstance(cams, Camera) else cams[0]
    cos_lim = math.cos(math.radians(0.5 * cam0.fov_diagonal_deg + 1.0))
    n_in = 0
    for c0 in range(0, mats.shape[0], 500):
        s = np.einsum("fij,sj->fsi", mats[c0 : c0 + 500], cat.vectors)
        fi, si = np.nonzero(s[..., 2] > cos_lim)
        sc = s[fi, si]
        if isinstance(cams, Camera):
            n_in += int(np.sum(cams.vector_to_pixel(sc)[2]))
            continue
        fi = fi + c0
        bounds = np.searchsorted(fi, np.arange(c0, min(c0 + 500, mats.shape[0]) + 1))
        for k in range(len(bounds) - 1):
            lo, hi = bounds[k], bounds[k + 1]
            if hi > lo:
                n_in += int(np.sum(cams[c0 + k].vector_to_pixel(sc[lo:hi])[2]))
    return n_in


def loop_reference(cat: Catalog, cam: Camera, atts, *, epoch: float, margin: float) -> int:
    """The per-frame path (cone, sub-catalog at the epoch, rotate, project)."""
    radius = math.radians(0.5 * cam.fov_diagonal_deg + 1.0) + math.radians(0.1)
    n_in = 0
    for k in range(len(atts)):
        idx = cat.cone_indices(atts[k].inv().apply([0.0, 0.0, 1.0]), radius)
        sub = cat[idx]
        if sub.epoch_jyear != epoch:
            sub = sub.at_epoch(epoch)
        x, y, _ = cam.vector_to_pixel(atts[k].apply(sub.vectors))
        with np.errstate(invalid="ignore"):
            n_in += int(
                np.sum(
                    (x >= -0.5 - margin)
                    & (x <= cam.width_px - 0.5 + margin)
                    & (y >= -0.5 - margin)
                    & (y <= cam.height_px - 0.5 + margin)
                )
            )
    return n_in


def timed(cases: dict, repeat: int) -> dict[str, tuple[float, int]]:
    """Median seconds of each case, the cases interleaved within each repeat."""
    times: dict[str, list[float]] = {k: [] for k in cases}
    counts: dict[str, int] = {}
    for _ in range(repeat):
        for name, fn in cases.items():
            t0 = time.perf_counter()
            counts[name] = fn()
            times[name].append(time.perf_counter() - t0)
    return {k: (statistics.median(v), counts[k]) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and repeats")
    parser.add_argument("--repeat", type=int, default=None, help="repeats per case")
    args = parser.parse_args()
    repeat = args.repeat or (3 if args.quick else 7)
    n_many = 1000 if args.quick else 5000
    n_drift = 400 if args.quick else 2000
    n_render = 20 if args.quick else 100

    cam = Camera.seed_default()
    bright = Catalog.load(mag_limit=5.0)  # J2026.0, the on-orbit simulator's catalog
    atts = random_attitudes(n_many, rng=2026)
    mats = atts.as_matrix()
    drift = atts[:n_drift]
    cams = [cam.replace(f_mm=cam.f_mm + 0.05 * k / (n_drift - 1)) for k in range(n_drift)]
    # Renderer-like: stars to Hp 8 at the catalog epoch, propagated per frame.
    faint = Catalog.load(mag_limit=8.0, epoch_jyear=CATALOG_EPOCH_JYEAR)
    render_atts = random_attitudes(n_render, rng=7)
    margin = 12.0
    project_stars(bright, cam, atts[:10])  # build the k-d trees once, outside the timing
    select_stars(cam, render_atts[0], faint, epoch_jyear=2026.0, margin_px=margin)

    def batched() -> int:
        return int(project_stars(bright, cam, atts).in_frame.sum())

    def per_frame() -> int:
        return sum(int(project_stars(bright, cam, atts[k]).in_frame.sum()) for k in range(n_many))

    # As the on-orbit simulator does: the shortest focal length's field radius.
    drift_radius = field_radius_rad(cams[0])

    def drift_batched() -> int:
        return int(project_stars(bright, cams, drift, radius_rad=drift_radius).in_frame.sum())

    def drift_radius_each() -> int:
        return int(project_stars(bright, cams, drift).in_frame.sum())

    def scene() -> int:
        return sum(
            int(select_stars(cam, a, faint, epoch_jyear=2026.0, margin_px=margin).x_px.size)
            for a in render_atts
        )

    rows = []
    many = timed(
        {
            f"project_stars, {n_many} frames in one call": batched,
            f"project_stars, {n_many} single-frame calls": per_frame,
            "dense reference (former on-orbit path)": lambda: dense_reference(bright, cam, mats),
            "loop reference (former per-frame path)": lambda: loop_reference(
                bright, cam, atts, epoch=bright.epoch_jyear, margin=0.0
            ),
        },
        repeat,
    )
    rows.append((f"{n_many} frames, Hp <= 5, seed camera", many))
    rows.append(
        (
            f"{n_drift} frames, one camera per frame (f drift)",
            timed(
                {
                    "project_stars, cameras list, radius given": drift_batched,
                    "project_stars, cameras list, radius of each camera": drift_radius_each,
                    "dense reference + per-frame cameras": lambda: dense_reference(
                        bright, cams, mats[:n_drift]
                    ),
                },
                repeat,
            ),
        )
    )
    rows.append(
        (
            f"renderer scene: {n_render} frames, Hp <= 8, J1991.25 -> J2026, margin 12 px",
            timed(
                {
                    "select_stars (project_stars)": scene,
                    "loop reference": lambda: loop_reference(
                        faint, cam, render_atts, epoch=2026.0, margin=margin
                    ),
                },
                repeat,
            ),
        )
    )
    sim = timed(
        {f"simulate_matches({n_many})": lambda: len(simulate_matches(n_many, rng=0).matches)},
        repeat,
    )

    load = os.getloadavg()[0]
    lines = [
        "# Projector benchmark (`benchmarks/sky.py`)",
        "",
        f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"numpy {np.__version__}; one thread; {repeat} interleaved repeats, medians; "
        f"load average {load:.1f} during the run.",
        "",
    ]
    for title, res in rows:
        names = list(res)
        base = res[names[-1]][0]
        lines += [
            f"## {title}",
            "",
            "| case | median ms | stars in frame | speed-up vs last row |",
        ]
        lines += ["|---|---:|---:|---:|"]
        for name in names:
            t, n = res[name]
            lines.append(f"| {name} | {t * 1e3:.1f} | {n} | {base / t:.2f}x |")
        lines.append("")
    ((name, (t, n)),) = sim.items()
    lines += [f"End to end: `{name}` {t * 1e3:.0f} ms ({n} matches).", ""]
    first = rows[0][1]
    names = list(first)
    lines.append(
        f"- batched vs the former on-orbit path: **{first[names[2]][0] / first[names[0]][0]:.1f}x** "
        f"faster; vs single-frame calls {first[names[1]][0] / first[names[0]][0]:.1f}x."
    )
    text = "\n".join(lines) + "\n"
    print(text)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text, encoding="utf-8")


if __name__ == "__main__":
    main()
