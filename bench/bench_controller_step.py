#!/usr/bin/env python3
"""The controller's step: Controller.step (the dispatcher at every call) against the step bound
once (ehs_ros.loop.controller_step.bound_step, what the controller node calls), in a tight
loop and inside the node.

- tight loop: ``--calls`` steps of each, ``--repeats`` times, per law; median ns per call;
- in the node (``--node``): a lockstep run of the controller and plant processes with a
  listener in this process (bench_lockstep.run_once with listen), the diagnostics column
  ``compute_s`` (the node's own wall time of the step) p50 / p99. Target <= 5 us.

    PYTHONPATH=. .venv/bin/python bench/bench_controller_step.py --node

Prints the load average beside the numbers (a shared 2-core VM: medians, not single runs).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ehs_ros.control import Controller, ControllerSettings  # noqa: E402
from ehs_ros.laws import law_names  # noqa: E402
from ehs_ros.loop.controller_step import bound_step  # noqa: E402
from ehs_ros.model import PlantParameters  # noqa: E402


def per_call_ns(step, calls: int, repeats: int) -> float:
    meas = np.array([0.01, 0.0, 5e6, 5e6, 0.0])
    rates = []
    for _ in range(repeats):
        start = time.perf_counter_ns()
        for i in range(calls):
            step(i * 1e-3, meas)
        rates.append((time.perf_counter_ns() - start) / calls)
    return statistics.median(rates)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=50_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--node", action="store_true", help="also measure inside the node (a lockstep run)")
    parser.add_argument("--duration", type=float, default=5.0, help="--node: simulated seconds (default 5)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    plant = PlantParameters.from_yaml("plant_table1.yaml")
    print(f"controller step: {args.calls} calls x {args.repeats}; load average {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} cores", flush=True)
    report: dict = {"bench": "controller_step", "tight_loop_ns": {}}
    for law in law_names():
        settings = ControllerSettings(law=law)
        dispatched = Controller(settings, plant)
        dispatched.step(0.0, np.zeros(5))
        bound = bound_step(Controller(settings, plant))
        a = per_call_ns(dispatched.step, args.calls, args.repeats)
        b = per_call_ns(bound, args.calls, args.repeats)
        report["tight_loop_ns"][law] = {"controller_step": a, "bound_step": b}
        print(f"  {law:17s} Controller.step {a:7.0f} ns   bound step {b:6.0f} ns   ({a / b:.1f}x)", flush=True)
    if args.node:
        from bench_lockstep import run_once

        r = run_once("events", "optimal_reaching", "ideal", 1e-3, args.duration, True, 120.0)
        report["in_node_compute_us"] = r.get("compute_us")
        c = r.get("compute_us") or {}
        print(f"  in the node (lockstep, {r['steps']} steps, diagnostics compute_s): "
              f"p50 {c.get('p50', float('nan')):.2f} us, "
              f"p99 {c.get('p99', float('nan')):.2f} us", flush=True)
    report["load_average_1min"] = os.getloadavg()[0]
    print(f"load average {report['load_average_1min']:.2f}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
