"""Centroid benchmark: time per 1024x1024 frame and accuracy against the Cramer-Rao bound,
beside tetra3rs's ``extract_centroids`` at its defaults and tuned for these frames.

Run: ``.venv/bin/python benchmarks/centroid.py [--quick] [--frames N]``;
``--profile`` prints instead the CPU time of each named step of ``find_stars``
(one thread, exclusive of the steps it calls; median over frames of the best
of 5 calls) and writes it to ``benchmarks/results/centroid_profile.md``.

Frames: seeded default frames of the seed sensor (Hipparcos to Hp 8, default
noise with ~100 hot pixels) at random attitudes (seed 2026).  The script runs
two worker processes on the same frames: one with every thread pool pinned to
one thread (``RAYON_NUM_THREADS`` for tetra3rs, the BLAS/OpenMP/numba pools,
``STARTRACK_RENDER_THREADS``; tetra3rs ``threads=1``), one with all of them at
their defaults (every core).  Times are medians over frames of the best of
three calls; ratios are to a full-frame ``scipy.ndimage.gaussian_filter``
(single-threaded) timed in the same process.

tetra3rs is tuned on other frames (seed 7) by a staged search (detection
threshold x matched filter, then sharpness x minimum blob size, then the other
options one at a time): the highest completeness with at most 3 false
detections per frame, ties broken by the RMS error / CRB; it runs with the
ADC's saturation level, and once more with its centre-of-mass positions.
The search and its result are part of the output.  Warm-up is measured
apart from the steady state: ``startrack warmup`` in a fresh process with an
empty numba cache (compilation) and with the filled cache.  Results go to
``benchmarks/results/centroid.md``.
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import tetra3rs
from scipy import ndimage
from scipy.spatial import cKDTree

from startrack.attitude import random_attitudes
from startrack.camera import Camera
from startrack.centroid import (
    FLAG_LOW_SNR,
    crb_position,
    detect_sources,
    estimate_background,
    find_stars,
    match_to_truth,
    truth_snr,
)
from startrack.fileio import atomic_write_text
from startrack.render import render_frame

PINNED_ENV = {
    "RAYON_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
    "STARTRACK_RENDER_THREADS": "1",
}
BENCH_SEED, TUNE_SEED = 2026, 7
BACKGROUND_E = 6.0  # sky 4 + dark 2 e-/px in 0.1 s (Detector defaults)
READ_NOISE_E = math.sqrt(25.0 + 25.0 / 12.0)  # 5 e- read + 5 e-/ADU quantisation
MAG_BINS = (-2.0, 4.0, 5.0, 6.0, 7.0, 7.5, 8.1)
METHODS = ("cog", "wcog", "iwcog", "gauss")
MAX_FALSE_PER_FRAME = 3.0
# The staged search for tetra3rs (values tried per option).
STAGE1 = {"matched_filter_sigma": (None, 0.7, 1.0, 1.5), "sigma_threshold": (3, 4, 5, 6, 8, 10)}
STAGE2 = {"max_sharpness": (None, 0.6, 0.75, 0.9), "min_pixels": (1, 2, 3, 4, 5)}
STAGE3 = (
    {"local_bg_block_size": 64},
    {"local_bg_block_size": 128},
    {"deblend": "reject"},
    {"border_margin": 2},
    {"max_elongation": 3.0},
)
ADC_FULL_SCALE_ADU = 4095  # 12-bit default detector: saturated blobs skip peak refinement
# saturation_level=1 marks every blob saturated, which (documented) skips the 3x3
# quadratic peak refinement and keeps the blob's centre of mass.
CENTRE_OF_MASS = {"saturation_level": 1}


# ------------------------------------------------------------------ worker side
def best_ms(fn, repeat: int = 3) -> tuple[float, float]:
    """Best of ``repeat`` calls: (wall ms, process CPU ms, all threads summed)."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return min(wall) * 1e3, min(cpu) * 1e3


def render_frames(n: int, seed: int):
    cam = Camera.seed_default()
    atts = random_attitudes(n, rng=seed)
    seqs = np.random.SeedSequence(seed).spawn(n)
    return [render_frame(cam, atts[i], rng=np.random.default_rng(seqs[i])) for i in range(n)]


def prepared(frames):
    """Per frame: (frame, truth SNR, truth stars used for accuracy)."""
    out = []
    for fr in frames:
        st = fr.stars
        snr = truth_snr(
            st["electrons"],
            sigma_psf_px=st["psf_width_px"],
            background_e=BACKGROUND_E,
            read_noise_e=READ_NOISE_E,
        )
        xy = np.column_stack([st["x_px"], st["y_px"]])
        d, _ = cKDTree(xy).query(xy, k=2)
        isolated = d[:, 1] > 6.0
        good = isolated & ~np.asarray(st["saturated"], dtype=bool) & (snr >= 10)
        out.append((fr, snr, good))
    return out


def tetra3rs_xy(extractor, image, settings: dict, threads: int | None):
    """tetra3rs centroids in this project's pixel convention (x_px, y_px)."""
    res = extractor.extract(image, threads=threads, **settings)
    h, w = image.shape
    # tetra3rs positions are relative to the image centre, (W-1)/2 in this
    # project's pixel-centre convention (the bias row of the output confirms it).
    x = np.array([c.x for c in res.centroids], dtype=float) + (w - 1) / 2
    y = np.array([c.y for c in res.centroids], dtype=float) + (h - 1) / 2
    return {"x_px": x, "y_px": y}


def score(table, frame, snr, good):
    """Completeness (truth SNR >= 10), false detections and accuracy samples."""
    st = frame.stars
    mt = match_to_truth(table, st, 1.5, count_mask=snr >= 10)
    comp = float((mt.truth_matched & mt.counted).sum() / mt.counted.sum())
    p = mt.pairs
    ti = np.asarray(p["truth_index"], dtype=int)
    ok = good[ti]
    if "flags" in p.colnames:
        ok &= (np.asarray(p["flags"]) & ~FLAG_LOW_SNR) == 0  # unflagged (low SNR: informational)
    ti = ti[ok]
    cx, cy = crb_position(
        np.asarray(st["electrons"])[ti],
        np.asarray(st["psf_width_px"])[ti],
        BACKGROUND_E,
        READ_NOISE_E,
        x_px=np.asarray(st["x_px"])[ti],
        y_px=np.asarray(st["y_px"])[ti],
    )
    mag = np.asarray(st["mag"])[ti]
    dx, dy = np.asarray(p["dx_px"])[ok], np.asarray(p["dy_px"])[ok]
    samples = {
        "mag": np.r_[mag, mag].tolist(),
        "err": np.r_[dx, dy].tolist(),
        "crb": np.r_[cx, cy].tolist(),
    }
    return comp, int(mt.n_false), samples


def summarise(per_frame):
    """Mean completeness and false detections, pooled RMS / CRB."""
    comp = float(np.mean([c for c, _, _ in per_frame]))
    false = float(np.mean([f for _, f, _ in per_frame]))
    err = np.concatenate([s["err"] for _, _, s in per_frame])
    crb = np.concatenate([s["crb"] for _, _, s in per_frame])
    return comp, false, float(np.sqrt(np.mean((err / crb) ** 2)))


def tune_tetra3rs(frames) -> tuple[dict, list]:
    """Staged search on ``frames``; returns the chosen settings and the search log."""
    ext = tetra3rs.CentroidExtractor()
    log = []

    def evaluate(settings: dict):
        per = [score(tetra3rs_xy(ext, fr.image, settings, 1), fr, s, g) for fr, s, g in frames]
        comp, false, ratio = summarise(per)
        log.append(
            {"settings": dict(settings), "completeness": comp, "false": false, "rms_crb": ratio}
        )
        return comp, false, ratio

    def best_of(candidates: list[dict]) -> dict:
        results = [(c, evaluate(c)) for c in candidates]
        ok = [(c, r) for c, r in results if r[1] <= MAX_FALSE_PER_FRAME] or results
        return max(ok, key=lambda cr: (round(cr[1][0], 3), -cr[1][2]))[0]

    def grid(stage: dict, base: dict) -> list[dict]:
        return [
            {**base, **dict(zip(stage, values, strict=True))}
            for values in itertools.product(*stage.values())
        ]

    best = best_of(grid(STAGE1, {}))
    best = best_of(grid(STAGE2, best))
    best = best_of([best] + [{**best, **extra} for extra in STAGE3])
    detection = {**best, "saturation_level": ADC_FULL_SCALE_ADU}
    evaluate(detection)
    position = {**best, **CENTRE_OF_MASS}
    evaluate(position)
    return {"detection": detection, "position": position}, log


def worker(args) -> dict:
    threads = 1 if args.threads == "1" else None
    frames = prepared(render_frames(args.frames, BENCH_SEED))
    out: dict = {"threads": args.threads, "cpu_count": os.cpu_count()}
    if args.tune:
        tuned, log = tune_tetra3rs(prepared(render_frames(args.tune_frames, TUNE_SEED)))
        out["tuned"], out["tune_log"] = tuned, log
    else:
        out["tuned"] = json.loads(args.settings)
    t3 = {
        "t3_default": {},
        "t3_tuned": out["tuned"]["detection"],
        "t3_tuned_com": out["tuned"]["position"],
    }
    ext = tetra3rs.CentroidExtractor()
    times: dict[str, list[tuple[float, float]]] = {
        k: [] for k in ("baseline", "detect", *METHODS, "gauss30")
    }
    times.update({k: [] for k in t3})
    acc: dict[str, list] = {k: [] for k in (*METHODS, *t3)}
    n_stars = []
    for m in METHODS:  # warm-up (compilation or the disk cache) is not timed
        find_stars(frames[0][0], method=m)
    for fr, snr, good in frames:
        img = fr.image
        f32 = img.astype(np.float32)
        times["baseline"].append(best_ms(lambda f32=f32: ndimage.gaussian_filter(f32, 1.0)))

        def detect_only(img=img, gain=fr.gain_e_per_adu):
            return detect_sources(img, estimate_background(img), gain_e_per_adu=gain)

        times["detect"].append(best_ms(detect_only))
        for m in METHODS:
            rep = 1 if m == "gauss" else 3
            times[m].append(best_ms(lambda m=m, fr=fr: find_stars(fr, method=m), rep))
            tab = find_stars(fr, method=m)
            if m == "iwcog":
                n_stars.append(len(tab))
            acc[m].append(score(tab, fr, snr, good))
        times["gauss30"].append(
            best_ms(lambda fr=fr: find_stars(fr, method="gauss", max_stars=30))
        )
        for key, settings in t3.items():
            times[key].append(
                best_ms(lambda img=img, s=settings: tetra3rs_xy(ext, img, s, threads))
            )
            acc[key].append(score(tetra3rs_xy(ext, img, settings, threads), fr, snr, good))
    out["median_ms"] = {k: float(np.median([w for w, _ in v])) for k, v in times.items()}
    out["median_cpu_ms"] = {k: float(np.median([c for _, c in v])) for k, v in times.items()}
    out["n_stars"] = float(np.median(n_stars))
    out["accuracy"] = acc
    out["load"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    return out


# (module under startrack.centroid, function, label): the named steps of find_stars,
# each timed exclusive of the steps it calls.
PROFILE_STEPS = (
    ("core", "_prepare_pixels", "dark/flat, non-finite pixels"),
    ("core", "estimate_background", "background mesh"),
    ("core", "_remove_readout_pattern", "row/column readout pattern"),
    ("detect", "_filtered_background", "detection: filtered background (noise ratio)"),
    ("detect", "_detected_pixels", "detection: filter + threshold + local maxima pass"),
    ("detect", "label_regions", "detection: labelling"),
    ("detect", "split_blends", "detection: blend splitting"),
    ("detect", "_raw_peaks", "detection: raw peaks"),
    ("detect", "neighbour_ratios", "detection: sharpness ratios"),
    ("core", "detect_sources", "detection: the rest (sorting, selection)"),
    ("core", "_psf_width", "PSF width (adaptive moments)"),
    ("core", "_reject_sharp", "hot pixels / cosmic rays"),
    ("core", "_cut_stamps", "stamp extraction"),
    ("core", "_measure", "IWCoG of all stars"),
    ("core", "close_pairs", "close pairs"),
    ("deblend", "_deblend_bare", "deblending passes"),
    ("core", "deblend_neighbours", "deblending: the rest"),
    ("core", "residual_candidates", "residual stars: search"),
    ("core", "append_candidates", "residual stars: new candidates"),
    ("core", "undo_dropped", "residual stars: undo dropped"),
    ("core", "_add_residual_stars", "residual stars: the rest"),
    ("uncertainty", "star_terms", "sigma: per-star terms (PRNU, residual, CRB)"),
    ("uncertainty", "_companion_excess", "sigma: companion term"),
    ("core", "honest_sigma", "sigma: the rest"),
    ("core", "final_flags_and_snr", "flags and SNR"),
    ("core", "star_table", "astropy Table"),
)


def profile_steps(n_frames: int, repeat: int = 5) -> tuple[float, list[tuple[str, float]]]:
    """Per-step CPU ms of ``find_stars`` (threads pinned by the caller).

    Each step function is wrapped in its module for the run (exclusive CPU
    time: a step's callees that are steps themselves are subtracted).
    Returns the median total and the per-step medians, the find_stars body last.
    """
    acc: dict[str, float] = {}
    stack: list[float] = []

    def timed(key, fn):
        def wrapper(*a, **k):
            c0 = time.process_time()
            stack.append(0.0)
            try:
                return fn(*a, **k)
            finally:
                dt = time.process_time() - c0
                acc[key] = acc.get(key, 0.0) + dt - stack.pop()
                if stack:
                    stack[-1] += dt

        return wrapper

    saved = []
    for mod, name, label in PROFILE_STEPS:
        m = importlib.import_module(f"startrack.centroid.{mod}")
        saved.append((m, name, getattr(m, name)))
        setattr(m, name, timed(label, getattr(m, name)))
    try:
        frames = render_frames(n_frames, BENCH_SEED)
        for fr in frames:
            find_stars(fr)
        totals, steps = [], []
        for fr in frames:
            best = None
            for _ in range(repeat):
                acc.clear()
                c0 = time.process_time()
                find_stars(fr)
                total = time.process_time() - c0
                if best is None or total < best[0]:
                    best = (total, dict(acc))
            totals.append(best[0])
            steps.append(best[1])
    finally:
        for m, name, fn in saved:
            setattr(m, name, fn)
    rows = [
        (label, float(np.median([s.get(label, 0.0) for s in steps])) * 1e3)
        for _, _, label in PROFILE_STEPS
    ]
    total_ms = float(np.median(totals)) * 1e3
    rows.append(("find_stars body (argument checks, meta)", total_ms - sum(v for _, v in rows)))
    return total_ms, rows


def profile_main(args) -> int:
    """``--profile``: the per-step table, printed and written next to the results."""
    n = args.frames or (3 if args.quick else 10)
    total, rows = profile_steps(n)
    lines = [
        f"# find_stars per-step CPU time ({n} seeded frames of the seed sensor, 1024x1024)\n",
        "One thread (every pool pinned), `time.process_time`, each step exclusive of the "
        "steps it calls; median over frames of the best of 5 calls (the steps' medians "
        "need not add up to the total's). Printed by "
        "`python benchmarks/centroid.py --profile`.\n",
        "| step | CPU ms | share |",
        "|---|---:|---:|",
    ]
    lines += [f"| {label} | {ms:.2f} | {ms / total:.0%} |" for label, ms in rows]
    lines.append(f"| **find_stars total** | **{total:.2f}** | 100% |")
    text = "\n".join(lines) + "\n"
    print(text)
    out = atomic_write_text(Path(args.out).with_name("centroid_profile.md"), text, mkdir=True)
    print(f"wrote {out}")
    return 0


# ------------------------------------------------------------------ driver side
def warmup_cost(cache_dir: Path | None) -> dict:
    """``startrack warmup`` in a fresh process: wall and CPU seconds (children's rusage).

    With ``cache_dir`` (an empty directory) numba compiles everything; without,
    it loads the kernels from the cache the benchmark run itself has filled.
    """
    env = {**os.environ, **PINNED_ENV}
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = str(cache_dir)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "startrack", "warmup", "--json"]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu, "reported_s": json.loads(out.stdout)["total_s"]}


def run_worker(extra: list[str], env_update: dict[str, str] | None, scratch: Path) -> dict:
    env = dict(os.environ)
    for k in PINNED_ENV:
        env.pop(k, None)
    env.update(env_update or {})
    out = scratch / f"worker_{len(list(scratch.iterdir()))}.json"
    cmd = [sys.executable, __file__, "--worker", "--json-out", str(out), *extra]
    subprocess.run(cmd, env=env, check=True)
    return json.loads(out.read_text())


def accuracy_table(acc: dict, names: list[str], labels: dict[str, str]) -> list[str]:
    lines = ["| Hp bin | " + " | ".join(labels[n] for n in names) + " |"]
    lines.append("|---|" + "---:|" * len(names))
    pooled = {}
    for n in names:
        s = [x for _, _, x in acc[n]]
        pooled[n] = {
            k: np.concatenate([np.asarray(v[k]) for v in s]) for k in ("mag", "err", "crb")
        }
    for lo, hi in itertools.pairwise(MAG_BINS):
        cells = []
        for n in names:
            p = pooled[n]
            sel = (p["mag"] >= lo) & (p["mag"] < hi)
            ratio = p["err"][sel] / p["crb"][sel]
            cells.append(
                f"{math.sqrt(np.mean(ratio**2)):.2f} (n={sel.sum() // 2})" if sel.any() else "-"
            )
        lines.append(f"| {lo:g} - {hi:g} | " + " | ".join(cells) + " |")
    rows = {"all": [], "bias": [], "completeness": [], "false / frame": []}
    for n in names:
        p = pooled[n]
        comp, false, ratio = summarise(acc[n])
        w = 1.0 / p["crb"] ** 2
        rows["all"].append(f"{ratio:.2f} (n={p['err'].size // 2})")
        rows["bias"].append(f"{np.sum(w * p['err']) / np.sum(w):+.4f} px")
        rows["completeness"].append(f"{comp:.3f}")
        rows["false / frame"].append(f"{false:.2f}")
    for label, cells in rows.items():
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def issue_target_lines(one: dict) -> list[str]:
    """Issue 16's figure: find_stars (IWCoG) over tetra3rs, one thread, same run."""
    cpu, wall = one["median_cpu_ms"], one["median_ms"]
    lines = [
        "Issue 16 target, `find_stars` (detection + IWCoG) <= tetra3rs `extract_centroids` "
        "on the same frames, one thread each (this run, medians):\n",
        "| tetra3rs | find_stars / tetra3rs, CPU | find_stars / tetra3rs, wall | met |",
        "|---|---:|---:|---|",
    ]
    for label, key in (("defaults", "t3_default"), ("tuned detection", "t3_tuned")):
        rc, rw = cpu["iwcog"] / cpu[key], wall["iwcog"] / wall[key]
        lines.append(f"| {label} | {rc:.2f} | {rw:.2f} | {'yes' if rc <= 1.0 else 'no'} |")
    return lines


def settings_text(settings: dict) -> str:
    return ", ".join(f"`{k}={v!r}`" for k, v in settings.items()) or "(defaults)"


def driver(args) -> int:
    n = args.frames or (3 if args.quick else 10)
    common = ["--frames", str(n)]
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        print(
            f"1 thread: tuning tetra3rs on {args.tune_frames} frames, then {n} frames", flush=True
        )
        one = run_worker(
            [*common, "--threads", "1", "--tune", "--tune-frames", str(args.tune_frames)],
            PINNED_ENV,
            scratch,
        )
        print("all threads ...", flush=True)
        settings = json.dumps(one["tuned"])
        every = run_worker([*common, "--threads", "all", "--settings", settings], None, scratch)
        print("warm-up: cold numba cache, then the filled one ...", flush=True)
        (scratch / "numba_cache").mkdir()
        cold = warmup_cost(scratch / "numba_cache")
        cached = warmup_cost(None)
    labels = {
        **{m: m for m in METHODS},
        "t3_default": "tetra3rs default",
        "t3_tuned": "tetra3rs tuned",
        "t3_tuned_com": "tetra3rs tuned, CoM",
    }
    same = all(
        [c for c, _, _ in one["accuracy"][k]] == [c for c, _, _ in every["accuracy"][k]]
        for k in one["accuracy"]
    )
    b1, ba = one["median_ms"]["baseline"], every["median_ms"]["baseline"]
    c1 = one["median_cpu_ms"]["baseline"]
    lines = [f"# Centroid benchmark ({n} seeded default frames of the seed sensor, 1024x1024)\n"]
    lines.append(
        f"Median {one['n_stars']:.0f} stars reported per frame (iwcog). ms per frame: median over "
        "frames of the best of 3 calls, in two processes on the same frames: every thread pool "
        "pinned to one thread (`RAYON_NUM_THREADS=1`, tetra3rs `threads=1`, BLAS/OpenMP/numba "
        "pools and `STARTRACK_RENDER_THREADS` = 1), and all pools at their defaults "
        f"({every['cpu_count']} cores; tetra3rs `threads=None`). Baseline: one full-frame "
        f"`scipy.ndimage.gaussian_filter(sigma=1)` (single-threaded) in the same process, "
        f"{b1:.1f} and {ba:.1f} ms wall. Load average {one['load']:.1f} and "
        f"{every['load']:.1f} on {every['cpu_count']} cores: compare the ratios; on a loaded "
        "machine the 1-thread CPU time (`time.process_time`, which a waiting process does not "
        f"accumulate; baseline {c1:.1f} ms) is the steadier figure, and all threads gain only "
        "what idle cores there are.\n"
    )
    lines.append(
        "| stage | 1 thread ms | / baseline | 1 thread CPU ms | / baseline | "
        "all threads ms | / baseline | target |"
    )
    lines.append("|---|---:|---:|---:|---:|---:|---:|---|")
    rows = [
        ("detection alone (background + filter + label + maxima)", "detect", ""),
        ("detection + CoG", "cog", ""),
        ("detection + WCoG", "wcog", ""),
        ("detection + IWCoG (default)", "iwcog", "<= tetra3rs (both); ~11 ms budget"),
        ("detection + Gaussian fit, all stars", "gauss", ""),
        ("detection + Gaussian fit of 30 stars", "gauss30", "<= 30 ms"),
        ("tetra3rs `extract_centroids`, defaults", "t3_default", "peer"),
        ("tetra3rs, tuned detection", "t3_tuned", "peer"),
        ("tetra3rs, tuned detection + centre of mass", "t3_tuned_com", "peer"),
    ]
    for label, key, target in rows:
        m1, ma = one["median_ms"][key], every["median_ms"][key]
        p1 = one["median_cpu_ms"][key]
        lines.append(
            f"| {label} | {m1:.1f} | {m1 / b1:.2f} | {p1:.1f} | {p1 / c1:.2f} | {ma:.1f} | "
            f"{ma / ba:.2f} | {target} |"
        )
    lines.append("")
    lines += issue_target_lines(one)
    lines.append("")
    lines.append(
        "Warm-up (`startrack warmup` in a fresh process, threads pinned): with an empty numba "
        f"cache (first run after an install) {cold['cpu_s']:.1f} s CPU, {cold['wall_s']:.1f} s "
        f"wall; with the kernels cached on disk {cached['cpu_s']:.1f} s CPU, "
        f"{cached['wall_s']:.1f} s wall (Python start-up and imports included; the command "
        f"itself reports {cold['reported_s']:.1f} and {cached['reported_s']:.1f} s). The "
        "times per frame above are steady state: each worker calls every method once before "
        "timing (and takes the best of 3 calls).\n"
    )
    lines.append(
        "Accuracy on isolated (no truth star within 6 px), unsaturated, unflagged stars of truth "
        "SNR >= 10: RMS error / Cramer-Rao bound (per star from its truth electrons, PSF width, "
        "background and read noise; x and y pooled), by magnitude bin; last rows: all bins, "
        "inverse-variance weighted mean error (bias), completeness (truth SNR >= 10, matched "
        "within 1.5 px) and false detections per frame (no truth star within 1.5 px). "
        + ("Identical with 1 and all threads.\n" if same else "(1-thread run.)\n")
    )
    names = [*METHODS, "t3_default", "t3_tuned", "t3_tuned_com"]
    lines += accuracy_table(one["accuracy"], names, labels)
    tuned = one["tuned"]
    lines.append("")
    lines.append(
        f"tetra3rs settings. Tuned detection: {settings_text(tuned['detection'])}; "
        f"tuned + centre of mass: {settings_text(tuned['position'])} (every blob counts as "
        "saturated, which skips tetra3rs's 3x3 quadratic peak refinement and keeps its "
        "centre-of-mass position). tetra3rs positions are relative to the image centre "
        "(W-1)/2, this project's pixel-centre convention."
    )
    lines.append("")
    lines.append(
        f"## How tetra3rs was tuned\n\nOn {args.tune_frames} other frames (seed {TUNE_SEED}, "
        f"not the benchmark's {BENCH_SEED}), a staged search: (1) `matched_filter_sigma` x "
        "`sigma_threshold`; (2) `max_sharpness` x `min_pixels` at the best of (1); (3) "
        "`local_bg_block_size`, `deblend`, `border_margin`, `max_elongation` one at a time; "
        "then `saturation_level` set to the ADC full scale (4095), and a variant with 1 (the "
        "centre of mass). Best: the highest completeness with at most "
        f"{MAX_FALSE_PER_FRAME:g} false detections per "
        "frame, ties (to 0.001) broken by RMS / CRB. The best ten of the search:\n"
    )
    lines.append("| settings | completeness | false / frame | RMS / CRB |")
    lines.append("|---|---:|---:|---:|")
    unique = {json.dumps(r["settings"], sort_keys=True): r for r in one["tune_log"]}
    log = sorted(
        (r for r in unique.values() if r["false"] <= MAX_FALSE_PER_FRAME),
        key=lambda r: (-round(r["completeness"], 3), r["rms_crb"]),
    )
    for r in log[:10]:
        lines.append(
            f"| {settings_text(r['settings'])} | {r['completeness']:.3f} | {r['false']:.2f} | "
            f"{r['rms_crb']:.2f} |"
        )
    default = next(
        r
        for r in one["tune_log"]
        if r["settings"] == {"matched_filter_sigma": 1.5, "sigma_threshold": 5}
    )
    lines.append(
        f"\nFor reference, the defaults (`matched_filter_sigma=1.5`, `sigma_threshold=5`) on "
        f"the tuning frames: completeness {default['completeness']:.3f}, "
        f"{default['false']:.1f} false per frame, RMS / CRB {default['rms_crb']:.2f}."
    )
    text = "\n".join(lines) + "\n"
    print(text)
    out = atomic_write_text(Path(args.out), text, mkdir=True)
    print(f"wrote {out}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 frames instead of 10")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--tune-frames", type=int, default=6)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "centroid.md"))
    ap.add_argument(
        "--profile", action="store_true", help="per-step CPU time of find_stars (one thread)"
    )
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--threads", choices=("1", "all"), default="1", help=argparse.SUPPRESS)
    ap.add_argument("--tune", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--settings", default="{}", help=argparse.SUPPRESS)
    ap.add_argument("--json-out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.profile and not args.worker:
        # The profile runs in a child with every pool pinned to one thread.
        env = {**os.environ, **PINNED_ENV}
        cmd = [sys.executable, __file__, "--worker", "--profile", "--out", args.out]
        if args.frames or args.quick:
            cmd += ["--frames", str(args.frames or 3)]
        return subprocess.run(cmd, env=env, check=False).returncode
    if args.profile:
        return profile_main(args)
    if not args.worker:
        return driver(args)
    result = worker(args)
    Path(args.json_out).write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
