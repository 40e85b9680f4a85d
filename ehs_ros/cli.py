"""``ehs-ros``: the command-line entry point.

Each subcommand is a module in :mod:`ehs_ros.commands` that defines ``NAME``, ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``; this file only discovers and dispatches.

Errors: every :class:`ehs_ros.errors.EhsError` becomes one line on stderr and its class's exit
code (2 for usage and configuration errors, 1 for run-time failures); any other exception is a
bug or an unforeseen failure: one line, exit 1, and ``--debug`` (or ``EHS_DEBUG=1``) shows the
traceback. Ctrl-C: one line, exit 130. A usage error found by argparse: its usage, exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import os
import sys
import traceback

from . import __version__, commands
from .errors import EXIT_RUN_ERROR, EXIT_USAGE_ERROR, EhsError, error_line

DEBUG_ENV = "EHS_DEBUG"
DESCRIPTION = ("Electro-hydraulic servo control with third-order sliding-mode laws: the paper's offline "
               "reproduction, campaigns and tuning, the closed loop over ROS 2, and its bags (compare, "
               "evaluate, replay, repair).")
EPILOG = ("`ehs-ros COMMAND --help` shows a command's options. Exit codes: 0 done, 1 a run-time failure, "
          f"2 a usage or configuration error (a bad option, value or input file), 130 interrupted; "
          f"--debug or {DEBUG_ENV}=1 shows the traceback of an error.")


def _command_modules():
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            yield importlib.import_module(f"{commands.__name__}.{info.name}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ehs-ros", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action="version", version=f"ehs_ros {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help=f"print the traceback of an error (as {DEBUG_ENV}=1 does)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in _command_modules():
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.DESCRIPTION)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _one_line(exc: BaseException) -> str:
    """The message (a command may append a node's log tail below it on purpose)."""
    return str(exc) or type(exc).__name__


def _nul_argument(argv: list[str]) -> str | None:
    """The first argument holding a NUL byte (no path, name or value may: a shell cannot even
    pass one, a program calling main() can; the OS would refuse it later, past the checks)."""
    return next((a for a in argv if "\0" in a), None)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    bad = _nul_argument(list(sys.argv[1:] if argv is None else argv))
    if bad is not None:
        print(error_line(f"ehs-ros {args.command}", f"argument {bad!r}: must hold no NUL byte"), file=sys.stderr)
        return EXIT_USAGE_ERROR
    try:
        return int(args._run(args) or 0)
    except EhsError as exc:
        if debug:
            traceback.print_exc()
        print(error_line(f"ehs-ros {args.command}", _one_line(exc)), file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        if debug:
            traceback.print_exc()
        print(f"ehs-ros {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the last line of defence: no traceback for users
        if debug:
            traceback.print_exc()
        print(f"ehs-ros {args.command}: unexpected error: {type(exc).__name__}: {_one_line(exc)} "
              f"(a bug? rerun with {DEBUG_ENV}=1 or --debug for the traceback)", file=sys.stderr)
        return EXIT_RUN_ERROR


if __name__ == "__main__":
    sys.exit(main())
