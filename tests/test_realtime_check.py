"""The machine check (ehs_ros.realtime_check, ehs-ros check-realtime): the floor and the rate held
from a check's counts (pure, no clock), and one short check run for real (its wiring only: no
figure of this machine is asserted)."""

from __future__ import annotations

import json

import pytest

from ehs_ros.realtime_check import BINS_US, CheckResult, assess, distribution, from_dict


def test_a_quiet_machine_holds_the_rate_and_names_the_rate_it_could_hold() -> None:
    floor, max_rate, held = assess(1000.0, due=2000, missed=0, floor_lateness_us=50.0, longest_gap_ms=1.05)
    assert (floor, max_rate, held) == (50.0, 10_000.0, True)


def test_a_rate_whose_period_is_shorter_than_twice_the_floor_is_not_held() -> None:
    floor, max_rate, held = assess(20_000.0, due=40_000, missed=10, floor_lateness_us=39.0, longest_gap_ms=0.2)
    assert floor == 39.0 and not held
    assert max_rate == pytest.approx(1e6 / 78.0) and max_rate < 20_000.0


def test_more_than_a_tenth_of_a_percent_missed_makes_the_longest_gap_the_floor() -> None:
    floor, max_rate, held = assess(1000.0, due=2000, missed=3, floor_lateness_us=40.0, longest_gap_ms=4.0)
    assert not held and floor == 4000.0 and max_rate == pytest.approx(125.0)
    # one missed tick of 2000 (0.05 %) is within the share: the lateness decides
    assert assess(1000.0, due=2000, missed=1, floor_lateness_us=40.0, longest_gap_ms=2.0)[2]


def test_the_distribution_keeps_every_tick() -> None:
    counts = [0] * 20_001
    counts[3], counts[60], counts[700], counts[20_000] = 5, 2, 1, 1
    d = distribution(counts)
    assert sum(d.values()) == 9 and len(d) == len(BINS_US) + 1
    assert d["0-10 us"] == 5 and d["50-100 us"] == 2 and d["500-1000 us"] == 1 and d["> 5000 us"] == 1


def _result(**kw) -> CheckResult:
    base = dict(rate_hz=20_000.0, duration_s=2.0, priority=50, fifo_granted=True, fifo="SCHED_FIFO 50 for 2 threads",
                wakeup_request_granted=False, wakeup_request="refused", due=40_000, taken=39_990, missed=10,
                late=300, lateness_us={"p50": 1.0, "p99": 9.0, "p99.9": 39.0, "max": 954.0},
                distribution={"0-10 us": 39_000}, longest_gap_ms=0.2,
                machine={"load_before": 0.5, "load_after": 0.6, "idle_pct": 40.0, "steal_pct": 0.3},
                floor_us=39.0, max_rate_hz=1e6 / 78.0, held=False)
    base.update(kw)
    return CheckResult(**base)  # type: ignore[arg-type]


def test_a_rate_beyond_the_floor_warns_naming_the_floor_and_a_held_one_does_not() -> None:
    r = _result()
    assert r.warning is not None and "20000 Hz is beyond this machine's floor of 39 us" in r.warning
    assert "holds about 12821 Hz" in r.warning and r.lines()[-1] == r.warning
    assert "NOT HELD" in r.summary_line() and "floor 39 us" in r.summary_line()
    held = _result(rate_hz=1000.0, held=True, missed=0, max_rate_hz=12_821.0)
    assert held.warning is None and "NOT HELD" not in held.summary_line()
    assert "CPU wake-up latency request: NOT granted" in "\n".join(held.lines())
    assert from_dict(json.loads(json.dumps(r.as_dict()))) == r


def test_check_realtime_runs_and_reports_its_set_up(tmp_path) -> None:
    """A short check at normal scheduling, in a process of its own (it sets up the process as a
    node's): it reports what it measured and what it was granted; nothing of the machine's
    speed is asserted."""
    import subprocess
    import sys

    out = tmp_path / "check.json"
    done = subprocess.run([sys.executable, "-m", "ehs_ros.cli", "check-realtime", "--rate", "500", "--duration",
                           "0.2", "--priority", "0", "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    text = done.stdout
    assert "bare periodic loop at 500 Hz" in text and "SCHED_FIFO 0: NOT granted" in text
    assert "stolen by the host (steal time)" in text and "floor:" in text and "holds about" in text
    data = json.loads(out.read_text())
    assert data["due"] == data["taken"] + data["missed"] and data["due"] >= 90
    assert data["fifo_granted"] is False


def test_the_run_sizes_the_stale_timeout_to_the_checks_stalls_within_a_cap() -> None:
    from ehs_ros.realtime_check import STALE_TIMEOUT_MAX_S, STALL_MARGIN, stale_timeout_for

    quiet = _result(longest_gap_ms=1.2)
    assert stale_timeout_for(quiet, 0.02) == (0.02, None)                 # the default holds: unchanged
    stalled, why = stale_timeout_for(_result(longest_gap_ms=10.0), 0.02)
    assert stalled == pytest.approx(STALL_MARGIN * 0.01) and why is not None
    assert "3 x the check's longest gap 10 ms" in why and "default 0.02 s" in why
    capped, why = stale_timeout_for(_result(longest_gap_ms=500.0), 0.02)
    assert capped == STALE_TIMEOUT_MAX_S and why is not None and "capped at 0.1 s" in why
