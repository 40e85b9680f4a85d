"""A campaign end to end: spec -> cached runs on the engine -> one results table.

:func:`run_campaign` computes what the cache lacks and returns the rows of every run in the
spec's order; :func:`write_results` writes them to Parquet (pyarrow) or CSV. A row holds the
run's hash, where it sits in the campaign (grid point, Monte Carlo sample), its full
parameter set (law, gains, scenario, tau, derivative source, duration, every plant
parameter), the outcomes (:data:`~ehs_ros.campaign.runner.METRIC_NAMES`), the pass/fail
flags of the spec's criteria, and the git revision that computed it.
"""

from __future__ import annotations

import csv
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Callable, Sequence

from ..config import ConfigError
from ..laws import get_law
from ..model import PlantParameters
from .engine import Engine, ResultCache, git_revision
from .runner import METRIC_NAMES
from .spec import CampaignSpec, Run

PLANT_COLUMNS = tuple(f"plant.{name}" for name in PlantParameters.__dataclass_fields__)


#: The progress bar's word while the workers start (and, on a first run, compile the loop).
STARTING_WORKERS = "starting the workers (a first run compiles the kernels)"


@dataclass
class CampaignOutcome:
    rows: list[dict[str, Any]]
    computed: int
    cached: int
    missing: int
    wall_s: float
    compute_s: float
    run_cpu_s: float = 0.0           # the workers' process CPU time in the runs computed
    compile_s: float = 0.0           # the longest time a worker spent compiling the kernels (a first run)


def gain_columns(spec: CampaignSpec) -> list[str]:
    names: list[str] = []
    for law in dict.fromkeys(r.config["law"] for r in spec.runs):
        for p in get_law(law).parameters:
            col = f"gain.{law}.{p.name}"
            if col not in names:
                names.append(col)
    return names


def make_row(spec: CampaignSpec, run: Run, entry: dict[str, Any] | None) -> dict[str, Any]:
    c = run.config
    row: dict[str, Any] = {"hash": run.hash, "grid_point": run.grid_point, "mc_sample": run.mc_sample,
                           "law": c["law"], "scenario": c["scenario"], "tau_s": c["tau_s"],
                           "derivative_source": c["derivative_source"], "duration_s": c["duration_s"],
                           "activation_delay_s": c["activation_delay_s"], "window_start_s": c["window_start_s"],
                           "tolerance_m": c["tolerance_m"], "max_substep_s": c["max_substep_s"],
                           "u_max_V": c["u_max_V"]}
    for col in gain_columns(spec):
        _, law, gain = col.split(".", 2)
        row[col] = c["gains"][gain] if law == c["law"] else None
    for name, value in c["plant"].items():
        row[f"plant.{name}"] = value
    outcome = (entry or {}).get("outcome") or {}
    for name in METRIC_NAMES:
        row[name] = outcome.get(name)
    row["error"] = outcome.get("error") if entry else "not run"
    row.update(spec.criteria.evaluate(row))
    row["git_revision"] = (entry or {}).get("git_revision")
    return row


def run_campaign(spec: CampaignSpec, cache: ResultCache, engine_factory: Callable[[], Engine] | None = None,
                 progress: bool = True, runs: Sequence[Run] | None = None,
                 on_result: Callable[[str], None] | None = None) -> CampaignOutcome:
    """Run what ``cache`` lacks of ``runs`` (default: the whole spec) and return every row."""
    started = time.perf_counter()
    runs = list(spec.runs if runs is None else runs)
    unique: dict[str, Run] = {}
    for r in runs:
        unique.setdefault(r.hash, r)
    todo = [(k, r.config) for k, r in unique.items() if k not in cache]
    cached = len(unique) - len(todo)
    revision = git_revision()
    compute_s = 0.0
    compile_s = 0.0
    run_cpu = [0.0]
    if todo:
        engine = (engine_factory or Engine)()
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=len(unique), initial=cached, desc=spec.name, unit="run", file=sys.stderr,
                       dynamic_ncols=True, smoothing=0.1,
                       postfix=STARTING_WORKERS)
        try:
            with engine:
                compile_s = engine.warm_up({c["law"] for _, c in todo}) or 0.0
                if compile_s >= 0.05:
                    line = f"compiling the kernels, first run only: {compile_s:.1f} s in the workers"
                    (getattr(bar, "write", None) or print)(line, file=sys.stderr)
                if bar is not None:     # the rate and ETA from the runs on, not the cluster's start
                    bar.reset(total=len(unique))
                    bar.set_postfix_str("", refresh=False)
                    bar.update(cached)
                t0 = time.perf_counter()

                def store(key: str, outcome: dict[str, Any], timing: dict[str, float]) -> None:
                    cache.put(key, {"config": unique[key].config, "outcome": outcome, "git_revision": revision,
                                    **timing})
                    run_cpu[0] += timing["cpu_s"]
                    if on_result is not None:
                        on_result(key)

                # the bar counts a task's runs at once: one by one, its first refresh saw 1 run
                # after a whole task's time, and showed an ETA of that time per run
                engine.map(todo, store, on_task=None if bar is None else bar.update)
                compute_s = time.perf_counter() - t0
        finally:
            if bar is not None:
                bar.close()
            cache.flush()
    rows = [make_row(spec, r, cache.get(r.hash)) for r in runs]
    missing = sum(1 for r in rows if r["error"] == "not run")
    return CampaignOutcome(rows=rows, computed=len(todo), cached=cached, missing=missing,
                           wall_s=time.perf_counter() - started, compute_s=compute_s, run_cpu_s=run_cpu[0],
                           compile_s=compile_s)


def columns_of(rows: Sequence[dict[str, Any]]) -> list[str]:
    cols: list[str] = []
    for row in rows:
        for k in row:
            if k not in cols:
                cols.append(k)
    return cols


def write_results(rows: Sequence[dict[str, Any]], path_stem: Path, fmt: str = "auto") -> Path:
    """Parquet (``<stem>.parquet``) when pyarrow is importable (or fmt='parquet'), else CSV."""
    if fmt not in ("auto", "parquet", "csv"):
        raise ConfigError(f"--format={fmt!r}: allowed: auto, parquet, csv")
    cols = columns_of(rows)
    if fmt in ("auto", "parquet"):
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            if fmt == "parquet":
                raise ConfigError("--format=parquet: pyarrow is not installed (pip install pyarrow)") from None
        else:
            path = path_stem.with_suffix(".parquet")
            table = pa.table({c: [r.get(c) for r in rows] for c in cols})
            pq.write_table(table, path)
            return path
    path = path_stem.with_suffix(".csv")
    with path.open("w", newline="", encoding="utf-8") as stream:
        writer = csv.DictWriter(stream, fieldnames=cols)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    return path


#: Columns of identifiers: kept as text when a CSV is read back, whatever they look like.
TEXT_COLUMNS = frozenset({"hash", "git_revision"})


def read_results(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a results file written by :func:`write_results` (Parquet or CSV)."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq
        return pq.read_table(path).to_pylist()
    with path.open("r", encoding="utf-8") as stream:
        rows = list(csv.DictReader(stream))
    out = []
    for r in rows:
        conv: dict[str, Any] = {}
        for k, v in r.items():
            if v == "":
                conv[k] = None
                continue
            if k in TEXT_COLUMNS:          # "3e2270693976" is a revision, not 3e2270693976
                conv[k] = v
                continue
            try:
                conv[k] = int(v) if v.lstrip("-").isdigit() else float(v)
            except ValueError:
                conv[k] = {"True": True, "False": False}.get(v, v)
        out.append(conv)
    return out


def success_rates(rows: Sequence[dict[str, Any]]) -> dict[str, tuple[int, int]]:
    """law -> (passed, total)."""
    out: dict[str, list[int]] = {}
    for r in rows:
        acc = out.setdefault(r["law"], [0, 0])
        acc[0] += bool(r.get("passed"))
        acc[1] += 1
    return {k: (v[0], v[1]) for k, v in out.items()}


def finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
