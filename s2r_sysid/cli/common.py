"""Shared CLI plumbing: typed configs written next to outputs, option parsing helpers."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from s2r_sysid.errors import S2RError


def to_jsonable(obj: Any) -> Any:
    """Dataclasses, paths, tuples and numpy scalars as plain JSON values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, os.PathLike):
        return str(obj)
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):
        return obj.item()
    if hasattr(obj, "value") and obj.__class__.__module__ != "builtins" and hasattr(obj, "name"):
        return obj.value  # enums
    return obj


def write_config(path: str | os.PathLike, config: Any, *, command: str) -> Path:
    """Write the resolved config of ``command`` as JSON at ``path``."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"command": command, "written": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "config": to_jsonable(config)}
    out.write_text(json.dumps(doc, indent=2) + "\n")
    return out


def finite(obj: Any) -> Any:
    """JSON has no NaN or infinity: such floats become null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [finite(v) for v in obj]
    return obj


def write_json(path: str | os.PathLike, doc: Any) -> Path:
    """Write ``doc`` as JSON (dataclasses, numpy values and paths converted; NaN -> null)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(finite(to_jsonable(doc)), indent=2, allow_nan=False) + "\n")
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
