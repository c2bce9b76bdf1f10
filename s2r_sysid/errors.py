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
