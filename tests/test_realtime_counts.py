"""Nothing lost silently in real time (issue 9): the plant and the controller publish and count
every sample and every step on every per-step topic, matched or not, so a message lost before
its reader matched (e.g. the recorder's pressure or diagnostics readers at start) is in the
``published`` counts the recorder checks its bag against (ehs_ros.loop.completeness: realtime
stamps have no grid, only the counts can tell). Lockstep keeps skipping unmatched topics: its
stamps are on a grid, a late reader sees the hole. On its own ROS domain (the harness)."""

from __future__ import annotations

from contextlib import ExitStack

import pytest

from ehs_ros.nodes._harness import Listener

pytestmark = [pytest.mark.ros]

START_TIMEOUT_S = 90.0


@pytest.mark.timeout(300)
def test_realtime_counts_every_sample_and_step_on_unmatched_per_step_topics_too():
    with ExitStack() as stack:
        # Nobody reads the pressures (source 'ideal': the controller neither) nor the diagnostics.
        listener = stack.enter_context(Listener(topics=("joint_state", "plant_status", "controller_status")))
        controller = stack.enter_context(listener.node_process("controller", {"mode": "realtime",
                                                                              "realtime_priority": 0}))
        assert controller.wait_for_output("controller at", START_TIMEOUT_S), controller.output()
        plant = stack.enter_context(listener.node_process("plant", {
            "mode": "realtime", "realtime_priority": 0, "wait_for_subscribers": 2, "duration_s": 1.0,
            "exit_when_done": True}))
        assert plant.wait(timeout=START_TIMEOUT_S) == 0, plant.output()
        assert controller.stop() == 0, controller.output()

        def final(key: str) -> dict | None:
            rows = [s for s in listener.json_rows(key) if s.get("final")]
            return rows[-1] if rows else None

        assert listener.wait_until(lambda: final("plant_status") and final("controller_status"), 30.0)
        plant_status, controller_status = final("plant_status"), final("controller_status")
    published = plant_status["published"]
    samples = plant_status["samples"]
    assert samples > 100, plant_status
    for key in ("joint_state", "chamber_pressure_a", "chamber_pressure_b"):
        assert published[listener.topic_name(key)] == samples, (key, published, samples)
    steps = controller_status["steps"]
    assert steps > 100, controller_status
    counts = controller_status["published"]
    assert counts[listener.topic_name("diagnostics")] == counts[listener.topic_name("valve_voltage")] == steps, counts
