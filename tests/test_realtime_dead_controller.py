"""Fault injection (issue 22): a realtime controller killed with SIGKILL leaves the valve neutral
within the stated bound. The stale policy (ehs_ros.loop.supervisor, "Stale commands"): the
last command is held up to ``stale_timeout_s`` after its sample, then ramps to 0 V at
``valve_limit_V * valve_bandwidth_hz``, so the valve is at 0 V by

    last applied command's sample + stale_timeout_s + valve_limit_V / ramp rate

at the plant's first tick after that instant. Every time asserted is one the plant recorded
itself (its events and its sample stamps), never the test's clock: a plant process the VM
stalls applies neutral at its first tick after the stall, and the assertion is that no tick of
the plant passed the bound with the valve not at 0 V. On its own ROS domain (the harness)."""

from __future__ import annotations

from contextlib import ExitStack

import pytest

from ehs_ros.nodes._harness import Listener
from ehs_ros.nodes.parameters import DEFAULT_VALVE_BANDWIDTH_HZ, stale_ramp_V_per_s, stale_timeout_default_s

pytestmark = [pytest.mark.ros]

START_TIMEOUT_S = 90.0
TAU_S = 1e-3


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_sigkilled_realtime_controller_leaves_the_valve_neutral_within_the_stated_bound():
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "valve_voltage", "plant_status",
                                                        "safety_events", "plant_settings")))
        controller = stack.enter_context(listener.node_process("controller", {
            "mode": "realtime", "realtime_priority": 0, "reference.offset_m": 0.0}))
        assert controller.wait_for_output("controller at", START_TIMEOUT_S), controller.output()
        plant = stack.enter_context(listener.node_process("plant", {
            "mode": "realtime", "realtime_priority": 0, "wait_for_subscribers": 2, "status_period_s": 0.2}))
        assert listener.wait_until(lambda: listener.count("valve_voltage") > 500, START_TIMEOUT_S + 30), (
            plant.output(), controller.output())
        controller.process.kill()                                  # SIGKILL: no goodbye, no last command
        controller.process.wait(timeout=30)

        def reached() -> list[dict]:
            return [e for e in listener.json_rows("safety_events") if e["event"] == "neutral_reached"]

        assert listener.wait_until(lambda: reached(), 30.0), (listener.json_rows("safety_events"), plant.output())
        assert listener.wait_until(lambda: (listener.latest_json("plant_status") or {}).get("valve_command_V") == 0.0,
                                   10.0), listener.latest_json("plant_status")
        samples_then = listener.count("joint_state")
        assert listener.wait_until(lambda: listener.count("joint_state") > samples_then + 100, 30.0)
        settings = listener.latest_json("plant_settings")
        events = listener.json_rows("safety_events")
        stamps = sorted(int(row[0]) for row in list(listener.rows["joint_state"]))
        assert plant.stop() == 0, plant.output()

    stale = stale_timeout_default_s(TAU_S)
    limit = settings["supervisor"]["valve_limit_V"]
    rate = settings["supervisor"]["stale_ramp_V_per_s"]
    assert rate == stale_ramp_V_per_s(limit, DEFAULT_VALVE_BANDWIDTH_HZ, 0.0)
    assert settings["stale_timeout_s"] == pytest.approx(stale) and rate > 0
    bound_s = stale + limit / rate                                 # the README's bound
    cuts = [e for e in events if e["event"] in ("no_fresh_command", "host_stall")]
    (done,) = reached()
    lapse = cuts[-1]
    assert lapse["t_ns"] <= done["t_ns"] and "valve neutral by a ramp" in lapse["action"]
    last_command_ns = done["t_ns"] - round(done["value"] * 1e9)   # the last applied command's sample
    assert done["value"] > stale                                   # held to the timeout, not cut earlier
    # The event's sample is the tick that put the valve at 0 V; the plant's tick before it (its
    # previous sample) was still within the bound: the first tick after the bound did it.
    before = [s for s in stamps if s < done["stamp_ns"]]
    assert before and before[-1] - last_command_ns <= bound_s * 1e9, (done, bound_s, before[-3:])


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_stalled_plant_counts_its_missed_ticks_and_names_the_cut_a_host_stall():
    """SIGSTOP the realtime plant itself for 0.3 s (a host stall, as far as the plant can tell):
    its final status counts the ticks it missed with the gap, and the lapse of the controller's
    command across the stall is a host_stall, not a silent controller. Lower bounds only: the
    plant was stopped at least as long as the test slept."""
    import os
    import signal
    import time

    stop_s = 0.3
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "valve_voltage", "plant_status",
                                                        "safety_events")))
        controller = stack.enter_context(listener.node_process("controller", {
            "mode": "realtime", "realtime_priority": 0, "reference.offset_m": 0.0}))
        assert controller.wait_for_output("controller at", START_TIMEOUT_S), controller.output()
        plant = stack.enter_context(listener.node_process("plant", {
            "mode": "realtime", "realtime_priority": 0, "wait_for_subscribers": 2}))
        assert listener.wait_until(lambda: listener.count("valve_voltage") > 500, START_TIMEOUT_S + 30), (
            plant.output(), controller.output())
        os.kill(plant.process.pid, signal.SIGSTOP)
        try:
            time.sleep(stop_s)
        finally:
            os.kill(plant.process.pid, signal.SIGCONT)
        assert listener.wait_until(lambda: any(e["event"] == "host_stall" for e in listener.json_rows("safety_events")),
                                   30.0), (listener.json_rows("safety_events"), plant.output())
        assert plant.stop() == 0, plant.output()
        assert listener.wait_until(lambda: (listener.latest_json("plant_status") or {}).get("final") is True, 20.0)
        status = listener.latest_json("plant_status")
    missed = status["realtime"]["missed_ticks"]
    assert missed["longest_gap_s"] >= stop_s
    assert missed["missed"] >= round(stop_s / TAU_S) - 1 and missed["due"] == missed["taken"] + missed["missed"]
    counters = status["supervisor"]["counters"]
    assert counters["host_stall_neutral"] >= 1
    (stall,) = [e for e in listener.json_rows("safety_events") if e["event"] == "host_stall"][:1]
    assert "the machine stalled the plant (not a silent controller)" in stall["detail"]
