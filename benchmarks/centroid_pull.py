"""Centroid pull study: are the reported ``sigma_px`` honest on default frames?

Run: ``.venv/bin/python benchmarks/centroid_pull.py [--frames N] [--seed S]
[--baseline-src DIR]``.

Frames: seeded default frames of the seed sensor (full detector model:
shot, dark and read noise, 1 % PRNU, DSNU, hot pixels, 12-bit ADC, full
well; Hipparcos to Hp 8) at random attitudes.  Each centroid is matched to
the truth within 1.5 px, and its pull ``error / sigma`` per axis is pooled
in 1-mag bins of the truth magnitude, blended stars included; only stars
flagged edge, saturated or failed are excused.  Two truth references:

* ``nearest``: the nearest single truth star;
* ``merged``: truth stars closer than half the PSF's pixel-integrated sigma
  (``s_e / 2``) merged into their photocentre first
  (:func:`startrack.centroid.match.merge_unresolved`): such a pair is one
  star image (its second moments exceed a single star's by at most
  ``s_e^2 / 16``), whose only observable position is the photocentre.

Each configuration runs in a worker process on the same frames (rendered
once, passed by a pickle): this tree, this tree with the uncertainty terms
switched off (``terms=()``: the method's own variance only), and, with
``--baseline-src``, another source tree (e.g. the main checkout before the
change).  ``find_stars`` CPU time per frame (process time, best of 3, one
thread) is the median over frames, each configuration timed twice in
alternation.  Results go to ``benchmarks/results/centroid_pull.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PINNED_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
    "STARTRACK_RENDER_THREADS": "1",
}
SEED = 2026
MATCH_RADIUS_PX = 1.5
PSF_SIGMA_PX = 1.0  # the default render's Gaussian PSF
MERGE_RADIUS_PX = 0.5 * math.sqrt(PSF_SIGMA_PX**2 + 1.0 / 12.0)
PULL_LOW, PULL_HIGH = 0.8, 1.25
MIN_BIN_STARS = 100
MAX_EXCUSED = 0.05
EXCUSED_FLAGS = 1 | 2 | 8  # edge, saturated, failed


def render(n: int, seed: int) -> list:
    from startrack.attitude import random_attitudes
    from startrack.camera import Camera
    from startrack.render import render_frame

    cam = Camera.seed_default()
    atts = random_attitudes(n, rng=seed)
    seqs = np.random.SeedSequence(seed).spawn(n)
    return [render_frame(cam, atts[i], rng=np.random.default_rng(seqs[i])) for i in range(n)]


# ------------------------------------------------------------------ worker side
def worker(frames_path: str, terms: str) -> dict:
    from startrack.centroid import find_stars

    if terms == "none":
        import dataclasses

        import startrack.centroid.core as core

        def method_variance_only(stamps, res, config, model, **kw):
            off = dataclasses.replace(model, terms=())
            return honest(stamps, res, config, off, **kw)

        honest = core.honest_sigma
        core.honest_sigma = method_variance_only
    frames = pickle.loads(Path(frames_path).read_bytes())
    find_stars(frames[0])  # compilation / disk cache, not timed
    cpu_ms, tables = [], []
    for fr in frames:
        best = math.inf
        for _ in range(3):
            c0 = time.process_time()
            t = find_stars(fr)
            best = min(best, time.process_time() - c0)
        cpu_ms.append(best * 1e3)
        tables.append(
            {c: np.asarray(t[c]).tolist() for c in ("x_px", "y_px", "sigma_x_px", "sigma_y_px")}
            | {"flags": np.asarray(t["flags"]).astype(int).tolist()}
        )
    return {"cpu_ms": cpu_ms, "tables": tables}


# ------------------------------------------------------------------ driver side
def run_worker(src: Path, frames_path: Path, terms: str) -> dict:
    env = {**os.environ, **PINNED_ENV, "PYTHONPATH": str(src)}
    cmd = [sys.executable, __file__, "--worker", str(frames_path), "--terms", terms]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def pooled(frames, tables, *, merge: bool) -> dict:
    """Matched stars of every frame: magnitude, errors, sigmas, flags."""
    from startrack.centroid import match_to_truth
    from startrack.centroid.match import merge_unresolved

    cols = {k: [] for k in ("mag", "dx", "dy", "sx", "sy", "flags")}
    for fr, tab in zip(frames, tables, strict=True):
        truth = merge_unresolved(fr.stars, MERGE_RADIUS_PX) if merge else fr.stars
        mt = match_to_truth(tab, truth, MATCH_RADIUS_PX)
        ci = np.asarray(mt.pairs["centroid_index"], int)
        ti = np.asarray(mt.pairs["truth_index"], int)
        cols["mag"].append(np.asarray(truth["mag"], float)[ti])
        cols["dx"].append(np.asarray(mt.pairs["dx_px"], float))
        cols["dy"].append(np.asarray(mt.pairs["dy_px"], float))
        cols["sx"].append(np.asarray(tab["sigma_x_px"], float)[ci])
        cols["sy"].append(np.asarray(tab["sigma_y_px"], float)[ci])
        cols["flags"].append(np.asarray(tab["flags"], int)[ci])
    return {k: np.concatenate(v) for k, v in cols.items()}


def verdict(rows: list[dict], excused_fraction: float) -> str:
    checked = [r for r in rows if r["n"] >= MIN_BIN_STARS]
    ok = all(PULL_LOW <= r["pull_std"] <= PULL_HIGH for r in checked)
    ok &= excused_fraction <= MAX_EXCUSED
    return "pass" if ok else "FAIL"


def table_md(rows: list[dict]) -> list[str]:
    lines = [
        "| Hp | n | excused | pull std | x | y | RMS error px | median sigma px |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["n"] == 0:
            continue  # only excused stars in the bin
        mark = "" if r["n"] >= MIN_BIN_STARS else " (< 100)"
        lines.append(
            f"| {r['mag_lo']:.0f}-{r['mag_hi']:.0f}{mark} | {r['n']} | {r['n_excused']} "
            f"| {r['pull_std']:.3f} | {r['pull_std_x']:.3f} | {r['pull_std_y']:.3f} "
            f"| {r['rms_px']:.4f} | {r['median_sigma_px']:.4f} |"
        )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--baseline-src", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results/centroid_pull.md")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--terms", default="all", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.terms)))
        return
    from startrack.centroid.match import pull_bins

    here = Path(__file__).resolve().parent.parent / "src"
    configs = {"this tree": (here, "all"), "terms off": (here, "none")}
    if args.baseline_src is not None:
        configs = {"baseline": (args.baseline_src.resolve(), "all"), **configs}
    frames = render(args.frames, args.seed)
    results: dict[str, dict] = {}
    cpu: dict[str, list[float]] = {k: [] for k in configs}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.pkl"
        path.write_bytes(pickle.dumps(frames))
        for _ in range(2):  # alternate, so that load changes hit every configuration
            for name, (src, terms) in configs.items():
                res = run_worker(src, path, terms)
                results[name] = res
                cpu[name].append(float(np.median(res["cpu_ms"])))
    load = os.getloadavg()[0]
    lines = [
        "# Centroid pull study",
        "",
        f"`python benchmarks/centroid_pull.py --frames {args.frames} --seed {args.seed}"
        + (f" --baseline-src {args.baseline_src}`" if args.baseline_src else "`"),
        f"({args.frames} default frames of the seed sensor; load average {load:.1f}).  Pull std:",
        "the root mean square of x and y pulls together; bins with >= 100 stars must lie in",
        f"{PULL_LOW}-{PULL_HIGH}, excused (edge, saturated, failed) <= 5 % of matched stars.",
        "",
        "| configuration | find_stars CPU ms / frame (median; two runs) | ratio to first |",
        "|---|---|---|",
    ]
    first = next(iter(cpu))
    for name, v in cpu.items():
        lines.append(
            f"| {name} | {v[0]:.1f}, {v[1]:.1f} | {np.median(v) / np.median(cpu[first]):.2f} |"
        )
    for name, res in results.items():
        for merge in (False, True):
            d = pooled(frames, res["tables"], merge=merge)
            exc = (d["flags"] & EXCUSED_FLAGS) != 0
            err = np.column_stack([d["dx"], d["dy"]])
            sig = np.column_stack([d["sx"], d["sy"]])
            rows = pull_bins(d["mag"], err, sig, excused=exc)
            ref = f"merged (< {MERGE_RADIUS_PX:.2f} px)" if merge else "nearest"
            lines += [
                "",
                f"## {name}, truth {ref}: {len(exc)} matched, excused {exc.mean() * 100:.2f} %,"
                f" {verdict(rows, float(exc.mean()))}",
                "",
                *table_md(rows),
            ]
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.write_text(text)


if __name__ == "__main__":
    main()
