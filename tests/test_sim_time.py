"""``use_sim_time:=true`` on the loop's nodes, as the launch file's ``use_sim_time`` argument
sets it: a lockstep loop still runs and ends. The lockstep plant is the source of /clock, so
a timer of it on the ROS clock (its start poll, its lockstep poll) would never fire before its
first /clock: the plant stayed configured, never started, and the launch hung. Separate
processes over DDS on the test's own domain (the harness's Listener), no ros2cli needed."""

from __future__ import annotations

from contextlib import ExitStack

import pytest

from ehs_ros.nodes._harness import Listener

pytestmark = [pytest.mark.ros]

START_TIMEOUT_S = 90.0          # process start + numba load/compile on a loaded 2-core machine


@pytest.mark.timeout(300)
def test_a_lockstep_loop_with_use_sim_time_runs_to_its_end():
    duration_s, tau_s = 0.5, 1e-3
    n_samples = int(round(duration_s / tau_s)) + 1
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "diagnostics")))
        controller = stack.enter_context(listener.node_process("controller", {"use_sim_time": True}))
        assert controller.wait_for_output("active: answering samples", START_TIMEOUT_S), controller.output()
        plant = stack.enter_context(listener.node_process("plant", {
            "use_sim_time": True, "duration_s": duration_s, "exit_when_done": True, "wait_for_subscribers": 2}))
        assert plant.wait_for_output("done: t = ", START_TIMEOUT_S + 60.0), (plant.output(), controller.output())
        assert plant.wait(timeout=30.0) == 0, plant.output()
        assert listener.wait_until(lambda: listener.count("diagnostics") >= n_samples, 30.0), (
            listener.count("diagnostics"), controller.output())
