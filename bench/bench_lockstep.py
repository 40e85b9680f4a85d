#!/usr/bin/env python3
"""Lockstep closed loop across processes: steps per wall-clock second.

Starts the controller (lockstep) and the plant (lockstep, duration_s, exit_when_done) as two
processes on a private ROS domain and topic prefix, for each executor kind asked for,
``--repeats`` times, and reads the plant's own measurement from its 'done' log line (wall time from publishing
sample 0 to publishing the last sample, so process start-up and numba loading are
excluded). Reports the median and range of steps/s. Target >= 2,000, goal 5,000.

    PYTHONPATH=. .venv/bin/python bench/bench_lockstep.py --duration 10 --repeats 3

The machine is shared: run it a few times and look at the medians, not single runs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from ehs_ros.nodes._harness import Listener  # noqa: E402
from ehs_ros.nodes.controller import DIAGNOSTIC_FIELDS  # noqa: E402

DONE = re.compile(r"done: t = (\S+) s after (\d+) steps .* in ([0-9.]+) s wall \((\d+) steps/s\)")


def run_once(executor: str, law: str, source: str, tau_s: float, duration_s: float, listen: bool,
             timeout_s: float) -> dict:
    controller_params = {"law": law, "tau_s": tau_s, "derivative_source": source, "executor": executor}
    plant_params = {"tau_s": tau_s, "duration_s": duration_s, "exit_when_done": True, "executor": executor,
                    "wait_for_subscribers": 2 if listen else 1}
    listener = Listener(topics=("joint_state", "diagnostics") if listen else ())
    controller = listener.node_process("controller", controller_params).start()
    plant = None
    try:
        if not controller.wait_for_output("lockstep controller", timeout_s):
            raise RuntimeError(f"controller did not start:\n{controller.output()}")
        plant = listener.node_process("plant", plant_params).start()
        plant.wait(timeout=timeout_s)
        match = DONE.search(plant.output())
        if plant.returncode != 0 or match is None:
            raise RuntimeError(f"plant failed (exit {plant.returncode}):\n{plant.output()}")
        steps, wall = int(match.group(2)), float(match.group(3))
        result = {"executor": executor, "law": law, "source": source, "tau_s": tau_s, "steps": steps,
                  "wall_s": wall, "steps_per_s": steps / wall}
        if listen:
            listener.wait_until(lambda: listener.count("diagnostics") >= steps + 1, 10.0)
            result["diagnostics_received"] = listener.count("diagnostics")
            diag = listener.array("diagnostics")
            if diag.size:           # the controller's own step time, measured in the node
                compute = diag[:, DIAGNOSTIC_FIELDS.index("compute_s")] * 1e6
                result["compute_us"] = {"p50": float(np.percentile(compute, 50)),
                                        "p99": float(np.percentile(compute, 99)), "n": int(compute.size)}
        return result
    finally:
        if plant is not None:
            plant.stop()
        controller.stop()
        listener.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run (default 10)")
    parser.add_argument("--tau", type=float, default=1e-3, help="control period [s] (default 1e-3)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--executor", choices=("events", "single_threaded", "both"), default="both")
    parser.add_argument("--law", default="optimal_reaching")
    parser.add_argument("--source", default="ideal", choices=("ideal", "model", "differentiator"))
    parser.add_argument("--listen", action="store_true",
                        help="also subscribe to joint_state and diagnostics in this process (like a recorder)")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    executors = ("events", "single_threaded") if args.executor == "both" else (args.executor,)
    timeout = 60.0 + args.duration / args.tau / 200.0
    print(f"lockstep bench: law {args.law}, source {args.source}, tau {args.tau:g} s, {args.duration:g} s "
          f"simulated per run, {args.repeats} repeats; load average {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} cores", flush=True)
    summary = []
    for executor in executors:
        rates = []
        for i in range(args.repeats):
            r = run_once(executor, args.law, args.source, args.tau, args.duration, args.listen, timeout)
            rates.append(r["steps_per_s"])
            extra = f", diagnostics received {r['diagnostics_received']}" if "diagnostics_received" in r else ""
            if "compute_us" in r:
                extra += (f", controller step in the node p50 {r['compute_us']['p50']:.2f} us, "
                          f"p99 {r['compute_us']['p99']:.2f} us")
            print(f"  {executor:16s} run {i + 1}: {r['steps']} steps in {r['wall_s']:.3f} s = "
                  f"{r['steps_per_s']:.0f} steps/s{extra}", flush=True)
            time.sleep(0.5)
        entry = {"executor": executor, "median_steps_per_s": statistics.median(rates), "min": min(rates),
                 "max": max(rates), "runs": rates}
        summary.append(entry)
        print(f"{executor:16s} median {entry['median_steps_per_s']:.0f} steps/s (min {entry['min']:.0f}, "
              f"max {entry['max']:.0f})", flush=True)
    report = {"bench": "lockstep", "law": args.law, "source": args.source, "tau_s": args.tau,
              "duration_s": args.duration, "repeats": args.repeats, "listen": args.listen,
              "load_average_1min": os.getloadavg()[0], "results": summary}
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
