"""Map a function over jobs in worker processes, for the data tools (synth, caches, shapes);
and the runtime's shared, lazily started thread pools (:func:`shared_thread_pool`,
:func:`run_parts`).

Workers are *spawned*, never forked: the callers run in processes that already hold thread
pools (torch's intra-op pool, onnxruntime's, tqdm's monitor), and a fork taken while another
thread holds a lock leaves the child waiting on that lock for ever. With one worker the jobs
run in this process and nothing is started. A worker whose parent dies (killed by a signal it
cannot clean up after) exits within a second instead of rendering the queued jobs into a
folder nobody reads.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from typing import TypeVar

_thread_pools: dict[str, ThreadPoolExecutor] = {}
_thread_pools_lock = threading.Lock()


def shared_thread_pool(name: str, workers: int) -> ThreadPoolExecutor:
    """The process's thread pool called ``name`` (its threads' name prefix), started with
    ``workers`` threads at the first call; every later call gets the same pool."""
    with _thread_pools_lock:
        pool = _thread_pools.get(name)
        if pool is None:
            pool = _thread_pools[name] = ThreadPoolExecutor(max_workers=max(1, int(workers)),
                                                            thread_name_prefix=name)
        return pool


J = TypeVar("J")
R = TypeVar("R")


def _exit_with_parent(parent: int) -> None:
    """Worker initializer: a daemon thread that ends this process once ``parent`` is gone
    (the worker is then re-parented, so its parent id changes)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def process_map(fn: Callable[[J], R], jobs: Sequence[J], workers: int,
                ordered: bool = True) -> Iterator[R]:
    """Yield ``fn(job)`` for every job, in the jobs' order (``ordered``) or as each finishes.

    ``fn`` must be a module-level function and the jobs picklable (spawned workers import
    ``fn`` by name). ``workers`` <= 1 runs the jobs here, one after another. An exception in
    a job is raised here and the jobs not yet started are cancelled.
    """
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield fn(job)
        return
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context,
                             initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
        futures = [pool.submit(fn, job) for job in jobs]
        try:
            for fut in (futures if ordered else as_completed(futures)):
                yield fut.result()
        finally:
            for fut in futures:
                fut.cancel()


def run_parts(name: str, workers: int, parts: int, run: Callable[[int], None]) -> None:
    """``run(0) .. run(parts - 1)``: part 0 in this thread, the others at once on the shared
    pool ``name`` (``workers`` threads), for kernels that leave the GIL; returns when all are
    done and raises the first error. One part runs here alone."""
    pool = shared_thread_pool(name, workers) if parts > 1 else None
    jobs = [pool.submit(run, p) for p in range(1, parts)] if pool is not None else []
    run(0)
    for job in jobs:
        job.result()
