"""Merge the per-stage results (``benchmarks/results/*.md``) into ``benchmarks/README.md``.

Each benchmark script writes its own ``results/<stage>.md``; ``make bench``
runs them all and then this script, so the README always holds the latest
figures of every stage, in pipeline order.
"""

from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
ORDER = (
    "summary",
    "catalog",
    "environment",
    "render",
    "centroid",
    "identify",
    "calibrate_onorbit",
    "calibrate_ground",
    "calibrate_sky",
    "twin",
    "hardware",
    "pipeline",
)
INTRO = """# startrack benchmarks

Runnable scripts with fixed seeds, one per stage (`python benchmarks/<stage>.py`,
most take `--quick`); `make bench` runs them all and rebuilds this file from
`results/*.md` (`python benchmarks/_collect.py`). The machine is a shared
2-core x86_64 VM: times are medians, and each target is judged by a ratio to a
baseline timed in the same run where the issue defines one. Each section
records the load average during its run.
"""


def main() -> None:
    parts = [INTRO]
    results = HERE / "results"
    names = [n for n in ORDER if (results / f"{n}.md").is_file()]
    names += sorted(p.stem for p in results.glob("*.md") if p.stem not in ORDER)
    for name in names:
        text = (results / f"{name}.md").read_text(encoding="utf-8").strip()
        # Demote the stage's title so the README has one top-level heading.
        lines = [("#" + line if line.startswith("#") else line) for line in text.splitlines()]
        parts.append("\n".join(lines))
    (HERE / "README.md").write_text("\n\n".join(parts) + "\n", encoding="utf-8")
    print(f"wrote {HERE / 'README.md'} ({len(names)} sections)")


if __name__ == "__main__":
    main()
