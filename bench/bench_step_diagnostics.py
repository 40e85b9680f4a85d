"""Per-step cost of the controller's diagnostics message: the DiagnosticArray it publishes
(ehs_ros.loop.step_diagnostics, one KeyValue string per field) against the former
Float64MultiArray (serialized by ehs_ros.nodes._cdr, as the composed loop did) and a JointState
with the field names (the cheapest named layout: named in PlotJuggler only).

    python bench/bench_step_diagnostics.py [--steps 20000] [--repeats 7]

Prints the median cost per step [us] of each over the repeats, with the machine's load. The
cost is the thread's CPU time (time.thread_time), so a busy machine slows it less than wall time;
each repeat is a fresh encoder (its layout cache cold) over steps of a varying signal.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import struct
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ehs_ros.loop.step_diagnostics import DIAGNOSTIC_FIELDS, StepDiagnosticsEncoder  # noqa: E402


def _values(k: int) -> list[float]:
    """A step of a lockstep run: full-precision signals, the timing columns as measured."""
    t = k * 1e-3
    return [t, 1e-4 * math.exp(-t) * math.sin(40 * t), 1e-3 * math.cos(40 * t), -2e-2 * math.sin(40 * t),
            12.5 * math.cos(3 * t), 0.05 * math.sin(t), (3 + k % 17) * 1.0e-7 + 2e-6, 1e-3, math.nan]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()

    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    from ehs_ros.nodes._cdr import serialize_float64_multi_array

    rows = [_values(k) for k in range(args.steps)]
    legacy = Float64MultiArray()
    legacy.layout.dim = [MultiArrayDimension(label=",".join(DIAGNOSTIC_FIELDS), size=9, stride=9)]
    legacy.data = [0.0] * 9
    names = b"".join(struct.pack("<I", len(n) + 1) + n.encode() + b"\0" * (4 - len(n) % 4 or 4)
                     for n in DIAGNOSTIC_FIELDS)
    joint = struct.Struct("<4siI4sI")

    def diagnostic_array() -> None:
        encode = StepDiagnosticsEncoder().encode        # cold layout cache every repeat
        for k, row in enumerate(rows):
            encode(k * 1_000_000, row)

    def float64_multi_array() -> None:
        data = legacy.data
        for row in rows:
            for i, value in enumerate(row):     # as the controller filled it
                data[i] = value
            serialize_float64_multi_array(legacy)

    def joint_state() -> None:                      # header, names (constant), position[9], 0, 0
        pack, f64 = joint.pack, struct.Struct("<I9dII").pack
        for k, row in enumerate(rows):
            pack(b"\x00\x01\x00\x00", k, 0, b"\x01\x00\x00\x00", 9) + names + f64(9, *row, 0, 0)

    print(f"per-step diagnostics message, {args.steps} steps x {args.repeats} repeats, "
          f"load {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for name, fn in (("DiagnosticArray (published)", diagnostic_array),
                     ("Float64MultiArray (former)", float64_multi_array),
                     ("JointState with names", joint_state)):
        costs = []
        for _ in range(args.repeats):
            t0 = time.thread_time()
            fn()
            costs.append((time.thread_time() - t0) / args.steps * 1e6)
        print(f"  {name:<30} median {statistics.median(costs):6.2f} us/step  (min {min(costs):.2f})")
    print(f"  load after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
