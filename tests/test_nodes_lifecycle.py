"""The plant and the controller as managed (lifecycle) nodes, driven through the standard
services ``<node>/change_state`` and ``<node>/get_state`` (ehs_ros.nodes.lifecycle_client).

In order (configure, activate, deactivate, cleanup, shutdown: the loop runs while both are
active, the valve is neutral after the plant's deactivate, both processes end after
shutdown); out of order (activate while unconfigured: refused by the state machine, with
the reason in the node's log, and the node still answers); a configure that fails on a bad
parameter (FAILURE, one line naming the value, still unconfigured). Each test on its own
ROS domain and topic prefix (ehs_ros.nodes._harness).
"""

from __future__ import annotations

from contextlib import ExitStack

import pytest

from ehs_ros.nodes._harness import Listener
from ehs_ros.nodes.lifecycle_client import LifecycleClient

pytestmark = [pytest.mark.ros]

START_TIMEOUT_S = 90.0
CALL_TIMEOUT_S = 60.0


def _managed(listener: Listener, node: str, params: dict | None = None):
    return listener.node_process(node, {"autostart": False, **(params or {})})


@pytest.mark.timeout(300)
def test_lifecycle_transitions_in_order_run_the_loop_and_leave_the_valve_neutral():
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "valve_voltage", "plant_status",
                                                        "safety_events")))
        lc = LifecycleClient(listener.node)
        controller = stack.enter_context(_managed(listener, "controller"))
        plant = stack.enter_context(_managed(listener, "plant", {"wait_for_subscribers": 2}))
        names = {"plant": f"/{listener.prefix}/plant", "controller": f"/{listener.prefix}/controller"}
        for target in names.values():
            assert lc.wait_for(target, START_TIMEOUT_S), (controller.output(), plant.output())
            assert lc.state(target) == "unconfigured"
        for name in ("controller", "plant"):
            assert lc.change(names[name], "configure", CALL_TIMEOUT_S), (controller.output(), plant.output())
            assert lc.state(names[name]) == "inactive"
        joints = listener.rows["joint_state"]
        assert not joints                     # configured, not active: no sample yet
        for name in ("controller", "plant"):
            assert lc.change(names[name], "activate", CALL_TIMEOUT_S), (controller.output(), plant.output())
            assert lc.state(names[name]) == "active"
        assert listener.wait_until(lambda: len(joints) >= 200 and listener.count("valve_voltage") >= 200,
                                   START_TIMEOUT_S), plant.output()

        assert lc.change(names["plant"], "deactivate", CALL_TIMEOUT_S), plant.output()
        assert lc.state(names["plant"]) == "inactive"
        assert plant.wait_for_output("deactivated: valve neutral", 10.0), plant.output()

        def neutral_status():
            status = listener.latest_json("plant_status")
            return (status is not None and status["lifecycle"]["state"] == "inactive"
                    and status["valve_command_V"] == 0.0 and status["supervisor"]["state"] == "disarmed")
        assert listener.wait_until(neutral_status, 10.0), listener.latest_json("plant_status")
        events = [e["event"] for e in listener.json_rows("safety_events")]
        assert "disarmed" in events, events
        count = len(joints)
        # Inactive: no new sample (the status keeps coming: compare after two more of them).
        statuses = listener.count("plant_status")
        assert listener.wait_until(lambda: listener.count("plant_status") >= statuses + 2, 10.0)
        assert len(joints) == count
        # The run that started does not resume: activate again is refused with the reason.
        assert not lc.change(names["plant"], "activate", CALL_TIMEOUT_S)
        assert plant.wait_for_output("lifecycle: activate refused: the loop has run already", 10.0)

        assert lc.change(names["controller"], "deactivate", CALL_TIMEOUT_S)
        for name in ("plant", "controller"):
            assert lc.change(names[name], "cleanup", CALL_TIMEOUT_S), (controller.output(), plant.output())
            assert lc.state(names[name]) == "unconfigured"
        # Configured again after cleanup: the same read-only parameters, a fresh backend.
        assert lc.change(names["plant"], "configure", CALL_TIMEOUT_S), plant.output()
        assert lc.state(names["plant"]) == "inactive"
        for name, process in (("plant", plant), ("controller", controller)):
            assert lc.change(names[name], "shutdown", CALL_TIMEOUT_S), process.output()
            assert process.wait(timeout=30.0) == 0, process.output()
        final = [s for s in listener.json_rows("plant_status") if s.get("final")]
        assert len(final) == 1 and final[0]["lifecycle"]["state"] in ("shuttingdown", "finalized"), final
        for process in (plant, controller):              # a clean exit: nothing destroyed is touched again
            assert "InvalidHandle" not in process.output() and "at exit:" not in process.output(), process.output()


@pytest.mark.timeout(200)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_shutdown_of_an_active_plant_exits_cleanly(mode):
    """configure, activate, shutdown (the plant still waiting for its subscribers): the process
    ends with 0 and logs no error at exit (its timers were destroyed by the shutdown's cleanup:
    the exit must not cancel them again, rclpy's InvalidHandle)."""
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("plant_status",)))
        lc = LifecycleClient(listener.node)
        plant = stack.enter_context(_managed(listener, "plant", {"mode": mode, "wait_for_subscribers": 5,
                                                                 "realtime_priority": 0}))
        target = f"/{listener.prefix}/plant"
        assert lc.wait_for(target, START_TIMEOUT_S), plant.output()
        for transition in ("configure", "activate", "shutdown"):
            assert lc.change(target, transition, CALL_TIMEOUT_S), plant.output()
        assert plant.wait(timeout=30.0) == 0, plant.output()
        output = plant.output()
        assert "InvalidHandle" not in output and "at exit:" not in output, output
        assert "[ERROR]" not in output and "[WARN]" not in output.replace("safety: disarmed", ""), output


@pytest.mark.timeout(200)
def test_activate_while_unconfigured_is_refused_with_the_reason():
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state",)))
        lc = LifecycleClient(listener.node)
        plant = stack.enter_context(_managed(listener, "plant"))
        target = f"/{listener.prefix}/plant"
        assert lc.wait_for(target, START_TIMEOUT_S), plant.output()
        assert not lc.change(target, "activate", CALL_TIMEOUT_S)
        assert not lc.change(target, "deactivate", CALL_TIMEOUT_S)
        assert plant.wait_for_output("lifecycle: activate refused: activate is not possible in state "
                                     "'unconfigured'; allowed there: configure, shutdown", 10.0), plant.output()
        # The node is still there and answers (a refused request does not stop its executor).
        assert plant.returncode is None, plant.output()
        assert lc.state(target) == "unconfigured"
        assert lc.change(target, "configure", CALL_TIMEOUT_S), plant.output()
        assert not lc.change(target, "configure", CALL_TIMEOUT_S)       # twice: refused
        assert lc.state(target) == "inactive"
        assert not listener.rows["joint_state"]
        assert lc.change(target, "shutdown", CALL_TIMEOUT_S)
        assert plant.wait(timeout=30.0) == 0, plant.output()


@pytest.mark.timeout(200)
def test_configure_fails_on_a_bad_parameter_naming_it_and_stays_unconfigured():
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("plant_status",)))
        lc = LifecycleClient(listener.node)
        plant = stack.enter_context(_managed(listener, "plant", {"rate_hz": -100.0}))
        controller = stack.enter_context(_managed(listener, "controller", {"law": "super_twisting"}))
        for node, process, message in (
                ("plant", plant, "parameter rate_hz=-100.0: must be > 0 [Hz]"),
                ("controller", controller, "parameter law='super_twisting': must be one of levant")):
            target = f"/{listener.prefix}/{node}"
            assert lc.wait_for(target, START_TIMEOUT_S), process.output()
            assert not lc.change(target, "configure", CALL_TIMEOUT_S)
            assert lc.state(target) == "unconfigured"
            assert process.wait_for_output(f"lifecycle: configure refused: {message}", 10.0), process.output()
            lines = [line for line in process.output().splitlines() if "configure refused" in line]
            assert len(lines) == 1, lines
            assert process.returncode is None
            assert lc.change(target, "shutdown", CALL_TIMEOUT_S)
            assert process.wait(timeout=30.0) == 0, process.output()


@pytest.mark.timeout(200)
def test_plain_autostart_runs_the_loop_and_both_nodes_report_on_diagnostics():
    from diagnostic_msgs.msg import DiagnosticArray

    from ehs_ros import topics

    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "valve_voltage")))
        reports: list = []
        listener.node.create_subscription(DiagnosticArray, listener.topic_name("ros_diagnostics"),
                                          lambda msg: reports.extend(msg.status),
                                          topics.topic_qos("ros_diagnostics"))
        stack.enter_context(listener.node_process("controller"))     # autostart: the default
        plant = stack.enter_context(listener.node_process("plant"))
        assert listener.wait_until(lambda: listener.count("joint_state") >= 300, START_TIMEOUT_S), plant.output()
        plant_name, controller_name = f"{listener.prefix}/plant: loop", f"{listener.prefix}/controller: loop"

        def seen(name):
            return [r for r in list(reports) if r.name == name]
        assert listener.wait_until(lambda: any(r.values and {kv.key: kv.value for kv in r.values}.get(
            "loop_state") == "running" for r in seen(plant_name)) and seen(controller_name), 30.0), \
            ([r.name for r in reports], plant.output())
        report = [r for r in seen(plant_name) if {kv.key: kv.value for kv in r.values}["loop_state"] == "running"][-1]
        values = {kv.key: kv.value for kv in report.values}
        assert report.level == bytes([0]), report.message          # OK
        assert report.hardware_id == "sim" and report.message == "running (armed)"
        for key in ("lifecycle_state", "armed", "deadline_misses", "watchdog_trips", "connection",
                    "last_safety_event", "samples", "rate_hz", "supervisor_state"):
            assert key in values, key
        assert values["lifecycle_state"] == "active" and values["armed"] == "true"
        assert values["rate_hz"] == "1000" and int(values["samples"]) > 0
        # a report after the controller heard the plant's settings, and not its first (which has
        # no measured rate yet: no interval to measure over)
        def measured() -> list:
            return [r for r in seen(controller_name) if r.hardware_id == "plant:sim"
                    and "step_rate_hz" in {kv.key for kv in r.values}]
        assert listener.wait_until(lambda: bool(measured()), 30.0), [r.hardware_id for r in seen(controller_name)]
        creport = measured()[-1]
        cvalues = {kv.key: kv.value for kv in creport.values}
        assert creport.hardware_id == "plant:sim" and cvalues["law"] == "optimal_reaching"
        for key in ("lifecycle_state", "steps", "deadline_misses", "late_samples", "step_rate_hz"):
            assert key in cvalues, key
        # The last report at stop says so.
        assert plant.stop() == 0, plant.output()
        assert listener.wait_until(lambda: {kv.key: kv.value for kv in seen(plant_name)[-1].values}
                                   .get("loop_state") == "stopped", 10.0)
