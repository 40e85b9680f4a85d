"""A realtime run gives a complete bag however late its recorder starts (or refuses clearly).

A realtime plant cannot re-send a sample, so ``wait_for_recorder`` (set by ``ehs-ros run`` and
the launch file in realtime) holds its first sample until the recorder is ready and matched by
every per-step publisher (ehs_ros.loop.recorder_gate). The gate's logic is tested without ROS;
the node tests run on their own ROS domain (the harness)."""

from __future__ import annotations

import json
import time
from contextlib import ExitStack
from pathlib import Path

import pytest

from ehs_ros.bag import read_metadata
from ehs_ros.loop.plant_lockstep import RecorderProgress
from ehs_ros.loop.recorder_gate import GIVE_UP, OPEN, WAIT, RecorderGate, TopicMatch
from ehs_ros.nodes._harness import Listener

START_TIMEOUT_S = 90.0
S = 1_000_000_000
MATCHED = {"/plant/joint_state": TopicMatch(True, 2, 2), "/plant/chamber_pressure_a": TopicMatch(True, 1, 1)}


# ---------------------------------------------------------------- the gate, ROS-free
def test_the_gate_waits_for_the_recorders_progress_then_its_readiness_then_the_writers_match() -> None:
    gate = RecorderGate(10 * S)
    assert gate.check(0, MATCHED) == WAIT
    assert "no recorder_progress" in gate.waiting_for(MATCHED)
    gate.on_progress(RecorderProgress(False, None, "/recorder", ("/plant/chamber_pressure_b",)))
    assert gate.check(1 * S, MATCHED) == WAIT
    assert "/plant/chamber_pressure_b" in gate.waiting_for(MATCHED)
    gate.on_progress(RecorderProgress(True, None, "/recorder"))
    # the recorder matched the plant's writer (reader side), the writer not yet the recorder
    late = {**MATCHED, "/plant/chamber_pressure_a": TopicMatch(True, 1, 0)}
    assert gate.check(2 * S, late) == WAIT
    assert "/plant/chamber_pressure_a (0 of 1 readers matched)" in gate.waiting_for(late)
    absent = {**MATCHED, "/plant/joint_state": TopicMatch(False, 1, 1)}
    assert gate.check(3 * S, absent) == WAIT
    assert "recorder not among its readers" in gate.waiting_for(absent)
    assert not gate.opened
    assert gate.check(4 * S, MATCHED) == OPEN
    assert gate.opened and gate.check(5 * S, late) == OPEN          # once open it stays open


def test_the_gate_gives_up_with_the_reason_after_its_timeout() -> None:
    gate = RecorderGate(2 * S)
    assert gate.check(5 * S, MATCHED) == WAIT       # the time-out counts from the first check
    assert gate.check(6 * S, MATCHED) == WAIT
    assert gate.check(7 * S, MATCHED) == GIVE_UP
    assert gate.failure.startswith("not starting: no recorder_progress from a recorder after 2 s")
    assert "recorder_timeout_s" in gate.failure
    with pytest.raises(ValueError, match="timeout_ns"):
        RecorderGate(0)


# ---------------------------------------------------------------- the nodes
@pytest.mark.ros
@pytest.mark.timeout(400)
def test_a_realtime_run_whose_recorder_starts_late_gives_a_complete_bag(tmp_path: Path) -> None:
    bag_dir = tmp_path / "late"
    with ExitStack() as stack:
        # The listener reads joint_state: with the controller that makes the plant's two
        # subscribers, so without the gate the plant would start before the recorder exists.
        listener = stack.enter_context(Listener(topics=("joint_state", "plant_status")))
        controller = stack.enter_context(listener.node_process("controller", {"mode": "realtime",
                                                                              "realtime_priority": 0}))
        assert controller.wait_for_output("controller at", START_TIMEOUT_S), controller.output()
        plant = stack.enter_context(listener.node_process("plant", {
            "mode": "realtime", "realtime_priority": 0, "wait_for_subscribers": 2, "duration_s": 1.0,
            "exit_when_done": True, "wait_for_recorder": True, "recorder_timeout_s": 300.0}))
        assert plant.wait_for_output("configured", START_TIMEOUT_S), plant.output()
        assert listener.wait_until(lambda: listener.matched("joint_state") >= 1, START_TIMEOUT_S)
        time.sleep(2.0)                  # the recorder comes late (not a timing assertion)
        assert listener.count("joint_state") == 0, plant.output()          # no sample without the recorder
        assert "starting realtime" not in plant.output()
        recorder = stack.enter_context(listener.node_process("recorder", {"output_dir": str(bag_dir)}))
        assert plant.wait(timeout=START_TIMEOUT_S + 60.0) == 0, plant.output() + recorder.output()
        assert plant.output().count("ready and matched on every per-step topic") == 1, plant.output()
        assert controller.stop(timeout=30.0) in (0, -2), controller.output()
        assert recorder.stop(timeout=60.0) == 0, recorder.output()
        recorder_log = recorder.output()
    record = json.loads(read_metadata(bag_dir).custom_data["ehs_ros.completeness"])
    assert record["complete"] is True, (record["problems"], recorder_log)
    assert len(record["status_sources"]) == 2
    joint = next(entry for name, entry in record["topics"].items() if name.endswith("plant/joint_state"))
    assert joint["written"] == joint["published"] > 100, joint


@pytest.mark.ros
@pytest.mark.timeout(300)
def test_a_realtime_plant_waiting_for_a_recorder_that_never_comes_refuses_in_one_line() -> None:
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state",)))
        plant = stack.enter_context(listener.node_process("plant", {
            "mode": "realtime", "realtime_priority": 0, "wait_for_subscribers": 1, "duration_s": 1.0,
            "exit_when_done": True, "wait_for_recorder": True, "recorder_timeout_s": 2.0}))
        assert plant.wait(timeout=START_TIMEOUT_S + 60.0) == 1, plant.output()
        output = plant.output()
    assert listener.count("joint_state") == 0
    assert "fault: not starting: no recorder_progress from a recorder after 2 s" in output, output
    assert "Traceback" not in output
