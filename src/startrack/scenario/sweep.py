"""Sweeps: a scenario run once per value of one or more keys, availability and NEA plotted.

``--vary TABLE.KEY=V1,V2,...`` (or ``TABLE.KEY=LO:HI:N``, ``N`` values from
``LO`` to ``HI``; the ``--vary NAME=LO:HI`` syntax of ``startrack dataset``
extended with lists) names any scalar key of the scenario file.  Several
``--vary`` make a grid.  Every scenario of the sweep is checked before any
work starts; their chunks all go to one cluster at once (:func:`run_scenarios`).
Each value gets its own full report in ``out/<key>=<value>/``; ``sweep.json``,
``sweep.md`` and ``sweep.png`` (availability and cross-boresight and roll NEA
against the first swept key, one line per combination of the others) sum them up.
"""

from __future__ import annotations

import itertools
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from startrack.errors import ConfigError

__all__ = ["SWEEP_KEYS", "parse_vary", "plot_sweep", "run_sweep"]

#: Summary values tabulated per sweep point (``sweep.json`` rows).
SWEEP_KEYS = ("availability", "tracking_frames", "lost_in_space_frames", "stars_per_frame_median")


def _value(text: str) -> Any:
    t = text.strip()
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    try:
        return int(t) if re.fullmatch(r"[+-]?\d+", t) else float(t)
    except ValueError:
        return t.strip("\"'")


def parse_vary(items: list[str]) -> list[tuple[str, list[Any]]]:
    """``["attitude.rate_deg_per_s=0,0.5,1"]`` -> ``[("attitude.rate_deg_per_s", [0, 0.5, 1])]``.

    Raises
    ------
    ConfigError
        A malformed item (the message shows the accepted forms).
    """
    out: list[tuple[str, list[Any]]] = []
    forms = "TABLE.KEY=V1,V2,... or TABLE.KEY=LO:HI:N"
    for item in items:
        key, sep, rest = item.partition("=")
        key = key.strip()
        if not sep or not key or not rest.strip():
            raise ConfigError(f"--vary expects {forms}, got {item!r}")
        if ":" in rest and "," not in rest:
            parts = rest.split(":")
            if len(parts) != 3:
                raise ConfigError(f"--vary {key}: a range is LO:HI:N, got {rest!r}")
            try:
                lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
            except ValueError:
                raise ConfigError(
                    f"--vary {key}: a range is LO:HI:N (N an integer), got {rest!r}"
                ) from None
            if n < 1 or not (math.isfinite(lo) and math.isfinite(hi)):
                raise ConfigError(f"--vary {key}: need finite LO, HI and N >= 1, got {rest!r}")
            values: list[Any] = [float(v) for v in np.linspace(lo, hi, n)]
        else:
            values = [_value(v) for v in rest.split(",") if v.strip()]
        if not values:
            raise ConfigError(f"--vary {key}: no values in {item!r}")
        if any(k == key for k, _ in out):
            raise ConfigError(f"--vary names {key} twice")
        out.append((key, values))
    if not out:
        raise ConfigError(f"a sweep needs at least one --vary {forms}")
    return out


def _label(assignment: dict[str, Any]) -> str:
    return ",".join(f"{k}={v}" for k, v in assignment.items())


def run_sweep(
    scenario: Any,
    vary: list[tuple[str, list[Any]]],
    out_dir: str | os.PathLike[str],
    *,
    level: str | None = None,
    workers: int = 1,
    scheduler: str | None = None,
    n_frames: int | None = None,
    progress: bool | None = None,
) -> dict[str, Any]:
    """Run a scenario for every combination of the swept values and write the sweep report.

    Returns
    -------
    dict
        ``sweep.json``'s content: ``keys``, ``points`` (one per combination:
        ``values``, ``availability``, ``cross_boresight_arcsec``, ``roll_arcsec``...,
        ``report``) and ``files``.
    """
    from startrack.fileio import atomic_write_json, atomic_write_text, check_writable_dir
    from startrack.scenario.report import write_report
    from startrack.scenario.runner import run_scenarios

    out = check_writable_dir(out_dir)
    keys = [k for k, _ in vary]
    combos = [dict(zip(keys, c, strict=True)) for c in itertools.product(*(v for _, v in vary))]
    scenarios = []
    for combo in combos:
        s = scenario
        for key, value in combo.items():
            try:
                s = s.with_value(key, value)
            except ConfigError as exc:
                raise ConfigError(f"--vary {key}={value}: {exc}") from None
        scenarios.append(s)
    points: list[dict[str, Any] | None] = [None] * len(combos)

    def finished(k: int, result: Any) -> None:
        sub = out / re.sub(r"[^A-Za-z0-9_.=,+-]", "_", _label(combos[k]))
        report = write_report(result, sub)
        s = report.data
        points[k] = {
            "values": combos[k],
            **{key: s[key] for key in SWEEP_KEYS},
            "unavailable": s["unavailable"],
            "cross_boresight_arcsec": s["cross_boresight_arcsec"],
            "roll_arcsec": s["roll_arcsec"],
            "report": str(sub.relative_to(out) / "report.json"),
        }

    run_scenarios(
        scenarios,
        level=level,
        workers=workers,
        scheduler=scheduler,
        n_frames=n_frames,
        progress=progress,
        on_result=finished,
    )
    data = {"format": "startrack-scenario-sweep", "version": 1, "keys": keys, "points": points}
    files = ["sweep.json", "sweep.md"]
    if plot_sweep(data, out / "sweep.png") is not None:
        files.append("sweep.png")
    data["files"] = files
    atomic_write_json(out / "sweep.json", data)
    atomic_write_text(out / "sweep.md", _markdown(data))
    return data


def _markdown(data: dict[str, Any]) -> str:
    keys = data["keys"]
    lines = [
        f"# Scenario sweep over {', '.join(keys)}",
        "",
        "| " + " | ".join(keys) + " | availability | cross NEA [arcsec] | roll NEA [arcsec] "
        "| cross total 3-sigma | report |",
        "|" + "---|" * (len(keys) + 5),
    ]
    for p in data["points"]:
        cb, roll = p["cross_boresight_arcsec"], p["roll_arcsec"]
        cells = [str(p["values"][k]) for k in keys]
        cells += [
            f"{p['availability']:.4f}",
            _num(cb["noise"]),
            _num(roll["noise"]),
            _num(cb["total_3sigma"]),
            f"[{p['report']}]({p['report']})",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    if "sweep.png" in data.get("files", []):
        lines += ["", "![availability and NEA](sweep.png)"]
    return "\n".join(lines) + "\n"


def _num(value: Any) -> str:
    return "n/a" if value is None or not math.isfinite(float(value)) else f"{float(value):.3g}"


def plot_sweep(data: dict[str, Any], path: Path) -> Path | None:
    """Availability and NEA against the first swept key (numeric keys only)."""
    from startrack.figures import new_figure, save_figure

    key = data["keys"][0]
    points = [p for p in data["points"] if p is not None]
    try:
        x_all = [float(p["values"][key]) for p in points]
    except (TypeError, ValueError):
        return None
    others = data["keys"][1:]
    groups: dict[str, list[int]] = {}
    for i, p in enumerate(points):
        groups.setdefault(_label({k: p["values"][k] for k in others}), []).append(i)
    fig = new_figure((8, 6.5))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for label, rows in groups.items():
        rows = sorted(rows, key=lambda i: x_all[i])
        x = [x_all[i] for i in rows]
        suffix = f" ({label})" if label else ""
        ax1.plot(x, [points[i]["availability"] for i in rows], "o-", label=f"availability{suffix}")
        for name, marker in (("cross_boresight_arcsec", "o-"), ("roll_arcsec", "s--")):
            y = [points[i][name]["noise"] for i in rows]
            y = [np.nan if v is None else v for v in y]
            ax2.plot(x, y, marker, label=f"{name.replace('_arcsec', '')} NEA{suffix}")
    ax1.set_ylabel("availability")
    ax1.set_ylim(-0.02, 1.02)
    ax1.legend(fontsize=8)
    ax2.set_ylabel("noise-equivalent angle [arcsec]")
    ax2.set_yscale("log")
    ax2.set_xlabel(key)
    ax2.legend(fontsize=8)
    fig.suptitle(f"scenario sweep over {key}")
    return save_figure(fig, path, tight=True)
