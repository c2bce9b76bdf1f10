"""User-facing errors.

Every mistake a user can make (a bad file, an unknown name, a value out of range) raises
``S2RError``: a ``ValueError`` whose message is one line naming the file, field or argument
and the offending value. The CLI prints it as ``s2r-sysid: error: <message>`` and exits 2,
without a traceback.
"""

from __future__ import annotations


class S2RError(ValueError):
    """A one-line, user-facing error (bad input, unknown name, value out of range)."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


def check_range(option: str, value, *, low=None, high=None, low_open: bool = False, high_open: bool = False,
                integer: bool = False, unit: str = ""):
    """``value`` if it is a number in ``[low, high]`` (``low_open``/``high_open``: that end
    excluded; ``None``: unbounded), else an ``S2RError`` naming the option, the value and
    the allowed range, e.g. ``--window 0.1: must be in [0.2, 1] s``."""
    if low is not None and high is not None:
        span = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    elif low is not None:
        span = f"{'>' if low_open else '>='} {low:g}"
    else:
        span = f"{'<' if high_open else '<='} {high:g}"
    span = f"{'an integer ' if integer else ''}{span}{' ' + unit if unit else ''}"
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if ok and integer:
        ok = float(value).is_integer()
    if ok:
        v = float(value)
        ok = v == v and (low is None or (v > low if low_open else v >= low)) and (
            high is None or (v < high if high_open else v <= high))
    if not ok:
        raise S2RError(f"{option} {value!r}: must be {span}")
    return value
