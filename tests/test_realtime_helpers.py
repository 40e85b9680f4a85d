"""The realtime helpers of the nodes without DDS: the CPU wake-up latency request."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from ehs_ros.nodes import _realtime


@pytest.fixture(autouse=True)
def _fresh_request(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(_realtime, "_process_request", None)


def test_the_request_writes_the_latency_and_holds_the_file_open(tmp_path: Path) -> None:
    target = tmp_path / "cpu_dma_latency"
    target.write_bytes(b"")
    ok, what = _realtime.hold_cpu_wakeup_latency(25, path=str(target))
    assert ok, what
    assert target.read_bytes() == (25).to_bytes(4, "little")
    request = _realtime._process_request
    assert request is not None and request.fd is not None and os.fstat(request.fd).st_size == 4
    fd = request.fd
    ok, what = _realtime.hold_cpu_wakeup_latency(0, path=str(target))   # idempotent: one request
    assert ok and "already held" in what
    os.close(fd)


def test_a_refused_request_is_reported_not_raised(tmp_path: Path) -> None:
    ok, what = _realtime.hold_cpu_wakeup_latency(0, path=str(tmp_path / "missing" / "cpu_dma_latency"))
    assert not ok
    assert "refused" in what and "No such file" in what
    assert _realtime._process_request is None


def test_a_negative_latency_is_a_usage_error() -> None:
    with pytest.raises(ValueError, match="latency_us=-1"):
        _realtime.hold_cpu_wakeup_latency(-1)


# ---------------------------------------------------------------------- a node's own request
def test_a_node_request_holds_its_own_file_until_released(tmp_path: Path) -> None:
    target = tmp_path / "cpu_dma_latency"
    target.write_bytes(b"")
    first = _realtime.CpuWakeupLatencyRequest(path=str(target))
    second = _realtime.CpuWakeupLatencyRequest(path=str(target))
    ok, what = first.hold(0)
    assert ok and "<= 0 us held" in what and first.held
    ok, _ = second.hold(30)                    # each node its own request (the kernel takes the smallest)
    assert ok and first.fd != second.fd
    assert target.read_bytes() == (30).to_bytes(4, "little")     # written through its own descriptor
    os.fstat(first.fd)                         # and the first one still open: still held
    fd = first.fd
    first.release()
    assert not first.held and first.latency_us is None and second.held
    with pytest.raises(OSError):
        os.fstat(fd)                           # closed: the request ended
    first.release()                            # idempotent
    second.hold(5)                             # a new value replaces the request held
    assert second.latency_us == 5 and second.held
    second.release()
    assert _realtime._process_request is None      # the process-wide request is not touched


def test_a_node_request_refused_or_invalid(tmp_path: Path) -> None:
    request = _realtime.CpuWakeupLatencyRequest(path=str(tmp_path / "missing" / "cpu_dma_latency"))
    ok, what = request.hold(0)
    assert not ok and "refused" in what and "cpu_wakeup_latency_us:=-1" in what and not request.held
    for bad in (-1, 1.5, True, "0"):
        with pytest.raises(ValueError, match="latency_us="):
            request.hold(bad)  # type: ignore[arg-type]


# ---------------------------------------------------------------- SCHED_FIFO only in a node's own process
class _Recorded:
    """Stands in for os.sched_setscheduler and hold_cpu_wakeup_latency: records, changes nothing."""

    def __init__(self) -> None:
        self.sched: list[tuple[int, int]] = []
        self.latency: list[int] = []

    def setscheduler(self, tid: int, policy: int, _param: object) -> None:
        self.sched.append((tid, policy))

    def hold(self, latency_us: int = 0, path: str = "") -> tuple[bool, str]:
        self.latency.append(latency_us)
        return True, "CPU wake-up latency <= 0 us held (stand-in)"


@pytest.fixture
def recorded(monkeypatch: pytest.MonkeyPatch) -> _Recorded:
    r = _Recorded()
    monkeypatch.setattr(os, "sched_setscheduler", r.setscheduler)
    monkeypatch.setattr(_realtime, "hold_cpu_wakeup_latency", r.hold)
    return r


def test_a_node_outside_its_own_process_sets_no_process_wide_policy(recorded: _Recorded) -> None:
    ok, what = _realtime.set_realtime_priority(50, owns_process=False)
    assert not ok
    assert what.startswith("SCHED_FIFO 50 not set: this node runs in a process it does not own")
    assert "normal scheduling" in what
    assert recorded.sched == [] and recorded.latency == []          # nothing asked of the kernel
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_in_its_own_process_every_thread_gets_the_policy(recorded: _Recorded) -> None:
    ok, what = _realtime.set_realtime_priority(50, owns_process=True)
    tids = {int(t) for t in os.listdir("/proc/self/task")}
    assert ok, what
    assert {tid for tid, _ in recorded.sched} <= tids and len(recorded.sched) >= 1
    assert {policy for _, policy in recorded.sched} == {os.SCHED_FIFO}
    assert recorded.latency == [0]
    assert _realtime.set_realtime_priority(0, owns_process=False) == (True, "normal scheduling")
    with pytest.raises(ValueError, match="realtime_priority=120"):
        _realtime.set_realtime_priority(120, owns_process=False)


class _Log:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def info(self, text: str) -> None:
        self.lines.append(("info", text))

    def warning(self, text: str) -> None:
        self.lines.append(("warning", text))


def test_hold_wakeup_latency_follows_the_parameter(tmp_path: Path) -> None:
    target = tmp_path / "cpu_dma_latency"
    target.write_bytes(b"")
    request = _realtime.CpuWakeupLatencyRequest(path=str(target))
    log = _Log()
    assert _realtime.hold_wakeup_latency(request, 0, log) and request.held
    assert log.lines == [("info", f"CPU wake-up latency <= 0 us held ({target})")]
    assert not _realtime.hold_wakeup_latency(request, -1, log) and not request.held   # -1: no request
    assert len(log.lines) == 1
    refused = _realtime.CpuWakeupLatencyRequest(path=str(tmp_path / "missing"))
    assert not _realtime.hold_wakeup_latency(refused, 10, log)
    assert log.lines[-1][0] == "warning" and "refused" in log.lines[-1][1]


# ---------------------------------------------------------------------- timer lateness
def test_tick_lateness_percentiles_are_nearest_rank_to_the_microsecond() -> None:
    import numpy as np

    rng = np.random.default_rng(7)
    late_ns = rng.integers(0, 400_000, size=5_000)
    late_ns[:7] = [25_000_000, 0, -50, 999, 1_000, 19_999_999, 20_000_000]   # overflow, negative, edges
    hist = _realtime.TickLateness(max_us=20_000)
    for v in late_ns:
        hist.add(int(v))
    clipped = np.maximum(late_ns, 0)
    assert hist.n == late_ns.size and hist.max_ns == 25_000_000
    for q in (1.0, 50.0, 90.0, 99.0, 99.9):
        exact_us = np.sort(clipped)[int(np.ceil(q / 100 * clipped.size)) - 1] / 1000.0
        got = hist.percentile_us(q)
        assert got is not None and exact_us <= got <= exact_us + 1.0, (q, exact_us, got)
    assert hist.percentile_us(100.0) == 25_000.0
    summary = hist.summary()
    assert summary["ticks"] == late_ns.size and summary["max_us"] == 25_000.0
    assert "woke p50" in hist.text() and "after the deadline" in hist.text()


def test_tick_lateness_before_the_first_tick_and_bad_input() -> None:
    hist = _realtime.TickLateness()
    assert hist.summary() == {"ticks": 0, "p50_us": None, "p99_us": None, "max_us": None}
    assert hist.text() == "no ticks"
    hist.add(3_400)
    assert hist.percentile_us(50.0) == 3.4             # within the maximum's bin: the maximum
    with pytest.raises(ValueError, match="q=0"):
        hist.percentile_us(0)
    with pytest.raises(ValueError, match="max_us=0"):
        _realtime.TickLateness(max_us=0)


def test_the_periodic_thread_records_the_lateness_of_every_tick() -> None:
    import threading
    import time

    done = threading.Event()
    seen: list[int] = []

    def tick(deadline_ns: int) -> None:
        seen.append(deadline_ns)
        if len(seen) >= 20:
            done.set()

    period = 1_000_000
    thread = _realtime.PeriodicThread(period, tick, time.monotonic_ns() + period, on_error=lambda exc: done.set())
    thread.start()
    try:
        assert done.wait(60.0)
    finally:
        thread.stop()
        thread.join(5.0)
    assert thread.lateness.n == thread.ticks == len(seen)
    assert thread.lateness.summary()["p99_us"] is not None


@pytest.mark.parametrize("process, level, policy_set", [
    ("embedded", "warning", False),          # a test's process, another program's
    ("composed", "warning", False),          # the composed loop's three nodes
    ("own", "info", True),                   # ehs-plant, ehs-controller
])
def test_the_plant_and_controller_ask_for_sched_fifo_only_in_their_own_process(
        recorded: _Recorded, process: str, level: str, policy_set: bool) -> None:
    """The hook the plant (_start_realtime) and the controller (_activate) call, on a stand-in
    node: what the process told the node decides, with one log line."""
    from types import SimpleNamespace

    from ehs_ros.nodes._managed import ManagedLoopNode
    from ehs_ros.nodes._params import EMBEDDED, OWN_PROCESS
    from ehs_ros.nodes.composed import companion_processes

    told = {"embedded": EMBEDDED, "composed": companion_processes()["plant"], "own": OWN_PROCESS}[process]
    node = SimpleNamespace(process=told, log=_Log())
    ManagedLoopNode._apply_realtime_priority(node, 50)
    assert len(node.log.lines) == 1 and node.log.lines[0][0] == level, node.log.lines
    assert node.log.lines[0][1].startswith("realtime priority: SCHED_FIFO 50")
    assert bool(recorded.sched) is policy_set
    ManagedLoopNode._apply_realtime_priority(node, 0)
    assert len(node.log.lines) == 1                             # 0: nothing, not even a line


def test_the_node_classes_default_to_a_process_they_do_not_own() -> None:
    """A node made in-process (a test, an application) is embedded unless told otherwise; the
    composed loop tells its three nodes so; only the entry points say they own theirs."""
    import inspect

    from ehs_ros.nodes import controller, plant, recorder
    from ehs_ros.nodes._managed import ManagedLoopNode
    from ehs_ros.nodes._params import EMBEDDED, OWN_PROCESS
    from ehs_ros.nodes.composed import companion_processes

    assert inspect.signature(ManagedLoopNode.__init__).parameters["process"].default is EMBEDDED
    assert inspect.signature(recorder.Recorder.__init__).parameters["process"].default is EMBEDDED
    assert not EMBEDDED.owned and OWN_PROCESS.owned
    assert not any(p.owned for p in companion_processes().values())
    for module in (plant, controller):
        assert "process=OWN_PROCESS" in inspect.getsource(module.main)
    assert "Recorder(OWN_PROCESS" in inspect.getsource(recorder._RecorderProcess)


class _StuckMain(_realtime.PeriodicThread):
    """A PeriodicThread whose main thread is "kept off its CPU" the n-th times it waits for a
    deadline, n in ``stuck``: it waits there until the backup has run that deadline (or it
    was skipped, or 30 s). ``stuck_ticks``: the deadlines' indices."""

    def __init__(self, stuck: set[int], *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.stuck = stuck
        self.stuck_ticks: set[int] = set()
        self.waits = 0
        self.ran: dict[int, str] = {}
        self.failed_at: int | None = None
        self.progress = __import__("threading").Condition()

    def _wait_for(self, deadline: int) -> None:
        super()._wait_for(deadline)
        self.waits += 1
        if self.waits in self.stuck:
            index = (deadline - self.first_deadline_ns) // self.period_ns
            self.stuck_ticks.add(index)
            with self.progress:
                self.progress.wait_for(lambda: index in self.ran or self._stop_event.is_set()
                                       or self._deadline > deadline, 30.0)


def _backup_run(stuck: set[int], n: int, fail_in_backup: bool = False, backup_after_ns: int = 250_000):
    import threading
    import time

    done = threading.Event()
    errors: list[BaseException] = []
    running = [0]
    overlaps = [0]
    period = 20_000_000                 # (long: a machine stall rarely skips a deadline of this test)

    def tick(deadline_ns: int) -> None:
        running[0] += 1
        overlaps[0] += running[0] > 1
        index = (deadline_ns - thread.first_deadline_ns) // period
        try:
            if fail_in_backup and threading.current_thread().name.endswith("-backup"):
                thread.failed_at = index
                raise RuntimeError(f"tick {index} failed")
            with thread.progress:
                thread.ran[index] = threading.current_thread().name
                thread.progress.notify_all()
            if len(thread.ran) >= n:
                done.set()
        finally:
            running[0] -= 1

    def on_error(exc: BaseException) -> None:
        errors.append(exc)
        done.set()
        with thread.progress:                          # (the stop event is set: a stuck main thread goes on)
            thread.progress.notify_all()

    thread = _StuckMain(stuck, period, tick, time.monotonic_ns() + period, on_error=on_error, name="test-main",
                        backup_after_ns=backup_after_ns)
    thread.start()
    try:
        assert done.wait(60.0)
    finally:
        thread.stop()
        thread.join(10.0)
    assert not thread.is_alive()
    return thread, errors, overlaps[0]


@pytest.mark.parametrize("placement, timer", [("pinned", False), ("pinned", True), ("follow", True),
                                              ("follow", False)])
def test_the_backup_runs_the_ticks_the_main_thread_cannot_start(monkeypatch: pytest.MonkeyPatch,
                                                                placement: str, timer: bool) -> None:
    """Two CPUs: pinned, the main thread on the first and the backup on the second; follow, the
    backup moved off the main thread's CPU whenever the main thread runs there. A tick whose
    main thread is kept from starting is run by the backup, once (never again by the main
    thread, never two ticks at once), and counted; the others by the main thread. Waiting on a
    timer (timerfd) or sleeping until the time armed."""
    monkeypatch.setattr(_realtime.os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(_realtime, "BACKUP_PLACEMENT", placement)
    monkeypatch.setattr(_realtime, "BACKUP_TIMER", timer)
    pinned: list[tuple[int, int]] = []
    monkeypatch.setattr(_realtime, "pin_thread", lambda tid, cpu: pinned.append((tid, cpu)) or True)
    where = iter([0, 1, 1] + [0] * 1000)                              # the main thread's CPU, tick by tick
    monkeypatch.setattr(_realtime, "current_cpu", lambda: next(where))
    thread, errors, overlaps = _backup_run({3, 4, 9}, 12)
    stuck = thread.stuck_ticks
    assert not errors and overlaps == 0
    wake = thread.backup_wake
    assert wake is not None and wake._fd is None                      # (closed as the backup ended)
    if placement == "pinned":
        assert sorted(pinned) == [(0, 0), (0, 1)] and wake.moves == 0, pinned    # each bound by itself
    else:       # bound to CPU 1; the main thread on it after its 2nd and 3rd tick: moved to 0, and back
        assert pinned[:3] == [(0, 1), (wake.tid, 0), (wake.tid, 1)], pinned
        assert wake.moves == 2 and wake.cpu == 1
    ran = dict(sorted(thread.ran.items()))
    by_backup = {i for i, name in ran.items() if name == "test-main-backup"}
    assert stuck & set(ran) <= by_backup and by_backup & stuck     # (a machine stall may skip one: an overrun)
    assert thread.backup_ticks == sum(name == "test-main-backup" for name in ran.values())
    # each deadline at most once, in order: every index up to the last run, bar counted overruns
    assert len(ran) == thread.ticks and max(ran) + 1 == thread.ticks + thread.overruns


def test_no_backup_with_one_cpu_or_when_asked_for_none(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(_realtime.os, "sched_getaffinity", lambda pid: {3})
    assert _realtime.backup_cpus() is None
    thread = _realtime.PeriodicThread(1_000_000, lambda d: None, 0, on_error=lambda e: None, backup_after_ns=250_000)
    assert thread.cpus is None
    monkeypatch.setattr(_realtime.os, "sched_getaffinity", lambda pid: {7, 2, 5})
    assert _realtime.backup_cpus() == (2, 5, 7)
    assert _realtime.PeriodicThread(1_000_000, lambda d: None, 0, on_error=lambda e: None,
                                    backup_after_ns=0).cpus is None
    monkeypatch.setattr(_realtime, "_backup_after_ns", 0)            # the default outside a loop process
    assert _realtime.PeriodicThread(1_000_000, lambda d: None, 0, on_error=lambda e: None).cpus is None
    monkeypatch.setattr(_realtime, "_backup_after_ns", _realtime.BACKUP_AFTER_NS)   # prepare_loop_process's
    assert _realtime.PeriodicThread(1_000_000, lambda d: None, 0, on_error=lambda e: None).cpus == (2, 5, 7)
    with pytest.raises(ValueError, match="backup_after_ns=-1"):
        _realtime.PeriodicThread(1_000_000, lambda d: None, 0, on_error=lambda e: None, backup_after_ns=-1)


def test_a_tick_failing_in_the_backup_stops_both_threads_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """The failing tick is run by the backup (the main thread is kept off it): on_error once,
    no later tick, and both threads end (join from inside a tick never waits on itself)."""
    monkeypatch.setattr(_realtime.os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(_realtime, "pin_thread", lambda tid, cpu: True)
    thread, errors, overlaps = _backup_run(set(range(3, 2_000)), 1_000, fail_in_backup=True)
    failed = thread.failed_at
    assert failed is not None and [str(e) for e in errors] == [f"tick {failed} failed"] and overlaps == 0
    assert max(thread.ran, default=-1) < failed and thread._backup is not None and not thread._backup.is_alive()
