"""Digital twin (issue 15): ``startrack twin`` on each of the 8 ESA frames, time and fidelity.

Run: ``.venv/bin/python benchmarks/twin.py [--repeats N] [--seeds N] [--figures]``.

Frames: ``../shared/realsky/*.tiff``; camera from ``calibrate sky`` on the 8
frames; gain by photon transfer over them.  Every thread pool is pinned to
one thread, so one process is one core.  Per frame: the median of
``--repeats`` runs (after a warm-up that loads the catalog and compiles the
kernels) of

* the twin (``digital_twin``: measure, render, measure the twin, up to two
  re-renders tuning the PSF width and zero point);
* the baseline it cannot avoid, in the same run: centroid + lost-in-space
  identification of the frame (``find_stars`` + ``identify``), the first
  step of every twin;

and the comparison numbers of the twin (the issue's must-show).  Then the
detected counts over ``--seeds`` seeds for both sources of the stars beyond
the catalog (``frame``, the default: the frame's unmatched detections;
``model``: the statistical faint stars), and where each twin's detections
come from (catalog stars or the added ones, matched to the twin's truth).
Results go to ``benchmarks/results/twin.md``; ``--figures`` also writes
``docs/images/twin_esa_alt60_azi45.png``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
             "RAYON_NUM_THREADS", "NUMEXPR_NUM_THREADS", "STARTRACK_RENDER_THREADS"):  # fmt: skip
    os.environ[_var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from startrack.calibrate.sky import calibrate_sky, load_sky_frames  # noqa: E402
from startrack.calibrate.sky.frames import (  # noqa: E402
    IDENTIFY_FOCAL_UNCERTAINTY,
    IDENTIFY_MAX_TIME_S,
)
from startrack.camera import Camera  # noqa: E402
from startrack.centroid import find_stars  # noqa: E402
from startrack.centroid.match import match_to_truth  # noqa: E402
from startrack.fileio import atomic_write_text  # noqa: E402
from startrack.frames import read_frame  # noqa: E402
from startrack.identify import IdentifyConfig, identify  # noqa: E402
from startrack.twin import TwinConfig, digital_twin, photon_transfer_of_images  # noqa: E402
from startrack.twin.faint import FIRST_FAINT_ID  # noqa: E402

HERE = Path(__file__).resolve().parent
FRAMES_DIR = HERE.parent.parent / "shared" / "realsky"
NOMINAL = Camera(width_px=1024, height_px=768, pitch_mm=0.0069, f_mm=35.0)


def _timed(fn) -> tuple[float, float, object]:
    """Wall and CPU seconds of ``fn()`` (one thread: CPU is the wall time on a free core)."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - t0, time.process_time() - c0, out


def _sources(twin) -> tuple[int, int]:
    """The twin's detections of catalog stars and of added ones (truth match within 1.5 px)."""
    truth = twin.twin_frame.stars
    match = match_to_truth(twin.twin.stars, truth, 1.5)
    added = np.asarray(truth["hip"])[np.asarray(match.pairs["truth_index"])] >= FIRST_FAINT_ID
    return int(np.count_nonzero(~added)), int(np.count_nonzero(added))


def _seed_rows(seeds, source: str) -> list[str]:
    """The per-frame, per-seed table of one source."""
    lines = [
        "| frame | real | twin (seeds) | relative min / median / max | all seeds within 15 % |",
        "|---|---:|---|---:|---|",
    ]
    for name, real, runs, _ in seeds:
        counts = [r[source]["n"] for r in runs]
        rel = sorted(100 * (n / real - 1) for n in counts)
        lines.append(
            f"| {name[18:-10]} | {real:.0f} | {', '.join(f'{n:.0f}' for n in counts)} | "
            f"{rel[0]:+.1f} / {statistics.median(rel):+.1f} / {rel[-1]:+.1f} % | "
            f"{'yes' if max(abs(r) for r in rel) < 15 else 'no'} |"
        )
    n_seeds = len(seeds[0][2])
    per_seed = [
        sum(abs(runs[k][source]["n"] / real - 1) < 0.15 for _, real, runs, _ in seeds)
        for k in range(n_seeds)
    ]
    together = [
        100 * (sum(runs[k][source]["n"] for _, _, runs, _ in seeds)
               / sum(real for _, real, _, _ in seeds) - 1)
        for k in range(n_seeds)
    ]  # fmt: skip
    lines += [
        "",
        f"- frames within 15 % per seed: {', '.join(map(str, per_seed))} of {len(seeds)} "
        f"({sum(p == len(seeds) for p in per_seed)} of {n_seeds} seeds with all "
        f"{len(seeds)}); all {len(seeds)} frames together per seed: "
        + ", ".join(f"{t:+.1f} %" for t in together),
    ]
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3, help="timed runs per frame (3)")
    p.add_argument("--figures", action="store_true", help="also write the docs/images PNG")
    p.add_argument(
        "--seeds", type=int, default=5, help="twin seeds for the detected counts' spread (5)"
    )
    args = p.parse_args()
    paths = sorted(FRAMES_DIR.glob("*.tiff"))
    if len(paths) != 8:
        print(f"benchmarks/twin.py: skipped, the 8 ESA TIFFs are not in {FRAMES_DIR}")
        return
    camera = calibrate_sky(load_sky_frames(paths, NOMINAL), NOMINAL).camera
    frames = [read_frame(q) for q in paths]
    ptc = photon_transfer_of_images([f.image for f in frames])
    config = IdentifyConfig(
        focal_uncertainty=IDENTIFY_FOCAL_UNCERTAINTY,
        fit_focal=True,
        max_time_s=IDENTIFY_MAX_TIME_S,
    )
    digital_twin(frames[0], camera, photon_transfer=ptc)  # warm-up
    rows, seeds = [], []
    for path, frame in zip(paths, frames, strict=True):
        t_twin, c_twin, c_base = [], [], []
        twin = None
        for _ in range(args.repeats):
            dt, dc, twin = _timed(lambda f=frame: digital_twin(f, camera, photon_transfer=ptc))
            t_twin.append(dt)
            c_twin.append(dc)
            _, dc, _ = _timed(lambda f=frame: identify(find_stars(f), camera, config=config))
            c_base.append(dc)
        c = twin.comparison()
        runs = []
        for seed in range(args.seeds):
            run = {}
            for source in ("frame", "model"):
                t = digital_twin(
                    frame, camera, photon_transfer=ptc,
                    config=TwinConfig(seed=seed, faint_source=source),
                )  # fmt: skip
                cat, added = _sources(t)
                run[source] = {
                    "n": t.twin.n_detected, "cat": cat, "added": added, "rendered": t.n_faint_stars,
                    "faint": t.faint_stars, "id": t.twin.n_identified,
                }  # fmt: skip
            runs.append(run)
        seeds.append((path.name, c["n_detected"]["real"], runs, twin))
        med = statistics.median
        rows.append((path.name, med(t_twin), med(c_twin), med(c_base), c, twin))
        print(path.name, f"{rows[-1][1]:.2f} s wall, {rows[-1][2]:.2f} s CPU", flush=True)
        if args.figures and "Alt60_Azi45_" in path.name:
            from startrack.twin.plots import plot_twin

            plot_twin(
                twin, HERE.parent / "docs" / "images" / "twin_esa_alt60_azi45.png", camera=camera
            )
    load = os.getloadavg()[0]
    lines = [
        "## Digital twin benchmark (8 ESA frames, ../shared/realsky)",
        "",
        f"Camera from `calibrate sky` on the 8 frames (f = {camera.f_mm:.4f} mm); gain by "
        f"photon transfer over them: {ptc.gain_e_per_adu:.4f} +- "
        f"{ptc.gain_sigma_e_per_adu:.4f} e-/ADU. All thread pools pinned to one thread. "
        f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}; "
        f"load average {load:.1f} at the end of the run. Median of {args.repeats} runs.",
        "",
        "| frame | twin wall s | twin CPU s | centroid + identify CPU s | CPU ratio | "
        "detected real / twin | ZP diff mag | FWHM diff | background diff | noise diff | "
        "stars beyond the catalog |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, tt, tc, tb, c, twin in rows:
        n = c["n_detected"]
        lines.append(
            f"| {name[18:-10]} | {tt:.2f} | {tc:.2f} | {tb:.2f} | {tc / tb:.1f} | "
            f"{n['real']:.0f} / {n['twin']:.0f} ({100 * n['relative']:+.1f} %) | "
            f"{c['zero_point_mag']['difference']:+.3f} | {100 * c['fwhm_px']['relative']:+.1f} % | "
            f"{100 * c['background_adu']['relative']:+.2f} % | "
            f"{100 * c['noise_adu']['relative']:+.2f} % | {twin.n_faint_stars} |"
        )
    mean, sd = statistics.fmean, statistics.pstdev
    lines += [
        "",
        f"Where the detections come from (means over seeds 0-{args.seeds - 1}): the frame's "
        "detections identified as catalog stars and the rest (unmatched); the twins' "
        "detections matched (1.5 px) to a rendered catalog star or to an added star (copies of "
        "the frame's unmatched detections off the catalog's stars, `frame`; the statistical "
        "faint stars, `model`), with the added ones' seed scatter against sqrt(mean).",
        "",
        "| frame | b deg | l deg | real: detected / identified / unmatched | frame twin: "
        "copies / detected: catalog + copies | model twin: faint stars / detected: catalog + "
        "faint (sd, sqrt) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, real, runs, twin in seeds:
        fr = [r["frame"] for r in runs]
        mo = [r["model"] for r in runs]
        fs = mo[0]["faint"]
        n_id = twin.real.n_identified
        lines.append(
            f"| {name[18:-10]} | {fs.galactic_b_deg:+.1f} | {fs.galactic_l_deg:.1f} | "
            f"{real:.0f} / {n_id} / {real - n_id:.0f} | {fr[0]['rendered']} / "
            f"{mean(r['cat'] for r in fr):.1f} + {mean(r['added'] for r in fr):.1f} | "
            f"{mean(r['rendered'] for r in mo):.0f} / {mean(r['cat'] for r in mo):.1f} + "
            f"{mean(r['added'] for r in mo):.1f} ({sd([r['added'] for r in mo]):.1f}, "
            f"{mean(r['added'] for r in mo) ** 0.5:.1f}) |"
        )
    lines += [
        "",
        f"Detected stars over {args.seeds} twin seeds (0-{args.seeds - 1}), **default "
        '(`faint_source="frame"`)**: the frame\'s own unmatched detections copied (the seed '
        "draws the noise only).",
        "",
        *_seed_rows(seeds, "frame"),
        "",
        'The same with the statistical faint stars (`faint_source="model"`; the seed '
        "draws the noise, the faint stars' positions and the rounding of their numbers); the "
        "model's field: Hipparcos survey limit (earlier than G5 / G5 and later) and the catalog "
        "stars that scale the counts.",
        "",
        *_seed_rows(seeds, "model"),
        "",
        "| frame | survey limit V | scaling stars |",
        "|---|---:|---:|",
        *(
            f"| {name[18:-10]} | {runs[0]['model']['faint'].survey_limit_v_mag[0]:.2f} / "
            f"{runs[0]['model']['faint'].survey_limit_v_mag[1]:.2f} | "
            f"{runs[0]['model']['faint'].n_normalise} |"
            for name, _, runs, _ in seeds
        ),
    ]
    med_t = statistics.median(r[1] for r in rows)
    med_c = statistics.median(r[2] for r in rows)
    worst_c = max(r[2] for r in rows)
    med_ratio = statistics.median(r[2] / r[3] for r in rows)
    lines += [
        "",
        f"- twin, median over frames: **{med_c:.2f} s CPU** (worst {worst_c:.2f} s), "
        f"{med_t:.2f} s wall at load {load:.1f} (target <= 5 s a frame): "
        f"{'PASS' if worst_c <= 5 else 'FAIL'} on CPU time (one thread: the wall time on a "
        f"core of its own), {'PASS' if med_t <= 5 else 'FAIL'} on this run's wall time. The "
        f"ratio to centroid + identify of the same frame (median {med_ratio:.1f}x CPU) is the "
        "steadier figure.",
        "- issue targets: detected within 15 %, ZP within 0.2 mag, FWHM within 10 %, "
        "background and noise within 10 %.",
    ]
    atomic_write_text(HERE / "results" / "twin.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
