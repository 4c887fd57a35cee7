"""Benchmark of the renderer: ms per 1024 x 1024 frame of the seed sensor.

Cases (medians over repeats, interleaved so that machine-load drift hits all
cases alike):

* ``noiseless``   -- default scene (Hp <= 8, Gaussian PSF, f/2, 0.1 s), no noise;
* ``full noise``  -- the same with the full detector model (shot, dark, read,
  PRNU/DSNU/hot pixels, bias, gain, 12-bit ADC);
* ``smear``       -- full noise with a 1 deg/s rate (5 px streaks);
* ``moffat``      -- full noise with a Moffat PSF (quadrature per pixel);
* references measured in the same run: ``naive`` = full-frame
  ``rng.poisson(expected) + rng.normal(0, read, shape)`` on the noiseless
  expectation, and ``floor`` = ``rng.standard_normal((1024, 1024), dtype=float32)``.

Targets (issue 3): full noise >= 3x faster than naive, <= 1.5x the floor,
peak memory (tracemalloc) <= 150 MB.

Usage: ``python benchmarks/render.py [--quick] [--repeats N]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

from startrack.attitude import random_attitudes
from startrack.camera import Camera
from startrack.render import Detector, MoffatPSF, RenderConfig, Renderer

RESULTS = Path(__file__).resolve().parent / "results" / "render.md"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few repeats (smoke run)")
    parser.add_argument("--repeats", type=int, default=None, help="repeats per case (default 40)")
    parser.add_argument("--no-write", action="store_true", help="do not write results/render.md")
    args = parser.parse_args(argv)
    repeats = args.repeats or (5 if args.quick else 40)

    camera = Camera.seed_default()
    renderer = Renderer(camera)
    smear = Renderer(camera)
    moffat = Renderer(camera, RenderConfig(psf=MoffatPSF(fwhm_px=2.35)))
    attitudes = random_attitudes(8, rng=2026)
    det = Detector()
    ideal = Renderer(camera, RenderConfig(detector=Detector.ideal()))
    # Scene statistics of the attitudes used.
    n5, n8 = [], []
    for i in range(len(attitudes)):
        stars = renderer.render(attitudes[i], noiseless=True).stars
        inside = stars[stars["in_frame"]]
        n5.append(int((inside["mag"] <= 5.0).sum()))
        n8.append(len(inside))
    # Noiseless expectation in electrons (stars + sky + dark) for the naive reference.
    expected = [
        ideal.render(attitudes[i]).image.astype(np.float64)
        + det.sky_e_per_px_per_s * 0.1
        + det.dark_current_e_per_s * 0.1
        for i in range(len(attitudes))
    ]
    rng = np.random.default_rng(1)

    def naive(i: int) -> None:
        img = rng.poisson(expected[i]) + rng.normal(0.0, det.read_noise_e, expected[i].shape)
        np.clip(img / det.gain_e_per_adu + det.bias_adu, 0, 4095).astype(np.uint16)

    cases = {
        "noiseless": lambda i: renderer.render(attitudes[i], noiseless=True),
        "full noise": lambda i: renderer.render(attitudes[i], rng=i),
        "smear 1 deg/s": lambda i: smear.render(attitudes[i], rng=i, rate_deg_per_s=(0.6, 0.8, 0)),
        "moffat": lambda i: moffat.render(attitudes[i], rng=i),
        "naive poisson+normal": naive,
        "floor standard_normal f32": lambda i: rng.standard_normal((1024, 1024), dtype=np.float32),
    }
    for fn in cases.values():  # warm up caches (catalog, fixed pattern, thread pool)
        fn(0)
    times: dict[str, list[float]] = {k: [] for k in cases}
    for r in range(repeats):
        for name, fn in cases.items():
            t0 = time.perf_counter()
            fn(r % len(attitudes))
            times[name].append((time.perf_counter() - t0) * 1e3)
    med = {k: statistics.median(v) for k, v in times.items()}
    best = {k: min(v) for k, v in times.items()}

    # Peak memory: a cold renderer and a new sensor (fixed-pattern and background
    # maps built inside the measurement), then a warm frame.
    tracemalloc.start()
    cold = Renderer(camera, RenderConfig(detector=Detector(sensor_seed=4242)))
    cold.render(attitudes[0], rng=0)
    _, peak_cold = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    cold.render(attitudes[1], rng=1)
    _, peak_full = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    cold.render(attitudes[1], noiseless=True)
    _, peak_noiseless = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    full, naive_ms, floor = (
        med["full noise"],
        med["naive poisson+normal"],
        med["floor standard_normal f32"],
    )
    speedup = naive_ms / full
    vs_floor = full / floor
    vs_floor_best = best["full noise"] / best["floor standard_normal f32"]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = [
        "# Render benchmark",
        "",
        f"Seed sensor 1024x1024, f/2, 0.1 s, Gaussian PSF sigma 1 px, stars to Hp 8; "
        f"{len(attitudes)} random attitudes (seed 2026): {statistics.median(n5):.0f} stars "
        f"to Hp 5 and {statistics.median(n8):.0f} to Hp 8 in frame (medians). "
        f"{repeats} interleaved repeats per case; {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, Python {sys.version.split()[0]}, numpy {np.__version__}.",
        "",
        "| case | median ms/frame | vs floor (median) | best ms | vs floor (best) |",
        "|---|---:|---:|---:|---:|",
    ]
    floor_best = best["floor standard_normal f32"]
    for name in cases:
        lines.append(
            f"| {name} | {med[name]:.1f} | {med[name] / floor:.2f}x | {best[name]:.1f} | "
            f"{best[name] / floor_best:.2f}x |"
        )
    lines += [
        "",
        f"- full noise vs naive reference: **{speedup:.1f}x faster** (target >= 3x): "
        f"{'PASS' if speedup >= 3 else 'FAIL'}",
        f"- full noise vs float32 standard_normal floor: **{vs_floor:.2f}x** median, "
        f"{vs_floor_best:.2f}x best-of-run (target <= 1.5x): "
        f"{'PASS' if vs_floor <= 1.5 else 'FAIL'} (median)",
        f"- machine load average during the run: {load:.1f} on {os.cpu_count()} CPUs "
        "(medians on a shared machine are inflated; 'best' approximates an idle one)",
        f"- peak traced memory (tracemalloc): first frame of a new renderer and sensor "
        f"**{peak_cold / 2**20:.1f} MB** (builds the fixed-pattern and background maps), "
        f"later frames {peak_full / 2**20:.1f} MB full noise, {peak_noiseless / 2**20:.1f} MB "
        f"noiseless (target <= 150 MB): {'PASS' if peak_cold <= 150 * 2**20 else 'FAIL'}",
        "",
        "How: every pixel (background and star) is one float32 normal, N(lam, lam + read^2), exact in "
        "mean and variance (skewness error <= 0.077 for the default 5 e- read noise; see "
        "docs/render.md); pixels that may saturate and cosmic-ray pixels are drawn exactly; "
        "the frame is processed in 16 fixed row blocks (own SFC64 child generator each, so "
        "the pixels do not depend on the core count) on up to 4 threads, each block's "
        "normals (Box-Muller on float32 uniforms, 2.5x cheaper than numpy's ziggurat) "
        "scaled, shifted and digitised while in cache.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(text, encoding="utf-8")
        print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
