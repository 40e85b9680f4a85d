"""``ehs-ros campaign SPEC.yaml``: a robustness campaign (grid and/or seeded Monte Carlo) on Dask."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from .. import preflight
from .._atomic import write_text_atomic
from ..config import ConfigError
from ._timing import total_line

NAME = "campaign"
#: What a campaign writes into --out besides its cache (results: .parquet or .csv).
OUTPUT_FILES = ("campaign.json", "results.parquet", "results.csv", "report.html")
HELP = "run a robustness campaign over laws, gains, plant parameters"
DESCRIPTION = ("Run a robustness campaign over laws, gains, tau, derivative source, scenario and plant "
               "parameters (a grid and/or a seeded Monte Carlo) on a local Dask cluster or a cluster's "
               "scheduler. Every run is cached; the results go into Parquet/CSV and an HTML report.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", type=Path, help="campaign spec (YAML; example: msgs_config/campaign.example.yaml)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default out/campaign/<spec name>)")
    p.add_argument("--cache", type=Path, default=None, help="result cache directory (default <out>/cache)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://host:8786 "
                   "(default: a LocalCluster of this machine)")
    p.add_argument("--workers", type=int, default=None, help="local cluster worker processes (default: every core)")
    p.add_argument("--batch", type=int, default=None,
                   help="runs per Dask task (default: tasks sized by work, ~1 s of a core each, shrinking "
                        "towards the end so the workers finish together)")
    p.add_argument("--format", default="auto", choices=("auto", "parquet", "csv"),
                   help="results file format (auto: Parquet if pyarrow is installed, else CSV)")
    p.add_argument("--only", default=None, metavar="HASH",
                   help="re-run one run of the spec alone (hash or a unique prefix), in this process, and keep "
                        "and record every sample: a bag (readable by ehs-ros evaluate), series.npz, a figure "
                        "and metrics.json under <out>/only-<hash>/")
    p.add_argument("--dry-run", action="store_true", help="validate the spec and print the plan, run nothing")
    p.add_argument("--no-report", action="store_true", help="skip the HTML report")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    preflight.add_force_argument(p)


def run(args: argparse.Namespace) -> int:
    from ..campaign.engine import Engine, ResultCache
    from ..campaign.runner import core_fingerprint
    from ..campaign.spec import load_spec
    from ..campaign.study import run_campaign, success_rates, write_results

    spec = load_spec(args.spec, fingerprint=core_fingerprint())
    out = args.out or preflight.contained("out/campaign", spec.name, option=f"{args.spec}: name")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out={str(out)!r}: cannot create it ({exc.strerror})") from None
    if args.only is not None:
        from ..campaign.single import rerun_one
        run_ = spec.by_hash(args.only)
        only_dir = preflight.contained(out, f"only-{run_.hash}", option="--only")
        preflight.refuse_existing(only_dir, "--only", args.force)
        target = rerun_one(spec, run_, only_dir)
        print(f"re-ran {run_.hash} ({run_.config['law']}, scenario {run_.config['scenario']}): {target} "
              f"(bag: {target / 'bag'})")
        return 0
    if not args.dry_run:   # the cache is kept and added to (a re-run resumes); former results are not replaced
        preflight.output_dir(out, "--out", files=OUTPUT_FILES, force=args.force)
    cache = ResultCache(args.cache or out / "cache")
    engine_factory = lambda: Engine(scheduler=args.scheduler, workers=args.workers, batch=args.batch)  # noqa: E731
    engine_factory()                       # check the engine options before anything runs
    n_unique = len({r.hash for r in spec.runs})
    print(f"campaign {spec.name}: {len(spec.runs)} runs ({n_unique} distinct), "
          f"{sum(1 for r in spec.runs if r.hash in cache)} already in the cache {cache.dir}")
    if args.dry_run:
        return 0
    interrupted = False
    try:
        outcome = run_campaign(spec, cache, engine_factory, progress=not args.no_progress)
    except KeyboardInterrupt:
        interrupted = True
        outcome = run_campaign(spec, cache, engine_factory=None, progress=False, runs=[
            r for r in spec.runs if r.hash in cache])
    rows = outcome.rows
    results = write_results(rows, out / "results", args.format)
    summary = {"spec": str(args.spec), "name": spec.name, "runs": len(spec.runs), "computed": outcome.computed,
               "cached": outcome.cached, "complete": not interrupted and outcome.missing == 0,
               "wall_s": outcome.wall_s, "compute_s": outcome.compute_s, "results": str(results),
               "criteria": spec.criteria.describe(),
               "success_rate": {law: {"passed": p, "total": n} for law, (p, n) in success_rates(rows).items()}}
    report = None
    if not args.no_report and rows:
        from ..campaign.report import write_report
        report = write_report(spec, rows, out / "report.html", spec_path=args.spec, out_dir=args.out)
        summary["report"] = str(report)
    write_text_atomic(out / "campaign.json", json.dumps(summary, indent=2) + "\n", mode=0o644)
    for law, (p, n) in success_rates(rows).items():
        print(f"  {law:<17} passed {p}/{n} ({100.0 * p / n if n else math.nan:.1f} %)")
    print(f"{outcome.computed} computed, {outcome.cached} from the cache, {outcome.wall_s:.1f} s wall for the "
          f"runs (the workers' start included); wrote {results}" + (f", {report}" if report else ""))
    print(total_line(outcome.compile_s, " in the workers", campaign=outcome.wall_s))
    if interrupted:
        print(f"ehs-ros campaign: interrupted; {len(rows)} of {len(spec.runs)} runs done, run the same command "
              "again with --force to resume (the cache keeps every finished run)", file=sys.stderr)
        return 130
    return 0
