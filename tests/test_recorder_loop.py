"""The recorder in the real loop (plant, controller, recorder as processes, isolated by the
harness's domain and topic prefix): the bag follows a run-time law switch (issue 6 item 8) and
the completeness record counts against the nodes' own statuses."""

from __future__ import annotations

import json
from contextlib import ExitStack
from pathlib import Path

import pytest

from ehs_ros.bag import read_metadata
from ehs_ros.nodes._harness import Listener
from ehs_ros.runs import read_run

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(300)]
START_TIMEOUT_S = 60.0


def _set(listener: Listener, client, **values):
    from rclpy.parameter import Parameter

    response = listener.call(lambda: client.set_parameters([Parameter(k, value=v) for k, v in values.items()]),
                             timeout=10.0)
    return response.results[0]


def test_the_bag_keeps_every_settings_revision_and_is_complete_after_a_law_switch(tmp_path: Path) -> None:
    from rclpy.parameter_client import AsyncParameterClient

    bag_dir = tmp_path / "switch"
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("diagnostics", "controller_settings")))
        recorder = stack.enter_context(listener.node_process("recorder", {"output_dir": str(bag_dir)}))
        assert recorder.wait_for_output("recording", START_TIMEOUT_S), recorder.output()
        controller = stack.enter_context(listener.node_process("controller", {"law": "levant"}))
        assert controller.wait_for_output("controller at", START_TIMEOUT_S), controller.output()
        plant = stack.enter_context(listener.node_process("plant", {"wait_for_subscribers": 2,
                                                                    "recorder_window": 50}))
        assert listener.wait_until(lambda: listener.count("diagnostics") > 300, START_TIMEOUT_S), \
            plant.output() + recorder.output()
        client = AsyncParameterClient(listener.node, "controller")
        assert client.wait_for_services(timeout_sec=20.0)
        before = listener.count("diagnostics")
        result = _set(listener, client, law="optimal_reaching")
        assert result.successful, result.reason
        assert listener.wait_until(lambda: listener.count("diagnostics") > before + 500, 60.0), controller.output()
        # the order that loses nothing: plant, controller, then the recorder (it drains)
        assert plant.stop(timeout=30.0) in (0, -2)
        assert controller.stop(timeout=30.0) in (0, -2)
        assert recorder.stop(timeout=60.0) == 0, recorder.output()
        recorder_log = recorder.output()
    custom = read_metadata(bag_dir).custom_data
    history = json.loads(custom["controller.settings_history"])
    assert [h["law"] for h in history] == ["levant", "optimal_reaching"]
    assert [h["revision"] for h in history] == [0, 1]
    assert history[0]["effective_after_stamp_ns"] is None
    assert isinstance(history[1]["effective_after_stamp_ns"], int) and history[1]["effective_after_stamp_ns"] > 0
    record = json.loads(custom["ehs_ros.completeness"])
    assert record["complete"] is True, (record["problems"], recorder_log)
    assert len(record["status_sources"]) == 2                     # plant and controller counted
    run = read_run(bag_dir)
    assert run.settings_history == history
    assert run.complete is True
    # the switch is where the history says: the samples after it were answered by the new law
    switch_s = history[1]["effective_after_stamp_ns"] * 1e-9
    assert run.diagnostics["t_s"].max() > switch_s
    assert "bag complete" in recorder_log
