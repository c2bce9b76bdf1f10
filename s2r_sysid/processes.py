"""A pool of worker processes that Ctrl-C can stop at any moment.

``ProcessPool(workers, context=...)`` starts ``workers`` processes, each fed one job at a
time through its own pipe (with ``context="forkserver"`` and ``preload=(modules)``, the
fork server imports those modules once and every worker is forked from it: two workers
that each need torch cost one import of it, not two); ``imap_unordered(fn, jobs)`` yields ``(index, result)`` as jobs
finish. Stopping is ``kill()``: every worker is killed and joined, nothing else is waited
for. As a context manager, the pool kills its workers when the block raises (Ctrl-C,
SIGTERM, an error) and lets them end normally otherwise.

Why not ``concurrent.futures.ProcessPoolExecutor``: its manager thread and the locks of
its queues and futures are shared with the caller's thread, and a ``KeyboardInterrupt``
raised in the caller while it holds one of them can leave ``shutdown`` waiting forever
(CI saw ``study`` still running 30 s after Ctrl-C). Here the calling process has no
threads and no shared locks: the only state is one pipe per worker.

The other place jobs run: ``run_ray(fn, jobs, address=...)``, each job a Ray Tune trial
of one CPU on an in-process Ray instance or a cluster (``study --ray``, ``train --seeds N
--ray``), with ``check_ray_address`` first.

A job's exception is raised again in the caller, with the worker's traceback as its
``__cause__``. A worker that dies (killed, out of memory) raises ``RuntimeError``. A
worker whose parent has gone (the parent was killed with SIGKILL) exits by itself.
"""

from __future__ import annotations

import multiprocessing
import os
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from multiprocessing.connection import wait
from typing import Any

from s2r_sysid import interrupt
from s2r_sysid.errors import S2RError


#: Environment variables that size a BLAS's thread pool: a user who sets one has chosen.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def limit_blas_threads() -> bool:
    """One BLAS thread for this process and the processes it starts, unless the user sized
    the pool (``BLAS_THREAD_VARIABLES``): then nothing changes and the result is False.

    Why: this package's linear algebra is on small matrices (the estimator's 4-12 states,
    a fit's normal equations), where a multi-threaded BLAS only costs. NumPy and SciPy
    each load an OpenBLAS with a thread per core; on a busy 2-core machine one
    ``scipy.linalg.expm`` of a 9x9 matrix took 2-12 ms with them against 0.16 ms with
    one thread, so the Kalman LQR's ``act`` took 24 ms a frame at 20 ms frames (0.7 ms
    with one), and ``deploy`` skipped frames and let a drifting rig fall. The running
    process is limited through ``threadpoolctl`` (the libraries are loaded already), and
    ``OPENBLAS_NUM_THREADS=1`` is set for the processes it starts (workers, Ray)."""
    if any(v in os.environ for v in BLAS_THREAD_VARIABLES):
        return False
    from threadpoolctl import threadpool_limits

    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    threadpool_limits(limits=1, user_api="blas")
    return True


def default_workers() -> int:
    """The cores this process may run on (its CPU affinity), at least 1: the default
    number of worker processes of ``study`` and ``train --seeds``."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))

POLL_S = 1.0  # s: how often an idle worker checks that its parent is still there


class WorkerTraceback(Exception):
    """The traceback of an exception raised in a worker process (as text)."""

    def __str__(self) -> str:
        return "\n" + str(self.args[0])


def _serve(conn, parent: int | None) -> None:
    # a worker of the fork server is its child: it watches the server, which ends with the
    # pool's process (then the worker is re-parented and sees a new parent)
    parent = os.getppid() if parent is None else parent
    interrupt.worker_init()
    while True:
        try:
            while not conn.poll(POLL_S):
                if os.getppid() != parent:
                    return
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        fn, job = msg
        try:
            reply = ("ok", fn(job), None)
        except BaseException as exc:  # noqa: BLE001 - sent to the parent, which raises it
            reply = ("error", exc, traceback.format_exc())
        try:
            conn.send(reply)
        except Exception:  # an exception or result that does not pickle
            conn.send(("error", RuntimeError(f"a result of {getattr(fn, '__name__', fn)} does not pickle"),
                       reply[2] or traceback.format_exc()))


class ProcessPool:
    """``workers`` processes of multiprocessing context ``context`` ("spawn", "fork",
    "forkserver"); ``preload``: modules the fork server imports before it forks the workers
    ("forkserver" only; a server already running keeps what it has imported)."""

    def __init__(self, workers: int, *, context: str = "spawn", preload: Sequence[str] = ()):
        if int(workers) < 1:
            raise ValueError(f"workers: {workers!r}; expected at least 1")
        if preload and context != "forkserver":
            raise ValueError(f"preload: {tuple(preload)!r} needs context 'forkserver', not {context!r}")
        ctx = multiprocessing.get_context(context)
        if preload:
            ctx.set_forkserver_preload(list(preload))
        watch = None if context == "forkserver" else os.getpid()
        self._workers: list[tuple[Any, Any]] = []  # (process, parent end of its pipe)
        try:
            for _ in range(int(workers)):
                here, there = ctx.Pipe()
                proc = ctx.Process(target=_serve, args=(there, watch), daemon=True)
                proc.start()
                there.close()
                self._workers.append((proc, here))
        except BaseException:
            self.kill()
            raise

    def __enter__(self) -> ProcessPool:
        return self

    def __exit__(self, kind, value, tb) -> None:
        if kind is None:
            self.close()
        else:
            self.kill()

    def imap_unordered(self, fn: Callable[[Any], Any], jobs: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        """Run ``fn(job)`` for each job in the workers, in order of submission; yield
        ``(index of the job, result)`` as each finishes. ``fn`` must pickle (a module-level
        function)."""
        todo = list(enumerate(jobs))[::-1]
        idle = [conn for _, conn in self._workers]
        busy: dict = {}  # parent end -> job index
        while todo or busy:
            while idle and todo:
                conn = idle.pop()
                i, job = todo.pop()
                conn.send((fn, job))
                busy[conn] = i
            for conn in wait(list(busy)):
                i = busy.pop(conn)
                try:
                    status, value, tb = conn.recv()
                except (EOFError, OSError):
                    proc = next(p for p, c in self._workers if c is conn)
                    proc.join(timeout=1)
                    raise RuntimeError(f"worker process {proc.pid} died (exit code {proc.exitcode}) while running "
                                       f"job {i}") from None
                if status == "error":
                    raise value from WorkerTraceback(tb)
                idle.append(conn)
                yield i, value

    def close(self) -> None:
        """Let idle workers end; kill any that do not within a few seconds."""
        for _, conn in self._workers:
            try:
                conn.send(None)
            except OSError:
                pass
        for proc, _ in self._workers:
            proc.join(timeout=5)
        self.kill()

    def kill(self) -> None:
        """Kill every worker now and wait for them to be gone."""
        for proc, _ in self._workers:
            if proc.is_alive():
                proc.kill()
        for proc, conn in self._workers:
            proc.join()
            conn.close()
        self._workers = []


#: Seconds a Ray cluster address has to answer before ``--ray ADDRESS`` gives up.
RAY_CONNECT_TIMEOUT_S = 10.0


def check_ray_address(address: str, *, timeout: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """A one-line error, within ``timeout`` seconds, when the Ray cluster ``address``
    (``HOST:PORT``, ``ray://HOST:PORT``) cannot be reached: its host does not resolve, or
    nothing answers on its port. ``local`` and ``auto`` (Ray finds the cluster) pass."""
    import socket

    text = str(address).strip()
    if text in ("local", "auto"):
        return
    rest = text.split("://", 1)[1] if "://" in text else text
    host, sep, port_text = rest.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise S2RError(f"--ray {address!r}: expected local, auto or HOST:PORT of a Ray cluster (e.g. 10.0.0.5:6379)")
    port = int(port_text)
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as exc:
        why = getattr(exc, "strerror", None) or exc
        raise S2RError(f"--ray {address}: cannot resolve the host {host!r} ({why})") from None
    try:
        with socket.create_connection((infos[0][4][0], port), timeout=timeout):
            pass
    except TimeoutError:
        raise S2RError(f"--ray {address}: no answer from {host} port {port} within {timeout:g} s; is a Ray head "
                       "node running there (ray start --head)?") from None
    except OSError as exc:
        raise S2RError(f"--ray {address}: cannot connect to {host} port {port} ({exc.strerror or exc}); is a Ray "
                       "head node running there (ray start --head)?") from None


def _ray_job(config: dict) -> dict:
    """A Ray Tune function trainable: ``config["fn"]`` (``"module:function"``) of the job
    ``config["item"]["job"]``, its result as JSON text with the job's index."""
    import importlib
    import json

    module, _, name = config["fn"].partition(":")
    item = config["item"]
    return {"index": item["index"], "result": json.dumps(getattr(importlib.import_module(module), name)(item["job"]))}


def run_ray(fn: str, jobs: list, *, address: str, workers: int, finished, describe=repr,
            name: str = "s2r-jobs") -> None:
    """Run ``fn(job)`` for each of ``jobs`` (JSON values) as Ray Tune trials of one CPU each, on
    an in-process Ray instance of ``workers`` CPUs (``address="local"``) or the cluster at
    ``address`` (checked first: ``check_ray_address``); ``fn`` is ``"module:function"``,
    importable where the trials run, returning JSON values. On a local instance the jobs run
    in the driver's working directory (relative paths hold; Tune's change to a trial folder is
    switched off); a cluster's workers need absolute paths they can see. ``finished(result)`` is called
    once per job as its result arrives. Ray Tune's SIGINT handler is switched off, so
    Ctrl-C interrupts as in any command; a job that ends without a result raises
    ``S2RError`` naming it (``describe(job)``)."""
    import json
    import tempfile

    from s2r_sysid.interrupt import check

    check_ray_address(address)
    if address != "local":  # Ray's own waits for a cluster (read when ray is imported): about as long
        os.environ.setdefault("RAY_gcs_server_request_timeout_seconds", str(int(RAY_CONNECT_TIMEOUT_S)))
        os.environ.setdefault("RAY_gcs_server_port_wait_time_s", str(max(1, int(RAY_CONNECT_TIMEOUT_S / 3))))
    # Tune's SIGINT handler would swallow Ctrl-C and end the trials as failures (exit 2)
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"
    # Tune runs each trial in its own trial folder: the jobs' relative paths (train --ray --out
    # runs/x, a study's dr files) would be read and written there, not where the driver runs
    os.environ["RAY_CHDIR_TO_TRIAL_DIR"] = "0"
    try:
        import ray
        from ray import tune
    except ImportError:
        raise S2RError("--ray needs Ray Tune: pip install 's2r-sysid[ray]'") from None
    started = not ray.is_initialized()
    if started:
        kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        try:
            if address == "local":
                ray.init(num_cpus=workers, **kw)
            else:
                ray.init(address=address, **kw)
        except (ConnectionError, TimeoutError) as exc:
            why = " ".join(str(exc).split())
            raise S2RError(f"--ray {address}: cannot connect to a Ray cluster there ({why[:300]})") from None
    reported: set[int] = set()
    try:
        check()  # a Ctrl-C that ray.init swallowed
    except KeyboardInterrupt:
        if started:
            ray.shutdown()
        raise

    class Report(tune.Callback):
        """Each job's result as it arrives; a Ctrl-C
        that Ray swallowed stops the run at Tune's next step."""

        def on_step(self, iteration, trials, **info):
            check()

        def on_trial_result(self, iteration, trials, trial, result, **info):
            if "result" in result and result.get("index") not in reported:
                reported.add(result["index"])
                finished(json.loads(result["result"]))

    try:
        with tempfile.TemporaryDirectory(prefix="s2r-ray-") as storage:
            tuner = tune.Tuner(tune.with_resources(_ray_job, {"cpu": 1}),
                               param_space={"fn": fn, "item": tune.grid_search([{"index": i, "job": j}
                                                                                for i, j in enumerate(jobs)])},
                               run_config=tune.RunConfig(storage_path=storage, name=name, verbose=0,
                                                         callbacks=[Report()]))
            grid = tuner.fit()
            check()  # Tune handles Ctrl-C itself and returns what it has: still an interruption
            for r in grid:
                if r.error is not None or "result" not in (r.metrics or {}):
                    raise S2RError(f"Ray trial {describe(r.config['item']['job'])} ended without a result: {r.error}")
                if r.metrics["index"] not in reported:
                    reported.add(r.metrics["index"])
                    finished(json.loads(r.metrics["result"]))
    finally:
        if started:
            ray.shutdown()


__all__ = ["ProcessPool", "WorkerTraceback", "RAY_CONNECT_TIMEOUT_S", "check_ray_address", "run_ray"]
