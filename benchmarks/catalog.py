"""Benchmark of the catalog: parse, cached load, cone search.

Cases (medians over repeats):

* ``parse``       -- first load of Hipparcos-2 (``hip2.dat`` parsed, cache written);
* ``cached load`` -- a load from the ``.npz`` cache, propagated to J2026.0;
* ``cone``        -- a 15 deg cone search on the full catalog (KD-tree built once);
* reference measured in the same run: ``np.load`` of the same cache file.

Target (issue 2): cached load <= 0.5 s.

Usage: ``python benchmarks/catalog.py [--repeats N] [--no-write]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from startrack.catalog import Catalog

RESULTS = Path(__file__).resolve().parent / "results" / "catalog.md"


def _median_s(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="repeats per case (default 7)")
    parser.add_argument("--no-write", action="store_true", help="do not write results/catalog.md")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as cache:
        os.environ["STARTRACK_CACHE_DIR"] = cache
        t0 = time.perf_counter()
        Catalog.load()
        parse_s = time.perf_counter() - t0
        (cache_file,) = Path(cache).glob("hip2-*.npz")
        cached_s = _median_s(Catalog.load, args.repeats)

        def np_load() -> None:
            with np.load(cache_file) as data:
                for k in data.files:
                    data[k]

        npload_s = _median_s(np_load, args.repeats)
        cat = Catalog.load()
        cat.cone_indices(np.array([0.0, 0.0, 1.0]), np.radians(15.0))  # builds the tree
        rng = np.random.default_rng(2026)
        axes = rng.standard_normal((args.repeats, 3))
        it = iter(axes)
        cone_s = _median_s(lambda: cat.cone_indices(next(it), np.radians(15.0)), args.repeats)

    load = os.getloadavg()[0]
    rows = [
        ("parse (first load)", parse_s, ""),
        ("cached load (J2026.0)", cached_s, f"{cached_s / npload_s:.2f}x np.load"),
        ("np.load of the cache (reference)", npload_s, "1.00x"),
        ("15 deg cone search", cone_s, ""),
    ]
    lines = [
        "# Catalog",
        "",
        f"`python benchmarks/catalog.py` ({len(cat)} stars; medians of {args.repeats};"
        f" load average {load:.1f}).",
        "",
        "| case | median ms | ratio |",
        "|---|---:|---:|",
        *(f"| {name} | {s * 1e3:.1f} | {ratio} |" for name, s, ratio in rows),
        "",
        f"Target: cached load <= 500 ms: **{'met' if cached_s <= 0.5 else 'not met'}**.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        RESULTS.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
