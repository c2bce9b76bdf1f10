"""One progress bar for every long command (``train``, ``study``, ``validate``, ``bench transfer``).

``Progress(total=..., desc=..., unit=..., stream=..., enabled=...)`` is a ``tqdm`` bar:
done/total, rate, elapsed and ETA, and a postfix (``update(n, survival="80%")``) that the
commands use for the current evaluation's survival. It is shown only when ``enabled`` (the
commands' ``--no-progress`` turns it off) and both ``stream`` and standard output are
terminals (``wanted``): a run whose output goes to a file or a pipe prints no bar. Lines
written through ``write`` (one per finished trial, say) go above the bar while it is shown,
and to ``stream`` as plain lines when it is not, so a log file keeps them.

Without ``tqdm`` installed (it is a dependency of the package) the bar falls back to one
plain line rewritten in place, with the same figures.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Mapping


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed stream
        return False


def wanted(enabled: bool, stream) -> bool:
    """Whether a bar is shown: ``enabled``, and ``stream`` and standard output are terminals."""
    return bool(enabled) and stream is not None and _isatty(stream) and _isatty(sys.stdout)


def _format_postfix(postfix: Mapping) -> str:
    return ", ".join(f"{k}={v}" for k, v in postfix.items())


def _clock(s: float) -> str:
    s = int(max(0.0, s))
    h, rem = divmod(s, 3600)
    return f"{h:d}:{rem // 60:02d}:{rem % 60:02d}" if h else f"{rem // 60:02d}:{rem % 60:02d}"


class _PlainBar:
    """The fallback without tqdm: ``desc: n/total unit [elapsed<eta, postfix]`` on one line."""

    def __init__(self, *, total: int, desc: str, unit: str, stream, initial: int, every_s: float = 0.5):
        self.total, self.desc, self.unit, self.stream = total, desc, unit, stream
        self.n, self.start, self.t0, self.every_s = initial, initial, time.monotonic(), every_s
        self.postfix: dict = {}
        self._last = -1e9

    def refresh(self, *, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < self.every_s:
            return
        self._last = now
        elapsed = now - self.t0
        rate = (self.n - self.start) / elapsed if elapsed > 0 else 0.0
        eta = _clock((self.total - self.n) / rate) if rate > 0 and self.total else "?"
        post = f", {_format_postfix(self.postfix)}" if self.postfix else ""
        self.stream.write(f"\r{self.desc}: {self.n}/{self.total} {self.unit} [{_clock(elapsed)}<{eta}{post}]\033[K")
        self.stream.flush()

    def write(self, text: str) -> None:
        self.stream.write("\r\033[K" + text + "\n")
        self.refresh(force=True)

    def close(self) -> None:
        self.refresh(force=True)
        self.stream.write("\n")
        self.stream.flush()


class Progress:
    """A progress bar of ``total`` ``unit``s (see the module docstring); a context manager."""

    def __init__(self, *, total: int, desc: str, unit: str, stream=None, enabled: bool = True, initial: int = 0):
        self.stream = stream
        self.shown = wanted(enabled, stream)
        self.n = int(initial)
        self.total = int(total)
        self._bar = None
        if self.shown:
            try:
                from tqdm import tqdm
            except ImportError:
                self._bar = _PlainBar(total=self.total, desc=desc, unit=unit, stream=stream, initial=self.n)
            else:
                self._bar = tqdm(total=self.total, desc=desc, unit=unit, file=stream, initial=self.n,
                                 dynamic_ncols=True, mininterval=0.5, smoothing=0.1)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, n: int = 1, **postfix) -> None:
        """``n`` more done; ``postfix`` (name=value) replaces the shown one when given."""
        self.goto(self.n + int(n), **postfix)

    def goto(self, n: int, **postfix) -> None:
        """``n`` done in all (never backwards)."""
        step = max(0, min(int(n), self.total) - self.n)
        self.n += step
        if self._bar is None:
            return
        if isinstance(self._bar, _PlainBar):
            self._bar.n = self.n
            if postfix:
                self._bar.postfix = dict(postfix)
            self._bar.refresh()
            return
        if postfix:
            self._bar.set_postfix(postfix, refresh=False)
        if step:
            self._bar.update(step)

    def write(self, text: str) -> None:
        """A line above the bar (plain on ``stream`` when no bar is shown; dropped without a stream)."""
        if self._bar is None:
            if self.stream is not None:
                self.stream.write(text + "\n")
                self.stream.flush()
        elif isinstance(self._bar, _PlainBar):
            self._bar.write(text)
        else:
            self._bar.write(text, file=self.stream)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


__all__ = ["Progress", "wanted"]
