"""processes.ProcessPool: results, errors and stopping."""

from __future__ import annotations

import os
import signal
import time

import pytest

from s2r_sysid.errors import S2RError
from s2r_sysid.processes import ProcessPool, WorkerTraceback


def _square(x):
    return x * x


def _fail(x):
    if x == 2:
        raise S2RError(f"job {x}: bad")
    return x


def _pid(_):
    return os.getpid()


def _sleep(s):
    time.sleep(s)
    return s


def _die(_):
    os.kill(os.getpid(), signal.SIGKILL)


@pytest.mark.parametrize("context", ["fork", "spawn"])
def test_every_job_runs_once_and_the_pool_is_reused(context):
    with ProcessPool(2, context=context) as pool:
        got = dict(pool.imap_unordered(_square, range(7)))
        assert got == {i: i * i for i in range(7)}
        pids = {p for _, p in pool.imap_unordered(_pid, range(6))}
    assert 1 <= len(pids) <= 2 and os.getpid() not in pids


def test_a_job_error_is_raised_in_the_caller_with_the_worker_traceback():
    with pytest.raises(S2RError, match="job 2: bad") as info:
        with ProcessPool(2, context="fork") as pool:
            list(pool.imap_unordered(_fail, range(4)))
    assert isinstance(info.value.__cause__, WorkerTraceback)
    assert "_fail" in str(info.value.__cause__)


def test_a_dead_worker_is_an_error_not_a_hang():
    with pytest.raises(RuntimeError, match="died"):
        with ProcessPool(1, context="fork") as pool:
            list(pool.imap_unordered(_die, [0]))


def test_leaving_the_block_on_an_exception_kills_running_jobs():
    pool = ProcessPool(2, context="fork")
    procs = [p for p, _ in pool._workers]
    jobs = pool.imap_unordered(_sleep, [0.0, 60.0, 60.0])
    with pytest.raises(KeyboardInterrupt):
        with pool:
            next(jobs)  # one finished; the other two are running
            raise KeyboardInterrupt
    # killed, not asked to end: the idle worker would have exited with 0
    assert [p.exitcode for p in procs] == [-signal.SIGKILL] * 2


def test_workers_must_be_positive():
    with pytest.raises(ValueError, match="workers"):
        ProcessPool(0)
