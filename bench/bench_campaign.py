#!/usr/bin/env python3
"""Campaign throughput: N runs of D s at tau on a Dask LocalCluster of 1 and of 2 workers.

    .venv/bin/python bench/bench_campaign.py [--runs 1000] [--duration 2] [--tau 1e-5]
                                             [--workers 1,2] [--repeats 1] [--json out.json]

The campaign is a seeded Monte Carlo over the plant (Be, m, kt, Ps, d1 amplitude, y0) with the
optimal-reaching law on scenario 1, every run computed (a fresh cache each time). Reported per
worker count: the wall time of the whole campaign (cluster start, one compile per worker,
the runs, the results) and of the runs alone (first task submitted to last result), control
steps per second, the workers' peak RSS (memory stays flat: metrics in pieces, no full-rate
series), the speed-up of 2 workers over 1, and the load average before and after. The
machine is shared: read medians and ratios together with the load.

CPU accounting over the runs' window (Linux /proc; what the wall times cannot show on a busy
machine): the CPU of the client process (it also hosts the local cluster's scheduler and
nannies), of the workers' task threads (the simulations) and of their other threads (Dask's
event loop: messages, heartbeats, monitors), the workers' busy fraction (task-thread CPU over
the window x workers) and the CPU the rest of the machine used meanwhile (other processes:
the load). With as many workers as cores, every CPU-second of the client, of the workers'
other threads or of the load is taken from the simulations.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from ehs_ros.campaign.engine import Engine, ResultCache, plan_batches, run_cost  # noqa: E402
from ehs_ros.campaign.runner import core_fingerprint  # noqa: E402
from ehs_ros.campaign.spec import parse_spec  # noqa: E402
from ehs_ros.campaign.study import run_campaign  # noqa: E402


WALL_TARGET_S = 30.0     # issue 10: 1,000 runs of 2 s at 1e-5 s on this 2-core machine
SPEEDUP_TARGET = 1.8     # issue 10: 2 workers over 1


def spec_for(runs: int, duration: float, tau: float):
    return parse_spec({
        "name": "bench", "seed": 1, "laws": ["optimal_reaching"], "scenario": 1, "tau_s": tau,
        "duration_s": duration,
        "monte_carlo": {"samples": runs, "parameters": {
            "Be": {"distribution": "uniform", "relative": 0.3}, "m": {"distribution": "uniform", "relative": 0.2},
            "kt": {"distribution": "uniform", "relative": 0.2}, "Ps": {"distribution": "uniform", "relative": 0.1},
            "d1_amplitude": {"distribution": "uniform", "low": 0.0, "high": 60.0},
            "y0": {"distribution": "uniform", "low": -0.001, "high": 0.001}}},
        "criteria": {"converged_within_s": 0.1, "no_end_stop": True}}, "bench", core_fingerprint())


_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _thread_cpu(pid: int) -> dict[int, float]:
    """tid -> CPU seconds (user + system) of every thread of ``pid`` (empty without /proc)."""
    out = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat", encoding="ascii") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(tid)] = (int(fields[11]) + int(fields[12])) / _TICK
    return out


def _machine_busy_s() -> float:
    """CPU seconds the whole machine has been busy (all but idle and iowait), from /proc/stat."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except OSError:
        return float("nan")
    return (sum(v[:8]) - v[3] - v[4]) / _TICK


def _task_threads() -> list[int]:
    """In a worker: the native ids of the threads that run tasks (Dask's executor)."""
    import threading
    return [t.native_id for t in threading.enumerate()
            if "Dask-Default-Threads" in t.name and t.native_id is not None]


class AccountedEngine(Engine):
    """The engine, with the CPU of the client and of each worker's threads taken over map(),
    and the wall time of its phases (cluster start, warm-up, runs, cluster close)."""

    accounting: dict

    def __init__(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        super().__init__(*args, **kwargs)
        self.phases: dict[str, float] = {}

    def _timed(self, phase: str, call, *args):  # type: ignore[no-untyped-def]
        t0 = time.perf_counter()
        try:
            return call(*args)
        finally:
            self.phases[phase] = self.phases.get(phase, 0.0) + time.perf_counter() - t0

    def __enter__(self):  # type: ignore[no-untyped-def]
        return self._timed("cluster_start_s", super().__enter__)

    def __exit__(self, *exc):  # type: ignore[no-untyped-def]
        return self._timed("cluster_close_s", super().__exit__, *exc)

    def warm_up(self, laws):  # type: ignore[no-untyped-def]
        """Timed, with each worker's CPU over it (the compile, or the load from numba's disk cache)."""
        pids = sorted(self.worker_pids().values())
        before = {pid: sum(_thread_cpu(pid).values()) for pid in pids}
        result = self._timed("warm_up_s", super().warm_up, laws)
        self.warm_up_cpu_s = [sum(_thread_cpu(pid).values()) - before[pid] for pid in pids]
        return result

    def map(self, items, on_result, on_task=None):  # type: ignore[no-untyped-def]
        return self._timed("map_s", self._accounted_map, items, on_result, on_task)

    def _accounted_map(self, items, on_result, on_task=None):  # type: ignore[no-untyped-def]
        client_pid = os.getpid()
        pids = sorted(self.worker_pids().values())
        before = {pid: _thread_cpu(pid) for pid in (client_pid, *pids)}
        busy0, t0 = _machine_busy_s(), time.perf_counter()
        super().map(items, on_result, on_task)
        window = time.perf_counter() - t0
        busy = _machine_busy_s() - busy0
        after = {pid: _thread_cpu(pid) for pid in (client_pid, *pids)}
        task_tids = {tid for tids in self._connected().run(_task_threads).values() for tid in tids}

        def cpu(pid: int, which) -> float:  # type: ignore[no-untyped-def]
            return sum(c - before[pid].get(tid, 0.0) for tid, c in after[pid].items() if which(tid))

        client_cpu = cpu(client_pid, lambda tid: True)
        task = sum(cpu(pid, lambda tid: tid in task_tids) for pid in pids)
        other = sum(cpu(pid, lambda tid: tid not in task_tids) for pid in pids)
        self.accounting = {"window_s": window, "client_cpu_s": client_cpu, "worker_task_cpu_s": task,
                           "worker_other_cpu_s": other, "busy_fraction": task / (window * len(pids)),
                           "machine_busy_s": busy, "rest_of_machine_cpu_s": busy - client_cpu - task - other,
                           "tasks": len(plan_batches([run_cost(c) for _, c in items], len(pids), self.batch))}


def _peak_rss_mb() -> float:
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def one(spec, workers: int, batch: int | None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cache = ResultCache(tmp)
        t0 = time.perf_counter()
        engine = AccountedEngine(workers=workers, batch=batch)
        rss: dict = {}
        done = [0]

        def on_result(key: str) -> None:       # after the last run, the workers' peak RSS
            done[0] += 1
            if done[0] == len(spec.runs):
                rss.update(engine.client.run(_peak_rss_mb))

        outcome = run_campaign(spec, cache, lambda: engine, progress=False, on_result=on_result)
        wall = time.perf_counter() - t0
    steps = sum(round(r.config["duration_s"] / r.config["tau_s"]) for r in spec.runs)
    return {"workers": workers, "wall_s": wall, "runs_s": outcome.compute_s, "steps": steps,
            "run_cpu_s": outcome.run_cpu_s, "cpu_ns_per_step": outcome.run_cpu_s / steps * 1e9,
            "steps_per_s_runs": steps / outcome.compute_s,
            "ns_per_step_per_worker": outcome.compute_s * workers / steps * 1e9,
            "worker_peak_rss_mb": sorted(rss.values()), "passed": sum(bool(r["passed"]) for r in outcome.rows),
            "cpu": getattr(engine, "accounting", None), "phases": dict(engine.phases),
            "warm_up_cpu_s": getattr(engine, "warm_up_cpu_s", []),
            "load_after": os.getloadavg()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--tau", type=float, default=1e-5)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--batch", type=int, default=None,
                    help="runs per task (default: the engine's, tasks sized by work)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    spec = spec_for(args.runs, args.duration, args.tau)
    report = {"runs": args.runs, "duration_s": args.duration, "tau_s": args.tau, "nproc": os.cpu_count(),
              "load_before": os.getloadavg(), "results": []}
    print(f"{args.runs} runs x {args.duration:g} s at tau {args.tau:g} s "
          f"({spec.runs and round(args.duration / args.tau):,} steps each); load before {report['load_before']}")
    for _ in range(args.repeats):
        for w in (int(x) for x in args.workers.split(",")):
            r = one(spec, w, args.batch)
            report["results"].append(r)
            print(f"  {w} worker(s): campaign {r['wall_s']:.1f} s wall (runs alone {r['runs_s']:.1f} s, "
                  f"{r['steps_per_s_runs'] / 1e6:.1f} M steps/s, {r['ns_per_step_per_worker']:.0f} ns/step/worker; "
                  f"workers' CPU {r['run_cpu_s']:.1f} s = {r['cpu_ns_per_step']:.0f} ns/step), "
                  f"worker peak RSS {', '.join(f'{m:.0f}' for m in r['worker_peak_rss_mb'])} MB, "
                  f"{r['passed']} passed; load {tuple(round(v, 1) for v in r['load_after'])}", flush=True)
            a = r["cpu"]
            if a:
                print(f"    CPU over the runs' {a['window_s']:.1f} s ({a['tasks']} tasks): workers' simulations "
                      f"{a['worker_task_cpu_s']:.2f} s (busy {a['busy_fraction'] * 100:.1f} %), workers' other "
                      f"threads {a['worker_other_cpu_s']:.2f} s, client+scheduler+nannies {a['client_cpu_s']:.2f} s, "
                      f"rest of the machine {a['rest_of_machine_cpu_s']:.2f} s", flush=True)
            ph = r["phases"]
            rest = r["wall_s"] - sum(ph.values())
            warm_cpu = ", ".join(f"{c:.2f}" for c in r["warm_up_cpu_s"])
            print(f"    wall by phase: cluster start {ph.get('cluster_start_s', 0):.2f} s, warm-up (compile or "
                  f"load from numba's cache) {ph.get('warm_up_s', 0):.2f} s (CPU per worker {warm_cpu} s), "
                  f"runs {ph.get('map_s', 0):.2f} s, cluster close "
                  f"{ph.get('cluster_close_s', 0):.2f} s, the rest (cache look-ups, rows) {rest:.2f} s", flush=True)
    by_w: dict[int, list[dict]] = {}
    for r in report["results"]:
        by_w.setdefault(r["workers"], []).append(r)
    med = {w: {"wall_s": statistics.median(x["wall_s"] for x in rs),
               "runs_s": statistics.median(x["runs_s"] for x in rs)}
           for w, rs in by_w.items()}
    report["median"] = med
    if 1 in med and 2 in med:
        report["speedup_2_over_1"] = {"wall": med[1]["wall_s"] / med[2]["wall_s"],
                                      "runs": med[1]["runs_s"] / med[2]["runs_s"]}
        sp = report["speedup_2_over_1"]
        print(f"  speed-up 2 workers over 1: {sp['runs']:.2f}x (runs), {sp['wall']:.2f}x (whole campaign); "
              f"target >= {SPEEDUP_TARGET:g}x: {'met' if sp['runs'] >= SPEEDUP_TARGET else 'NOT met'} on the runs")
    if 2 in med:
        print(f"  2 workers, whole campaign {med[2]['wall_s']:.1f} s wall; target <= {WALL_TARGET_S:g} s "
              f"(for 1000 x 2 s at 1e-5): {'met' if med[2]['wall_s'] <= WALL_TARGET_S else 'NOT met'}")
    report["load_after"] = os.getloadavg()
    print(f"load after {report['load_after']}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
