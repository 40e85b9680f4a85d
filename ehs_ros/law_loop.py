"""The law-specialized closed loop, compiled once per law and kept in numba's disk cache.

:func:`ehs_ros.simulator._closed_loop_chunk` takes the law's kernel (a numba Dispatcher) as
its first argument, so that numba compiles one specialization per law with a direct call to
the law. That specialization cannot be cached on disk (``cache=True``): numba keys a
Dispatcher-typed argument by a per-process id, so the cache never hits and its index grows
(numba issues #6264, #9348), and every process -- each Dask worker of a campaign -- compiled
the loop again, ~1-1.5 s of CPU per law.

The other ways to hand numba the law are not cacheable either: a closure over the kernel
puts the kernel into the cache key by pickling it (with its per-process id), and a jitted
wrapper that passes the kernel on to the loop as an argument embeds the Dispatcher's
address in the machine code ("dynamic globals": not cacheable). What is cacheable is a
function that refers to the kernel as a *global* and only calls it. :func:`law_loop` builds
one such wrapper per law, from the one template below, with its own globals: ``_LAW`` (the
law's kernel) and ``_LOOP`` (the loop of ``simulator``, re-jitted with ``inline="always"``, the
same Python function and options), so that numba inlines the loop into the wrapper and the
law's kernel is only called, never passed. The compiled code is the same loop (the same
operations in the same order; no fast-math): its results are bit for bit those of
``_closed_loop_chunk`` (tested).

numba's cache checks only the time stamp of the caching function's own file, not of the
files it calls into; the loop inlines the model, the controller, the metrics and the law.
The index key of these wrappers therefore includes :func:`kernel_fingerprint`, a hash of
those sources (and of the law kernel's file), so a change to any of them compiles again
instead of loading stale code.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import threading
import types
from pathlib import Path
from typing import Any

import numba as nb
from numba.core.caching import FunctionCache
from numba.core.dispatcher import Dispatcher

_PACKAGE = Path(__file__).resolve().parent
#: The sources compiled into the closed loop (relative to the package; a folder: its *.py).
KERNEL_SOURCES = ("simulator.py", "model.py", "control.py", "metrics.py", "differentiator.py", "numerics.py",
                  "laws")


def source_files(names: tuple[str, ...] = KERNEL_SOURCES) -> list[Path]:
    """The files of ``names`` (package-relative; a folder gives its *.py), in a fixed order."""
    files: list[Path] = []
    for name in names:
        path = _PACKAGE / name
        files.extend(sorted(path.glob("*.py")) if path.is_dir() else [path])
    return files


def hash_files(files: list[Path]) -> str:
    """sha256 (16 hex digits) over the package-relative names and contents of ``files``."""
    h = hashlib.sha256()
    for f in files:
        try:
            name = f.resolve().relative_to(_PACKAGE).as_posix()
        except ValueError:          # a law registered from outside the package
            name = f.resolve().as_posix()
        h.update(name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def kernel_fingerprint(law_kernel: Any) -> str:
    """The hash of the loop's sources and of the file that defines ``law_kernel``."""
    files = source_files()
    law_file = Path(inspect.getfile(law_kernel.py_func)).resolve()
    if law_file not in {f.resolve() for f in files}:
        files.append(law_file)
    return hash_files(files)


class _FingerprintedCache(FunctionCache):
    """numba's on-disk function cache with ``extra`` (the sources' fingerprint) in every index key."""

    def __init__(self, py_func: Any, extra: str):
        super().__init__(py_func)
        self._extra = extra

    def _index_key(self, sig: Any, codegen: Any) -> tuple:
        return (*super()._index_key(sig, codegen), self._extra)


# The globals of each copy of _template (law_loop gives every copy its own); never called here.
_LAW: Any = None
_LOOP: Any = None


def _template(law_p, memory, ctrl, ref, plant_p, red_state, x, integrator, tau_ns, k_start, k_end, n_sub,
              decimate, out, meas_out, row, acc, metric_p):
    """_closed_loop_chunk(_LAW, ...): the arguments after ``law``, in its order (tested)."""
    return _LOOP(_LAW, law_p, memory, ctrl, ref, plant_p, red_state, x, integrator, tau_ns,
                 k_start, k_end, n_sub, decimate, out, meas_out, row, acc, metric_p)


@functools.cache
def _inlinable_loop() -> Any:
    from .simulator import _closed_loop_chunk
    options = {k: v for k, v in _closed_loop_chunk.targetoptions.items() if k != "nopython"}
    return nb.njit(inline="always", **options)(_closed_loop_chunk.py_func)


_LAW_LOOPS: dict[str, Any] = {}
_LOCK = threading.Lock()          # threads of one worker (--nthreads > 1) make each loop once


def law_loop(law: str) -> Any:
    """The closed loop of ``simulator._closed_loop_chunk`` for ``law`` (its arguments without
    the first, the law's kernel), compiled once per process at its first call or loaded from
    numba's disk cache (one entry per law, argument types and sources' fingerprint)."""
    dispatcher = _LAW_LOOPS.get(law)
    if dispatcher is not None:
        return dispatcher
    with _LOCK:
        if law not in _LAW_LOOPS:
            _LAW_LOOPS[law] = _make_law_loop(law)
        return _LAW_LOOPS[law]


def _make_law_loop(law: str) -> Any:
    from .laws import get_law
    from .simulator import _closed_loop_chunk

    kernel = get_law(law).kernel
    name = f"_closed_loop_{law}"
    py_func = types.FunctionType(_template.__code__,
                                 {"_LAW": kernel, "_LOOP": _inlinable_loop(), "__name__": __name__}, name)
    py_func.__qualname__ = name          # one cache file (index) per law
    options = {k: v for k, v in _closed_loop_chunk.targetoptions.items() if k != "nopython"}
    dispatcher = nb.njit(**options)(py_func)
    if isinstance(dispatcher, Dispatcher):        # not a plain function (NUMBA_DISABLE_JIT)
        dispatcher._cache = _FingerprintedCache(py_func, f"{law}:{kernel_fingerprint(kernel)}")
    return dispatcher


def compiled_law_loops() -> int:
    """How many specializations of the law loops this process holds (compiled or loaded from
    the disk cache): one per law and variant; a task that compiled again would raise it."""
    return sum(len(d.signatures) for d in _LAW_LOOPS.values() if isinstance(d, Dispatcher))


def cache_stats() -> dict[str, dict[str, int]]:
    """{law: {"hits": n, "misses": n}}: the disk cache's hits and misses of each law loop made."""
    return {law: {"hits": sum(d.stats.cache_hits.values()), "misses": sum(d.stats.cache_misses.values())}
            for law, d in _LAW_LOOPS.items() if isinstance(d, Dispatcher)}
