"""What the commands' timing lines count: the whole command, and the kernels' compile apart.

A command's "total wall time" is the whole command, from its process's start (Python's start-up
and the imports included), where the system says when the process started (Linux's /proc);
elsewhere it counts from the command's own start and says so. The time the process spent
compiling numba kernels (a first run, or the first after a change of the core:
:class:`ehs_ros.kernel_cache.CompileWatch`) is given apart, since the next run does not pay it.
"""

from __future__ import annotations

import os
import time

_COMMAND_STARTED = time.perf_counter()          # when this module is first imported: the command's start


def process_age_s() -> float | None:
    """Seconds since this process started (None where /proc does not say)."""
    try:
        with open("/proc/self/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        with open("/proc/uptime", encoding="ascii") as f:
            uptime_s = float(f.read().split()[0])
        return max(0.0, uptime_s - int(fields[19]) / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return None


def compile_note(compile_s: float) -> str:
    """`` + 23.1 s compiling the kernels (first run only)`` when there was a compile, else ``""``."""
    return f" + {compile_s:.1f} s compiling the kernels (first run only)" if compile_s >= 0.05 else ""


def total_line(compile_s: float, compiled_where: str = "", **parts: float) -> str:
    """``total wall time 4.2 s, the whole command (simulations 1.6 s; compiling the kernels 0.0 s)``:
    the whole command's wall time with its named ``parts`` [s] and the compile apart
    (``compiled_where``: e.g. " in the workers", when another process compiled)."""
    age = process_age_s()
    total, what = (age, "the whole command") if age is not None else (
        time.perf_counter() - _COMMAND_STARTED, "the command after Python's start-up and imports")
    named = "; ".join(f"{name.replace('_', ' ')} {seconds:.1f} s" for name, seconds in parts.items())
    return (f"total wall time {total:.1f} s, {what} ({named + '; ' if named else ''}"
            f"compiling the kernels{compiled_where} {compile_s:.1f} s)")
