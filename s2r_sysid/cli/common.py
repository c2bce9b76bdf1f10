"""Shared CLI plumbing, re-exported from the library (``s2r_sysid.jsonio``, ``s2r_sysid.outputs``),
and ``show_defaults``: every option's ``--help`` names its default."""

from __future__ import annotations

import argparse

from s2r_sysid.jsonio import finite, to_jsonable, write_config, write_json  # noqa: F401  (re-exported)
from s2r_sysid.outputs import (default_run_dir, disjoint_heldout, existing_files,  # noqa: F401  (re-exported)
                               file_identity)


#: A seed is what ``numpy.random.default_rng`` and SB3 take: an integer in [0, 2**32 - 1].
SEED_MAX = 2**32 - 1


def seed(text: str) -> int:
    """``--seed N``: an integer in [0, SEED_MAX]; an argparse error naming the value otherwise
    (numpy would raise ``ValueError: expected non-negative integer`` deep inside the work)."""
    try:
        value = int(str(text).strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer seed in [0, {SEED_MAX}]") from None
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"{value} must be an integer seed in [0, {SEED_MAX}]")
    return value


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
    are. Every ``--seed`` option is read with ``seed`` (one range for all commands). Applied
    once to the whole ``s2r-sysid`` parser by ``build_parser``."""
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
            if "--seed" in action.option_strings and action.type in (None, int):
                action.type = seed
            if action.help is argparse.SUPPRESS or not _has_default(action):
                continue
            if not action.help:
                action.help = "default: %(default)s"
            elif "default" not in action.help.lower():
                action.help = f"{action.help.rstrip()} (default: %(default)s)"
    return parser


__all__ = ["SEED_MAX", "default_run_dir", "disjoint_heldout", "existing_files", "file_identity", "finite", "seed",
           "show_defaults", "to_jsonable", "write_config", "write_json"]
