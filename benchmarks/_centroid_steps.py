"""The per-step CPU profile of ``find_stars`` (``benchmarks/centroid.py --profile``).

Kept apart from the benchmark's driver (file size).  Each named step of
:func:`startrack.centroid.find_stars` is wrapped in its module for the run
and timed exclusive of the steps it calls (``time.process_time``, the
caller pins every thread pool to one thread).
"""

from __future__ import annotations

import importlib
import time
from pathlib import Path

import numpy as np

from startrack.centroid import find_stars
from startrack.fileio import atomic_write_text

__all__ = [
    "BACK_END_FROM",
    "BACK_END_TARGET_MS",
    "PROFILE_STEPS",
    "back_end_ms",
    "profile_main",
    "profile_steps",
]

# (module under startrack.centroid, function, label): the named steps of find_stars,
# each timed exclusive of the steps it calls.
PROFILE_STEPS = (
    ("core", "_prepare_pixels", "dark/flat, non-finite pixels"),
    ("core", "estimate_background", "background mesh"),
    ("core", "_remove_readout_pattern", "row/column readout pattern"),
    ("detect", "_filtered_background", "detection: filtered background (noise ratio)"),
    ("detect", "_detected_pixels", "detection: filter + threshold + local maxima pass"),
    ("detect", "label_regions", "detection: labelling"),
    ("detect", "candidates", "detection: candidates (maxima, blends, order, raw peaks)"),
    ("detect", "neighbour_ratios", "detection: sharpness ratios"),
    ("core", "detect_sources", "detection: the rest (sorting, selection)"),
    ("core", "_psf_width", "PSF width (adaptive moments)"),
    ("core", "_reject_sharp", "hot pixels / cosmic rays"),
    ("core", "_cut_stamps", "stamp extraction"),
    ("methods", "measure_iwcog", "IWCoG of all stars"),
    ("core", "close_pairs", "close pairs"),
    ("deblend", "_deblend_bare", "deblending passes"),
    ("core", "deblend_neighbours", "deblending: the rest"),
    ("core", "residual_candidates", "residual stars: search"),
    ("core", "residual_detections", "residual stars: new candidates"),
    ("core", "residual_round", "residual stars: the stars of the round"),
    ("core", "undo_dropped", "residual stars: undo dropped"),
    ("core", "_add_residual_stars", "residual stars: the rest"),
    ("uncertainty", "_terms_array", "sigma: per-star terms (PRNU, residual, CRB)"),
    ("uncertainty", "_local_reference", "sigma: companion reference (nearest stars)"),
    ("uncertainty", "combine_terms", "sigma: terms combined (residual, companion, floor)"),
    ("core", "honest_sigma", "sigma: the rest"),
    ("core", "final_flags_and_snr", "flags and SNR"),
    ("core", "star_table", "astropy Table"),
)


# The per-star back end: from the candidate list to the returned table (the
# steps from this label on), and its target (CPU ms per frame, one thread).
BACK_END_FROM, BACK_END_TARGET_MS = "stamp extraction", 3.0


def back_end_ms(rows: list[tuple[str, float]]) -> float:
    """The back end's share of :func:`profile_steps` rows: the steps from
    :data:`BACK_END_FROM` to the table (the find_stars body left out)."""
    labels = [label for label, _ in rows]
    first = labels.index(BACK_END_FROM)
    return sum(ms for _, ms in rows[first:-1])  # the body row is last


def profile_steps(frames: list, repeat: int = 5) -> tuple[float, list[tuple[str, float]]]:
    """Per-step CPU ms of ``find_stars`` (threads pinned by the caller).

    Each step function is wrapped in its module for the run (exclusive CPU
    time: a step's callees that are steps themselves are subtracted).
    Returns the median total and the per-step medians, the find_stars body last
    (per frame, the best call's total less its own steps: the medians of the
    steps need not add up to the median total, so their difference is no body).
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
    body = [t - sum(s.values()) for t, s in zip(totals, steps, strict=True)]
    rows.append(("find_stars body (argument checks, meta)", float(np.median(body)) * 1e3))
    return total_ms, rows


def profile_main(args, frames: list) -> int:
    """``--profile``: the per-step table of ``frames``, printed and written next to
    the results (``args.out``'s folder)."""
    n = len(frames)
    total, rows = profile_steps(frames)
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
    back = back_end_ms(rows)
    met = "met" if back <= BACK_END_TARGET_MS else "not met"
    lines.append(
        f"\nPer-star back end (stamps to the table, the rows from {BACK_END_FROM!r} "
        f"on): **{back:.2f} ms** CPU per frame; target <= {BACK_END_TARGET_MS:g} ms "
        f"(issue 16): {met}."
    )
    front = sum(ms for _, ms in rows[: [label for label, _ in rows].index(BACK_END_FROM)])
    lines.append(
        f"Detection front end (the rows before {BACK_END_FROM!r}): **{front:.2f} ms**; "
        f"with the find_stars body: {front + rows[-1][1]:.2f} ms."
    )
    text = "\n".join(lines) + "\n"
    print(text)
    out = atomic_write_text(Path(args.out).with_name("centroid_profile.md"), text, mkdir=True)
    print(f"wrote {out}")
    return 0


# ------------------------------------------------------------------ driver side
