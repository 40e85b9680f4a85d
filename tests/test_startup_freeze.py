"""What a process owner does before its realtime loop runs (ehs_ros.nodes._realtime.
prepare_loop_process): the garbage-collector freeze (a full collection of a process with numpy,
numba and pymodbus loaded stops every thread of it for tens of milliseconds: a 500 Hz loop skips
deadlines) and a short interpreter switch interval (a loop thread never waits ms for the lock)."""

from __future__ import annotations

import gc
from types import SimpleNamespace

import pytest

from ehs_ros.nodes import _realtime


def test_freeze_moves_the_objects_so_far_out_of_the_collectors_sight() -> None:
    gc.unfreeze()
    try:
        kept = [[i] for i in range(1000)]          # tracked containers that outlive the call
        _realtime.freeze_startup_objects()
        assert gc.get_freeze_count() >= len(kept)
        assert gc.get_count()[0] < 700              # the collection ran first: generation 0 was emptied
    finally:
        gc.unfreeze()


@pytest.mark.parametrize("process, frozen", [("embedded", False), ("composed", False), ("own", True)])
@pytest.mark.parametrize("priority", [0, 50])
def test_a_node_freezes_at_its_loop_start_only_in_its_own_process(monkeypatch: pytest.MonkeyPatch, process: str,
                                                                    frozen: bool, priority: int) -> None:
    """The hook the plant (_start_realtime) and the controller (_activate) call as their
    realtime loop starts: the node freezes only a process it owns, with or without SCHED_FIFO."""
    from ehs_ros.nodes._managed import ManagedLoopNode
    from ehs_ros.nodes._params import EMBEDDED, OWN_PROCESS
    from ehs_ros.nodes.composed import companion_processes

    calls: list[str] = []
    monkeypatch.setattr(_realtime, "prepare_loop_process", lambda: calls.append("freeze"))
    monkeypatch.setattr(_realtime, "set_realtime_priority",
                        lambda priority, wakeup_latency_us=None, *, owns_process: (owns_process, "stub"))
    told = {"embedded": EMBEDDED, "composed": companion_processes()["plant"], "own": OWN_PROCESS}[process]
    lines: list[str] = []
    node = SimpleNamespace(process=told, log=SimpleNamespace(info=lines.append, warning=lines.append))
    ManagedLoopNode._apply_realtime_priority(node, priority)
    assert calls == (["freeze"] if frozen else [])
    assert len(lines) == (1 if priority else 0)


def test_the_loop_process_gets_a_short_switch_interval_never_a_longer_one(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setattr(_realtime, "freeze_startup_objects", lambda: None)
    monkeypatch.setattr(_realtime, "_backup_after_ns", 0)       # restored after the test
    before = sys.getswitchinterval()
    try:
        sys.setswitchinterval(0.005)
        _realtime.prepare_loop_process()
        assert sys.getswitchinterval() == pytest.approx(_realtime.LOOP_SWITCH_INTERVAL_S, abs=2e-6)
        assert _realtime._backup_after_ns == 0                   # no backup threads unless asked for
        _realtime.prepare_loop_process(backup=True)
        assert _realtime._backup_after_ns == _realtime.BACKUP_AFTER_NS      # PeriodicThreads get a backup
        sys.setswitchinterval(5e-5)                 # already shorter: kept
        _realtime.prepare_loop_process()
        assert sys.getswitchinterval() == pytest.approx(5e-5, abs=2e-6)  # (kept to the microsecond)
    finally:
        sys.setswitchinterval(before)


def test_the_replay_node_prepares_its_own_process_only_before_its_player_starts(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """One home of the loop process's set-up: the replay node calls prepare_loop_process (no
    switch interval of its own), in its own process only, before the player thread starts."""
    from ehs_ros.nodes import replay

    assert not hasattr(replay, "SWITCH_INTERVAL_S")
    calls: list[str] = []
    monkeypatch.setattr(_realtime, "prepare_loop_process", lambda: calls.append("prepare"))
    thread = SimpleNamespace(start=lambda: calls.append("player"))
    replay.ReplayNode.start(SimpleNamespace(owns_process=True, _thread=thread))   # type: ignore[arg-type]
    assert calls == ["prepare", "player"]
    calls.clear()
    replay.ReplayNode.start(SimpleNamespace(owns_process=False, _thread=thread))  # type: ignore[arg-type]
    assert calls == ["player"]
    made: list[dict] = []
    monkeypatch.setattr(replay, "ReplayNode", lambda **kwargs: made.append(kwargs))
    monkeypatch.setattr(replay, "run_node", lambda name, factory, argv: factory("context") or 0)
    replay.main([])
    assert made == [{"context": "context", "owns_process": True}]     # main: the process is the node's


def test_the_composed_loop_process_gets_the_same_set_up(monkeypatch: pytest.MonkeyPatch) -> None:
    """composed.main prepares its process like the other loop processes (the gc freeze and the
    switch interval), after the loop's start-up and before it runs."""
    from rclpy.task import Future

    from ehs_ros.nodes import composed

    calls: list[str] = []

    class Loop:
        def __init__(self, context: object) -> None:
            self.stop = Future()

        def start(self) -> None:
            calls.append("start")

        def run(self) -> int:
            calls.append("run")
            return 0

        def destroy(self) -> None:
            calls.append("destroy")

    monkeypatch.setattr(composed, "ComposedLoop", Loop)
    monkeypatch.setattr(_realtime, "prepare_loop_process", lambda: calls.append("prepare"))
    monkeypatch.setattr(_realtime, "freeze_startup_objects", lambda: calls.append("freeze only"))
    assert composed.main(["composed"]) == 0
    assert calls == ["start", "prepare", "run", "destroy"]
