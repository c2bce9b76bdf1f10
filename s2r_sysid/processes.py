"""A pool of worker processes that Ctrl-C can stop at any moment.

``ProcessPool(workers, context=...)`` starts ``workers`` processes, each fed one job at a
time through its own pipe; ``imap_unordered(fn, jobs)`` yields ``(index, result)`` as jobs
finish. Stopping is ``kill()``: every worker is killed and joined, nothing else is waited
for. As a context manager, the pool kills its workers when the block raises (Ctrl-C,
SIGTERM, an error) and lets them end normally otherwise.

Why not ``concurrent.futures.ProcessPoolExecutor``: its manager thread and the locks of
its queues and futures are shared with the caller's thread, and a ``KeyboardInterrupt``
raised in the caller while it holds one of them can leave ``shutdown`` waiting forever
(CI saw ``study`` still running 30 s after Ctrl-C). Here the calling process has no
threads and no shared locks: the only state is one pipe per worker.

A job's exception is raised again in the caller, with the worker's traceback as its
``__cause__``. A worker that dies (killed, out of memory) raises ``RuntimeError``. A
worker whose parent has gone (the parent was killed with SIGKILL) exits by itself.
"""

from __future__ import annotations

import multiprocessing
import os
import traceback
from collections.abc import Callable, Iterable, Iterator
from multiprocessing.connection import wait
from typing import Any

from s2r_sysid import interrupt

POLL_S = 1.0  # s: how often an idle worker checks that its parent is still there


class WorkerTraceback(Exception):
    """The traceback of an exception raised in a worker process (as text)."""

    def __str__(self) -> str:
        return "\n" + str(self.args[0])


def _serve(conn, parent: int) -> None:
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
    """``workers`` processes of multiprocessing context ``context`` ("spawn", "fork")."""

    def __init__(self, workers: int, *, context: str = "spawn"):
        if int(workers) < 1:
            raise ValueError(f"workers: {workers!r}; expected at least 1")
        ctx = multiprocessing.get_context(context)
        self._workers: list[tuple[Any, Any]] = []  # (process, parent end of its pipe)
        try:
            for _ in range(int(workers)):
                here, there = ctx.Pipe()
                proc = ctx.Process(target=_serve, args=(there, os.getpid()), daemon=True)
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


__all__ = ["ProcessPool", "WorkerTraceback"]
