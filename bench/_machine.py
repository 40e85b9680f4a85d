"""The benchmarks' view of the machine: :mod:`ehs_ros.machine` (one implementation, shared
with ``ehs-ros check-realtime``)."""

from __future__ import annotations

from ehs_ros.machine import MachineWatch, cpu_times

__all__ = ["MachineWatch", "cpu_times"]
