"""Dask distributed clients for the pipeline: a local cluster or an existing one.

:func:`dask_client` opens one; :func:`map_tasks` runs tasks on it (or in this
process) and hands each result back as it completes.

``workers <= 1`` and no scheduler means "run in this process" (no Dask at
all); ``workers > 1`` starts a :class:`distributed.LocalCluster` of that many
single-threaded worker *processes* (the stages are CPU-bound numpy code; every
thread pool of a worker, the renderer's included, has one thread);
``scheduler="tcp://host:port"`` connects to a running cluster, whose workers
must see the output directory at the same path (a shared filesystem).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any

from startrack.errors import ConfigError, SchedulerError

__all__ = [
    "dask_client",
    "frozen_heap",
    "map_tasks",
    "progress_enabled",
    "warmed_workers",
    "worker_count",
]

# How long to wait for an existing scheduler before calling it unreachable.
_CONNECT_TIMEOUT_S = 5.0


def _probe(address: str) -> None:
    """Fail at once on a refused TCP connection (Client retries until its timeout)."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(address)
    if parts.scheme not in ("tcp", "tls") or not parts.hostname or not parts.port:
        return  # other transports (inproc, ucx): leave it to the client
    try:
        with socket.create_connection((parts.hostname, parts.port), timeout=_CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise SchedulerError(
            f"cannot reach the Dask scheduler at {address}: {exc.strerror or exc}; is it running?"
        ) from None


# The workers share the cores they compute on with the scheduler and the
# client (this process): no statistical profiler sampling each task's stack
# every 10 ms, and the event loops' latency tick and system monitor at 1 s and
# 5 s instead of 20 ms and 0.5 s (measured: this process idles at 1.5 % of a
# core instead of 6 %).  No work stealing (the scheduler's balancing pass; the
# run's tasks are already sized to finish together, ``batch_bounds``) and the
# memory monitors at 1 s instead of 0.1 s: the idle cluster's CPU, this
# process and the two workers each, about halves (measured: 22 -> 10-13 ms of
# CPU per second here, 22 -> 10-14 in the workers).  None of it feeds
# anything startrack reads; the memory limits still hold, checked each second.
_QUIET_CLUSTER = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.scheduler.work-stealing": False,
    "distributed.worker.memory.monitor-interval": "1s",
}


@contextlib.contextmanager
def dask_client(
    *,
    workers: int = 1,
    scheduler: str | None = None,
    client: Any = None,
    pin_workers: bool = True,
) -> Iterator[Any]:
    """Yield a ``distributed.Client`` (or ``None`` for in-process execution).

    Parameters
    ----------
    workers : int
        Number of local worker processes; 1 (or less) runs in this process.
    scheduler : str, optional
        Address of an existing scheduler (``tcp://HOST:PORT``); overrides
        ``workers``.
    client : distributed.Client, optional
        A client the caller already holds: yielded as it is (and left open),
        whatever ``workers`` and ``scheduler`` say.
    pin_workers : bool
        Pin each local worker process to a core of its own (Linux, when the
        workers are as many as the CPUs this process may use; default True).  A
        scheduler's or a caller's workers are never pinned.

    Raises
    ------
    SchedulerError
        When the scheduler cannot be reached within 5 s.
    ConfigError
        When ``workers`` is not a positive integer.
    """
    if client is not None:
        yield client
        return
    if scheduler is None and (not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"workers must be a positive integer, got {workers!r}")
    if scheduler is None and workers == 1:
        yield None
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - dask is a declared extra
        raise ConfigError(
            "more than one worker needs dask.distributed: pip install 'startrack[dist]'"
        ) from exc
    # The worker and scheduler loggers are noisy about normal shutdowns.
    for name in ("distributed", "distributed.worker", "distributed.scheduler"):
        logging.getLogger(name).setLevel(logging.ERROR)
    if scheduler is not None:
        if "://" not in scheduler:
            raise ConfigError(
                f"scheduler address must look like tcp://HOST:PORT, got {scheduler!r}"
            )
        _probe(scheduler)
        try:
            client = Client(scheduler, timeout=_CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise SchedulerError(
                f"cannot reach the Dask scheduler at {scheduler} within "
                f"{_CONNECT_TIMEOUT_S:g} s ({type(exc).__name__}); is it running?"
            ) from None
        try:
            yield client
        finally:
            client.close()
        return
    import dask

    # Dask's default worker environment sets MALLOC_TRIM_THRESHOLD_, which
    # also switches off glibc's dynamic mmap threshold: every frame-sized
    # numpy array is then mmap'ed and page-faulted afresh (measured: 25 %
    # slower frames).  Keep only the one-thread-per-library settings.
    environ = {
        k: v
        for k, v in dict(dask.config.get("distributed.nanny.pre-spawn-environ", {})).items()
        if k != "MALLOC_TRIM_THRESHOLD_"
    }
    # One worker is one core: Dask pins OpenMP/MKL/OpenBLAS to one thread;
    # the renderer's noise threads and numba's pool get the same.
    environ.update({"STARTRACK_RENDER_THREADS": "1", "NUMBA_NUM_THREADS": "1"})
    with dask.config.set({"distributed.nanny.pre-spawn-environ": environ, **_QUIET_CLUSTER}):
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",  # a free port: never clash with another cluster
            silence_logs=logging.ERROR,
        )
    # Results are fetched from the workers themselves, not relayed by the
    # scheduler (two messages less per task on the cores the workers share).
    client = Client(cluster, direct_to_workers=True)
    try:
        from startrack.pipeline._pinning import PinWorkersToCores, pinnable_cpus

        cpus = pinnable_cpus(workers) if pin_workers else ()
        if cpus:
            # One core per worker: unpinned, the busy workers are moved between
            # the cores each time the nannies or this process wake (a cold cache
            # each time: up to +4.5 ms CPU per frame; see startrack.pipeline._pinning).
            client.register_plugin(PinWorkersToCores(cpus))
        yield client
    finally:
        client.close()
        cluster.close()


def worker_count(client: Any, default: int = 1) -> int:
    """Workers behind ``client`` (``default`` when it cannot tell; 1 without a client)."""
    if client is None:
        return 1
    return len(client.scheduler_info().get("workers", {})) or default


def map_tasks(
    client: Any,
    function: Callable[..., Any],
    calls: Iterable[tuple[tuple, Mapping[str, Any]]],
    on_result: Callable[[Any], None],
) -> None:
    """Run ``function(*args, **kwargs)`` for each ``(args, kwargs)`` of ``calls``.

    Without a client the calls run here, one after the other (each as soon as
    ``calls`` yields it); with one, ``on_result`` gets each result in
    completion order.  Calls given as a list or tuple (all known up front) go
    to the scheduler as one graph: one message instead of one per task (each
    costs ~2 ms of CPU here, on cores the workers share); an iterator's calls
    are submitted as it yields them (a live source's frames are processed
    while the next ones are read).  A task's exception is raised here.

    A result travels back pickled into one ``bytes`` object (:func:`_apply`):
    Dask would send each numpy array in it as a frame of its own, with a
    compression attempt, a header and a read for each (a batch of frame
    results holds some 500 arrays).
    """
    with frozen_heap():
        if client is None:
            for args, kwargs in calls:
                on_result(function(*args, **kwargs))
            return
        for result in _completed(client, function, calls):
            on_result(result)


def _completed(
    client: Any, function: Callable[..., Any], calls: Iterable[tuple[tuple, Mapping[str, Any]]]
) -> Iterator[Any]:
    """The results of :func:`map_tasks`' calls on the workers of ``client``, as they complete."""
    from distributed import as_completed
    from distributed.protocol.pickle import loads

    if isinstance(calls, (list, tuple)):
        if not calls:
            return
        # Keys named after the function (what the dashboard shows; with
        # pure=False dask makes them unique); the tasks run in the order given
        # (the scheduler keeps a map's order).
        futures = client.map(
            _apply,
            [function] * len(calls),
            [args for args, _ in calls],
            [kwargs for _, kwargs in calls],
            key=function.__name__,
            pure=False,
        )
    else:
        futures = [
            client.submit(_apply, function, args, kwargs, key=_task_key(function), pure=False)
            for args, kwargs in calls
        ]
    for future in as_completed(futures):
        yield loads(future.result())


def _apply(function: Callable[..., Any], args: tuple, kwargs: Mapping[str, Any]) -> bytes:
    """``function(*args, **kwargs)`` pickled (one task :func:`map_tasks` submits).

    In-band: the arrays inside are copied into the one ``bytes`` object
    (about 0.1 ms per frame result), not handed to Dask one by one.
    """
    from distributed.protocol.pickle import dumps

    return dumps(function(*args, **kwargs))


def _task_key(function: Callable[..., Any]) -> str:
    """A unique task key named after ``function`` (what the dashboard shows)."""
    import uuid

    return f"{function.__name__}-{uuid.uuid4().hex}"


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """Keep the objects alive now out of the garbage collector's passes, for a loop.

    This process's heap (the modules, and for a local cluster the scheduler,
    a warm run's catalogs and database) outlives the loop; a full collection
    during it would walk all of it (measured: 85 ms of CPU, 0.7 ms a frame of
    a 120-frame run, on the cores the workers share) to free only what the
    loop made.  ``gc.freeze`` and ``gc.unfreeze`` cost nothing; objects the
    loop makes are collected as usual.  A caller's own freeze is left alone.
    """
    froze = _freeze_heap()
    try:
        yield
    finally:
        if froze:
            _thaw_heap()


@contextlib.contextmanager
def warmed_workers(client: Any, warm: Callable[..., Any], *args: Any) -> Iterator[None]:
    """Run ``warm(*args)`` in each worker of ``client`` (none: here), then a loop.

    Each worker's heap is then frozen (:func:`frozen_heap`) until the block
    ends: after a warm-up it holds the catalogs, the identification database
    and the renderer's maps, which a full collection (about 100 ms of CPU
    each, measured: one per worker in its first few hundred frames) would
    walk to free nothing.  One ``client.run`` for both (each costs ~3.5 ms of
    CPU); a worker frozen by someone else is left as it is.

    Parameters
    ----------
    client : distributed.Client or None
        The cluster's client; None runs ``warm`` in this process and freezes nothing.
    warm : callable
        The warm-up, run once in every worker.
    *args
        Its arguments.

    Raises
    ------
    Exception
        The first worker's warm-up error, after every worker that did freeze is
        thawed again.  A worker lost during the loop does not hide the loop's
        own error: the thaw skips it.
    """
    if client is None:
        warm(*args)
        yield
        return
    answers = client.run(_warm_and_freeze, warm, *args, on_error="return")
    frozen = [w for w, ok in answers.items() if ok is True]
    try:
        failed = next((a for a in answers.values() if isinstance(a, BaseException)), None)
        if failed is not None:
            raise failed
        yield
    finally:
        if frozen:
            # A worker that died in the loop must not replace the loop's error.
            with contextlib.suppress(OSError):
                client.run(_thaw_heap, workers=frozen, on_error="ignore")


def _warm_and_freeze(warm: Callable[..., Any], *args: Any) -> bool:
    """``warm(*args)``, then :func:`_freeze_heap` (one call of :func:`warmed_workers`)."""
    warm(*args)
    return _freeze_heap()


def _freeze_heap() -> bool:
    """``gc.freeze()`` unless something is frozen already; whether it froze."""
    import gc

    if gc.get_freeze_count():
        return False
    gc.freeze()
    return True


def _thaw_heap() -> None:
    import gc

    gc.unfreeze()


def progress_enabled(progress: bool | None) -> bool:
    """Whether to show a tqdm bar: as asked, else when stderr is a terminal."""
    import sys

    if progress is not None:
        return bool(progress)
    return bool(getattr(sys.stderr, "isatty", lambda: False)())
