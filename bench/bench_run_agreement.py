#!/usr/bin/env python3
"""Does ``ehs-ros run --mode realtime`` get what ``bench/bench_realtime.py`` measures?

Both start the same plant and controller nodes, whose realtime loop start is one function
(``ehs_ros.nodes._realtime.set_up_loop_scheduling``: SCHED_FIFO 50 for every thread, the
collector frozen, the short switch interval; each node's CPU wake-up latency request); the run
adds its recorder (SCHED_FIFO 40) and its lifecycle manager. This script runs them back to
back, alternating (bench, run, bench, run, ... within minutes of each other), at the same rate
and duration, and compares

- the sensor-to-command latency p50 and p99 (the controller's ``latency_s`` diagnostics: the
  listener's copy in the bench, the bag's in the run);
- the plant's missed ticks (its ``deadlines missed`` / ``missed_ticks``: the same counter),
  as a share of the ticks due;

the bench with the recorder node as the run starts it (``bench_realtime.py --recorder``; its
readers of the chamber pressures make every plant tick publish to a matched reader, which the
bench's own listener does not ask for: without it, ``--no-recorder``, the plant misses fewer
ticks than in a user's run);

each pair within ``--tolerance`` (default 20 %) of each other or not. The machine's load and
steal time are printed with every run (a missed-tick share of a few per mille is a handful of
host stalls: two runs of either kind differ by more than that on a shared machine).

    flock /tmp/ehs_fifo_bench.lock .venv/bin/python bench/bench_run_agreement.py --duration 20 --pairs 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _machine import MachineWatch  # noqa: E402 - bench/_machine.py, beside this script
from bench_realtime import run_once  # noqa: E402


def bench_figures(rate: float, duration: float, recorder: bool) -> dict:
    r = run_once("thread", 50, duration, rate, "events", recorder=recorder)
    due = r["plant_samples"] + r["plant_deadlines_missed"]
    latency = r.get("bag_latency_us") or r["latency_us"]        # with the recorder: every step, as the run reads
    return {"kind": "bench", "latency_p50_us": latency["p50"], "latency_p99_us": latency["p99"],
            "missed": r["plant_deadlines_missed"], "due": due, "machine": r["machine_text"]}


def run_figures(rate: float, duration: float, work: Path, i: int) -> dict:
    out = work / f"run{i}.json"
    machine = MachineWatch().start()
    command = [sys.executable, "-m", "ehs_ros.cli", "run", "--mode", "realtime", "--rate", str(rate), "--duration",
               str(duration), "--out", str(work / f"bag{i}"), "--json", str(out), "--no-figure", "--no-check"]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0 or not out.exists():
        raise RuntimeError(f"ehs-ros run failed ({done.returncode}):\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    m = json.loads(out.read_text())
    missed = m.get("missed_ticks") or {}
    return {"kind": "run", "latency_p50_us": m["latency_p50_s"] * 1e6, "latency_p99_us": m["latency_p99_s"] * 1e6,
            "missed": missed.get("missed"), "due": missed.get("due"), "machine": machine.text()}


def _within(a: float | None, b: float | None, tolerance: float) -> bool | None:
    if a is None or b is None:
        return None
    if a == b:
        return True
    return abs(a - b) <= tolerance * max(abs(a), abs(b))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--pairs", type=int, default=2)
    parser.add_argument("--tolerance", type=float, default=0.2)
    parser.add_argument("--no-recorder", action="store_true",
                        help="the bench without the recorder the run has (bench_realtime.py's default)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    print(f"bench vs run: {args.rate:g} Hz, {args.duration:g} s each, {args.pairs} pair(s), load "
          f"{os.getloadavg()[0]:.2f}", flush=True)
    pairs = []
    with tempfile.TemporaryDirectory(prefix="ehs-agreement-") as tmp:
        for i in range(args.pairs):
            started = time.strftime("%H:%M:%S", time.gmtime())
            b = bench_figures(args.rate, args.duration, not args.no_recorder)
            r = run_figures(args.rate, args.duration, Path(tmp), i)
            share = {k: (x["missed"] / x["due"] if x["due"] else None) for k, x in (("bench", b), ("run", r))}
            verdict = {"latency_p50": _within(b["latency_p50_us"], r["latency_p50_us"], args.tolerance),
                       "latency_p99": _within(b["latency_p99_us"], r["latency_p99_us"], args.tolerance),
                       "missed_share": _within(share["bench"], share["run"], args.tolerance)}
            pairs.append({"started_utc": started, "bench": b, "run": r, "missed_share": share, "within": verdict})
            print(f"\npair {i + 1} (from {started} UTC)")
            for x in (b, r):
                print(f"  {x['kind']:5}  latency p50 {x['latency_p50_us']:7.1f} us  p99 {x['latency_p99_us']:7.1f} us  "
                      f"missed {x['missed']} of {x['due']} ({100 * (x['missed'] or 0) / (x['due'] or 1):.3f} %)  "
                      f"[{x['machine']}]")
            print(f"  within {100 * args.tolerance:.0f} %: "
                  + ", ".join(f"{k} {'yes' if v else 'no' if v is not None else '?'}" for k, v in verdict.items()),
                  flush=True)
    if args.json:
        args.json.write_text(json.dumps({"bench": "run_agreement", "pairs": pairs}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
