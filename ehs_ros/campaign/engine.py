"""Running a campaign's runs on Dask (a LocalCluster of this machine, or a cluster's scheduler).

One code path: :class:`Engine` opens a ``dask.distributed`` Client, either on a
``LocalCluster`` of ``workers`` single-threaded worker processes (default: every core) or on
a running scheduler (``tcp://host:8786``), warms the compiled loop up once per worker
process, and maps :func:`ehs_ros.campaign.runner.run_batch` over the runs with a bounded
number of tasks in flight (a million-run campaign does not flood the scheduler).

Tasks are sized by work, not by a fixed count (unless ``batch`` is given): each task holds
runs worth about :data:`TASK_COST` plant substeps (~1 s of one core), and towards the end of
the campaign the tasks shrink (guided self-scheduling: at most the remaining work over
``GUIDED_FACTOR`` x workers), down to one run, so the workers finish together. Every Dask
task costs milliseconds of CPU in the scheduler, the client and the worker; on a machine whose
every core runs a worker that CPU is taken from the workers, so few large tasks matter
(measured: docs/lab/2026-12-15-performance.md). The local
cluster also runs with Dask's statistical profiler off and its monitors at a slower pace
(:data:`LOCAL_CLUSTER_CONFIG`): they cost a few % of every core for nothing a campaign uses.

:class:`ResultCache` keeps one small JSON file per finished run, named by the run's hash
and written atomically (temporary file + rename) by the client as each task returns: an
interrupted campaign, a killed client or a killed worker loses no finished task's runs, and the
next invocation computes only what is missing. Dask reschedules the tasks of a worker that
dies; its finished tasks were already stored. The files are not fsynced one by one (that cost
the client CPU per run): a killed process loses nothing (the data is in the
kernel's page cache), a power loss may lose the last entries, and a torn entry is refused
by :meth:`ResultCache.get` and recomputed. :meth:`ResultCache.flush` makes the entries
written so far durable (once, at the end of a campaign or a tuning, interrupted or not).
"""

from __future__ import annotations

import json
import logging
import math
import os
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING, Any
from collections.abc import Callable, Iterable, Mapping, Sequence

from .._atomic import write_text_atomic
from ..config import ConfigError
from .runner import run_batch, warm_up

if TYPE_CHECKING:
    from dask.distributed import Client, LocalCluster

#: Plant substeps (control periods x RK4 substeps per period) a task holds at most: about a
#: second of one core. A killed worker loses at most its task in progress.
TASK_COST = 10_000_000
#: The most worker processes a local cluster may start (more on one machine is a typo, not a plan).
MAX_LOCAL_WORKERS = 256
#: Guided self-scheduling: a task holds at most the remaining work / (this x workers).
GUIDED_FACTOR = 2
#: Dask settings of the local cluster (its scheduler, nannies and workers): no statistical
#: profiler (a 10 ms callback in every worker's event loop; nothing reads it, no dashboard),
#: the memory monitors, event-loop ticks and system monitor at a slower pace.
LOCAL_CLUSTER_CONFIG = {"distributed.worker.profile.enabled": False,
                        "distributed.worker.memory.monitor-interval": "1s",
                        "distributed.admin.tick.interval": "1s",
                        "distributed.admin.system-monitor.interval": "5s",
                        "distributed.scheduler.work-stealing": False}
# A worker process is one core: no library thread pools on top of it (numba's threading
# layer, OpenMP, BLAS). The campaign's kernels are serial; these keep an import from
# starting a pool of threads per worker that would oversubscribe the cores.
SINGLE_THREADED_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                       "MKL_NUM_THREADS": "1"}


def git_revision() -> str:
    """``git describe --always --dirty`` of the package's checkout, else 'unknown'."""
    root = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty", "--abbrev=12"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


class ResultCache:
    """One JSON file per finished run: ``<dir>/<hash[:2]>/<hash>.json``."""

    def __init__(self, directory: str | Path):
        self.dir = Path(os.path.abspath(directory))     # absolute: no getcwd per entry written
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cache directory {str(directory)!r}: cannot create it ({exc.strerror})") from None
        if not os.access(self.dir, os.W_OK):
            raise ConfigError(f"cache directory {str(directory)!r}: not writable")
        self._unflushed = False

    def path(self, key: str) -> Path:
        return self.dir / key[:2] / f"{key}.json"

    def get(self, key: str) -> dict[str, Any] | None:
        try:
            with self.path(key).open("r", encoding="utf-8") as stream:
                entry = json.load(stream)
        except (OSError, ValueError):
            return None            # missing, or a torn file from a crash: rerun it
        return entry if isinstance(entry, dict) and entry.get("hash") == key and "outcome" in entry else None

    def put(self, key: str, entry: Mapping[str, Any]) -> None:
        target = self.path(key)
        text = json.dumps(dict(entry, hash=key), sort_keys=True, allow_nan=False)
        try:
            write_text_atomic(target, text, prefix=f".{key}.", fsync=False)
        except FileNotFoundError:      # its directory <hash[:2]> is not there yet (or was removed)
            target.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomic(target, text, prefix=f".{key}.", fsync=False)
        self._unflushed = True

    def flush(self) -> None:
        """Make every entry written so far durable (one ``syncfs`` of the cache's file system
        where the platform has it, else ``sync``); a no-op when nothing was written."""
        if not self._unflushed:
            return
        fd = os.open(self.dir, os.O_RDONLY)
        try:
            _syncfs(fd)
        finally:
            os.close(fd)
        self._unflushed = False

    def __contains__(self, key: str) -> bool:
        return self.get(key) is not None


def _syncfs(fd: int) -> None:
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.syncfs(fd) == 0:
            return
    except (OSError, AttributeError):
        pass
    os.sync()


def run_cost(config: Mapping[str, Any]) -> int:
    """The work of one run in plant substeps (control periods x RK4 substeps per period), the
    measure tasks are sized by; 1 for a configuration it cannot read (it fails at once)."""
    try:
        tau = float(config["tau_s"])
        periods = round(float(config["duration_s"]) / tau)
        substeps = max(1, math.ceil(tau / float(config["max_substep_s"]) - 1e-9))
    except (KeyError, TypeError, ValueError, ZeroDivisionError, OverflowError):
        return 1
    return max(1, periods * substeps)


def plan_batches(costs: Sequence[int], workers: int, batch: int | None = None, task_cost: int = TASK_COST,
                 guided_factor: int = GUIDED_FACTOR) -> list[int]:
    """The sizes (runs per task, in order) of the tasks over runs of ``costs``: ``batch`` runs
    each when given, else runs worth up to ``task_cost`` per task and at most the remaining
    cost / (``guided_factor`` x ``workers``), at least one run. Sums to ``len(costs)``."""
    n = len(costs)
    if batch is not None:
        return [min(batch, n - i) for i in range(0, n, batch)]
    sizes: list[int] = []
    remaining = sum(costs)
    i = 0
    while i < n:
        limit = min(task_cost, remaining / (guided_factor * max(1, workers)))
        j, acc = i, 0
        while j < n and (j == i or acc + costs[j] <= limit):
            acc += costs[j]
            j += 1
        sizes.append(j - i)
        remaining -= acc
        i = j
    return sizes


class Engine:
    """A Dask client: ``scheduler`` (``tcp://host:8786``) or a LocalCluster of ``workers``."""

    def __init__(self, scheduler: str | None = None, workers: int | None = None, batch: int | None = None,
                 in_flight_per_worker: int = 4):
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                    or not 1 <= workers <= MAX_LOCAL_WORKERS):
            raise ConfigError(f"--workers={workers!r}: must be an integer in [1, {MAX_LOCAL_WORKERS}] "
                              "(worker processes of this machine)")
        if scheduler is not None and workers is not None:
            raise ConfigError("--workers applies to the local cluster; with --scheduler the cluster's workers run")
        if scheduler is not None and not (isinstance(scheduler, str) and "://" in scheduler):
            raise ConfigError(f"--scheduler={scheduler!r}: give an address like tcp://host:8786")
        if batch is not None and (isinstance(batch, bool) or not isinstance(batch, int) or batch < 1):
            raise ConfigError(f"--batch={batch!r}: must be an integer >= 1 (or absent: tasks sized by work)")
        self.scheduler = scheduler
        self.workers = workers if workers is not None else (len(os.sched_getaffinity(0)) or 1)
        self.batch = batch
        self.in_flight_per_worker = in_flight_per_worker
        self.client: Client | None = None
        self.cluster: LocalCluster | None = None
        self._config: Any = None
        self._warm: set[str] = set()

    def __enter__(self) -> Engine:
        from dask.distributed import Client, LocalCluster
        if self.scheduler is not None:
            try:
                self.client = Client(self.scheduler, timeout="30s")
            except (OSError, TimeoutError) as exc:
                raise ConfigError(f"--scheduler={self.scheduler!r}: cannot connect ({exc})") from None
        else:
            import dask
            # set for the cluster's lifetime: the in-process scheduler and nannies read it,
            # the nannies hand it to the worker processes they start (and restart)
            self._config = dask.config.set(LOCAL_CLUSTER_CONFIG)
            try:
                self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                            dashboard_address=":0", silence_logs=logging.ERROR,
                                            env=dict(SINGLE_THREADED_ENV))
                self.client = Client(self.cluster)
            except BaseException:
                self.__exit__()
                raise
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            if self.client is not None:
                self.client.close()
            if self.cluster is not None:
                self.cluster.close()
        finally:
            self.client = self.cluster = None
            if self._config is not None:
                self._config.__exit__(None, None, None)
                self._config = None

    def n_workers(self) -> int:
        return max(1, len(self.client.scheduler_info(n_workers=-1)["workers"])) if self.client else self.workers

    def _connected(self) -> Client:
        if self.client is None:
            raise RuntimeError("Engine: not connected; use it as a context manager (with Engine(...) as engine)")
        return self.client

    def worker_pids(self) -> dict[str, int]:
        return self._connected().run(os.getpid)

    def warm_up(self, laws: Iterable[str]) -> float:
        """Load (or compile) the loop for ``laws`` once in every worker process now connected;
        returns the longest time a worker spent compiling [s] (0 when every one loaded it)."""
        laws = sorted(set(laws) - self._warm)
        compile_s = 0.0
        if laws:
            compile_s = max(self._connected().run(warm_up, laws).values(), default=0.0)
            self._warm.update(laws)
        return compile_s

    def map(self, items: Sequence[tuple[str, Mapping[str, Any]]],
            on_result: Callable[[str, dict[str, Any], dict[str, float]], None],
            on_task: Callable[[int], None] | None = None) -> None:
        """Run every (hash, config) of ``items``; ``on_result(hash, outcome, timing)`` is called
        in the client as each task returns (in completion order), for each of its runs, then
        ``on_task(number of its runs)`` once (a progress bar counts a task's runs at once)."""
        from dask.distributed import as_completed
        if not items:
            return
        client = self._connected()
        workers = self.n_workers()
        sizes = plan_batches([run_cost(c) for _, c in items], workers, self.batch)
        starts = [0]
        for size in sizes:
            starts.append(starts[-1] + size)
        pending = iter(list(items[a:b]) for a, b in zip(starts, starts[1:]))
        limit = max(2, self.in_flight_per_worker * workers)
        submitted = []
        for _ in range(min(limit, len(sizes))):
            submitted.append(client.submit(run_batch, next(pending), pure=False))
        queue = as_completed(submitted)
        for future in queue:
            results = future.result()
            future.release()
            for key, outcome, timing in results:
                on_result(key, outcome, timing)
            if on_task is not None:
                on_task(len(results))
            nxt = next(pending, None)
            if nxt is not None:
                queue.add(client.submit(run_batch, nxt, pure=False))
