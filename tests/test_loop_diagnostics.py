"""The /diagnostics levels and values (ehs_ros.loop.diagnostics), without ROS."""

from __future__ import annotations

import copy

import pytest

from ehs_ros.loop.diagnostics import ERROR, OK, WARN, controller_diagnostic, hardware_id, plant_diagnostic


def _plant(**changes):
    status = {
        "node": "/plant", "identity": "/plant#01", "lifecycle": {"state": "active", "error": None},
        "mode": "realtime", "state": "running", "samples": 1000, "withheld_samples": 0,
        "valve_command_V": 1.5, "sensors_valid": True,
        "supervisor": {"state": "armed", "paired_controller": "/controller#02",
                       "counters": {"watchdog_neutral": 0, "dropped_stale": 0, "refused_token": 0},
                       "last_event": {"event": "armed", "detail": ""}},
        "backend": {"backend": "sim", "state": "active"},
        "realtime": {"missed_deadlines": 0},
    }
    for path, value in changes.items():
        node = status
        keys = path.split("__")
        for key in keys[:-1]:
            node = node[key]
        node[keys[-1]] = value
    return status


def _controller(**changes):
    status = {"node": "/controller", "lifecycle": {"state": "active", "error": None}, "mode": "realtime",
              "steps": 500, "repeated": 0, "restarts": 0, "settings_revision": 0, "late_samples": 0,
              "stale_ticks": 0, "missed_deadlines": 0}
    status.update(changes)
    return status


def test_a_running_armed_plant_is_ok_with_every_key():
    d = plant_diagnostic(_plant(samples=2000), _plant(), 1.0, rate_hz=1000.0)
    assert d.level == OK and d.level_name == "OK", d.message
    assert d.message == "running (armed)"
    assert d.name == "plant: loop" and d.hardware_id == "sim"
    for key in ("lifecycle_state", "loop_state", "armed", "deadline_misses", "watchdog_trips", "connection",
                "last_safety_event", "samples", "sample_rate_hz", "rate_hz", "stale_commands_dropped"):
        assert key in d.values, key
    assert d.values["armed"] == "true" and d.values["sample_rate_hz"] == "1000"
    assert d.values["last_safety_event"] == "armed" and d.values["connection"] == "connected"
    assert all(isinstance(v, str) for v in d.values.values())


def test_the_first_report_has_no_empty_rate_field():
    """The first report has no interval to measure a rate over: the measured rate's key is
    absent (never an empty string), the configured one is there; both from the second on."""
    first = plant_diagnostic(_plant(samples=2000), None, 0.0, rate_hz=1000.0)
    assert "sample_rate_hz" not in first.values and first.values["rate_hz"] == "1000"
    second = plant_diagnostic(_plant(samples=3000), _plant(samples=2000), 1.0, rate_hz=1000.0)
    assert second.values["sample_rate_hz"] == "1000"
    controller = controller_diagnostic(_controller(steps=1500), None, 0.0, rate_hz=1000.0)
    assert "step_rate_hz" not in controller.values and controller.values["rate_hz"] == "1000"
    unconfigured = plant_diagnostic(_plant(lifecycle={"state": "unconfigured", "error": None}))
    assert "rate_hz" not in unconfigured.values and "sample_rate_hz" not in unconfigured.values
    for d in (first, controller, unconfigured):
        assert all(d.values[k] != "" for k in d.values if "rate" in k), d.values


@pytest.mark.parametrize("changes,reason", [
    ({"state": "fault"}, "fault: the loop stopped"),
    ({"supervisor__state": "estop"}, "e-stop latched"),
    ({"backend__connected": False, "backend__last_error": "timed out"}, "bench connection lost (timed out)"),
    ({"sensors_valid": False}, "sensor fault"),
    ({"lifecycle__state": "unconfigured", "lifecycle__error": "configure: parameter rate_hz=-1.0: must be > 0"},
     "unconfigured: configure: parameter rate_hz=-1.0"),
])
def test_errors(changes, reason):
    d = plant_diagnostic(_plant(**changes), _plant())
    assert d.level == ERROR and reason in d.message, d.message


@pytest.mark.parametrize("changes,reason", [
    ({"lifecycle__state": "inactive"}, "not active (lifecycle state inactive)"),
    ({"supervisor__state": "disarmed"}, "disarmed"),
    ({"realtime__missed_deadlines": 3}, "3 deadlines missed since the last report"),
    ({"supervisor__counters__watchdog_neutral": 1}, "1 watchdog trips"),
    ({"supervisor__counters__dropped_stale": 2}, "2 stale commands dropped"),
    ({"supervisor__counters__refused_token": 5}, "5 commands without the pairing token refused"),
    ({"supervisor__counters__second_publisher": 1}, "1 second publishers on the command topic"),
    ({"withheld_samples": 4}, "4 samples withheld"),
])
def test_warnings_name_what_grew_since_the_last_report(changes, reason):
    d = plant_diagnostic(_plant(**changes), _plant())
    assert d.level == WARN and reason in d.message, d.message


def test_counters_that_did_not_grow_since_the_last_report_are_ok_again():
    old = _plant(realtime__missed_deadlines=7, supervisor__counters__watchdog_neutral=2)
    assert plant_diagnostic(old, _plant()).level == WARN
    d = plant_diagnostic(copy.deepcopy(old), old, 1.0)
    assert d.level == OK, d.message
    assert d.values["deadline_misses"] == "7" and d.values["watchdog_trips"] == "2"   # totals still shown


def test_the_worst_level_wins_and_every_reason_is_named():
    d = plant_diagnostic(_plant(supervisor__state="estop", realtime__missed_deadlines=2), _plant())
    assert d.level == ERROR
    assert "e-stop latched" in d.message and "2 deadlines missed" in d.message


def test_lockstep_plant_done_is_ok_and_resends_warn():
    status = _plant(mode="lockstep", state="done")
    status["lockstep"] = {"resends": 0}
    assert plant_diagnostic(status, status).message == "done"
    later = copy.deepcopy(status)
    later["lockstep"]["resends"] = 2
    d = plant_diagnostic(later, status)
    assert d.level == WARN and "2 lockstep samples resent" in d.message
    assert d.values["deadline_misses"] == "0"          # no deadline in lockstep


def test_hardware_id_names_the_backend_and_the_rig():
    assert hardware_id(_plant()) == "sim"
    assert hardware_id(_plant(backend={"backend": "modbus"}), "127.0.0.1:1502") == "modbus:127.0.0.1:1502"
    assert plant_diagnostic(_plant(backend={"backend": "modbus", "connected": True,
                                            "connection": "connected"}), rig="10.0.0.5:502").hardware_id \
        == "modbus:10.0.0.5:502"


def test_a_never_configured_node_reports_without_its_loop_fields():
    status = {"node": "/plant", "lifecycle": {"state": "unconfigured", "error": None}, "published": {}}
    d = plant_diagnostic(status)
    assert d.level == WARN and "not active (lifecycle state unconfigured)" in d.message
    assert d.hardware_id == "unknown" and d.values["samples"] == ""


def test_controller_levels():
    d = controller_diagnostic(_controller(steps=1500), _controller(), 1.0, rate_hz=1000.0, plant="sim",
                              law="levant")
    assert d.level == OK and d.message == "running (levant)" and d.hardware_id == "plant:sim"
    assert d.values["step_rate_hz"] == "1000" and d.values["law"] == "levant"
    late = controller_diagnostic(_controller(late_samples=3, missed_deadlines=1), _controller())
    assert late.level == WARN and "3 late samples" in late.message and "1 deadlines missed" in late.message
    assert controller_diagnostic(_controller(lifecycle={"state": "inactive", "error": None})).level == WARN
    refused = controller_diagnostic(_controller(lifecycle={"state": "active", "error": "activate: refused"}),
                                    _controller())
    assert refused.level == WARN and "transition refused" in refused.message
    assert controller_diagnostic(_controller(), plant=None).values["connection"] == "no plant yet"


@pytest.mark.parametrize("loop,text", [("stopped", "stopped"), ("starting", "starting (waiting for the subscribers)"),
                                       ("done", "done")])
def test_the_ok_message_says_what_the_loop_does(loop, text):
    assert plant_diagnostic(_plant(state=loop), _plant()).message == text
