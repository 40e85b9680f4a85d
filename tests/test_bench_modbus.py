"""bench/bench_modbus.py's classification of late samples, on made-up logs (no bench run)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[1] / "bench" / "bench_modbus.py"
_spec = importlib.util.spec_from_file_location("bench_modbus", _PATH)
assert _spec is not None and _spec.loader is not None
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

TAU = 2_000_000
LEAD = 1_500_000
WAIT = 500_000
RTT = 300_000
FIRST = 10_000_000_000
N = 40


def _logs(late_tick: int, woke_late: int = 0, rtt: int = RTT, by: int = 0, loop_late: int = 5_000,
          skip_read: bool = False):
    """A run of N ticks where every read goes as usual but the one for ``late_tick``."""
    grid = np.arange(N, dtype=np.int64)
    deadline = FIRST + grid * TAU
    wake = deadline + 5_000
    wake[late_tick] = deadline[late_tick] + loop_late
    end = wake + 100_000
    rows = []
    for k in range(N):
        if skip_read and k == late_tick:
            continue
        scheduled = int(deadline[k]) - LEAD
        woke = scheduled + (woke_late if k == late_tick else 10_000)
        sent = woke + 5_000
        reply = sent + (rtt if k == late_tick else RTT)
        rows.append((k + 1, k, scheduled, woke, sent, reply, by if k == late_tick else 0))
    poll_log = np.array(rows, dtype=np.int64)
    late = np.zeros(N, dtype=bool)
    late[late_tick] = True
    return grid, wake, end, late, poll_log


def _classify(logs, write_log=None, **kwargs):
    grid, wake, end, late, poll_log = logs
    writes = np.zeros((0, 2), dtype=np.int64) if write_log is None else np.array(write_log, dtype=np.int64)
    return bench.classify_late(grid, wake, end, late, poll_log, writes, FIRST, TAU, WAIT, **kwargs)


def test_a_read_whose_thread_woke_too_late_is_poll_late():
    out = _classify(_logs(20, woke_late=1_800_000), shared_connection=False)
    event, = out["events"]
    assert event["cause"] == "poll_late" and out["causes"]["poll_late"] == 1
    assert event["woke_late_us"] == pytest.approx(1800.0) and event["deadline_ns"] == FIRST + 20 * TAU


def test_a_backup_read_started_late_by_design_with_a_slow_reply_is_a_slow_reply():
    """The backup reader starts 0.2 ms after the schedule; its reply came 2.1 ms later than
    usual: the slow reply is the cause (the larger delay), split by the server's log."""
    logs = _logs(20, woke_late=250_000, rtt=2_400_000, by=1)
    sent = FIRST + 20 * TAU - LEAD + 255_000
    server_log = np.array([(sent + 2_000_000, sent + 2_300_000, 4), (sent + 2_310_000, sent + 2_350_000, 16)])
    out = _classify(logs, shared_connection=False, server_log=server_log)
    event, = out["events"]
    assert event["cause"] == "slow_reply" and event["backup_read"] is True
    assert event["slow_reply_part"] == "server_woke_late" and out["slow_reply_parts"]["server_woke_late"] == 1
    assert event["to_server_us"] == pytest.approx(2000.0) and event["service_us"] == pytest.approx(300.0)


@pytest.mark.parametrize("shared, cause", [(True, "behind_write"), (False, "poll_late_command_busy")])
def test_a_late_start_with_a_valve_write_in_flight(shared, cause):
    """Behind the write only where the write holds the read's connection (shared); with an own
    command connection the write was only busy at the time."""
    scheduled = FIRST + 20 * TAU - LEAD
    out = _classify(_logs(20, woke_late=1_800_000), [(scheduled - 100_000, scheduled + 1_700_000)],
                    shared_connection=shared)
    assert out["events"][0]["cause"] == cause


def test_the_loop_thread_a_period_late_and_a_read_never_taken():
    assert _classify(_logs(20, loop_late=TAU + 1))["events"][0]["cause"] == "loop_stalled"
    assert _classify(_logs(20, skip_read=True))["events"][0]["cause"] == "read_skipped"
