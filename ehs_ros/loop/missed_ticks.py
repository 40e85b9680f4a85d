"""Missed ticks of a realtime loop: the ticks it should have taken and did not.

Plain Python, no ROS, no clock of its own: the caller gives the start time of each tick it
takes (integer ns, CLOCK_MONOTONIC). A periodic loop due every ``period_ns`` that starts two
ticks further apart than 1.5 periods did not take the ticks in between, whatever the cause:
its previous tick overran, it woke up late, or the machine stopped it (a host stall). The gap
rounded to whole periods, minus one, is the number missed; the longest gap is kept.

These are not safety cuts (the supervisor's, :mod:`ehs_ros.loop.supervisor`): a missed tick is
a sample that was never taken, and a command that was never applied at its time. A realtime
run's result carries both, told apart (:func:`missed_ticks_line`): the plant's final status
(``realtime.missed_ticks``), the bag's completeness record (``missed_ticks``), ``ehs-ros run``'s
summary and ``ehs-ros compare`` / ``evaluate``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

#: Above this share of missed ticks the line is loud: the run did not hold its rate, its
#: metrics are not those of a loop at that rate.
LOUD_SHARE = 1e-3


class MissedTicks:
    """Counts the ticks a loop of period ``period_ns`` should have taken and did not."""

    def __init__(self, period_ns: int):
        if period_ns <= 0:
            raise ValueError(f"period_ns={period_ns!r}: must be > 0")
        self.period_ns = int(period_ns)
        self.taken = 0
        self.missed = 0
        self.longest_gap_ns = 0
        self.last_ns: int | None = None

    def tick(self, now_ns: int) -> int:
        """A tick taken at ``now_ns``; returns the ticks missed just before it (0 usually)."""
        missed = 0
        last = self.last_ns
        if last is not None:
            gap = now_ns - last
            if gap > self.longest_gap_ns:
                self.longest_gap_ns = gap
            period = self.period_ns
            if 2 * gap > 3 * period:                   # more than 1.5 periods: ticks missed
                missed = (gap + period // 2) // period - 1
                self.missed += missed
        self.last_ns = now_ns
        self.taken += 1
        return missed

    @property
    def due(self) -> int:
        return self.taken + self.missed

    @property
    def share(self) -> float:
        """Missed ticks / ticks due (0 before the first tick)."""
        return self.missed / self.due if self.due else 0.0

    def summary(self) -> dict[str, Any]:
        """JSON-ready: ``due``, ``taken``, ``missed``, ``share``, ``longest_gap_s``, ``period_s``."""
        return {"due": self.due, "taken": self.taken, "missed": self.missed, "share": self.share,
                "longest_gap_s": self.longest_gap_ns * 1e-9, "period_s": self.period_ns * 1e-9}


def missed_ticks_line(record: Mapping[str, Any] | None, who: str = "the plant") -> str | None:
    """One line for a run's missed ticks (``record``: a :meth:`MissedTicks.summary`), or None
    when there were none (or the record is absent). Loud (capitals) above :data:`LOUD_SHARE`."""
    if not isinstance(record, Mapping):
        return None
    missed = record.get("missed")
    due = record.get("due")
    if not isinstance(missed, int) or isinstance(missed, bool) or missed <= 0 or not isinstance(due, int) or due <= 0:
        return None
    share = missed / due
    gap = record.get("longest_gap_s")
    period = record.get("period_s")
    rate = f" at {1.0 / period:g} Hz" if isinstance(period, (int, float)) and period > 0 else ""
    longest = f", longest gap {gap * 1e3:.3g} ms" if isinstance(gap, (int, float)) else ""
    text = (f"{who} missed {missed} of {due} ticks{rate} ({100.0 * share:.3g} %){longest} (overrun, late "
            "wake-up or host stall: samples never taken; not safety cuts)")
    if share > LOUD_SHARE:
        return (f"MISSED TICKS: {text}. Above {100.0 * LOUD_SHARE:g} %: the loop did not hold its rate on this "
                "machine; its metrics are not those of a loop at that rate")
    return f"missed ticks: {text}"
