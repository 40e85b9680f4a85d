"""Running a campaign's runs on Dask (a LocalCluster of this machine, or a cluster's scheduler).

One code path: :class:`Engine` opens a ``dask.distributed`` Client, either on a
``LocalCluster`` of ``workers`` single-threaded worker processes (default: every core) or on
a running scheduler (``tcp://host:8786``), warms the compiled loop up once per worker
process, and maps :func:`ehs_ros.campaign.runner.run_batch` over the runs with a bounded
number of tasks in flight (a million-run campaign does not flood the scheduler).

:class:`ResultCache` keeps one small JSON file per finished run, named by the run's hash
and written atomically (temporary file + rename) by the client as each task returns: an
interrupted campaign, a killed client or a killed worker loses no finished run, and the
next invocation computes only what is missing. Dask reschedules the tasks of a worker that
dies; its finished tasks were already stored.
"""

from __future__ import annotations

import json
import logging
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

DEFAULT_BATCH = 4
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
        self.dir = Path(directory)
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cache directory {str(self.dir)!r}: cannot create it ({exc.strerror})") from None
        if not os.access(self.dir, os.W_OK):
            raise ConfigError(f"cache directory {str(self.dir)!r}: not writable")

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
        target.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(target, json.dumps(dict(entry, hash=key), sort_keys=True, allow_nan=False),
                          prefix=f".{key}.")

    def __contains__(self, key: str) -> bool:
        return self.get(key) is not None


class Engine:
    """A Dask client: ``scheduler`` (``tcp://host:8786``) or a LocalCluster of ``workers``."""

    def __init__(self, scheduler: str | None = None, workers: int | None = None, batch: int = DEFAULT_BATCH,
                 in_flight_per_worker: int = 4):
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise ConfigError(f"--workers={workers!r}: must be an integer >= 1")
        if scheduler is not None and workers is not None:
            raise ConfigError("--workers applies to the local cluster; with --scheduler the cluster's workers run")
        if scheduler is not None and not (isinstance(scheduler, str) and "://" in scheduler):
            raise ConfigError(f"--scheduler={scheduler!r}: give an address like tcp://host:8786")
        if not (isinstance(batch, int) and batch >= 1):
            raise ConfigError(f"--batch={batch!r}: must be an integer >= 1")
        self.scheduler = scheduler
        self.workers = workers if workers is not None else (len(os.sched_getaffinity(0)) or 1)
        self.batch = batch
        self.in_flight_per_worker = in_flight_per_worker
        self.client: Client | None = None
        self.cluster: LocalCluster | None = None
        self._warm: set[str] = set()

    def __enter__(self) -> Engine:
        from dask.distributed import Client, LocalCluster
        if self.scheduler is not None:
            try:
                self.client = Client(self.scheduler, timeout="30s")
            except (OSError, TimeoutError) as exc:
                raise ConfigError(f"--scheduler={self.scheduler!r}: cannot connect ({exc})") from None
        else:
            self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                        dashboard_address=":0", silence_logs=logging.ERROR,
                                        env=dict(SINGLE_THREADED_ENV))
            self.client = Client(self.cluster)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.client = self.cluster = None

    def n_workers(self) -> int:
        return max(1, len(self.client.scheduler_info(n_workers=-1)["workers"])) if self.client else self.workers

    def _connected(self) -> Client:
        if self.client is None:
            raise RuntimeError("Engine: not connected; use it as a context manager (with Engine(...) as engine)")
        return self.client

    def worker_pids(self) -> dict[str, int]:
        return self._connected().run(os.getpid)

    def warm_up(self, laws: Iterable[str]) -> None:
        """Compile the loop for ``laws`` once in every worker process now connected."""
        laws = sorted(set(laws) - self._warm)
        if laws:
            self._connected().run(warm_up, laws)
            self._warm.update(laws)

    def map(self, items: Sequence[tuple[str, Mapping[str, Any]]],
            on_result: Callable[[str, dict[str, Any], dict[str, float]], None]) -> None:
        """Run every (hash, config) of ``items``; ``on_result(hash, outcome, timing)`` is called
        in the client as each finishes (in completion order)."""
        from dask.distributed import as_completed
        batches = [list(items[i:i + self.batch]) for i in range(0, len(items), self.batch)]
        if not batches:
            return
        limit = max(2, self.in_flight_per_worker * self.n_workers())
        pending = iter(batches)
        client = self._connected()
        submitted = []
        for _ in range(min(limit, len(batches))):
            submitted.append(client.submit(run_batch, next(pending), pure=False))
        queue = as_completed(submitted)
        for future in queue:
            results = future.result()
            future.release()
            for key, outcome, timing in results:
                on_result(key, outcome, timing)
            nxt = next(pending, None)
            if nxt is not None:
                queue.add(client.submit(run_batch, nxt, pure=False))
