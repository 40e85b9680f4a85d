"""What the machine did during a run or a benchmark, printed beside its numbers: the load
average and, from /proc/stat, the share of CPU time that was idle and stolen (on a virtual
machine the host takes the vCPUs away for this share; it lands on a run as stalls of up to
seconds). Used by ``ehs-ros check-realtime`` (:mod:`ehs_ros.realtime_check`) and the
benchmarks (bench/_machine.py re-exports it)."""

from __future__ import annotations

import os
from pathlib import Path


def cpu_times() -> tuple[int, int, int] | None:
    """(total, idle + iowait, steal) clock ticks of all CPUs since boot; None without /proc."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except (OSError, IndexError):
        return None
    values = [int(v) for v in fields[:8]] + [0] * (8 - len(fields[:8]))
    return sum(values), values[3] + values[4], values[7]


class MachineWatch:
    """``start()`` before a run, ``summary()`` after: load average at both ends, idle and
    stolen share of the CPU time in between [%]."""

    def __init__(self) -> None:
        self._start: tuple[int, int, int] | None = None
        self.load_before = 0.0

    def start(self) -> MachineWatch:
        self._start = cpu_times()
        self.load_before = os.getloadavg()[0]
        return self

    def summary(self) -> dict[str, float | None]:
        end = cpu_times()
        idle = steal = None
        if self._start is not None and end is not None and end[0] > self._start[0]:
            total = end[0] - self._start[0]
            idle = 100.0 * (end[1] - self._start[1]) / total
            steal = 100.0 * (end[2] - self._start[2]) / total
        return {"load_before": self.load_before, "load_after": os.getloadavg()[0], "idle_pct": idle,
                "steal_pct": steal}

    def text(self, s: dict[str, float | None] | None = None) -> str:
        """One line for the report (of ``s``, a :meth:`summary`, or a new one)."""
        s = self.summary() if s is None else s
        cpu = ("" if s["idle_pct"] is None else
               f", CPU idle {s['idle_pct']:.0f} %, stolen by the host {s['steal_pct']:.1f} %")
        return f"load {s['load_before'] or 0.0:.2f} -> {s['load_after'] or 0.0:.2f}{cpu}"
