"""Where the points of a sweep run: in this process, in a local process pool, or on Dask.

Workers are processes, never threads: Mitsuba's variant and Dr.Jit's JIT (its kernel cache, its
thread pool, the state of the trace being recorded) are global to a process, so two threads
measuring at once would share one JIT (and the NumPy half of the forward engine holds the GIL
anyway); a process per worker gets its own JIT. Pool workers are *spawned*, not forked: a fork
copies a running Dr.Jit (threads, LLVM) into a child, which can deadlock. Each worker process
runs Dr.Jit on ``jit_threads`` threads (default 1: one process per core is the recipe); the
numbers do not depend on it (the forward engine is deterministic whatever the thread count).

Every executor takes *jobs*: tuples of tasks that one worker runs in order, one after the other
(a point alone is a job of one). Points that share work a worker keeps (the closed-form BRDF's
lobes) go in one job: handed out one by one, two workers each took the next point as they
finished and both computed most lobes of a row. A job's results come back when it finishes, so
an interrupted job is measured again on resuming a store: jobs of many points suit only
points as quick as the closed form's (a row's ~10 s).

Dask's nanny starts its workers with ``MALLOC_TRIM_THRESHOLD_=65536`` (its default
``distributed.nanny.pre-spawn-environ``; a pool spawned after a ``LocalCluster`` inherits it).
Setting that variable also freezes glibc's mmap threshold at 128 KiB, so every NumPy temporary
above it is a fresh ``mmap`` whose pages fault in again on each use: a point of the forward
engine ran ~1.8x slower in such a process. The first point of a worker therefore raises both
thresholds back to where glibc's own dynamic rule would take them (:func:`_keep_freed_memory`).
"""
from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
from typing import Iterator

__all__ = ["run_point", "in_process", "process_pool", "dask_client", "dask_cluster", "call_job", "reraise"]

_WORKER_THREADS = None
_MALLOC_TUNED = False
#: glibc's mallopt() parameters and the largest mmap threshold its dynamic rule reaches (64-bit)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX = -1, -3, 32 * 2 ** 20


def _keep_freed_memory() -> bool:
    """In a process started with ``MALLOC_TRIM_THRESHOLD_`` or ``MALLOC_MMAP_THRESHOLD_`` (a
    Dask worker): mmap threshold 32 MiB, trim threshold 64 MiB (glibc's dynamic maximum), so
    freed NumPy buffers are reused instead of unmapped. Returns whether it changed anything
    (False without those variables or without glibc)."""
    global _MALLOC_TUNED
    import os
    if _MALLOC_TUNED or not {"MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_"} & set(os.environ):
        return False
    import ctypes
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    _MALLOC_TUNED = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX)) and \
        bool(mallopt(_M_TRIM_THRESHOLD, 2 * _MMAP_THRESHOLD_MAX))
    return _MALLOC_TUNED


def _setup_worker(jit_threads):
    """Once per worker process: Dr.Jit's thread count, glibc's thresholds, Ctrl-C left to the
    driver."""
    global _WORKER_THREADS
    _keep_freed_memory()
    if _WORKER_THREADS == jit_threads:
        return
    import drjit as dr
    if jit_threads:
        dr.set_thread_count(int(jit_threads))
    _WORKER_THREADS = jit_threads


def _pool_init(jit_threads):
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the driver handles Ctrl-C and stops the pool
    _setup_worker(jit_threads)


def run_point(settings: dict, task: tuple, jit_threads=None):
    """Measure one point of a spectrum sweep: ``task = (index, point, seed)`` -> ``(index,
    arrays, seed)``. The default ``run`` of the executors; any other is a module-level
    function with this signature (a worker imports it by name), e.g. a BRDF table's
    :func:`calidea_mi.multiscale.table.run_brdf_point`."""
    from ..spectrometer.measure import measure
    from .parameters import measure_inputs
    from .store import point_arrays
    if jit_threads is not None:
        _setup_worker(jit_threads)
    index, point, seed = task
    kwargs = measure_inputs(settings, point, seed)
    spectrum = measure(kwargs.pop("incidence_deg"), **kwargs)
    if spectrum.partial:            # the forward engine returns what it has on Ctrl-C
        raise KeyboardInterrupt
    return index, point_arrays(spectrum), seed


def call_job(run, settings: dict, job: tuple, jit_threads=None) -> tuple:
    """(``[run(settings, task) for task in job]``, the warnings they raised as (message,
    category)) in a worker set up for ``jit_threads`` (None: as it is). The driver raises the
    warnings again (:func:`reraise`): a worker's own would print in Python's two-line format in
    its own process, or on another machine."""
    import warnings
    if jit_threads is not None:
        _setup_worker(jit_threads)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        results = [run(settings, task) for task in job]
    return results, [(str(w.message), w.category) for w in caught]


def reraise(caught) -> None:
    """Raise a worker's warnings (:func:`call_job`) here, where the caller's filters and
    format apply (the CLI's one line each; a repeated one once)."""
    import warnings
    for message, category in caught:
        warnings.warn(message, category, stacklevel=2)


def in_process(settings, jobs, run=run_point) -> Iterator[tuple]:
    """The embedded default: points one after the other, here (``run(settings, task)``)."""
    for job in jobs:
        for task in job:
            yield run(settings, task)


#: the most local worker processes per core: each is a process with its own JIT (~0.3 GB), and
#: the work is CPU-bound (a tester's --workers 100000 would have spawned as many)
MAX_WORKERS_PER_CORE = 4


def check_workers(workers, name: str = "workers") -> int:
    """``workers`` as a whole number from 1 to MAX_WORKERS_PER_CORE x this machine's cores."""
    from ..validate import whole_number
    workers = whole_number(name, workers, 1)
    cores = os.cpu_count() or 1
    if workers > MAX_WORKERS_PER_CORE * cores:
        raise ValueError(f"{name} must be at most {MAX_WORKERS_PER_CORE * cores} (local worker processes on this "
                         f"machine's {cores} cores, each with its own JIT), got {workers}; for more machines use a "
                         f"Dask scheduler")
    return workers


def process_pool(settings, jobs, workers: int, jit_threads: int = 1, run=run_point) -> Iterator[tuple]:
    """Jobs on ``workers`` spawned processes (no more than there are jobs), each job's results
    as it finishes."""
    jobs = list(jobs)
    ctx = multiprocessing.get_context("spawn")
    pool = ctx.Pool(max(1, min(workers, len(jobs))), initializer=_pool_init, initargs=(jit_threads,))
    ok = False
    try:
        for results, caught in pool.imap_unordered(_PoolJob(settings, run), jobs):
            reraise(caught)
            yield from results
        ok = True
    finally:
        if ok:
            pool.close()
        else:                    # Ctrl-C, an error, or the caller stopped: drop the points in flight
            pool.terminate()
        pool.join()


class _PoolJob:
    """A picklable ``job -> [run(settings, task) for task in job]``."""

    def __init__(self, settings, run=run_point):
        self.settings, self.run = settings, run

    def __call__(self, job):
        return call_job(self.run, self.settings, job)


#: how long connecting to a Dask scheduler may take [s]
CONNECT_TIMEOUT_S = 10.0


def _probe(address: str) -> None:
    """Open and close a TCP connection to a ``tcp://`` scheduler address (raises OSError).

    Done before ``Client(address)``: a Client that cannot connect waits its whole timeout, then
    prints a traceback from its ``__del__`` while closing (distributed 2026.11)."""
    import socket

    from distributed.comm import parse_address
    from distributed.comm.addressing import parse_host_port
    scheme, location = parse_address(address)
    if scheme != "tcp":
        return
    host, port = parse_host_port(location)
    with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
        pass


@contextlib.contextmanager
def dask_client(scheduler) -> Iterator:
    """The ``distributed.Client`` of ``scheduler`` (an address: connected here, closed after;
    a Client: used as it is; None: None). One-line ValueError naming ``scheduler`` and the
    address when it cannot connect."""
    if scheduler is None:
        yield None
        return
    from distributed import Client
    if isinstance(scheduler, Client):
        yield scheduler
        return
    if not isinstance(scheduler, str) or not scheduler.strip():
        raise ValueError(f"scheduler must be a Dask scheduler address such as tcp://host:8786 or a "
                         f"distributed.Client, got {scheduler!r}")
    try:
        _probe(scheduler)
        client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
    except (OSError, ValueError, TypeError) as e:     # socket errors, bad addresses, timeouts
        reason = getattr(e, "strerror", None) or str(e) or type(e).__name__
        raise ValueError(f"scheduler {scheduler!r}: cannot connect ({' '.join(reason.split())})") from None
    try:
        yield client
    finally:
        client.close()


def dask_cluster(settings, jobs, client, jit_threads: int = 1, key_prefix: str = "calidea-point",
                 run=run_point) -> Iterator[tuple]:
    """Jobs on a Dask distributed cluster through ``client`` (see :func:`dask_client`), each
    task ``run(settings, task)``. A job's results come back to this process as it finishes."""
    from distributed import as_completed
    futures = []
    try:
        settings_future = client.scatter(settings, broadcast=True, hash=False)
        futures = [client.submit(call_job, run, settings_future, job, jit_threads, pure=False,
                                 key=f"{key_prefix}-{i}") for i, job in enumerate(jobs)]
        for future in as_completed(futures, loop=client.loop):   # no default Client needed
            results, caught = future.result()
            reraise(caught)
            yield from results
        futures = []
    finally:
        if futures:
            client.cancel(futures)
