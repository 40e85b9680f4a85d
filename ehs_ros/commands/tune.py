"""``ehs-ros tune LAW --scenario N``: tune a law's gains for a stated criterion under the valve limit."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .. import preflight
from ..config import ConfigError
from ..validation import STUDY_SAMPLING_PERIOD_S, check_int

NAME = "tune"
HELP = "tune a law's gains on a scenario and write a gains file"
DESCRIPTION = ("Tune a law's gains (differential evolution, scipy) for J = mean|e| over the scenario's window + "
               "weight * total variation of u, under the valve limit, through the campaign engine. Writes a "
               "gains file (ROS 2 params YAML) for the controller node, reproduce and run.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..campaign.tune import DEFAULT_WEIGHT, TUNABLE_LAWS
    p.add_argument("law", help=f"law to tune ({', '.join(TUNABLE_LAWS)})")
    p.add_argument("--scenario", default="2", help="scenario id of msgs_config/scenarios.yaml (default 2)")
    p.add_argument("--duration", type=float, default=2.0, help="simulated time per evaluation [s] (default 2)")
    p.add_argument("--tau", type=float, default=STUDY_SAMPLING_PERIOD_S,
                   help=f"control period [s] (default {STUDY_SAMPLING_PERIOD_S:g})")
    p.add_argument("--weight", type=float, default=DEFAULT_WEIGHT,
                   help=f"weight of TV(u) in J [m/(V/s)] (default {DEFAULT_WEIGHT:g})")
    p.add_argument("--valve-limit", type=float, default=100.0, help="valve limit: alpha <= it, |u| clamped to it [V]")
    p.add_argument("--derivative-source", default="ideal", help="ideal | model | differentiator (default ideal)")
    p.add_argument("--params-file", type=Path, default=None,
                   help="starting gains: a controller params YAML (default msgs_config/controllers.yaml, the paper's)")
    p.add_argument("--maxiter", type=int, default=12, help="differential-evolution generations (default 12)")
    p.add_argument("--popsize", type=int, default=6, help="population per gain (default 6)")
    p.add_argument("--seed", type=int, default=0, help="optimizer seed (default 0)")
    p.add_argument("--out", type=Path, default=None, help="gains file (default out/tune/<law>-s<scenario>.params.yaml)")
    p.add_argument("--json", type=Path, default=None, help="also write start/tuned metrics as JSON here")
    p.add_argument("--cache", type=Path, default=Path("out/tune/cache"), help="run cache (default out/tune/cache)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (default: a local cluster)")
    p.add_argument("--workers", type=int, default=None, help="local cluster worker processes (default: every core)")
    p.add_argument("--batch", type=int, default=None,
                   help="runs per Dask task (default: a generation's candidates in tasks sized by work, like "
                        "campaign's; the result does not depend on it)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    preflight.add_force_argument(p)


def run(args: argparse.Namespace) -> int:
    from ..campaign.engine import Engine, ResultCache
    from ..campaign.tune import TuneProblem, params_yaml, tune
    from ..laws import gains_from_params_file

    check_int("--maxiter", args.maxiter, minimum=1, maximum=10_000)
    check_int("--popsize", args.popsize, minimum=2, maximum=10_000)
    check_int("--seed", args.seed, minimum=0, maximum=2**32 - 1)     # numpy's seed range
    start = {}
    if args.params_file is not None:
        _, by_law = gains_from_params_file(args.params_file)
        if args.law not in by_law:
            raise ConfigError(f"--params-file {args.params_file}: holds no gains of {args.law}")
        start = by_law[args.law]
    problem = TuneProblem(law=args.law, scenario_id=args.scenario, duration_s=args.duration, tau_s=args.tau,
                          weight=args.weight, valve_limit_V=args.valve_limit,
                          derivative_source=args.derivative_source, start_gains=start)
    from ..control import DERIVATIVE_SOURCES
    if args.derivative_source not in DERIVATIVE_SOURCES:
        raise ConfigError(f"--derivative-source={args.derivative_source!r}: allowed: {', '.join(DERIVATIVE_SOURCES)}")
    steps = problem.duration_s / problem.tau_s      # one evaluation (a 1e300 s one ran forever)
    preflight.check_work(steps, f"--duration={problem.duration_s:g} s at --tau={problem.tau_s:g} s, one evaluation")
    if problem.start_note:
        print(f"tune: {problem.start_note}", file=sys.stderr)
    out = preflight.output_file(args.out or Path("out/tune") / f"{args.law}-s{problem.scenario.id}.params.yaml",
                                "--out", force=args.force)    # before the work, like --json
    if args.json is not None:
        preflight.output_file(args.json, "--json", force=args.force)
    cache = ResultCache(args.cache)
    engine = Engine(scheduler=args.scheduler, workers=args.workers, batch=args.batch)
    bar = None
    if not args.no_progress:
        from tqdm import tqdm
        bar = tqdm(total=args.maxiter, desc=f"tune {args.law}", unit="generation", file=sys.stderr)
    t0 = time.perf_counter()
    try:
        with engine:
            result = tune(problem, engine, cache, maxiter=args.maxiter, popsize=args.popsize, seed=args.seed,
                          progress=bar)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    command = " ".join(["ehs-ros", NAME, *(sys.argv[2:] if sys.argv[1:2] == [NAME] else [])])
    preflight.write_results(out, params_yaml(result, command), "gains file")
    for label, ev in (("start", result.start), ("tuned", result.best)):
        m = ev.outcome
        print(f"{label:<6} J = {ev.criterion_m:.4g} m  mean|e| = {m['mean_abs_error_m']:.4g} m  "
              f"TV(u) = {m['u_total_variation_per_s']:.4g} V/s  max|u| = {m['max_abs_u_V']:.4g} V  "
              f"gains {json.dumps({k: float(f'{v:.6g}') for k, v in ev.gains.items()})}")
    print(f"{result.evaluations} runs ({result.generations} generations) in {wall:.1f} s; wrote {out}")
    if args.json is not None:
        preflight.write_results(args.json, json.dumps({
            "law": args.law, "scenario": problem.scenario.id, "duration_s": problem.duration_s, "tau_s": problem.tau_s,
            "weight_m_per_V_per_s": problem.weight, "valve_limit_V": problem.valve_limit_V,
            "start": {"gains": result.start.gains, "criterion_m": result.start.criterion_m,
                      "metrics": result.start.outcome},
            "tuned": {"gains": result.best.gains, "criterion_m": result.best.criterion_m,
                      "metrics": result.best.outcome},
            "evaluations": result.evaluations, "wall_s": wall}, indent=2) + "\n", "metrics JSON")
    return 0
