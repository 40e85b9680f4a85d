"""Missed ticks of a realtime loop (ehs_ros.loop.missed_ticks), on a fake clock: no sleeps."""

from __future__ import annotations

import pytest

from ehs_ros.loop.missed_ticks import LOUD_SHARE, MissedTicks, missed_ticks_line

P = 1_000_000      # 1 ms


def _run(starts: list[int]) -> MissedTicks:
    ticks = MissedTicks(P)
    for t in starts:
        ticks.tick(t)
    return ticks


def test_a_loop_on_time_and_with_jitter_below_half_a_period_misses_nothing() -> None:
    ticks = _run([k * P + (400_000 if k % 3 == 0 else 0) for k in range(1000)])
    assert (ticks.taken, ticks.missed, ticks.due) == (1000, 0, 1000)
    assert ticks.longest_gap_ns == P + 400_000
    assert missed_ticks_line(ticks.summary()) is None             # nothing said when there are none


def test_an_overrun_a_late_wake_up_and_a_stall_are_counted_with_the_longest_gap() -> None:
    starts = list(range(0, 10 * P, P))              # ticks 0..9
    starts += [11 * P]                              # tick 10 overran: 1 missed
    starts += [13 * P + 600_000]                    # woke 1.6 periods late: 12 and 13 missed (rounded)
    starts += [14 * P + 600_000]
    starts += [26 * P]                              # a host stall of 11.4 ms: 10 missed
    ticks = _run(starts)
    assert ticks.missed == 1 + 2 + 10
    assert ticks.taken == len(starts) and ticks.due == ticks.taken + ticks.missed
    assert ticks.longest_gap_ns == 26 * P - (14 * P + 600_000)
    s = ticks.summary()
    assert s["missed"] == 13 and s["longest_gap_s"] == pytest.approx(0.0114) and s["period_s"] == 1e-3


def test_one_loud_line_above_a_tenth_of_a_percent_a_quiet_one_below() -> None:
    loud = _run([0, P, 2 * P, 10 * P]).summary()                 # 7 of 11: loud
    line = missed_ticks_line(loud)
    assert line is not None and line.startswith("MISSED TICKS:")
    assert "missed 7 of 11 ticks at 1000 Hz" in line and "longest gap 8 ms" in line and "not safety cuts" in line
    quiet = _run([k * P for k in range(5000)] + [5001 * P]).summary()   # 1 of 5002: 0.02 %
    assert quiet["share"] < LOUD_SHARE
    line = missed_ticks_line(quiet)
    assert line is not None and line.startswith("missed ticks:") and "missed 1 of 5002" in line
    assert "\n" not in line


def test_no_line_without_a_record_or_with_a_malformed_one() -> None:
    assert missed_ticks_line(None) is None
    assert missed_ticks_line({"missed": "3", "due": 10}) is None
    assert missed_ticks_line({"missed": 0, "due": 10}) is None


def test_a_period_that_is_not_positive_is_refused() -> None:
    with pytest.raises(ValueError, match="period_ns=0"):
        MissedTicks(0)
