"""process_map: the jobs' results in order or as finished, errors raised here, and workers
that are spawned, so that a lock some thread of this process holds cannot hang them."""

from __future__ import annotations

import os
import threading

import pytest

from runtime.parallel import process_map

HELD = threading.Lock()


def _square(x: int) -> int:
    return x * x


def _pid(_: int) -> int:
    return os.getpid()


def _fails_on_three(x: int) -> int:
    if x == 3:
        raise ValueError(f"job {x} is bad")
    return x


def _takes_the_lock(_: int) -> bool:
    got = HELD.acquire(timeout=5.0)
    if got:
        HELD.release()
    return got


def test_results_come_in_the_jobs_order_or_all_of_them_as_finished():
    jobs = list(range(7))
    assert list(process_map(_square, jobs, workers=2)) == [x * x for x in jobs]
    assert sorted(process_map(_square, jobs, workers=2, ordered=False)) == [x * x for x in jobs]


def test_one_worker_runs_the_jobs_in_this_process():
    assert set(process_map(_pid, [0, 1, 2], workers=1)) == {os.getpid()}
    assert os.getpid() not in set(process_map(_pid, [0, 1, 2], workers=2))


def test_an_error_in_a_job_is_raised_here():
    with pytest.raises(ValueError, match="job 3 is bad"):
        list(process_map(_fails_on_three, list(range(6)), workers=2))
    with pytest.raises(ValueError, match="job 3 is bad"):
        list(process_map(_fails_on_three, list(range(6)), workers=1))


def test_workers_do_not_inherit_a_lock_another_thread_holds():
    # A forked worker would start with HELD locked and wait on it; a spawned one imports
    # this module afresh.
    taken, release = threading.Event(), threading.Event()

    def hold():
        with HELD:
            taken.set()
            release.wait(30.0)

    holder = threading.Thread(target=hold)
    holder.start()
    try:
        assert taken.wait(5.0)
        assert list(process_map(_takes_the_lock, [0, 1], workers=2)) == [True, True]
    finally:
        release.set()
        holder.join()
