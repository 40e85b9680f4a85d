"""The machine check before realtime work (``ehs-ros check-realtime``; briefly at the start of
``ehs-ros run --mode realtime``): what this machine's scheduling does to a periodic loop.

A bare periodic loop (:class:`~ehs_ros.nodes._realtime.PeriodicThread`, the plant's and the
controller's loop, with an empty tick) runs at the requested rate for a few seconds with the
nodes' own real-time set-up (:func:`~ehs_ros.nodes._realtime.set_up_loop_scheduling`:
SCHED_FIFO at the nodes' priority, the garbage-collector freeze, the short switch interval;
the CPU wake-up latency request of the nodes' default). It reports

- whether SCHED_FIFO and the CPU wake-up latency request were granted;
- how late the ticks began against their deadlines (1 us bins: p50, p99, p99.9, max, and a
  coarse distribution), the share of *late* ticks (later than :data:`LATE_FRACTION` of the
  period) and of *missed* ones (not taken at all: :mod:`ehs_ros.loop.missed_ticks`);
- the load average and the share of CPU time idle and stolen by a hypervisor
  (:mod:`ehs_ros.machine`, /proc/stat);
- the machine's **floor**: the wake-up lateness that all but 0.1 % of the ticks stayed under
  (p99.9), or, when more than 0.1 % of the ticks were missed, the longest gap (a host stall);
- the **rate this machine can hold**: 1 / (2 x floor), a loop whose ticks start within half a
  period of their deadline (the other half is the tick's own work). The requested rate is
  *held* when its missed ticks stay within 0.1 % and the floor within half its period; beyond
  it the check warns, naming the floor. It never refuses: a warning is the answer.

The estimate holds for a loop as light as the bare one; the plant's tick (integration,
publishing) and the controller's add their compute time. A check lasts seconds, so a stall
that comes once a minute may not be in it: read it as a floor, not as a guarantee.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

from .loop.missed_ticks import LOUD_SHARE

#: A tick that began later than this share of its period after its deadline is *late*.
LATE_FRACTION = 0.1
#: The percentile of the wake-up lateness taken as the machine's floor.
FLOOR_PERCENTILE = 99.9
#: Bounds of the coarse lateness distribution [us] (the last bin: beyond the last bound).
BINS_US = (10, 50, 100, 250, 500, 1000, 5000)
DEFAULT_RATE_HZ = 1000.0
DEFAULT_DURATION_S = 5.0
#: The check ``ehs-ros run --mode realtime`` makes before it starts the nodes [s].
RUN_CHECK_S = 2.0
START_DELAY_NS = 20_000_000      # the loop's first deadline, after its thread has started


@dataclass
class CheckResult:
    """One check (see the module docstring); JSON-ready with :meth:`as_dict`."""

    rate_hz: float
    duration_s: float
    priority: int
    fifo_granted: bool
    fifo: str
    wakeup_request_granted: bool
    wakeup_request: str
    due: int
    taken: int
    missed: int
    late: int
    lateness_us: dict[str, float | None]
    distribution: dict[str, int]
    longest_gap_ms: float
    machine: dict[str, float | None]
    floor_us: float
    max_rate_hz: float
    held: bool
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def warning(self) -> str | None:
        """The warning when the requested rate is beyond this machine's floor, else None."""
        if self.held:
            return None
        why = (f"{self.missed} of {self.due} ticks missed ({_pct(self.missed, self.due)}), longest gap "
               f"{self.longest_gap_ms:.3g} ms" if self.missed > LOUD_SHARE * self.due else
               f"p{FLOOR_PERCENTILE:g} of the wake-up lateness {self.floor_us:.0f} us > half the period "
               f"{0.5e6 / self.rate_hz:.0f} us")
        return (f"WARNING: {self.rate_hz:g} Hz is beyond this machine's floor of {self.floor_us:.0f} us ({why}): "
                f"it holds about {self.max_rate_hz:.0f} Hz; a realtime run at {self.rate_hz:g} Hz will miss ticks "
                "and its supervisor may cut it")

    def summary_line(self) -> str:
        """One line for a run's summary: the floor this result was measured on."""
        return (f"machine check ({self.duration_s:g} s bare loop at {self.rate_hz:g} Hz, {self.fifo_word}): floor "
                f"{self.floor_us:.0f} us, holds about {self.max_rate_hz:.0f} Hz, {self.missed} of {self.due} ticks "
                f"missed, max lateness {_us(self.lateness_us.get('max'))}, "
                f"stolen {_opt_pct(self.machine.get('steal_pct'))}, load {self.machine.get('load_before') or 0:.2f}"
                + ("" if self.held else f" -- {self.rate_hz:g} Hz NOT HELD"))

    @property
    def fifo_word(self) -> str:
        return f"SCHED_FIFO {self.priority}" if self.fifo_granted else "normal scheduling"

    def lines(self) -> list[str]:
        """The report of ``ehs-ros check-realtime``."""
        m = self.machine
        out = [f"check-realtime: {self.duration_s:g} s bare periodic loop at {self.rate_hz:g} Hz "
               f"(period {1e6 / self.rate_hz:.1f} us), the nodes' real-time set-up",
               f"  SCHED_FIFO {self.priority}: {'granted' if self.fifo_granted else 'NOT granted'} ({self.fifo})",
               f"  CPU wake-up latency request: {'granted' if self.wakeup_request_granted else 'NOT granted'} "
               f"({self.wakeup_request})",
               f"  machine: load {m.get('load_before') or 0:.2f} -> {m.get('load_after') or 0:.2f}, CPU idle "
               f"{_opt_pct(m.get('idle_pct'))}, stolen by the host (steal time) {_opt_pct(m.get('steal_pct'))}",
               f"  ticks: {self.due} due, {self.taken} taken, {self.missed} missed ({_pct(self.missed, self.due)}), "
               f"longest gap {self.longest_gap_ms:.3g} ms; late (> {100 * LATE_FRACTION:g} % of the period "
               f"after the deadline): {self.late} ({_pct(self.late, self.taken)})",
               "  wake-up lateness: " + ", ".join(f"{k} {_us(v)}" for k, v in self.lateness_us.items()),
               "  distribution: " + ", ".join(f"{k}: {v}" for k, v in self.distribution.items()),
               f"  floor: {self.floor_us:.0f} us ({self.floor_source()}); this machine holds about "
               f"{self.max_rate_hz:.0f} Hz (ticks within half a period of their deadline)"]
        out += [f"  note: {n}" for n in self.notes]
        out.append(self.warning or f"  {self.rate_hz:g} Hz: held (missed ticks within {100 * LOUD_SHARE:g} %, "
                                   "the floor within half the period)")
        return out

    def floor_source(self) -> str:
        if self.missed > LOUD_SHARE * self.due:
            return f"the longest gap: more than {100 * LOUD_SHARE:g} % of the ticks missed"
        return f"p{FLOOR_PERCENTILE:g} of the wake-up lateness"


def _pct(n: int, d: int) -> str:
    return f"{100.0 * n / d:.3g} %" if d else "—"


def _opt_pct(v: float | None) -> str:
    return "—" if v is None else f"{v:.1f} %"


def _us(v: float | None) -> str:
    return "—" if v is None else f"{v:.0f} us"


def assess(rate_hz: float, due: int, missed: int, floor_lateness_us: float | None,
           longest_gap_ms: float) -> tuple[float, float, bool]:
    """(floor [us], the rate this machine holds [Hz], whether ``rate_hz`` is held) from a
    check's counts; see the module docstring. Pure (unit-tested)."""
    period_us = 1e6 / rate_hz
    floor = float(floor_lateness_us or 0.0)
    stalled = due > 0 and missed > LOUD_SHARE * due
    if stalled:
        floor = max(floor, longest_gap_ms * 1e3)
    floor = max(floor, 1.0)                      # 1 us: the bins' resolution
    held = not stalled and floor <= 0.5 * period_us
    max_rate = 1e6 / (2.0 * floor)
    if not held:
        max_rate = min(max_rate, rate_hz)
    return floor, max_rate, held


def distribution(counts: list[int]) -> dict[str, int]:
    """The 1 us lateness bins (:class:`~ehs_ros.nodes._realtime.TickLateness` counts) in the
    coarse bins of :data:`BINS_US`."""
    out: dict[str, int] = {}
    low = 0
    for high in BINS_US:
        out[f"{low}-{high} us"] = sum(counts[low:high])
        low = high
    out[f"> {low} us"] = sum(counts[low:])
    return out


def check(rate_hz: float = DEFAULT_RATE_HZ, duration_s: float = DEFAULT_DURATION_S,
          priority: int | None = None, wakeup_latency_us: int | None = None) -> CheckResult:
    """Run the check in this process (which it changes: SCHED_FIFO, the collector frozen;
    ``ehs-ros run`` makes it in a process of its own). ``priority``/``wakeup_latency_us``:
    default the nodes' (:data:`~ehs_ros.nodes.parameters.DEFAULT_REALTIME_PRIORITY`,
    :data:`~ehs_ros.nodes.parameters.DEFAULT_CPU_WAKEUP_LATENCY_US`)."""
    from .machine import MachineWatch
    from .nodes._realtime import CpuWakeupLatencyRequest, PeriodicThread, set_up_loop_scheduling
    from .nodes.parameters import DEFAULT_CPU_WAKEUP_LATENCY_US, DEFAULT_REALTIME_PRIORITY
    from .loop.missed_ticks import MissedTicks

    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate {rate_hz!r} Hz: must be a finite number > 0")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration {duration_s!r} s: must be a finite number > 0")
    priority = DEFAULT_REALTIME_PRIORITY if priority is None else priority
    latency = DEFAULT_CPU_WAKEUP_LATENCY_US if wakeup_latency_us is None else wakeup_latency_us
    period_ns = max(1, int(round(1e9 / rate_hz)))
    granted = set_up_loop_scheduling(priority, owns_process=True)
    fifo_ok, fifo = granted if granted is not None else (False, "realtime priority 0: normal scheduling")
    request = CpuWakeupLatencyRequest()
    wake_ok, wake = request.hold(latency) if latency >= 0 else (False, "no request (cpu_wakeup_latency_us < 0)")
    missed = MissedTicks(period_ns)
    late = [0]
    late_ns = int(LATE_FRACTION * period_ns)
    errors: list[BaseException] = []

    def tick(deadline_ns: int) -> None:
        now = time.monotonic_ns()
        missed.tick(now)
        if now - deadline_ns > late_ns:
            late[0] += 1

    machine = MachineWatch().start()
    first = time.monotonic_ns() + START_DELAY_NS
    n_ticks = max(2, int(round(duration_s * 1e9 / period_ns)))
    loop = PeriodicThread(period_ns, tick, first, on_error=errors.append, name="ehs-check-realtime")
    try:
        loop.start()
        end = first + n_ticks * period_ns
        while time.monotonic_ns() < end and loop.is_alive():
            time.sleep(min(0.05, max(0.0, (end - time.monotonic_ns()) * 1e-9)))
        loop.stop()
        loop.join(5.0)
    finally:
        request.release()
    if errors:
        raise errors[0]
    lateness = loop.lateness
    summary = lateness.summary()
    longest_ms = missed.longest_gap_ns * 1e-6
    floor_lateness = lateness.percentile_us(FLOOR_PERCENTILE)
    floor, max_rate, held = assess(rate_hz, missed.due, missed.missed, floor_lateness, longest_ms)
    notes = []
    if not fifo_ok:
        notes.append("without SCHED_FIFO any busy process delays the loop: run as root or grant rtprio "
                     "(the nodes ask for it too)")
    if not wake_ok:
        notes.append("without the CPU wake-up latency request an idle CPU may take milliseconds to wake")
    return CheckResult(
        rate_hz=rate_hz, duration_s=duration_s, priority=priority, fifo_granted=fifo_ok, fifo=fifo,
        wakeup_request_granted=wake_ok, wakeup_request=wake, due=missed.due, taken=missed.taken,
        missed=missed.missed, late=late[0],
        lateness_us={"p50": summary["p50_us"], "p99": summary["p99_us"], "p99.9": floor_lateness,
                     "max": summary["max_us"]},
        distribution=distribution(lateness.counts), longest_gap_ms=longest_ms, machine=machine.summary(),
        floor_us=floor, max_rate_hz=max_rate, held=held, notes=notes)


#: ``ehs-ros run`` sizes the plant's stale timeout to the machine: at least this many times the
#: check's longest gap between two ticks (a host stall of that length then holds the last
#: command instead of cutting it) ...
STALL_MARGIN = 3.0
#: ... and never more than this [s] from a check (a dead controller's command acts this long).
STALE_TIMEOUT_MAX_S = 0.1


def stale_timeout_for(result: CheckResult, default_s: float) -> tuple[float, str | None]:
    """The stale timeout [s] for a run on the machine ``result`` measured: ``default_s``, or
    :data:`STALL_MARGIN` x the check's longest gap where that is longer (at most
    :data:`STALE_TIMEOUT_MAX_S`); and a line saying why when it is not the default."""
    gap_s = result.longest_gap_ms * 1e-3
    wanted = STALL_MARGIN * gap_s
    if wanted <= default_s:
        return default_s, None
    chosen = min(wanted, STALE_TIMEOUT_MAX_S)
    capped = f", capped at {STALE_TIMEOUT_MAX_S:g} s" if wanted > STALE_TIMEOUT_MAX_S else ""
    return chosen, (f"stale timeout {chosen:.3g} s ({STALL_MARGIN:g} x the check's longest gap {gap_s * 1e3:.3g} ms"
                    f"{capped}; the default {default_s:g} s would turn such host stalls into cuts; a dead controller's "
                    "last command acts that long before the ramp to neutral)")


def from_dict(d: dict[str, Any]) -> CheckResult:
    """A :meth:`CheckResult.as_dict` read back (``ehs-ros run``: the check made in a process of its own)."""
    return CheckResult(**d)
