"""The law-taking kernels specialized per law, compiled once per law and kept in numba's disk cache.

:func:`ehs_ros.simulator._closed_loop_chunk` (the offline closed loop) and
:func:`ehs_ros.control.control_step` (the controller's step, what the ROS controller node
calls) take the law's kernel (a numba Dispatcher) as their first argument, so that numba
compiles one specialization per law with a direct call to the law. That specialization cannot
be cached on disk (``cache=True``): numba keys a Dispatcher-typed argument by a per-process
id, so the cache never hits and its index grows (numba issues #6264, #9348), and every
process -- each Dask worker of a campaign, each controller node at its configure -- compiled
them again, ~0.5-1.5 s of CPU per law.

The other ways to hand numba the law are not cacheable either: a closure over the kernel
puts the kernel into the cache key by pickling it (with its per-process id), and a jitted
wrapper that passes the kernel on as an argument embeds the Dispatcher's address in the
machine code ("dynamic globals": not cacheable). What is cacheable is a function that refers
to the kernel as a *global* and only calls it. :func:`law_specialized` builds one such wrapper
per kernel and law, from that kernel's template below, with its own globals: ``_LAW`` (the
law's kernel) and ``_INNER`` (the law-taking kernel, re-jitted with ``inline="always"``, the
same Python function and options), so that numba inlines it into the wrapper and the law's
kernel is only called, never passed. The compiled code is the same (the same operations in
the same order; no fast-math): its results are bit for bit those of the kernel with the law
as an argument (tested). :func:`law_loop` and :func:`law_step` are the two kinds.

numba's cache checks only the contents of the caching function's own file, not of the files
it calls into; the wrappers inline the model, the controller, the metrics and the law. Like
every kernel of the package their cache is guarded by the fingerprint of those sources
(ehs_ros.kernel_cache), and their index key also includes :func:`kernel_fingerprint`, the
same hash with the law kernel's file (which may be outside the package), so a change to any
of them compiles again instead of loading stale code.
"""

from __future__ import annotations

import functools
import inspect
import threading
import types
from pathlib import Path
from typing import Any

import numba as nb
from numba.core.caching import FunctionCache
from numba.core.dispatcher import Dispatcher

from .kernel_cache import hash_files, source_files


def kernel_fingerprint(law_kernel: Any) -> str:
    """The hash of the kernel sources (ehs_ros.kernel_cache) and of the file that defines ``law_kernel``."""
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


# The globals of each copy of a template (every law's copy has its own); never called here.
_LAW: Any = None
_INNER: Any = None


def _loop_template(law_p, memory, ctrl, ref, plant_p, red_state, x, integrator, tau_ns, k_start, k_end, n_sub,
                   decimate, out, meas_out, row, acc, metric_p):
    """_closed_loop_chunk(_LAW, ...): the arguments after ``law``, in its order (tested)."""
    return _INNER(_LAW, law_p, memory, ctrl, ref, plant_p, red_state, x, integrator, tau_ns,
                  k_start, k_end, n_sub, decimate, out, meas_out, row, acc, metric_p)


def _step_template(law_params, memory, t, meas, ref, plant_p, ctrl, red_state, tau, diag):
    """control_step(_LAW, ...): the arguments after ``law``, in its order (tested)."""
    return _INNER(_LAW, law_params, memory, t, meas, ref, plant_p, ctrl, red_state, tau, diag)


def _closed_loop() -> Any:
    from .simulator import _closed_loop_chunk
    return _closed_loop_chunk


def _control_step() -> Any:
    from .control import control_step
    return control_step


#: The law-taking kernels specialized per law: kind -> (the kernel, the template calling it).
_KINDS: dict[str, tuple[Any, Any]] = {"closed_loop": (_closed_loop, _loop_template),
                                      "control_step": (_control_step, _step_template)}


@functools.cache
def _inlinable(kind: str) -> Any:
    inner = _KINDS[kind][0]()
    options = {k: v for k, v in inner.targetoptions.items() if k != "nopython"}
    return nb.njit(inline="always", **options)(inner.py_func)


_SPECIALIZED: dict[tuple[str, str], Any] = {}
_LOCK = threading.Lock()          # threads of one worker (--nthreads > 1) make each once


def law_specialized(kind: str, law: str) -> Any:
    """The law-taking kernel ``kind`` (``closed_loop``: simulator._closed_loop_chunk,
    ``control_step``: control.control_step) for ``law``, taking that kernel's arguments without
    the first (the law's kernel); compiled once per process at its first call or loaded from
    numba's disk cache (one entry per law, argument types and sources' fingerprint)."""
    dispatcher = _SPECIALIZED.get((kind, law))
    if dispatcher is not None:
        return dispatcher
    with _LOCK:
        if (kind, law) not in _SPECIALIZED:
            _SPECIALIZED[(kind, law)] = _make_specialized(kind, law)
        return _SPECIALIZED[(kind, law)]


def law_loop(law: str) -> Any:
    """The closed loop of ``simulator._closed_loop_chunk`` for ``law`` (its arguments without
    the first, the law's kernel): :func:`law_specialized` ``("closed_loop", law)``."""
    return law_specialized("closed_loop", law)


def law_step(law: str) -> Any:
    """``control.control_step`` for ``law`` (its arguments without the first, the law's
    kernel): :func:`law_specialized` ``("control_step", law)``."""
    return law_specialized("control_step", law)


def _make_specialized(kind: str, law: str) -> Any:
    from .laws import get_law

    inner_of, template = _KINDS[kind]
    inner = inner_of()
    kernel = get_law(law).kernel
    name = f"_{kind}_{law}"
    py_func = types.FunctionType(template.__code__,
                                 {"_LAW": kernel, "_INNER": _inlinable(kind), "__name__": __name__}, name)
    py_func.__qualname__ = name          # one cache file (index) per kind and law
    options = {k: v for k, v in inner.targetoptions.items() if k != "nopython"}
    dispatcher = nb.njit(**options)(py_func)
    if isinstance(dispatcher, Dispatcher):        # not a plain function (NUMBA_DISABLE_JIT)
        dispatcher._cache = _FingerprintedCache(py_func, f"{law}:{kernel_fingerprint(kernel)}")
    return dispatcher


def compiled_law_loops() -> int:
    """How many specializations of the law loops this process holds (compiled or loaded from
    the disk cache): one per law and variant; a task that compiled again would raise it."""
    return sum(len(d.signatures) for (kind, _), d in _SPECIALIZED.items()
               if kind == "closed_loop" and isinstance(d, Dispatcher))


def cache_stats(kind: str = "closed_loop") -> dict[str, dict[str, int]]:
    """{law: {"hits": n, "misses": n}}: the disk cache's hits and misses of each specialization
    of ``kind`` made (the law loops by default)."""
    return {law: {"hits": sum(d.stats.cache_hits.values()), "misses": sum(d.stats.cache_misses.values())}
            for (k, law), d in _SPECIALIZED.items() if k == kind and isinstance(d, Dispatcher)}
