"""Markdown tables of ``benchmarks/identify.py``'s results (kept apart: file size)."""

from __future__ import annotations

import json
import math

__all__ = ["case_table", "render_markdown"]


def _pct(c: dict, n: int, what: str) -> str:
    return f"{100.0 * c[what] / n:.2f}%"


def render_markdown(runs: dict, comp: dict) -> str:
    lines = []
    one = runs["1"]
    lines.append(
        f"Seed sensor (1024^2, 15 um, f 43.3 mm, 20.1 deg), stars to Hp 5.5, "
        f"{next(iter(one['cases'].values()))['n']} random attitudes per case (fixed seeds). "
        "Wall-clock medians per call, Python overhead included (CPU time of the process "
        "beside it: the machine is shared); ratios = startrack / tetra3rs wall medians in the "
        "same run."
    )
    lines.append("")
    lines.append(
        f"Numba: compile of every identification kernel in a fresh cache **{comp['compile_s']:.1f} s** "
        f"(once after install; `startrack.identify.warmup()`), load from the disk cache "
        f"{comp['load_s']:.2f} s. First calls below are timed apart from the steady state."
    )
    pdb = one.get("pair_db")
    if pdb:
        lines += [
            "",
            f"Pair database of the seed sensor (default magnitude limit Hp "
            f"{pdb['mag_limit']:.2f}: {pdb['n_stars']} stars, {pdb['n_pairs']} pairs): built in "
            f"{pdb['build_s']:.2f} s in a fresh cache, loaded from it in {pdb['load_s']:.3f} s "
            "(median of 5).",
        ]
    for th in ("1", "all"):
        run = runs.get(th)
        if run is None:
            continue
        label = "one thread each (pinned to one core)" if th == "1" else "all threads each"
        lines += ["", f"### Point level, {label} (load {run['load']:.1f})", ""]
        lines += case_table(run)
        r = run["rendered"]
        lines += ["", f"Lost-in-space on the 40 brightest centroids of {r['n_frames']} rendered "
                  "seed frames (known camera; tetra3rs with its FOV estimate from the same "
                  f"camera model; tuned: {json.dumps(r['tuned'])}):", ""]  # fmt: skip
        lines.append("| solver | correct frames | median ms | ours / this |")
        lines.append("|---|---|---|---|")
        for s, ms in r["median_ms"].items():
            ratio = r["median_ms"]["ours"] / ms
            lines.append(
                f"| {_SOLVER[s]} | {r['correct'][s]}/{r['n_frames']} | {ms:.3f} | "
                f"{'-' if s == 'ours' else f'{ratio:.2f}x'} |"
            )
        u = run["unidentifiable"]
        lines += [
            "",
            f"Unidentifiable frame (2,000 random centroids without sigmas, so 0.5 px "
            f"assumed; the brightest 40 searched): median {u['median_ms']:.1f} ms wall "
            f"({u['cpu_median_ms']:.1f} ms CPU), max {u['max_ms']:.1f} ms, to {u['status']}.",
        ]
    sky = runs["1"].get("realsky")
    if sky:
        lines += ["", "### Real frames, blind (`solve --fov-range-deg 5 30`), one core", ""]
        lines.append(
            f"Pattern database {sky['db']}; built once in {sky['db_build_s']:.1f} s "
            f"(0 = loaded), loaded from the cache in {sky['db_load_s']:.2f} s."
        )
        lines.append("")
        lines.append(
            "| frame | status | centroids | matched | FOV blind deg | FOV known-FOV solve | "
            "rel. diff | identify ms | find_stars ms |"
        )
        lines.append("|---|---|---|---|---|---|---|---|---|")
        for row in sky["rows"]:
            rel = row["fov_blind_deg"] / row["fov_known_deg"] - 1.0
            lines.append(
                f"| {row['frame']} | {row['status']} | {row['n_centroids']} | {row['n_matches']} | "
                f"{row['fov_blind_deg']:.4f} | {row['fov_known_deg']:.4f} | {rel:+.1e} | "
                f"{row['blind_ms']:.1f} | {row['centroid_ms']:.0f} |"
            )
        lines += ["", "`--fov-deg` off by a fraction on the first ESA frame (true 11.43 deg):", ""]
        lines.append("| --fov-deg off | status | fitted FOV deg | identify ms (median) |")
        lines.append("|---|---|---|---|")
        for o in sky["fov_off"]:
            lines.append(
                f"| +{100 * o['rel']:.0f} % | {o['status']} | {o['fov_deg']:.4f} | {o['ms']:.1f} |"
            )
        cli = "; ".join(
            f"{c['frame']} {c['wall_s']:.2f} s wall ({c['identify_ms']:.0f} ms in identify, "
            "numba kernels loaded from the disk cache included)"
            for c in sky["cli"]
        )
        lines += [
            "",
            f"Command line, one fresh process per frame (`startrack solve FRAME --fov-range-deg "
            f"5 30 --json`): {cli}. Importing startrack's CLI, centroid and identify alone "
            f"takes {sky['import_s']:.2f} s in this run.",
        ]
    return "\n".join(lines)


def case_table(run: dict) -> list[str]:
    """The point-level cases of one run: correct / wrong rates, times, ratios to tetra3rs."""
    lines = []
    lines.append(
        "| case | solver | correct | wrong | median ms | CPU median ms | p99 ms | "
        "first call ms | ours / this |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for name, c in run["cases"].items():
        n = c["n"]
        for s in c["counts"]:
            cnt = c["counts"][s]
            wrong = _pct(cnt, n, "wrong")
            if s == "ours" and cnt["attitude_only"]:
                beyond = cnt.get("attitude_beyond_crb")
                crb = "" if beyond is None else f", {beyond} beyond its CRB"
                wrong += f" ({cnt['attitude_only']} attitude only{crb})"
            ratio = c["median_ms"]["ours"] / c["median_ms"][s]
            lines.append(
                f"| {name} | {_SOLVER[s]} | {_pct(cnt, n, 'correct')} | {wrong} | "
                f"{c['median_ms'][s]:.3f} | {c.get('cpu_median_ms', {}).get(s, math.nan):.3f} | "
                f"{c['p99_ms'][s]:.2f} | "
                f"{c['first_ms'].get(s, math.nan):.1f} | "
                f"{'-' if s == 'ours' else f'{ratio:.2f}x'} |"
            )
    if any(
        c["counts"]["ours"].get("attitude_beyond_crb") is not None for c in run["cases"].values()
    ):
        lines += [
            "",
            'Wrong = a wrong HIP or a boresight error > 1 arcmin. "Attitude only": every HIP '
            'right, the boresight > 1 arcmin; "beyond its CRB": of those, the ones whose error '
            "is beyond the 99.9 % quantile of the Cramer-Rao covariance of the matched stars "
            "(`startrack.identify.simulate.boresight_chi2`; the rest is centroid noise: 1 px is "
            "71 arcsec on the seed sensor).",
        ]
    for name, c in run["cases"].items():
        if name.startswith("tracking"):
            cpu = c.get("cpu_median_ms", {}).get("ours", math.nan)
            lines += [
                "",
                f"Issue 16 target, tracking <= {_TRACKING_TARGET_MS} ms (CPU median, each "
                f"field simulated before its call): {cpu:.3f} ms, "
                f"{'met' if cpu <= _TRACKING_TARGET_MS else '**not met**'}.",
            ]
    tuned = {k: v["tuned"] for k, v in run["cases"].items() if v["tuned"]}
    if tuned:
        lines.append("")
        lines.append(
            "tetra3rs tuned (grid over database `pattern_max_error` 0.001/0.003 and "
            "`match_radius` 0.003/0.006/0.01 x `pattern_checking_stars` 12/24, chosen on "
            "separate attitudes): " + "; ".join(f"{k}: {json.dumps(v)}" for k, v in tuned.items())
        )
    return lines


_TRACKING_TARGET_MS = 0.2
_SOLVER = {"ours": "startrack", "t3_default": "tetra3rs default", "t3_tuned": "tetra3rs tuned"}
