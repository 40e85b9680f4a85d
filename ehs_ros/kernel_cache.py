"""numba's disk cache of the package's kernels, guarded by a fingerprint of all their sources.

numba checks a cached kernel (``cache=True``) against the contents of the file that defines
it, and of that file only. A kernel of ``model.py`` that inlines or calls a function of
``numerics.py`` (or of ``laws/_common.py``...) carries that function's machine code in its
cache entry; after a change to ``numerics.py`` alone, numba would load the old entry and run
stale code without a word -- after an upgrade, or while a developer edits the package.

This module closes that hole for every cached kernel of the package: :class:`FingerprintedLocator`
is put first in numba's list of cache locators (:func:`install`, at this module's import; the
kernel modules import it before their first ``@nb.njit``). For a function defined in this
package it wraps the locator numba would have chosen (the same cache directory: numba's
``NUMBA_CACHE_DIR`` or the package's ``__pycache__``) and adds :func:`sources_fingerprint`, a
hash of every kernel source (:data:`KERNEL_SOURCES`), to the source stamp numba stores in each
cache index. When any of those files changes, every index of the package stops matching:
numba treats it as empty, compiles, and overwrites it (no stale directories pile up). Functions
of other packages get numba's own locators, untouched.

The same hash, over the same files, is the core of the campaign cache's fingerprint
(``ehs_ros.campaign.runner.core_fingerprint``) and of the index keys of the law-specialized
kernels (``ehs_ros.law_loop``).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from numba.core import caching
from numba.core import event as _event

_PACKAGE = Path(__file__).resolve().parent
#: Every module that defines or builds numba kernels, and this one (package-relative; a folder:
#: its *.py). A module that defines a kernel must be listed here (tested).
KERNEL_SOURCES = ("simulator.py", "model.py", "control.py", "metrics.py", "differentiator.py", "numerics.py",
                  "law_loop.py", "kernel_cache.py", "laws")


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
        except ValueError:          # e.g. a law registered from outside the package
            name = f.resolve().as_posix()
        h.update(name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


@functools.cache
def sources_fingerprint() -> str:
    """:func:`hash_files` of every kernel source (once per process: the code it loaded)."""
    return hash_files(source_files())


def in_package(py_file: str) -> bool:
    """Whether ``py_file`` is a file of this package."""
    try:
        Path(py_file).resolve().relative_to(_PACKAGE)
    except (OSError, ValueError):
        return False
    return True


def _numba_locators() -> list[Any]:
    """numba's own list of cache locator classes (the class attribute, shared by its caches)."""
    impl = getattr(caching, "CacheImpl", None) or caching._CacheImpl  # numba >= 0.68 / older
    classes: list[Any] = impl._locator_classes
    return classes


class FingerprintedLocator(caching._CacheLocator):
    """The locator numba would choose for a function of this package, with
    :func:`sources_fingerprint` added to its source stamp."""

    def __init__(self, inner: Any):
        self._inner = inner

    def ensure_cache_path(self) -> None:
        self._inner.ensure_cache_path()

    def get_cache_path(self) -> str:
        path: str = self._inner.get_cache_path()
        return path

    def get_source_stamp(self) -> Any:
        return (self._inner.get_source_stamp(), "ehs_ros kernel sources", sources_fingerprint())

    def get_disambiguator(self) -> str:
        disambiguator: str = self._inner.get_disambiguator()
        return disambiguator

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> FingerprintedLocator | None:
        if not in_package(py_file):
            return None                         # not ours: numba's next locator
        for other in _numba_locators():
            if other is not cls:
                inner = other.from_function(py_func, py_file)
                if inner is not None:
                    return cls(inner)
        return None


def install() -> None:
    """Put :class:`FingerprintedLocator` first in numba's locators (idempotent). It must run
    before the package's first ``@nb.njit(cache=True)``: the kernel modules import this module
    first. (A user's ``NUMBA_CACHE_LOCATOR_CLASSES`` replaces numba's list and this guard.)"""
    classes = _numba_locators()
    if FingerprintedLocator not in classes:
        classes.insert(0, FingerprintedLocator)


def guarded(dispatcher: Any) -> bool:
    """Whether numba ``dispatcher``'s disk cache (if it has one) checks the fingerprint."""
    cache = getattr(dispatcher, "_cache", None)
    impl = getattr(cache, "_impl", None)
    if impl is None:
        return True                             # no disk cache: nothing can go stale
    return isinstance(getattr(impl, "locator", None) or getattr(impl, "_locator", None), FingerprintedLocator)


install()


#: The line said once, when a process starts compiling kernels (a cold or stale disk cache).
COMPILING_LINE = "compiling the kernels, first run only (numba; later runs load them from the disk cache)"


class CompileWatch(_event.Listener):
    """Counts the time this process spends compiling kernels (numba's ``numba:compile`` events,
    which fire on a compile only, never on a load from the disk cache; nested compiles count
    once) and calls ``announce`` with :data:`COMPILING_LINE` when the first compile starts."""

    def __init__(self, announce: Callable[[str], None] | None = None):
        super().__init__()
        self.announce = announce
        self.seconds = 0.0                      # wall time inside outermost compiles [s]
        self.compiles = 0                       # outermost compiles
        self._depth: dict[int, int] = {}
        self._started: dict[int, float] = {}
        self._lock = threading.Lock()

    def on_start(self, event: Any) -> None:
        thread = threading.get_ident()
        with self._lock:
            depth = self._depth.get(thread, 0)
            self._depth[thread] = depth + 1
            if depth:
                return
            self._started[thread] = time.perf_counter()
            first = self.compiles == 0
            self.compiles += 1
        if first and self.announce is not None:
            self.announce(COMPILING_LINE)

    def on_end(self, event: Any) -> None:
        thread = threading.get_ident()
        with self._lock:
            depth = self._depth.get(thread, 1) - 1
            self._depth[thread] = depth
            if depth == 0 and thread in self._started:
                self.seconds += time.perf_counter() - self._started.pop(thread)


def say_on_stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


@contextlib.contextmanager
def watch_compiles(announce: Callable[[str], None] | None = say_on_stderr) -> Iterator[CompileWatch]:
    """A :class:`CompileWatch` listening while the block runs (``announce``: where the one
    line goes, stderr by default; None: count only)."""
    watch = CompileWatch(announce)
    _event.register("numba:compile", watch)
    try:
        yield watch
    finally:
        _event.unregister("numba:compile", watch)
