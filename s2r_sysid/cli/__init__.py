"""``s2r-sysid``: a thin command line over the library.

Each subcommand lives in its own module here. A module's ``register(subparsers)`` adds
its parser and sets ``func``: a function that turns the parsed options into a typed,
frozen config and calls one plain ``run_*`` function of the library, which writes the
resolved config next to its outputs. User mistakes raise ``S2RError`` and are printed as
one line, without a traceback (exit 2). Ctrl-C (SIGINT) and SIGTERM stop any command
within a few seconds, with exit code 130 for both and no result written
(``s2r_sysid.interrupt``).

Nothing here imports MuJoCo before ``main`` has checked ``MUJOCO_GL``: MuJoCo's import
raises ``RuntimeError`` on a value it does not know (``osmesaa``), which would otherwise
crash every command, ``--help`` included. Every ``--help`` shows the defaults
(``common.show_defaults``).
"""

from __future__ import annotations

import argparse
import errno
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
    from s2r_sysid.cli.common import show_defaults

    show_defaults(parser)
    return parser


#: The values of ``MUJOCO_GL`` that MuJoCo's import takes on Linux (case and spaces ignored;
#: ``mujoco/rendering/classic/gl_context.py``): the backends, and MuJoCo's own on/off words.
MUJOCO_GL_BACKENDS = ("glfw", "glx", "egl", "osmesa")
MUJOCO_GL_VALUES = MUJOCO_GL_BACKENDS + ("", "enable", "enabled", "on", "true", "1", "disable", "disabled", "off",
                                         "false", "0") + (("wgl",) if sys.platform == "win32" else ()) + (
                                         ("cgl",) if sys.platform == "darwin" else ())


def mujoco_gl_error(environ=None) -> str | None:
    """The one-line error for a ``MUJOCO_GL`` that MuJoCo's import would refuse, else ``None``."""
    environ = os.environ if environ is None else environ
    value = environ.get("MUJOCO_GL")
    if value is None or value.strip().lower() in MUJOCO_GL_VALUES:
        return None
    return (f"environment variable MUJOCO_GL={value!r} is not a valid value; expected one of "
            f"{', '.join(MUJOCO_GL_BACKENDS)} (or unset it: render then chooses osmesa or egl)")


def _os_error(exc: OSError) -> str | None:
    """One line for an ``OSError`` that is the user's (a name too long for the file system)."""
    if exc.errno == errno.ENAMETOOLONG:
        name = str(exc.filename or "")
        short = name if len(name) <= 120 else f"{name[:60]}...{name[-60:]}"
        return f"{short}: file name too long for the file system (a name may have at most 255 bytes)"
    return None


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
    from s2r_sysid.processes import limit_blas_threads

    limit_blas_threads()  # before NumPy loads its BLAS, where it can: see its docstring
    gl = mujoco_gl_error()
    if gl is not None:
        print(f"s2r-sysid: error: {gl}", file=sys.stderr)
        return 2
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
        except OSError as exc:
            line = _os_error(exc)
            if line is None:
                raise
            print(f"s2r-sysid: error: {line}", file=sys.stderr)
            return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
