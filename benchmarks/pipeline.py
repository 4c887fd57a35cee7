"""Pipeline benchmark: end-to-end frames/s (render + centroid + identify) and dataset frames/s.

Runs each configuration with 1 worker (in this process) and with 2 worker
processes (a local Dask cluster), on the seed sensor (1024 x 1024) with the
default render settings and the true camera, fixed seeds.  Throughput is
frames / wall time of the frame loop, after the workers are started and warm
(catalog and identification database loaded); start-up is reported beside.
Scaling = (frames/s with 2 workers) / (2 x frames/s with 1 worker).

"1 worker" is one core: every thread pool is pinned to one thread before
anything is imported (the renderer's noise threads ``STARTRACK_RENDER_THREADS``,
OpenMP, MKL, OpenBLAS, Accelerate, numexpr, numba), here and in the Dask
workers (which inherit this environment; ``startrack.pipeline`` starts its
workers single-threaded too).  The 1-worker row reports CPU time / wall time
of the loop, which must stay near 1.0 if the pinning holds.

Targets: issue 16, >= 60 frames/s end to end with 2 workers and >= 85 %
scaling, with a budget per frame per core of about render 13 ms, centroid 11
ms, identify 1 ms, everything else 3 ms (issue 9 asked >= 25 frames/s and >=
80 %).  The per-stage table times each stage's CPU (``time.process_time``,
one thread) in this process, on the run's own frames, so it holds on a loaded
machine where the wall-clock rates do not; "everything else" is
``process_frame`` minus its centroid and identify calls (truth comparison,
result tables) plus the driver's work per frame.  The 2-worker row reports
this process's CPU per frame during the loop (the client and the scheduler
share the workers' cores: Dask's cost per frame).

Workers process simulated frames in batches (``process_simulated_frames``,
up to ``MAX_BATCH_FRAMES`` per task, shrinking to one frame at the end,
``batch_bounds``), submitted as one graph: ``--batch 1`` measures one task
per frame, the first path.

Local workers are pinned one to a core (``startrack.pipeline._pinning``);
``--contention ROUNDS`` measures why: the per-stage CPU of one worker alone
against two at once, with the workers free to move between the cores and
pinned, alternated (the table of ``bench_contention``).

Usage::

    .venv/bin/python benchmarks/pipeline.py [--quick] [--frames N]
    .venv/bin/python benchmarks/pipeline.py --run-only      # the end-to-end runs only
    .venv/bin/python benchmarks/pipeline.py --contention 6  # one worker alone vs two

Writes ``benchmarks/results/pipeline.md``.
"""

from __future__ import annotations

import os

# One thread per worker, in this process too: the 1-worker baseline must not
# borrow the second core through the renderer's noise threads or a
# multithreaded BLAS.  Forced (not defaulted): a caller's OMP_NUM_THREADS=4
# would make "1 worker" several cores.  Set before numpy or startrack import.
PINNED_THREADS = (
    "STARTRACK_RENDER_THREADS",
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "NUMBA_NUM_THREADS",
)
for _var in PINNED_THREADS:
    os.environ[_var] = "1"

import argparse  # noqa: E402
import pickle  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from startrack.camera import Camera  # noqa: E402
from startrack.pipeline.dataset import DatasetConfig, generate_dataset  # noqa: E402
from startrack.pipeline.run import RunConfig, run_pipeline  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "pipeline.md"


def _batch() -> int:
    import startrack.pipeline.run.workers as run_workers

    return run_workers.MAX_BATCH_FRAMES


def bench_stages(n_frames: int, seed: int) -> dict:
    """Median CPU ms per frame of each stage, in this process (one core), on a run's frames."""
    import statistics

    from startrack.pipeline import stage_calls
    from startrack.pipeline.run.driver import simulated_source
    from startrack.pipeline.run.frame import process_frame

    cfg = RunConfig(n_frames=n_frames, seed=seed, sim_camera=Camera.seed_default())
    source = simulated_source(cfg)
    process_frame(source.frame(0), None, index=0, name="warm")
    cpu: dict[str, list[float]] = {"render": [], "centroid": [], "identify": [], "frame": []}
    for i in range(1, n_frames + 1):
        c0 = time.process_time()
        frame = source.frame(i)
        c1 = time.process_time()
        stars = stage_calls.find_stars(frame)
        c2 = time.process_time()
        stage_calls.identify(stars, frame.camera)
        c3 = time.process_time()
        process_frame(frame, None, index=i, name=f"sim:{i}")
        c4 = time.process_time()
        for key, dt in zip(cpu, (c1 - c0, c2 - c1, c3 - c2, c4 - c3), strict=True):
            cpu[key].append(1e3 * dt)
    # "else" frame by frame (process_frame minus the same frame's centroid and
    # identify), then its median: a difference of medians swings with their noise.
    rest = [
        f - c - i for f, c, i in zip(cpu["frame"], cpu["centroid"], cpu["identify"], strict=True)
    ]
    out = {k: statistics.median(v) for k, v in cpu.items() if k != "frame"}
    out["else"] = statistics.median(rest)
    return out


def bench_run(n_frames: int, workers: int, seed: int) -> dict:
    cfg = RunConfig(n_frames=n_frames, seed=seed, sim_camera=Camera.seed_default())
    loop: dict[str, float] = {}

    def stamp(_frame) -> None:
        # CPU time of this process at the first and last frame (1 worker: the loop).
        loop.setdefault("cpu0", time.process_time())
        loop.setdefault("t0", time.perf_counter())
        loop["cpu1"], loop["t1"] = time.process_time(), time.perf_counter()

    t0 = time.perf_counter()
    if workers == 1:
        res = run_pipeline(cfg, workers=1, progress=False, on_frame=stamp)
        cluster_s = 0.0
        split = {}
        cpu_all_ms = 1e3 * (loop.get("cpu1", 0.0) - loop.get("cpu0", 0.0))
    else:
        # The cluster is opened here so that every process's CPU time can be read
        # around the run: the workers' (client.run) and this one's (client and
        # scheduler).  Each worker renders and processes frame 0 first (catalogs,
        # database), then run_pipeline warms it once more (one frame each).
        from distributed import get_task_stream

        from startrack.pipeline._cluster import dask_client
        from startrack.pipeline.run.driver import simulated_source
        from startrack.pipeline.run.workers import warm_worker

        with dask_client(workers=workers) as client:
            client.run(warm_worker, simulated_source(cfg), None, 0)
            cluster_s = time.perf_counter() - t0
            idle = _idle_cpu(client)
            (w0, t0_tasks), c0 = _summed(client.run(_worker_cpu)), time.process_time()
            with get_task_stream(client) as stream:
                res = run_pipeline(cfg, client=client, progress=False, on_frame=stamp)
            (w1, t1_tasks), c1 = _summed(client.run(_worker_cpu)), time.process_time()
            worker_cpus = sorted(map(tuple, client.run(_affinity).values()))
        cpu_all_ms = 1e3 * ((w1 - w0) + (c1 - c0)) * n_frames / (n_frames + workers)
        split = {
            # Per frame, the workers' warm-up frame (one each) counted as the others.
            "driver_ms": 1e3 * (c1 - c0) / (n_frames + workers),
            "workers_ms": 1e3 * (w1 - w0) / (n_frames + workers),
            # The task threads run the loop's frames only (client.run warms a
            # worker in its event loop).
            "task_threads_ms": 1e3 * (t1_tasks - t0_tasks) / n_frames,
            "idle": idle,
            "busy": _busy_fractions(stream.data, res.wall_s),
            "tasks": len(stream.data),
            "worker_cpus": worker_cpus,
            "result_kb": len(pickle.dumps(res.frames)) / 1e3 / len(res.frames),
        }
    total = time.perf_counter() - t0
    s = res.summary()
    span = loop["t1"] - loop["t0"]
    return {
        "cpu_per_wall": (loop["cpu1"] - loop["cpu0"]) / span if span > 0 else float("nan"),
        "cpu_ms_per_frame": 1e3 * (loop["cpu1"] - loop["cpu0"]) / max(1, s["frames"] - 1),
        # Every process's CPU per frame (1 worker: the loop's, this process).
        "cpu_all_ms_per_frame": cpu_all_ms / max(1, s["frames"] - (1 if workers == 1 else 0)),
        "fps": res.frames_per_s,
        "wall_s": res.wall_s,
        "startup_s": cluster_s + res.warmup_s,
        "total_s": total,
        "identified": s["identified"],
        "frames": s["frames"],
        "stage_ms": {k: v["median_ms"] for k, v in s["stage_ms"].items()},
        "split": split,
    }


def _worker_cpu() -> tuple[float, float]:
    """A worker's CPU time, s: its process's, and its task threads' (NaN where unknown)."""
    import threading

    tasks = 0.0
    for thread in threading.enumerate():
        if "Dask-Default-Threads" in thread.name and thread.ident is not None:
            try:
                tasks += time.clock_gettime(time.pthread_getcpuclockid(thread.ident))
            except (AttributeError, OSError):  # not Linux, or the thread just ended
                tasks = float("nan")
    return time.process_time(), tasks


def _summed(per_worker: dict) -> tuple[float, float]:
    """Each column of ``per_worker``'s tuples summed over the workers."""
    return tuple(map(sum, zip(*per_worker.values(), strict=True)))  # type: ignore[return-value]


def _idle_cpu(client, seconds: float = 2.0) -> dict:
    """CPU ms per second of the idle cluster: this process (client, scheduler), each worker."""
    w0, c0, t0 = client.run(time.process_time), time.process_time(), time.perf_counter()
    time.sleep(seconds)
    w1, c1 = client.run(time.process_time), time.process_time()
    dt = time.perf_counter() - t0
    return {
        "driver_ms_per_s": 1e3 * (c1 - c0) / dt,
        "worker_ms_per_s": 1e3 * sum(w1[k] - w0[k] for k in w1) / dt / max(1, len(w1)),
    }


def _busy_fractions(tasks: list[dict], loop_s: float) -> dict[str, float]:
    """Per worker: the fraction of the frame loop spent computing its tasks."""
    busy: dict[str, float] = {}
    for task in tasks:
        for ss in task["startstops"]:
            if ss["action"] == "compute":
                busy[task["worker"]] = busy.get(task["worker"], 0.0) + ss["stop"] - ss["start"]
    return {w: v / loop_s for w, v in sorted(busy.items())}


def _affinity() -> list[int]:
    """The CPUs this thread may run on."""
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


def _set_affinity(cpus: list[int]) -> None:
    """Every thread of this process on ``cpus`` (a worker: pinned, or left free)."""
    for tid in os.listdir("/proc/self/task"):
        os.sched_setaffinity(int(tid), set(cpus))


def bench_contention(rounds: int, n_frames: int) -> list[str]:
    """Per-stage CPU of one worker alone against two at once, pinned and not.

    On a 2-worker cluster, round after round (the order rotating): one worker
    runs the stage loop of ``bench_stages`` while the other idles ("alone"),
    then both at once, once with every thread of each worker free to run on
    either core ("both, free": the OS's choice) and once with worker k on
    core k ("both, pinned").  The growth from "alone" to "both" is what the
    second core costs the frames' own work; "pinned" against "free" is what
    the OS's moving the workers between the cores costs.
    """
    import statistics

    from startrack.pipeline._cluster import dask_client

    cpus = _affinity()
    modes = ["alone", "both, free", "both, pinned"]
    rows: dict[str, list[dict]] = {m: [] for m in modes}
    with dask_client(workers=2) as client:
        workers = sorted(client.scheduler_info()["workers"])
        for r in range(rounds):
            for mode in modes[r % 3 :] + modes[: r % 3]:
                for k, w in enumerate(workers):
                    pin = [cpus[k % len(cpus)]] if mode == "both, pinned" else cpus
                    client.run(_set_affinity, pin, workers=[w])
                use = [workers[r % 2]] if mode == "alone" else workers
                futures = [
                    client.submit(bench_stages, n_frames, 100 + r, workers=[w], pure=False)
                    for w in use
                ]
                rows[mode] += [f.result() for f in futures]
    stages = ("render", "centroid", "identify", "else")
    med = {m: {k: statistics.median(x[k] for x in rows[m]) for k in stages} for m in modes}
    lines = [
        f"### Contention: CPU ms per frame and stage, one worker alone or two at once "
        f"({rounds} rounds of {n_frames} frames, medians over workers and rounds)",
        "",
        "| stage | " + " | ".join(modes) + " | both, free - alone | both, pinned - alone |",
        "|---|" + "---|" * (len(modes) + 2),
    ]
    for k in (*stages, "total"):
        v = (
            {m: sum(med[m].values()) for m in modes}
            if k == "total"
            else {m: med[m][k] for m in modes}
        )
        lines.append(
            f"| {k} | "
            + " | ".join(f"{v[m]:.2f}" for m in modes)
            + f" | {v['both, free'] - v['alone']:+.2f} | {v['both, pinned'] - v['alone']:+.2f} |"
        )
    return lines


def bench_dataset(n_frames: int, workers: int, seed: int, fmt: str) -> dict:
    out = Path(tempfile.mkdtemp(prefix="startrack-bench-ds-"))
    stamps: list[float] = []
    try:
        cfg = DatasetConfig(n_frames=n_frames, seed=seed, format=fmt)
        t0 = time.perf_counter()
        res = generate_dataset(
            cfg,
            out,
            workers=workers,
            progress=False,
            on_frame=lambda rec: stamps.append(time.perf_counter()),
        )
        total = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in out.iterdir() if p.is_file())
    finally:
        shutil.rmtree(out, ignore_errors=True)
    # Steady state: frames after the first over the time they took (no start-up).
    steady = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 2 else float("nan")
    return {"fps": steady, "fps_total": res.n_rendered / total, "total_s": total, "mb": size / 1e6}


def bench_two_processes(n_frames: int) -> float:
    """Reference: two independent single-process runs at once (no Dask), frames/s summed.

    This is what the machine gives two processes right now; on a shared or
    throttled machine it is far below twice the 1-process rate.
    """
    import json
    import subprocess
    import sys

    cmd = [sys.executable, __file__, "--solo", "--frames", str(n_frames)]
    procs = [
        subprocess.Popen([*cmd, "--seed", str(s)], stdout=subprocess.PIPE, text=True)
        for s in (300, 301)
    ]
    return sum(json.loads(p.communicate()[0].strip().splitlines()[-1])["fps"] for p in procs)


def _scaling_lines(runs: dict) -> list[str]:
    """Where the 2-worker run's CPU goes, per frame, against the 1-worker loop's."""
    r1, r2 = runs[1], runs[2]
    sp = r2["split"]
    n_w = max(1, len(sp["busy"]))
    standing_ms = sp["idle"]["worker_ms_per_s"] * n_w * r2["wall_s"] / r2["frames"]
    in_task = sp["workers_ms"] - standing_ms
    base = r1["cpu_ms_per_frame"]
    total = sp["workers_ms"] + sp["driver_ms"]
    busy = ", ".join(f"{v:.2f}" for v in sp["busy"].values())
    rows = [
        ("1-worker loop (in this process)", base),
        ("2 workers: the frames' own work (in the worker tasks)", in_task),
        (
            "  of which more than the 1-worker loop (both cores busy: caches "
            "refilled after the other tenants' processes; messages; results pickled)",
            in_task - base,
        ),
        ("2 workers: the workers' standing cost (event loops, heartbeats)", standing_ms),
        ("2 workers: this process (client and scheduler; results unpickled)", sp["driver_ms"]),
        ("2 workers: all processes", total),
    ]
    return [
        "### Where the scaling goes (CPU ms per frame, every process)",
        "",
        "| item | CPU ms per frame | share of the 2-worker total |",
        "|---|---|---|",
        *(f"| {name} | {v:.2f} | {100 * v / total:.0f} % |" for name, v in rows),
        "",
        f"Idle cluster: this process {sp['idle']['driver_ms_per_s']:.1f} ms of CPU per second, "
        f"each worker {sp['idle']['worker_ms_per_s']:.1f}. Worker busy fraction over the "
        f"frame loop (computing / loop wall): {busy} (1.00 = no idling at the start or the "
        f"end). Worker tasks in the loop: {sp['tasks']} ({r2['frames']} frames; each costs "
        "~5 ms of CPU: ~2.5 in the client and the scheduler, ~2 in its worker's event loop). "
        f"The worker task threads (the frames' stages, each batch's results pickled): "
        f"{sp['task_threads_ms']:.2f} ms of CPU per frame ({sp['task_threads_ms'] - base:+.2f} "
        "over the 1-worker loop); the rest of the frames' own work is the workers' event "
        "loops (task messages, result transfers, the warm-up frame). "
        f"Results travel back at {sp['result_kb']:.0f} kB per frame (pickled, one bytes object "
        "per task). "
        f"Workers' CPUs: {', '.join(str(list(c)) for c in sp['worker_cpus'])} (one each: "
        "pinned). "
        f"CPU-bound ceiling of the scaling: {100 * base / total:.0f} % "
        "(1-worker CPU per frame over the 2-worker run's, every process).",
    ]


def _alternating_pairs(pairs: int, n_frames: int) -> list[str]:
    """``pairs`` runs of 1 then 2 workers, alternated: each pair's scaling and the medians."""
    import statistics

    one, two, lines = [], [], []
    for k in range(pairs):
        r1, r2 = bench_run(n_frames, 1, seed=100), bench_run(n_frames, 2, seed=100)
        one.append(r1)
        two.append(r2)
        lines.append(
            f"pair {k + 1}: 1 worker {r1['fps']:.1f} frames/s ({r1['cpu_all_ms_per_frame']:.1f} "
            f"ms CPU a frame), 2 workers {r2['fps']:.1f} ({r2['cpu_all_ms_per_frame']:.1f}, "
            f"client and scheduler {r2['split']['driver_ms']:.2f}): scaling "
            f"{100 * r2['fps'] / (2 * r1['fps']):.0f} %"
        )
    f1 = statistics.median(r["fps"] for r in one)
    f2 = statistics.median(r["fps"] for r in two)
    scal = statistics.median(b["fps"] / (2 * a["fps"]) for a, b in zip(one, two, strict=True))
    lines.append(
        f"median of {pairs} pairs: 1 worker {f1:.1f} frames/s, 2 workers {f2:.1f} frames/s "
        f"(target >= 60); scaling: median of the pairs {100 * scal:.0f} %, of the medians "
        f"{100 * f2 / (2 * f1):.0f} % (target >= 85 %)"
    )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (24 frames)")
    parser.add_argument("--frames", type=int, default=None, help="frames per configuration")
    parser.add_argument("--solo", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument(
        "--run-only",
        action="store_true",
        help="only the end-to-end runs (1 and 2 workers) and where the scaling goes; "
        "printed, no results file (A/B runs)",
    )
    parser.add_argument(
        "--contention",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="only the contention study (per-stage CPU, one worker alone or two at once, "
        "pinned and not), ROUNDS rounds of --frames (default 40) frames; printed",
    )
    parser.add_argument(
        "--pairs",
        type=int,
        default=1,
        metavar="N",
        help="with --run-only: N alternating (1 worker, 2 workers) pairs and the median "
        "scaling (the host's speed drifts between runs: one pair's ratio is noisy)",
    )
    parser.add_argument("--seed", type=int, default=300, help=argparse.SUPPRESS)
    parser.add_argument(
        "--batch", type=int, default=None, help="most frames per worker task (default: 32)"
    )
    args = parser.parse_args()
    if args.batch is not None:
        import startrack.pipeline.run.workers as run_workers

        run_workers.MAX_BATCH_FRAMES = max(1, args.batch)
    if args.solo:
        import json

        print(json.dumps(bench_run(args.frames or 40, 1, seed=args.seed)))
        return
    if args.contention:
        print("\n".join(bench_contention(args.contention, args.frames or 40)))
        return
    n = args.frames or (24 if args.quick else 120)
    n_ds = max(8, n // 4)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"pipeline benchmark: {n} frames per run, {n_ds} per dataset, "
        f"{os.cpu_count()} cores, load average {load:.1f}; "
        f"threads pinned to 1: {', '.join(PINNED_THREADS)}"
    )

    if args.run_only and args.pairs > 1:
        print("\n".join(_alternating_pairs(args.pairs, n)))
        return
    if args.run_only:
        runs = {w: bench_run(n, w, seed=100) for w in (1, 2)}
        for w, r in runs.items():
            print(
                f"{w} worker(s): {r['fps']:.1f} frames/s, CPU per frame (every process) "
                f"{r['cpu_all_ms_per_frame']:.1f} ms, start-up {r['startup_s']:.2f} s"
            )
        print(f"scaling {100 * runs[2]['fps'] / (2 * runs[1]['fps']):.0f} % (target >= 85 %)")
        print("\n".join(_scaling_lines(runs)))
        return
    stages = bench_stages(max(12, n // 4), seed=100)
    runs = {w: bench_run(n, w, seed=100) for w in (1, 2)}
    two_solo = bench_two_processes(max(16, n // 2))
    datasets = {w: bench_dataset(n_ds, w, seed=200, fmt="fits") for w in (1, 2)}
    formats = {f: bench_dataset(n_ds, 1, seed=200, fmt=f) for f in ("png", "tiff", "exr")}
    scale_run = runs[2]["fps"] / (2 * runs[1]["fps"])
    cpu_eff = runs[1]["cpu_all_ms_per_frame"] / runs[2]["cpu_all_ms_per_frame"]
    scale_ds = datasets[2]["fps"] / (2 * datasets[1]["fps"])

    lines = [
        "# Pipeline benchmark",
        "",
        f"`benchmarks/pipeline.py{' --quick' if args.quick else ''}`: seed sensor 1024 x 1024, "
        f"default render settings, true camera; {n} frames per end-to-end run, {n_ds} per dataset "
        f"(FITS). Machine: {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"load average {load:.1f} at the start (other jobs share the cores: compare the "
        "ratios, not the absolute rates).",
        "",
        "Every thread pool is pinned to one thread, so 1 worker is one core: "
        f"{', '.join(f'`{v}=1`' for v in PINNED_THREADS)} (in this process and, inherited, in "
        "the Dask workers). CPU/wall of the 1-worker loop checks it (1.0 = one core busy).",
        "",
        "## End to end (render + centroid + identify)",
        "",
        "| workers | frames/s | ratio to 1 worker | loop s | start-up s | identified | render ms | centroid ms | identify ms | CPU/wall (this process) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for w, r in runs.items():
        st = r["stage_ms"]
        cpu = (
            f"{r['cpu_per_wall']:.2f}"
            if w == 1
            else f"- (workers are other processes; this process {r['cpu_ms_per_frame']:.1f} "
            "ms CPU per frame)"
        )
        lines.append(
            f"| {w} | {r['fps']:.1f} | {r['fps'] / runs[1]['fps']:.2f} | {r['wall_s']:.2f} | "
            f"{r['startup_s']:.2f} | {r['identified']}/{r['frames']} | {st['source']:.1f} | "
            f"{st['centroid']:.1f} | {st['identify']:.1f} | {cpu} |"
        )
    budget = {"render": 13.0, "centroid": 11.0, "identify": 1.0, "else": 3.0}
    total = sum(stages.values())
    lines += [
        "",
        f"### CPU per frame and stage (one core, this process, median of "
        f"{max(12, n // 4)} frames)",
        "",
        "| stage | CPU ms | budget ms (issue 16) | ratio |",
        "|---|---|---|---|",
        *(
            f"| {k} | {stages[k]:.1f} | {budget[k]:.0f} | {stages[k] / budget[k]:.2f} |"
            for k in budget
        ),
        f"| total | {total:.1f} | {sum(budget.values()):.0f} | {total / sum(budget.values()):.2f} |",
        "",
        f"One core at this CPU cost: {1e3 / total:.1f} frames/s; two cores at 100 % scaling: "
        f"{2e3 / total:.1f} frames/s (target >= 60).",
    ]
    lines += [
        "",
        f"Reference: two independent 1-process runs at the same time (no Dask) give "
        f"{two_solo:.1f} frames/s together, i.e. {100 * two_solo / (2 * runs[1]['fps']):.0f} % "
        "of twice the 1-process rate: the ceiling this machine allows right now. The "
        f"2-worker run reaches {100 * runs[2]['fps'] / two_solo:.0f} % of that ceiling.",
        "",
        f"CPU per frame, every process counted: 1 worker {runs[1]['cpu_all_ms_per_frame']:.1f} "
        f"ms, 2 workers {runs[2]['cpu_all_ms_per_frame']:.1f} ms (workers, client and "
        f"scheduler): CPU efficiency {100 * cpu_eff:.0f} %, the scaling Dask's own CPU cost "
        "allows on cores nothing else uses (a CPU-time ratio: it holds on a loaded machine, "
        "where the wall-clock scaling does not).",
        "",
        *_scaling_lines(runs),
        "",
        f"Scaling 1 -> 2 workers against the pinned 1-core baseline: {100 * scale_run:.0f} % "
        f"(target >= 85 %: {'PASS' if scale_run >= 0.85 else 'FAIL'}); "
        f"2-worker throughput {runs[2]['fps']:.1f} frames/s (target >= 60: "
        f"{'PASS' if runs[2]['fps'] >= 60 else 'FAIL'}). "
        "Stage times are medians per frame measured inside the workers (wall clock). "
        f"Worker tasks: batches of up to {_batch()} frames (`--batch`).",
        "",
        "## Dataset generation (render + write + JSON sidecar + hashes)",
        "",
        "| format | workers | frames/s (steady) | ratio to 1 worker | frames/s incl. start-up | MB written |",
        "|---|---|---|---|---|---|",
    ]
    for w, d in datasets.items():
        lines.append(
            f"| fits | {w} | {d['fps']:.1f} | {d['fps'] / datasets[1]['fps']:.2f} | "
            f"{d['fps_total']:.1f} | {d['mb']:.1f} |"
        )
    for f, d in formats.items():
        lines.append(f"| {f} | 1 | {d['fps']:.1f} | - | {d['fps_total']:.1f} | {d['mb']:.1f} |")
    lines += [
        "",
        f"FITS scaling 1 -> 2 workers (steady state, after start-up): {100 * scale_ds:.0f} %.",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    from startrack.fileio import atomic_write_text

    atomic_write_text(RESULTS, text)
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
