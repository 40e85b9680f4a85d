#!/usr/bin/env python3
"""The paper's gains against tuned gains, for the three 3-SMC laws on both scenarios.

    .venv/bin/python bench/tune_table.py [--duration 2] [--tau 1e-5] [--weights 1e-14,0]
                                         [--maxiter 30] [--popsize 8] [--out out/tune_table]

For each weight of the criterion J = mean|e| + weight*TV(u) (ehs_ros.campaign.tune), each
scenario and each law: tune from the paper's gains (msgs_config/controllers.yaml) on a
``--duration`` s horizon, then evaluate the paper's and the tuned gains on the scenario's
full 20 s (same engine, same runner). Writes the gains files, a JSON and a Markdown table.
A study script, not a test: it takes minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from ehs_ros.campaign.engine import Engine, ResultCache  # noqa: E402
from ehs_ros.campaign.tune import TuneProblem, params_yaml, tune, _EngineMap  # noqa: E402

LAWS = ("levant", "quasi_continuous", "optimal_reaching")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--tau", type=float, default=1e-5)
    ap.add_argument("--weights", default="1e-14,0")
    ap.add_argument("--maxiter", type=int, default=30)
    ap.add_argument("--popsize", type=int, default=8)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", type=Path, default=Path("out/tune_table"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    cache = ResultCache(args.out / "cache")
    weights = [float(w) for w in args.weights.split(",")]
    rows = []
    t0 = time.perf_counter()
    with Engine(workers=args.workers, batch=1) as engine:
        for weight in weights:
            for sid in ("1", "2"):
                for law in LAWS:
                    problem = TuneProblem(law=law, scenario_id=sid, duration_s=args.duration, tau_s=args.tau,
                                          weight=weight)
                    t1 = time.perf_counter()
                    result = tune(problem, engine, cache, maxiter=args.maxiter, popsize=args.popsize, seed=0)
                    name = f"{law}-s{sid}-w{weight:g}.params.yaml"
                    (args.out / name).write_text(params_yaml(result, f"bench/tune_table.py ({law}, scenario {sid})"))
                    full = TuneProblem(law=law, scenario_id=sid, duration_s=20.0, tau_s=args.tau, weight=weight)
                    start_full, best_full = _EngineMap(full, engine, cache).evaluate(
                        [result.start.gains, result.best.gains])
                    row = {"weight": weight, "scenario": sid, "law": law, "evaluations": result.evaluations,
                           "wall_s": time.perf_counter() - t1,
                           "paper": {"gains": result.start.gains, "J_m": result.start.criterion_m,
                                     "short": result.start.outcome, "full_J_m": start_full.criterion_m,
                                     "full": start_full.outcome},
                           "tuned": {"gains": result.best.gains, "J_m": result.best.criterion_m,
                                     "short": result.best.outcome, "full_J_m": best_full.criterion_m,
                                     "full": best_full.outcome}}
                    rows.append(row)
                    print(f"w={weight:g} s{sid} {law:<17} J paper {result.start.criterion_m:.3g} -> tuned "
                          f"{result.best.criterion_m:.3g} m ({result.evaluations} runs, {row['wall_s']:.0f} s); "
                          f"20 s: mean|e| {start_full.outcome['mean_abs_error_m']:.3g} -> "
                          f"{best_full.outcome['mean_abs_error_m']:.3g} m", flush=True)
                    (args.out / "tune_table.json").write_text(json.dumps(
                        {"rows": rows, "duration_s": args.duration, "tau_s": args.tau, "maxiter": args.maxiter,
                         "popsize": args.popsize, "load_average": os.getloadavg(),
                         "wall_s": time.perf_counter() - t0}, indent=2))
    print(f"total {time.perf_counter() - t0:.0f} s, load {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
