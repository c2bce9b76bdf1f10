"""Shared CLI plumbing: typed configs written next to outputs, option parsing helpers."""

from __future__ import annotations

import hashlib
import json
import os
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from s2r_sysid.errors import S2RError
from s2r_sysid.jsonio import finite, to_jsonable, write_json  # noqa: F401  (re-exported)


def write_config(path: str | os.PathLike, config: Any, *, command: str) -> Path:
    """Write the resolved config of ``command`` as JSON at ``path``."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"command": command, "written": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "config": to_jsonable(config)}
    out.write_text(json.dumps(doc, indent=2) + "\n")
    return out


def default_run_dir(kind: str) -> Path:
    """``runs/<kind>-<UTC timestamp>/``."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{kind}-{stamp}"


def file_identity(path: str | os.PathLike) -> tuple[int, str]:
    """``(size, content digest)``: the same for a file under any name, link or copy."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return os.path.getsize(path), h.hexdigest()


def existing_files(paths, *, what: str = "log") -> list[Path]:
    """The given paths as ``Path``s, with a one-line error for one that is missing. A file
    given twice (under any name, or a copy of it) is read once, with a warning: its data
    counted twice would shrink the standard deviations by sqrt(2)."""
    paths = list(paths)
    out = []
    seen: dict[tuple[int, str], Path] = {}
    for p in paths:
        q = Path(p)
        if not q.is_file():
            raise S2RError(f"{q}: {what} file not found")
        if len(paths) > 1:
            first = seen.setdefault(file_identity(q), q)
            if first is not q:
                also = "" if str(first) == str(q) else f" (as {first} and {q}, same content)"
                print(f"s2r-sysid: warning: {first} is given twice{also}: it is read once", file=sys.stderr)
                continue
        out.append(q)
    if not out:
        raise S2RError(f"no {what} files given")
    return out


def disjoint_heldout(logs, heldout) -> None:
    """A one-line error when a ``--heldout`` log is also a training log (the same file
    under any name, or a copy of it): scores on training data are not held out."""
    train = {file_identity(p): p for p in logs} if heldout else {}
    for h in heldout:
        t = train.get(file_identity(h))
        if t is not None:
            same = "" if str(t) == str(h) else f" (as {t}, same content)"
            raise S2RError(f"--heldout {h} is also a training log{same}: a score on training data is not "
                           "held out; give other logs to --heldout, or leave it out")
