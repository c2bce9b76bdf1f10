"""Ctrl-C and SIGTERM: a long command stops within a few seconds and writes no result.

``handle_signals()`` (the CLI's ``main`` runs every command inside it) turns SIGINT and
SIGTERM into ``KeyboardInterrupt`` and records that one arrived. Plain Python code stops
at once; the CLI prints ``s2r-sysid: interrupted`` and exits 130 for either signal.

CasADi catches an exception raised inside IPOPT's callbacks, prints a warning and lets
the caller go on as if the solve had ended normally. The solver therefore asks
``requested()`` in its iteration callback (and stops IPOPT there) and calls ``check()``
after each solve, which raises ``KeyboardInterrupt`` again once a signal was recorded.

A signal that is ignored when the process starts (``SIG_IGN``: a background job of a
shell without job control, ``nohup``) stays ignored, as for any Unix program.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

#: The signal that interrupted the command, if any (``None``: none yet).
_received: int | None = None

SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _handler(signum, frame) -> None:
    global _received
    _received = signum
    raise KeyboardInterrupt(signal.Signals(signum).name)


def requested() -> bool:
    """True once SIGINT or SIGTERM arrived inside ``handle_signals``."""
    return _received is not None


def received() -> int | None:
    """The signal number that arrived, or ``None``."""
    return _received


def check() -> None:
    """Raise ``KeyboardInterrupt`` if a signal arrived (for code after a call, such as a
    CasADi solve, that swallows the first one)."""
    if _received is not None:
        raise KeyboardInterrupt(signal.Signals(_received).name)


@contextlib.contextmanager
def handle_signals() -> Iterator[None]:
    """Within the block, SIGINT and SIGTERM raise ``KeyboardInterrupt`` and are recorded;
    the previous handlers come back afterwards. Outside the main thread: a no-op."""
    global _received
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _received = None
    previous = {}
    try:
        for sig in SIGNALS:
            old = signal.getsignal(sig)
            if old is signal.SIG_IGN:
                continue
            previous[sig] = old
            signal.signal(sig, _handler)
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old if old is not None else signal.SIG_DFL)
        _received = None


def worker_init() -> None:
    """Initializer of worker processes: Ctrl-C (sent to the whole process group) is left
    to the parent, which stops the workers; SIGTERM ends a worker at once."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


__all__ = ["SIGNALS", "check", "handle_signals", "received", "requested", "worker_init"]
