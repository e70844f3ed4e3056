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


_ORPHAN_SCRIPT = """
import os, sys, time
from runtime.parallel import process_map
from tests.runtime.test_parallel import _sleep_and_report
out = sys.argv[1]
list(process_map(_sleep_and_report, [out] * 8, workers=2))
"""


def _sleep_and_report(out: str) -> int:
    with open(os.path.join(out, f"{os.getpid()}.pid"), "w") as f:
        f.write("x")
    import time

    time.sleep(30)
    return 0


def _alive(pid: int) -> bool:
    """Running (a zombie that nobody has reaped yet counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def test_workers_exit_when_their_parent_is_killed(tmp_path):
    # SIGKILL to the parent alone (no process-group signal, as `kill PID` or a job
    # scheduler sends) must not leave its workers running the queued jobs.
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    parent = subprocess.Popen([sys.executable, "-c", _ORPHAN_SCRIPT, str(tmp_path)], cwd=root,
                              env={**os.environ, "PYTHONPATH": str(root)})
    deadline = time.monotonic() + 60
    while len(list(tmp_path.glob("*.pid"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    workers = [int(p.stem) for p in tmp_path.glob("*.pid")]
    assert len(workers) == 2, "the workers did not start"
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers)
