"""The project's error classes: one base the CLI catches, and what each class means for its exit code.

    EhsError                 base of every error this package reports to a user (one line, no traceback)
    ├── ConfigError          usage or configuration: a bad option, value or input file   -> exit 2
    └── RunError             a run-time failure: the work started and could not finish   -> exit 1

Every message names the bad value and what is allowed (or what failed and what to do).
``ehs_ros.config.ConfigError`` is this ConfigError (same class, re-exported). Other modules'
error classes derive from these, so ``ehs-ros`` turns each of them into one line and the exit
code of its class (:func:`exit_code_of`), in one shape (:func:`error_line`), as every node
process does for its own errors.
"""

from __future__ import annotations

EXIT_RUN_ERROR = 1
EXIT_USAGE_ERROR = 2


class EhsError(Exception):
    """Base of the errors ``ehs-ros`` reports as one line; ``exit_code`` is what the CLI returns."""

    exit_code: int = EXIT_RUN_ERROR


class ConfigError(EhsError, ValueError):
    """A configuration value or file is invalid; the message names the key and what is allowed."""

    exit_code = EXIT_USAGE_ERROR


class RunError(EhsError, RuntimeError):
    """The work started and failed (a node died, a disk filled, a bag is damaged): exit 1."""

    exit_code = EXIT_RUN_ERROR


def error_line(who: str, message: object) -> str:
    """The one shape of an error line on stderr, the CLI's and every node process's:
    ``<who>: error: <message>`` (``who``: ``ehs-ros <command>``, or the node's name)."""
    return f"{who}: error: {message}"


def exit_code_of(error: BaseException) -> int:
    """The CLI exit code for ``error``: its class's ``exit_code`` (1 for anything else)."""
    return int(getattr(error, "exit_code", EXIT_RUN_ERROR))
