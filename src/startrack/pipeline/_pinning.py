"""One core per local Dask worker: worker ``k``'s threads on the ``k``-th CPU this process may use.

Measured on 2 cores (``benchmarks/pipeline.py --contention``, results in
``benchmarks/README.md``): two unpinned single-threaded workers at once
spend, in some windows, more CPU per frame than one alone (up to +4.5 ms of
30, render most), while two pinned ones spend what one does.  The frames do
not contend for the shared L3 or memory (two pinned plain processes cost
what one does); the OS moves the busy workers between the cores whenever the
nannies, the scheduler or the client wake, and each move presumably costs a
cold L1/L2.  Linux only (``os.sched_setaffinity``), and only when the
workers are as many as the CPUs this process may use; elsewhere, with fewer
or more workers than CPUs, or for a worker without an integer name (not
started by :func:`~startrack.pipeline._cluster.dask_client`), nothing is pinned.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from typing import Any

from distributed.diagnostics.plugin import WorkerPlugin

__all__ = ["PinWorkersToCores", "pin_process_to_cpu", "pinnable_cpus"]


def pinnable_cpus(n_workers: int) -> tuple[int, ...]:
    """The CPUs this process may run on when ``n_workers`` take exactly all of them, else ().

    Only a cluster that fills the machine is pinned: with fewer workers than
    CPUs, two jobs started side by side would both pin to the first CPUs and
    leave the others idle, which is worse than what the OS scheduler does.
    """
    if not hasattr(os, "sched_getaffinity") or not os.path.isdir("/proc/self/task"):
        return ()
    cpus = tuple(sorted(os.sched_getaffinity(0)))
    return cpus if 1 < n_workers == len(cpus) else ()


def pin_process_to_cpu(cpu: int) -> None:
    """Pin every thread of this process to ``cpu`` (threads started later inherit it)."""
    for tid in os.listdir("/proc/self/task"):
        # A thread that ended meanwhile, or a restricted one: left as it is.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.sched_setaffinity(int(tid), {cpu})


class PinWorkersToCores(WorkerPlugin):
    """Pin worker ``k`` (its ``name``, as :class:`distributed.LocalCluster` numbers
    them) to ``cpus[k]``, on start and on every restart by its nanny."""

    idempotent = True
    name = "startrack-pin-workers-to-cores"

    def __init__(self, cpus: Sequence[int]) -> None:
        self.cpus = tuple(int(c) for c in cpus)

    def setup(self, worker: Any) -> None:
        index = worker.name
        if isinstance(index, int) and 0 <= index < len(self.cpus):
            pin_process_to_cpu(self.cpus[index])
