"""Centroid benchmark: time per 1024x1024 frame and accuracy against the Cramer-Rao bound.

Run: ``.venv/bin/python benchmarks/centroid.py [--quick] [--frames N]``.

Frames: seeded default frames of the seed sensor (Hipparcos to Hp 8, default
noise with ~100 hot pixels) at random attitudes.  Times are medians over
frames of the best of three calls (single thread, no warm-up effects);
ratios are to a full-frame ``scipy.ndimage.gaussian_filter`` measured in the
same run (the cost the detection avoids).  tetra3rs's ``extract_centroids``
(optional) is timed and scored on the same frames.  Results go to
``benchmarks/results/centroid.md``.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import time
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from startrack.attitude import random_attitudes
from startrack.camera import Camera
from startrack.centroid import (
    crb_position,
    detect_sources,
    estimate_background,
    find_stars,
    match_to_truth,
    truth_snr,
)
from startrack.render import render_frame

BACKGROUND_E = 6.0  # sky 4 + dark 2 e-/px in 0.1 s (Detector defaults)
READ_NOISE_E = math.sqrt(25.0 + 25.0 / 12.0)  # 5 e- read + 5 e-/ADU quantisation
MAG_BINS = (-2.0, 4.0, 5.0, 6.0, 7.0, 7.5, 8.1)
METHODS = ("cog", "wcog", "iwcog", "gauss")


def best_ms(fn, repeat: int = 3) -> float:
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return min(out) * 1e3


def frames(n: int, seed: int = 2026):
    cam = Camera.seed_default()
    atts = random_attitudes(n, rng=seed)
    seqs = np.random.SeedSequence(seed).spawn(n)
    return [render_frame(cam, atts[i], rng=np.random.default_rng(seqs[i])) for i in range(n)]


def isolated(stars, radius_px: float = 6.0):
    xy = np.column_stack([stars["x_px"], stars["y_px"]])
    d, _ = cKDTree(xy).query(xy, k=2)
    return d[:, 1] > radius_px


def tetra3rs_table(image):
    import tetra3rs

    res = tetra3rs.extract_centroids(image, threads=1)
    cents = res.centroids if hasattr(res, "centroids") else res
    h, w = image.shape
    x = np.array([c.x for c in cents], dtype=float)
    y = np.array([c.y for c in cents], dtype=float)
    return x, y, w, h


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 frames instead of 10")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "centroid.md"))
    args = ap.parse_args()
    n = args.frames or (3 if args.quick else 10)
    print(f"rendering {n} frames ...", flush=True)
    frs = frames(n)
    t = {k: [] for k in ("baseline", "detect", *METHODS, "gauss30", "tetra3rs")}
    n_stars, n_gauss = [], []
    errs = {m: [] for m in (*METHODS, "tetra3rs")}
    comp = {m: [] for m in ("iwcog", "tetra3rs")}
    false = {m: [] for m in ("iwcog", "tetra3rs")}
    offsets_t3 = []
    try:
        import tetra3rs  # noqa: F401

        have_t3 = True
    except ImportError:
        have_t3 = False
    for fr in frs:
        img = fr.image
        st = fr.stars
        f32 = img.astype(np.float32)
        t["baseline"].append(best_ms(lambda f32=f32: ndimage.gaussian_filter(f32, 1.0)))

        def detect_only(img=img, gain=fr.gain_e_per_adu):
            b = estimate_background(img)
            return detect_sources(img, b, gain_e_per_adu=gain)

        t["detect"].append(best_ms(detect_only))
        snr = truth_snr(
            st["electrons"],
            sigma_psf_px=st["psf_width_px"],
            background_e=BACKGROUND_E,
            read_noise_e=READ_NOISE_E,
        )
        good_truth = isolated(st) & ~np.asarray(st["saturated"], dtype=bool) & (snr >= 10)
        for m in METHODS:
            t[m].append(
                best_ms(lambda m=m, fr=fr: find_stars(fr, method=m), 1 if m == "gauss" else 3)
            )
            tab = find_stars(fr, method=m)
            if m == "iwcog":
                n_stars.append(len(tab))
                mt = match_to_truth(tab, st, 1.5, count_mask=snr >= 10)
                comp[m].append((mt.truth_matched & mt.counted).sum() / mt.counted.sum())
                false[m].append(mt.n_false)
            if m == "gauss":
                n_gauss.append(len(tab))
            p = match_to_truth(tab, st, 1.5).pairs
            ti = np.asarray(p["truth_index"])
            ok = good_truth[ti] & ((np.asarray(p["flags"]) & ~128) == 0)
            errs[m].append((ti[ok], np.asarray(p["dx_px"])[ok], np.asarray(p["dy_px"])[ok], st))
        t["gauss30"].append(best_ms(lambda fr=fr: find_stars(fr, method="gauss", max_stars=30)))
        if have_t3:
            t["tetra3rs"].append(best_ms(lambda img=img: tetra3rs_table(img)))
            x, y, w, h = tetra3rs_table(img)
            # Find the origin convention empirically: (W-1)/2 or W/2.
            best = None
            for ox, oy in (((w - 1) / 2, (h - 1) / 2), (w / 2, h / 2)):
                cand = {"x_px": x + ox, "y_px": y + oy}
                mt = match_to_truth(cand, st, 1.5, count_mask=snr >= 10)
                med = float(np.median(np.asarray(mt.pairs["distance_px"]))) if len(mt.pairs) else 9
                if best is None or med < best[0]:
                    best = (med, ox, mt)
            _, ox, mt = best
            offsets_t3.append(ox)
            comp["tetra3rs"].append((mt.truth_matched & mt.counted).sum() / mt.counted.sum())
            false["tetra3rs"].append(mt.n_false)
            p = mt.pairs
            ti = np.asarray(p["truth_index"])
            ok = good_truth[ti]
            errs["tetra3rs"].append(
                (ti[ok], np.asarray(p["dx_px"])[ok], np.asarray(p["dy_px"])[ok], st)
            )
    med = {k: float(np.median(v)) if v else math.nan for k, v in t.items()}
    base = med["baseline"]
    lines = []
    lines.append(
        f"# Centroid benchmark ({n} seeded default frames of the seed sensor, 1024x1024)\n"
    )
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    lines.append(
        f"Median {np.median(n_stars):.0f} stars reported per frame (iwcog); ms per frame, median "
        "over frames of the best of 3 calls, one thread. Baseline: one full-frame "
        f"`scipy.ndimage.gaussian_filter(sigma=1)` = {base:.1f} ms (load average during the "
        f"run {load:.1f} on {os.cpu_count()} cores: compare the ratios).\n"
    )
    lines.append("| stage | ms / frame | / baseline | target |")
    lines.append("|---|---:|---:|---|")
    rows = [
        ("detection alone (background + filter + label + maxima)", "detect", ""),
        ("detection + CoG", "cog", ""),
        ("detection + WCoG", "wcog", ""),
        ("detection + IWCoG (default)", "iwcog", "<= 10 ms"),
        (f"detection + Gaussian fit, all (median {np.median(n_gauss):.0f}) stars", "gauss", ""),
        ("detection + Gaussian fit of 30 stars", "gauss30", "<= 30 ms"),
    ]
    if have_t3:
        rows.append(("tetra3rs `extract_centroids` (threads=1)", "tetra3rs", "reference"))
    for label, key, target in rows:
        lines.append(f"| {label} | {med[key]:.1f} | {med[key] / base:.2f} | {target} |")
    lines.append("")
    lines.append(
        "Accuracy on isolated (no truth star within 6 px), unsaturated, unflagged stars of truth "
        "SNR >= 10: RMS error / Cramer-Rao bound (per star from its truth electrons, PSF width, "
        "background and read noise; x and y pooled), by magnitude bin; last rows: all bins, "
        "inverse-variance weighted mean error (bias), completeness (truth SNR >= 10) and false "
        "detections per frame.\n"
    )
    names = [m for m in (*METHODS, "tetra3rs") if errs[m]]
    lines.append("| Hp bin | " + " | ".join(names) + " |")
    lines.append("|---|" + "---:|" * len(names))
    stats = {}
    for m in names:
        mags, ratio, raw, crbs = [], [], [], []
        for ti, dx, dy, st in errs[m]:
            if ti.size == 0:
                continue
            cx, cy = crb_position(
                np.asarray(st["electrons"])[ti],
                np.asarray(st["psf_width_px"])[ti],
                BACKGROUND_E,
                READ_NOISE_E,
                x_px=np.asarray(st["x_px"])[ti],
                y_px=np.asarray(st["y_px"])[ti],
            )
            mag = np.asarray(st["mag"])[ti]
            mags.append(np.r_[mag, mag])
            ratio.append(np.r_[dx / cx, dy / cy])
            raw.append(np.r_[dx, dy])
            crbs.append(np.r_[cx, cy])
        stats[m] = tuple(np.concatenate(a) for a in (mags, ratio, raw, crbs))
    for lo, hi in itertools.pairwise(MAG_BINS):
        cells = []
        for m in names:
            mags, ratio, _, _ = stats[m]
            sel = (mags >= lo) & (mags < hi)
            cells.append(
                f"{math.sqrt(np.mean(ratio[sel] ** 2)):.2f} (n={sel.sum() // 2})"
                if sel.any()
                else "-"
            )
        lines.append(f"| {lo:g} - {hi:g} | " + " | ".join(cells) + " |")
    cells, bias, cmp_, fls = [], [], [], []
    for m in names:
        _, ratio, raw, crbs = stats[m]
        w = 1.0 / crbs**2
        cells.append(f"{math.sqrt(np.mean(ratio**2)):.2f} (n={ratio.size // 2})")
        bias.append(f"{np.sum(w * raw) / np.sum(w):+.4f} px")
        cmp_.append(f"{np.mean(comp[m]):.3f}" if comp.get(m) else "")
        fls.append(f"{np.mean(false[m]):.2f}" if false.get(m) else "")
    lines.append("| all | " + " | ".join(cells) + " |")
    lines.append("| bias | " + " | ".join(bias) + " |")
    lines.append("| completeness | " + " | ".join(cmp_) + " |")
    lines.append("| false / frame | " + " | ".join(fls) + " |")
    if have_t3:
        lines.append(
            f"\ntetra3rs positions are relative to the image centre; the offset that matched "
            f"the truth best was {np.median(offsets_t3):g} px ((W-1)/2 = 511.5 is this "
            "project's pixel-centre convention)."
        )
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".md.tmp")
    tmp.write_text(text)
    tmp.replace(out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
