"""Benchmark of the renderer: ms per 1024 x 1024 frame of the seed sensor.

Cases (medians over repeats, interleaved so that machine-load drift hits all
cases alike):

* ``noiseless``   -- default scene (Hp <= 8, Gaussian PSF, f/2, 0.1 s), no noise;
* ``full noise``  -- the same with the full detector model (shot, dark, read,
  PRNU/DSNU/hot pixels, bias, gain, 12-bit ADC);
* ``smear``       -- full noise with a 1 deg/s rate (5 px streaks);
* ``moffat``      -- full noise with a Moffat PSF (quadrature per pixel);
* ``optical``     -- full noise with the default :class:`OpticalPSF` (defocused
  f/2 lens, coma, astigmatism and field curvature over a 5 x 5 field grid;
  its effective PSF is computed once per process, reported separately, and
  drawn from 1/8-px B-spline stamps);
* ``full noise, 1 thread`` -- the same renderer with its read-out pinned to
  one thread (``STARTRACK_RENDER_THREADS=1``), the like-for-like comparison
  with the single-threaded references;
* references measured in the same run: ``naive`` = the textbook
  implementation, float64, single-threaded, exact Poisson: full-frame
  ``rng.poisson(expected) + rng.normal(0, read, shape)`` on the noiseless
  float64 expectation, then gain, bias and the 12-bit ADC; and ``floor`` =
  ``rng.standard_normal((1024, 1024), dtype=float32)`` (one float32 normal
  per pixel, single-threaded).

Thread pools are pinned: BLAS/OpenMP pools to one thread for the whole run
(set before numpy is imported), the renderer's read-out to the default (4,
at most the CPU count) or 1 as the case says.

Targets (issue 3): full noise >= 3x faster than naive, <= 1.5x the floor,
peak memory (tracemalloc) <= 150 MB; issue 16: full noise <= 1.2x the floor;
issue 15: the optical PSF within 2x the Gaussian's time (full noise, median).

Usage: ``python benchmarks/render.py [--quick] [--repeats N]``.
"""

from __future__ import annotations

import os

# One thread per BLAS/OpenMP pool (before numpy is imported): the references
# are single-threaded, and the renderer's own threads are set per case.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import contextlib  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from startrack.attitude import random_attitudes  # noqa: E402
from startrack.camera import Camera  # noqa: E402
from startrack.render import Detector, MoffatPSF, OpticalPSF, RenderConfig, Renderer  # noqa: E402
from startrack.render.readout import render_threads  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "render.md"
NAIVE = "naive (float64, 1 thread, exact Poisson)"
FLOOR = "floor standard_normal f32 (1 thread)"


@contextlib.contextmanager
def read_out_threads(n: int | None):
    """Pin the renderer's read-out threads (None: the default) for the block."""
    old = os.environ.pop("STARTRACK_RENDER_THREADS", None)
    if n is not None:
        os.environ["STARTRACK_RENDER_THREADS"] = str(n)
    try:
        yield
    finally:
        os.environ.pop("STARTRACK_RENDER_THREADS", None)
        if old is not None:
            os.environ["STARTRACK_RENDER_THREADS"] = old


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
    t0 = time.perf_counter()
    optical = Renderer(camera, RenderConfig(psf=OpticalPSF()))
    optical_bind_s = time.perf_counter() - t0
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

    with read_out_threads(None):
        threads = render_threads()
    full_n = f"full noise ({threads} threads)"
    # (case, read-out threads or None for the default, call)
    cases = {
        "noiseless": (None, lambda i: renderer.render(attitudes[i], noiseless=True)),
        full_n: (None, lambda i: renderer.render(attitudes[i], rng=i)),
        "full noise (1 thread)": (1, lambda i: renderer.render(attitudes[i], rng=i)),
        "smear 1 deg/s": (
            None,
            lambda i: smear.render(attitudes[i], rng=i, rate_deg_per_s=(0.6, 0.8, 0)),
        ),
        "moffat": (None, lambda i: moffat.render(attitudes[i], rng=i)),
        "optical": (None, lambda i: optical.render(attitudes[i], rng=i)),
        NAIVE: (1, naive),
        FLOOR: (1, lambda i: rng.standard_normal((1024, 1024), dtype=np.float32)),
    }
    for n_threads, fn in cases.values():  # warm up caches (catalog, fixed pattern, pool)
        with read_out_threads(n_threads):
            fn(0)
    times: dict[str, list[float]] = {k: [] for k in cases}
    for r in range(repeats):
        for name, (n_threads, fn) in cases.items():
            with read_out_threads(n_threads):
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

    full, full_1, naive_ms, floor = (
        med[full_n],
        med["full noise (1 thread)"],
        med[NAIVE],
        med[FLOOR],
    )
    speedup, speedup_1 = naive_ms / full, naive_ms / full_1
    vs_floor, vs_floor_1 = full / floor, full_1 / floor
    vs_floor_best = best[full_n] / best[FLOOR]
    vs_gauss = med["optical"] / full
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
        "| case | median ms/frame | vs floor (median) | vs naive (median) | best ms | "
        "vs floor (best) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    floor_best = best[FLOOR]
    for name in cases:
        lines.append(
            f"| {name} | {med[name]:.1f} | {med[name] / floor:.2f}x | "
            f"{med[name] / naive_ms:.2f}x | {best[name]:.1f} | {best[name] / floor_best:.2f}x |"
        )
    lines += [
        "",
        "Naive reference: the textbook renderer's noise, float64, single-threaded, exact "
        "Poisson (full-frame `rng.poisson` + `rng.normal` read noise, gain, bias, 12-bit ADC). "
        "Floor: one float32 `standard_normal` per pixel, single-threaded. BLAS/OpenMP pools "
        "pinned to 1 thread; the renderer's read-out on "
        f"{threads} threads (default) or 1 (`STARTRACK_RENDER_THREADS=1`).",
        "",
        f"- full noise vs the naive reference (float64, 1 thread, exact Poisson): "
        f"**{speedup:.1f}x faster** on {threads} threads, **{speedup_1:.1f}x faster** on 1 "
        f"thread (target >= 3x): {'PASS' if speedup >= 3 else 'FAIL'} "
        f"({'PASS' if speedup_1 >= 3 else 'FAIL'} on 1 thread)",
        f"- full noise vs the float32 standard_normal floor (1 thread): **{vs_floor:.2f}x** "
        f"median on {threads} threads ({vs_floor_best:.2f}x best-of-run), **{vs_floor_1:.2f}x** "
        f"on 1 thread (target <= 1.5x): {'PASS' if vs_floor <= 1.5 else 'FAIL'} (median, "
        f"{threads} threads); issue 16's target <= 1.2x: "
        f"{'PASS' if vs_floor <= 1.2 else 'FAIL'}",
        f"- optical PSF (full noise) vs the Gaussian (full noise): **{vs_gauss:.2f}x** median "
        f"({best['optical'] / best[full_n]:.2f}x best-of-run; target <= 2x): "
        f"{'PASS' if vs_gauss <= 2 else 'FAIL'}; its effective PSF (25 field nodes, 6 computed, the rest by "
        f"symmetry; 5 wavelengths; FFTs) is computed once per process and optics in "
        f"{optical_bind_s:.1f} s (not in the per-frame times)",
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
        "the frame is processed in 16 fixed row blocks (own SFC64 stream each, seeded from "
        "a child SeedSequence, so the pixels do not depend on the core count) on up to 4 "
        "threads (at most the CPU count); each block is one compiled pass (numba, GIL "
        "released) that draws a row's normals (exact ziggurat, SFC64 in registers, ~1/4 "
        "of numpy's float32 ziggurat) and turns signal into codes pixel by pixel (PRNU, "
        "shot + background variance, offsets, ADC) with no full-frame temporaries.",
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
