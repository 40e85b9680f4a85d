#!/usr/bin/env python3
"""Real-time loop at 1 kHz across processes: timer jitter, sensor-to-command latency, misses.

Starts the controller and the plant in ``mode: realtime`` on a private ROS domain and topic
prefix, runs for ``--duration`` seconds (default 60), and listens from this process to the
controller's diagnostics and commands and to the plant's joint states. For each timing variant asked
for (``thread``: absolute-deadline thread phase-locked to the plant's samples; ``ros_timer``:
an rclpy timer) and each SCHED_FIFO priority (0 = normal scheduling) it reports

- timer jitter: how late the plant's sampling timer and the controller's guard timer began
  their ticks against their deadlines (p50 / p99 / max [us], measured by the nodes' periodic
  threads and logged at stop; thread timing);
- controller step interval jitter: |period_s - tau| over all steps [us] (with
  compute_on_arrival the interval between two steps follows the samples' arrival);
- sensor-to-command latency: latency_s = command publish time (publish returned) -
  measurement stamp [us];
- plant sample interval jitter: |stamp_k+1 - stamp_k - tau| of the joint states [us];
- missed samples: plant samples in the run not answered by any command, plant deadlines
  missed (from its log), controller ticks without a new sample (from its log), and the host
  stalls (gaps > 10 ms between plant samples) that account for most of them on a shared VM;
- compute time of Controller.step [us].

Targets (issue 9, on a quiet machine): timer jitter p99 <= 100 us, latency p99 <= 0.5 ms, no
missed samples. The machine is a shared 2-core VM: each run prints the load average and the
share of CPU time idle and stolen by the host while it ran (bench/_machine.py).

    PYTHONPATH=. .venv/bin/python bench/bench_realtime.py --duration 60 --timing both --priority 0 50
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _machine import MachineWatch  # noqa: E402 - bench/_machine.py, beside this script
from ehs_ros.nodes._harness import Listener  # noqa: E402
from ehs_ros.nodes.controller import ALIGN_SAMPLES, DIAGNOSTIC_FIELDS  # noqa: E402

COL = {name: i for i, name in enumerate(DIAGNOSTIC_FIELDS)}
PLANT_DONE = re.compile(r"done: (\d+) samples in ([0-9.]+) s wall, (\d+) deadlines missed")
TIMER = re.compile(r"timer woke p50 (\S+) us, p99 (\S+) us, max (\S+) us after the deadline")
CONTROLLER_STOP = re.compile(r"stopping after (\d+) steps \((\d+) repeated stamps(?:, (\d+) late samples waited for)?"
                             r", (\d+) ticks without a new sample, (\d+) deadlines missed")


def percentiles(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    p50, p99, mx = np.percentile(x, [50, 99, 100])
    return {"p50": float(p50), "p99": float(p99), "max": float(mx), "n": int(x.size)}


def run_once(timing: str, priority: int, duration_s: float, rate_hz: float, executor: str,
             phase_fraction: float | None = None, start_timeout_s: float = 120.0,
             compute_on_arrival: bool = True, recorder: bool = False) -> dict:
    """One run. ``recorder``: with the recorder node as ``ehs-ros run`` starts it (its
    priority, queue depth and drain; the plant waits for it, ``wait_for_recorder``), into a
    temporary bag: the loop a user's realtime run is (its readers cost the plant's ticks)."""
    import tempfile

    from ehs_ros.commands.run import RECORDER_DRAIN_S, RECORDER_QUEUE_DEPTH, RECORDER_REALTIME_PRIORITY

    tau = 1.0 / rate_hz
    common = {"mode": "realtime", "rate_hz": rate_hz, "timing": timing, "realtime_priority": priority,
              "executor": executor}
    load_before = os.getloadavg()[0]
    machine = MachineWatch().start()
    with Listener(topics=("joint_state", "valve_voltage", "diagnostics")) as listener, \
            tempfile.TemporaryDirectory(prefix="ehs-bench-rt-") as tmp:
        phase = {} if phase_fraction is None else {"phase_fraction": phase_fraction}
        phase["compute_on_arrival"] = compute_on_arrival
        bag = None
        if recorder:
            bag = listener.node_process("recorder", {
                "output_dir": str(Path(tmp) / "bag"), "drain_timeout_s": RECORDER_DRAIN_S,
                "queue_depth": RECORDER_QUEUE_DEPTH,
                "realtime_priority": RECORDER_REALTIME_PRIORITY if priority else 0}).start()
            if not bag.wait_for_output("recording", start_timeout_s):
                raise RuntimeError(f"recorder did not start:\n{bag.output()}")
        controller = listener.node_process("controller", {**common, **phase}).start()
        plant = None
        try:
            if not controller.wait_for_output("realtime controller", start_timeout_s):
                raise RuntimeError(f"controller did not start:\n{controller.output()}")
            listener.wait_until(lambda: listener.matched("diagnostics") >= 1, 30.0)
            time.sleep(0.3)
            plant = listener.node_process("plant", {**common, "duration_s": duration_s, "exit_when_done": True,
                                                    "wait_for_subscribers": 2, "wait_for_recorder": recorder}).start()
            plant.wait(timeout=start_timeout_s + duration_s + 30.0)
            time.sleep(0.3)
        finally:
            if plant is not None:
                plant.stop()
            controller.stop()
            if bag is not None:
                bag.stop(timeout=RECORDER_DRAIN_S + 15.0)
        diag = listener.array("diagnostics")
        joint = listener.array("joint_state")
        valve = listener.array("valve_voltage")
        bag_latency = None
        if bag is not None:
            # The bag holds every step (the listener, a normal process, may lose some under load):
            # the latency as ehs-ros run reads it back.
            from ehs_ros.runs import read_run

            column = read_run(Path(tmp) / "bag").diagnostics.get("latency_s")
            bag_latency = None if column is None else percentiles(column * 1e6)
    during = machine.summary()
    plant_log, controller_log = plant.output(), controller.output()
    p = PLANT_DONE.search(plant_log)
    c = CONTROLLER_STOP.search(controller_log)
    if p is None or c is None or diag.size == 0:
        raise RuntimeError(f"run failed:\nplant:\n{plant_log}\ncontroller:\n{controller_log}")
    stamps = joint[:, 0].astype(np.int64)
    # Samples out of order would be another run's plant on our domain: report, do not hide.
    foreign = int(np.sum(np.diff(stamps) <= 0))
    # Host stalls: gaps of more than 10 ms between plant samples (the VM or the machine
    # stopped us), and the samples they swallowed.
    gaps = np.diff(stamps) * 1e-9
    stalls = gaps[gaps > 0.01]
    stalled_samples = int(np.sum(np.round(stalls / tau) - 1)) if stalls.size else 0
    answered = set(valve[:, 0].astype(np.int64))
    # The run: from the first answered sample to the last plant sample (the first ALIGN_SAMPLES
    # samples only place the controller's phase in thread timing).
    first = int(valve[0, 0])
    window = stamps[stamps >= first]
    unanswered = int(sum(1 for s in window if s not in answered))
    def timer(log: str) -> dict:
        m = TIMER.search(log)
        if m is None:
            return {"p50": None, "p99": None, "max": None, "n": 0}
        return {"p50": float(m.group(1)), "p99": float(m.group(2)), "max": float(m.group(3)), "n": 1}

    result = {
        "timing": timing, "realtime_priority": priority, "phase_fraction": phase_fraction, "executor": executor,
        "compute_on_arrival": compute_on_arrival,
        "rate_hz": rate_hz,
        "duration_s": duration_s, "load_average_1min_before": load_before,
        "load_average_1min_after": os.getloadavg()[0], "machine": during, "machine_text": machine.text(during),
        # The timers' own jitter: how late each periodic thread began its ticks (logged by the nodes).
        "plant_timer_lateness_us": timer(plant_log),
        "controller_timer_lateness_us": timer(controller_log),
        # |period_s - tau| of the controller's steps: with compute_on_arrival the time between
        # two steps follows the samples' arrival, so this is the plant's and DDS's jitter too.
        "controller_timer_jitter_us": percentiles(np.abs(diag[:, COL["period_s"]] - tau) * 1e6),
        "latency_us": percentiles(diag[:, COL["latency_s"]] * 1e6),
        "bag_latency_us": bag_latency,          # --recorder: over every recorded step
        "plant_sample_jitter_us": percentiles(np.abs(np.diff(stamps) * 1e-9 - tau) * 1e6),
        "out_of_order_samples": foreign,
        "stalls_over_10ms": int(stalls.size), "samples_lost_in_stalls": stalled_samples,
        "longest_stall_ms": float(stalls.max() * 1e3) if stalls.size else 0.0,
        "compute_us": percentiles(diag[:, COL["compute_s"]] * 1e6),
        "plant_samples": int(p.group(1)), "plant_deadlines_missed": int(p.group(3)),
        "controller_steps": int(c.group(1)), "controller_late_samples_waited": int(c.group(3) or 0),
        "controller_ticks_without_sample": int(c.group(4)), "controller_deadlines_missed": int(c.group(5)),
        "samples_in_run": int(window.size), "samples_unanswered": unanswered,
        "alignment_samples": ALIGN_SAMPLES if timing == "thread" else 0,
        "mean_abs_e_second_half_m": float(np.mean(np.abs(diag[len(diag) // 2:, COL["e_m"]]))),
    }
    return result


def _fmt(d: dict) -> str:
    return "p50 {p50:7.1f}  p99 {p99:8.1f}  max {max:9.1f}".format(**d) if d["n"] else "n/a"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of real time per run (default 60)")
    parser.add_argument("--rate", type=float, default=1000.0, help="sample and control rate [Hz] (default 1000)")
    parser.add_argument("--timing", choices=("thread", "ros_timer", "both"), default="both")
    parser.add_argument("--priority", type=int, nargs="+", default=[0, 50],
                        help="SCHED_FIFO priorities to try, 0 = normal scheduling (default: 0 50)")
    parser.add_argument("--executor", choices=("events", "single_threaded"), default="events")
    parser.add_argument("--phase", type=float, help="controller phase_fraction (default: the node's, 0.3)")
    parser.add_argument("--no-compute-on-arrival", action="store_true",
                        help="controller steps on its tick only (compute_on_arrival:=false)")
    parser.add_argument("--recorder", action="store_true",
                        help="with the recorder node, as ehs-ros run --mode realtime starts it (its readers of every "
                             "per-step topic cost the plant's ticks)")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    timings = ("thread", "ros_timer") if args.timing == "both" else (args.timing,)
    print(f"realtime bench: {args.rate:g} Hz, {args.duration:g} s per run, executor {args.executor}, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}", flush=True)
    results = []
    for priority in args.priority:
        for timing in timings:
            r = run_once(timing, priority, args.duration, args.rate, args.executor, args.phase,
                         compute_on_arrival=not args.no_compute_on_arrival, recorder=args.recorder)
            results.append(r)
            print(f"\n== timing {timing}, realtime_priority {priority} ({r['machine_text']})")
            print(f"  plant sampling timer lateness [us]   {_fmt(r['plant_timer_lateness_us'])}")
            print(f"  controller guard timer lateness [us] {_fmt(r['controller_timer_lateness_us'])}")
            print(f"  controller step interval jitter [us] {_fmt(r['controller_timer_jitter_us'])}")
            print(f"  sensor-to-command latency [us]       {_fmt(r['latency_us'])}")
            print(f"  plant sample interval jitter [us]    {_fmt(r['plant_sample_jitter_us'])}")
            print(f"  Controller.step compute [us]         {_fmt(r['compute_us'])}")
            print(f"  missed: {r['samples_unanswered']} of {r['samples_in_run']} plant samples unanswered; plant "
                  f"deadlines missed {r['plant_deadlines_missed']}; controller ticks without a new sample "
                  f"{r['controller_ticks_without_sample']} (late samples waited for "
                  f"{r['controller_late_samples_waited']}), controller deadlines missed "
                  f"{r['controller_deadlines_missed']}", flush=True)
            print(f"  host stalls > 10 ms between plant samples: {r['stalls_over_10ms']} (longest "
                  f"{r['longest_stall_ms']:.0f} ms), {r['samples_lost_in_stalls']} samples not taken in them")
            if r["out_of_order_samples"]:
                print(f"  WARNING: {r['out_of_order_samples']} joint states out of order: another plant shared "
                      "the ROS domain; this run's numbers are not valid", flush=True)
            time.sleep(1.0)
    report = {"bench": "realtime", "results": results}
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
