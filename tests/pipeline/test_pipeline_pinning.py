"""Local Dask workers pinned one to a core (startrack.pipeline._pinning)."""

from __future__ import annotations

import os

import pytest

from startrack.pipeline._cluster import dask_client

pytest.importorskip("distributed")  # the `dist` extra; the plugin subclasses its WorkerPlugin
from startrack.pipeline._pinning import pinnable_cpus

linux_affinity = pytest.mark.skipif(
    not hasattr(os, "sched_getaffinity") or not os.path.isdir("/proc/self/task"),
    reason="CPU affinity is Linux-only",
)


def _thread_cpus() -> list[list[int]]:
    return [sorted(os.sched_getaffinity(int(t))) for t in os.listdir("/proc/self/task")]


@linux_affinity
def test_pinnable_cpus_only_when_the_workers_fill_the_cpus(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3, 1})
    assert pinnable_cpus(2) == (1, 3)
    # One worker is this process (nothing to pin); three do not fit on two CPUs.
    assert pinnable_cpus(1) == ()
    assert pinnable_cpus(3) == ()
    # Two workers on four CPUs are left free: a second job would pin to the same two.
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    assert pinnable_cpus(2) == ()


@linux_affinity
@pytest.mark.skipif(
    not 2 <= len(getattr(os, "sched_getaffinity", lambda p: ())(0)) <= 4,
    reason="pins only a cluster that fills the CPUs: run where that is 2-4 workers",
)
@pytest.mark.xdist_group("dask")
def test_each_local_worker_runs_on_a_core_of_its_own():
    allowed = sorted(os.sched_getaffinity(0))
    with dask_client(workers=len(allowed)) as client:
        per_worker = client.run(_thread_cpus)
        in_task = client.submit(lambda: sorted(os.sched_getaffinity(0)), pure=False).result()
    cpus = []
    for threads in per_worker.values():
        # Every thread of a worker (event loop, task thread...) on the same one CPU.
        assert all(t == threads[0] and len(t) == 1 for t in threads)
        cpus.append(threads[0][0])
    assert sorted(cpus) == allowed
    assert len(in_task) == 1 and in_task[0] in cpus
    # This process (client, scheduler) is left free.
    assert sorted(os.sched_getaffinity(0)) == allowed
