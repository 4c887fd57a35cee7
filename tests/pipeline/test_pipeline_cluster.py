"""How tasks and results travel (startrack.pipeline._cluster) and a 2-worker run's outputs."""

from __future__ import annotations

import gc
import math

import numpy as np
import pytest

from startrack.camera import Camera
from startrack.pipeline._cluster import (
    _apply,
    dask_client,
    frozen_heap,
    map_tasks,
    warmed_workers,
)
from startrack.pipeline.run import RunConfig, run_pipeline


def _record(i: int, *, scale: float = 1.0) -> dict:
    return {"i": i, "xy": np.arange(3.0) * scale, "flags": np.array([i], np.uint8)}


def _fails(i: int) -> None:
    raise ValueError(f"task {i} failed")


def test_a_task_result_travels_as_one_bytes_object():
    from distributed.protocol.pickle import loads

    blob = _apply(_record, (4,), {"scale": 2.0})
    assert isinstance(blob, bytes)  # one frame for Dask, not one per array
    out = loads(blob)
    assert out["i"] == 4 and out["xy"].tolist() == [0.0, 2.0, 4.0]
    assert out["flags"].dtype == np.uint8


def test_frozen_heap_restores_the_collector():
    # Something earlier in this process may have frozen objects already.
    before = gc.get_freeze_count()
    with frozen_heap():
        assert gc.get_freeze_count() > 0
    assert gc.get_freeze_count() == before
    if before:
        # That freeze was a caller's own and was left as it was; the check
        # below would thaw it (gc.unfreeze takes back every freeze).
        return
    # A caller's own freeze is left as it was.
    gc.freeze()
    try:
        frozen = gc.get_freeze_count()
        with frozen_heap():
            pass
        assert gc.get_freeze_count() == frozen
    finally:
        gc.unfreeze()


def test_map_tasks_in_this_process_and_on_threads():
    pytest.importorskip("distributed")
    from distributed import Client, LocalCluster

    calls = [((i,), {"scale": 0.5}) for i in range(5)]
    here: list[dict] = []
    map_tasks(None, _record, calls, here.append)
    with (
        LocalCluster(
            n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0"
        ) as cluster,
        Client(cluster) as client,
    ):
        graph: list[dict] = []
        map_tasks(client, _record, calls, graph.append)
        streamed: list[dict] = []
        map_tasks(client, _record, iter(calls), streamed.append)  # submitted one by one
        with pytest.raises(ValueError, match="task 1 failed"):
            map_tasks(client, _fails, [((1,), {})], lambda r: None)
    assert gc.get_freeze_count() == 0
    for got in (graph, streamed):
        got.sort(key=lambda r: r["i"])
        assert [r["i"] for r in got] == [r["i"] for r in here]
        for a, b in zip(got, here, strict=True):
            assert np.array_equal(a["xy"], b["xy"]) and a["flags"].dtype == b["flags"].dtype


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return sorted(a) == sorted(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if hasattr(a, "as_quat"):
        return np.array_equal(a.as_quat(), b.as_quat())
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b


@pytest.mark.xdist_group("dask")
def test_two_workers_give_the_one_worker_results_field_by_field():
    pytest.importorskip("distributed")
    cfg = RunConfig(n_frames=6, seed=11, sim_camera=Camera.seed_default(), keep_frame=2)
    serial = run_pipeline(cfg, workers=1, progress=False)
    with dask_client(workers=2) as client:
        parallel = run_pipeline(cfg, client=client, progress=False)
        # The workers' heaps, frozen for the loop, are collected as usual again.
        assert set(client.run(gc.get_freeze_count).values()) == {0}
    assert gc.get_freeze_count() == 0
    assert parallel.workers == 2 and len(parallel.frames) == 6
    for a, b in zip(serial.frames, parallel.frames, strict=True):
        fields = {k for k in vars(a) if not k.startswith("_")} - {"timings_ms"}
        assert fields == {k for k in vars(b) if not k.startswith("_")} - {"timings_ms"}
        for name in sorted(fields):
            assert _same(getattr(a, name), getattr(b, name)), (a.index, name)
        assert sorted(a.timings_ms) == sorted(b.timings_ms)
    assert parallel.frames[2].image is not None


def _warm_once(path: str) -> None:
    """The first worker to call it warms up; the next one fails (exactly one each)."""
    import os

    os.close(os.open(path, os.O_CREAT | os.O_EXCL))


@pytest.mark.xdist_group("dask")
def test_a_failed_warm_up_thaws_the_workers_that_froze(tmp_path):
    pytest.importorskip("distributed")
    with dask_client(workers=2) as client:
        with (
            pytest.raises(FileExistsError),
            warmed_workers(client, _warm_once, str(tmp_path / "warm")),
        ):
            pytest.fail("the loop ran after a failed warm-up")
        # The worker that warmed up froze its heap; it is collected as usual again.
        assert set(client.run(gc.get_freeze_count).values()) == {0}
