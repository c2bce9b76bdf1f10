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


_BLAS_PROBE = """
import json, os, sys
{setup}
import numpy, scipy.linalg
from threadpoolctl import threadpool_info
print(json.dumps([{{"result": result, "env": os.environ.get("OPENBLAS_NUM_THREADS")}}]
                 + [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]))
"""


@pytest.mark.parametrize("case", ["library", "load_policy", "user_sized"])
def test_blas_runs_one_thread_unless_the_user_sized_it(case, tmp_path):
    """``limit_blas_threads`` (the command line's first step, and ``load_policy``'s) leaves
    NumPy's and SciPy's BLAS one thread, in the process and for those it starts; a user's
    ``OPENBLAS_NUM_THREADS`` wins. (On a busy 2-core machine a 9x9 ``expm`` took 2-12 ms
    with a thread per core, 0.16 ms with one: the Kalman LQR's act, 24 ms against 0.7.)"""
    import json
    import subprocess
    import sys

    from s2r_sysid.processes import BLAS_THREAD_VARIABLES
    from tests.conftest import REPO

    env = {k: v for k, v in os.environ.items() if k not in BLAS_THREAD_VARIABLES}
    env["PYTHONPATH"] = str(REPO)
    if case == "library":  # after NumPy has loaded its BLAS: threadpoolctl limits it
        setup = "import numpy\nfrom s2r_sysid.processes import limit_blas_threads\nresult = limit_blas_threads()"
    elif case == "load_policy":
        fit = tmp_path / "identified.json"
        from tests.conftest import TRUTH, fit_result

        fit_result(dict(TRUTH), ()).write(fit)
        setup = (f"from s2r_sysid.deploy import load_policy\nload_policy('lqr:{fit}')\n"
                 "result = os.environ.get('OPENBLAS_NUM_THREADS') == '1'")
    else:
        env["OPENBLAS_NUM_THREADS"] = "2"
        setup = "from s2r_sysid.processes import limit_blas_threads\nresult = limit_blas_threads()"
    out = subprocess.run([sys.executable, "-c", _BLAS_PROBE.format(setup=setup)], env=env, capture_output=True,
                         text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    head, *threads = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(threads) >= 1  # NumPy's OpenBLAS at least
    if case == "user_sized":
        assert head == {"result": False, "env": "2"} and set(threads) == {2}
    else:
        assert head == {"result": True, "env": "1"} and set(threads) == {1}
