"""``s2r-sysid``: a thin command line over the library.

Each subcommand lives in its own module here. A module's ``register(subparsers)`` adds
its parser and sets ``func``: a function that turns the parsed options into a typed,
frozen config and calls one plain ``run_*`` function of the library, which writes the
resolved config next to its outputs. User mistakes raise ``S2RError`` and are printed as
one line, without a traceback (exit 2). Ctrl-C (SIGINT) and SIGTERM stop any command
within a few seconds, with exit code 130 for both and no result written
(``s2r_sysid.interrupt``).
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

from s2r_sysid.errors import S2RError
from s2r_sysid.interrupt import handle_signals, received

#: Subcommand modules, in the order ``--help`` lists them.
COMMAND_MODULES = ("demo", "log", "rig", "fit", "compare", "diagnose", "train", "evaluate", "study", "render",
                   "deploy", "record", "loop", "bench")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="s2r-sysid",
        description="Why does a simulation-trained cart-pole policy fail on the real rig? "
        "Identify the rig, diagnose the sim-to-real gap, fix the simulator.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"s2r_sysid.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"s2r_sysid.cli.{name}":
                continue
            raise
        module.register(sub)
    return parser


def _subcommand_parser(parser: argparse.ArgumentParser, args) -> argparse.ArgumentParser:
    """The innermost (sub)command parser that ``args`` went through."""
    while True:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            return parser
        chosen = getattr(args, subs[0].dest, None)
        if chosen not in subs[0].choices:
            return parser
        parser = subs[0].choices[chosen]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # named by the subcommand's parser, so its usage is shown
        _subcommand_parser(parser, args).error(f"unrecognized arguments: {' '.join(unknown)}")
    with handle_signals():
        try:
            result = args.func(args)
        except S2RError as exc:
            print(f"s2r-sysid: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt as exc:
            sig = received()
            name = f" ({signal.Signals(sig).name})" if sig is not None else ""
            notes = "".join(f"; {n}" for n in getattr(exc, "__notes__", ()))
            print(f"\ns2r-sysid: interrupted{name}{notes}", file=sys.stderr)
            return 130
        except BrokenPipeError:  # output piped into e.g. head
            try:
                sys.stdout = open(os.devnull, "w")
            except OSError:
                pass
            return 0
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
