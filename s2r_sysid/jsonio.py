"""JSON helpers shared by every command: plain values, no NaN; one-line read errors;
atomic writes (``s2r_sysid.outputs.atomic_write``)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from s2r_sysid.outputs import write_text


def to_jsonable(obj: Any) -> Any:
    """Dataclasses, paths, tuples, enums and numpy scalars as plain JSON values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, os.PathLike):
        return str(obj)
    if isinstance(obj, Mapping):  # dicts and read-only views (MappingProxyType)
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):
        return obj.item()
    if hasattr(obj, "value") and obj.__class__.__module__ != "builtins" and hasattr(obj, "name"):
        return obj.value  # enums
    return obj


def finite(obj: Any) -> Any:
    """JSON has no NaN or infinity: such floats become null (numpy scalars included)."""
    if hasattr(obj, "item") and callable(obj.item) and not isinstance(obj, (list, dict, str)):
        try:
            obj = obj.item()
        except (TypeError, ValueError):
            pass
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    return obj


def read_json(path: str | os.PathLike, *, what: str) -> Any:
    """The JSON document at ``path``, or a one-line error naming the file (``what``: e.g.
    "fit result") when it is missing or not JSON."""
    from s2r_sysid.errors import S2RError

    from s2r_sysid.outputs import check_input_file

    p = check_input_file(path, what=what)
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise S2RError(f"{p}: not JSON ({getattr(exc, 'msg', exc)})") from None


def write_json(path: str | os.PathLike, doc: Any) -> Path:
    """Write ``doc`` as indented JSON (converted with ``to_jsonable``; NaN -> null),
    atomically: a failure leaves the old file as it was."""
    text = json.dumps(finite(to_jsonable(doc)), indent=2, allow_nan=False) + "\n"
    return write_text(path, text)


def write_config(path: str | os.PathLike, config: Any, *, command: str) -> Path:
    """Write the resolved config of ``command`` as JSON at ``path`` (atomically)."""
    doc = {"command": command, "written": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "config": to_jsonable(config)}
    return write_json(path, doc)
