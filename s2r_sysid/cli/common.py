"""Shared CLI plumbing: typed configs written next to outputs, option parsing helpers."""

from __future__ import annotations

import json
import os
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


def existing_files(paths, *, what: str = "log") -> list[Path]:
    """The given paths as ``Path``s, with a one-line error for one that is missing."""
    out = []
    for p in paths:
        q = Path(p)
        if not q.is_file():
            raise S2RError(f"{q}: {what} file not found")
        out.append(q)
    if not out:
        raise S2RError(f"no {what} files given")
    return out
