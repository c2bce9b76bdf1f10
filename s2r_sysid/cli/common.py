"""Shared CLI plumbing, re-exported from the library (``s2r_sysid.jsonio``, ``s2r_sysid.outputs``),
and ``show_defaults``: every option's ``--help`` names its default."""

from __future__ import annotations

import argparse

from s2r_sysid.jsonio import finite, to_jsonable, write_config, write_json  # noqa: F401  (re-exported)
from s2r_sysid.outputs import (default_run_dir, disjoint_heldout, existing_files,  # noqa: F401  (re-exported)
                               file_identity)


def _has_default(action: argparse.Action) -> bool:
    """True when ``action`` has a default worth showing: a value, not a flag's False,
    ``None`` (the option's absence) or an empty list (a repeatable option not given)."""
    d = action.default
    if action.nargs == 0 or d is None or d is argparse.SUPPRESS or d is False:
        return False
    if isinstance(d, (list, tuple, dict, set)) and not d:
        return False
    return not (isinstance(d, str) and not d.strip())


def show_defaults(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Append ``(default: VALUE)`` to the help of every option of ``parser`` and of all its
    subcommands whose help does not name its default already; an option without help gets
    ``default: VALUE``. Flags, and options whose default is their absence, are left as they
    are. Applied once to the whole ``s2r-sysid`` parser by ``build_parser``."""
    seen: set[int] = set()
    stack = [parser]
    while stack:
        p = stack.pop()
        if id(p) in seen:
            continue
        seen.add(id(p))
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                stack.extend(action.choices.values())
                continue
            if action.help is argparse.SUPPRESS or not _has_default(action):
                continue
            if not action.help:
                action.help = "default: %(default)s"
            elif "default" not in action.help.lower():
                action.help = f"{action.help.rstrip()} (default: %(default)s)"
    return parser


__all__ = ["default_run_dir", "disjoint_heldout", "existing_files", "file_identity", "finite", "show_defaults",
           "to_jsonable", "write_config", "write_json"]
