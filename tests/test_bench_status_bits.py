"""The bench's status bits as safety inputs, over real TCP on loopback (issue 18, case 1).

The virtual bench in its own process (faults injected through its JSON-lines control port),
the plant node on ``backend:=modbus`` and the controller node (pid with an integral, derivative
source ``model``), each its own process; this test plays the operator. The bench's fault bit
for a while with the stack armed: the valve neutral, the plant disarmed and latched, a safety
event, the PID's integral held; after the bit clears the valve stays neutral until ~/reset
(refused while the bit was set) and ~/arm, then the command ramps in. The same for the
e-stop bit. No timing is asserted: the held rows are found from the controller's own status
(its last answered stamp while it said ``integrators_held``), waits are generous.
"""

from __future__ import annotations

from contextlib import ExitStack

import pytest

from ehs_ros.nodes._harness import Listener
from ehs_ros.nodes.controller import DIAGNOSTIC_FIELDS

from test_backend_nodes import _controller_params, _plant_params
from test_bench_faults import START_TIMEOUT_S, WAIT_S, Bench, Events, _call

pytestmark = [pytest.mark.ros, pytest.mark.slow]

COL = {name: i for i, name in enumerate(DIAGNOSTIC_FIELDS)}
KP, KI = 1000.0, 200.0
TOPICS = ("joint_state", "diagnostics", "valve_voltage", "plant_status", "controller_status", "safety_events")


def _status(listener: Listener, key: str) -> dict:
    return listener.latest_json(key) or {}


def _state(listener: Listener) -> str | None:
    return _status(listener, "plant_status").get("supervisor", {}).get("state")


def _held_status(listener: Listener, held: bool, after_stamp: int = -1) -> dict:
    """The first controller_status saying integrators_held == held, answered beyond after_stamp."""
    found: list[dict] = []

    def seen() -> bool:
        s = _status(listener, "controller_status")
        if s.get("integrators_held") is held and (s.get("last_stamp_ns") or -1) > after_stamp:
            found.append(s)
            return True
        return False

    assert listener.wait_until(seen, WAIT_S), _status(listener, "controller_status")
    return found[0]


def _integrals(listener: Listener, first_stamp: int, last_stamp: int) -> list[float]:
    """The PID integral of each step answering a stamp in (first_stamp, last_stamp]:
    -(u + kp*e)/ki from its diagnostics row (kd = 0, u not saturated), the step found by its
    command (valve_voltage: stamp and u)."""
    stamp_of = {}
    for stamp, u, _ in list(listener.rows["valve_voltage"]):
        stamp_of.setdefault(u, []).append(stamp)
    out = []
    for row in list(listener.rows["diagnostics"]):
        u, e = row[COL["u_V"]], row[COL["e_m"]]
        stamps = stamp_of.get(u, [])
        if len(stamps) == 1 and first_stamp < stamps[0] <= last_stamp:
            assert abs(u) < 100.0, row
            out.append(-(u + KP * e) / KI)
    return out


def _rearmed_and_ramped_in(listener: Listener, events: Events, bench: Bench, mark: int) -> None:
    counters = _status(listener, "plant_status")["supervisor"]["counters"]
    ramps = counters.get("ramp_ins", 0)
    assert _call(listener, "reset").success
    events.wait("reset", mark)
    assert bench.status()["command_V"] == 0.0                     # reset alone: still neutral
    answer = _call(listener, "arm")
    assert answer.success, answer.message
    assert listener.wait_until(lambda: bench.status()["command_V"] != 0.0, WAIT_S)

    def ramped() -> bool:
        c = _status(listener, "plant_status")["supervisor"]["counters"]
        return c.get("ramp_ins", 0) > ramps and c.get("ramp_limited", 0) > 0
    assert listener.wait_until(ramped, WAIT_S), _status(listener, "plant_status")


@pytest.mark.timeout(600)
def test_the_bench_fault_and_estop_bits_latch_neutral_hold_the_integrators_and_ramp_in_after_reset_and_arm():
    with ExitStack() as stack:
        bench = stack.enter_context(Bench())
        listener = stack.enter_context(Listener(topics=TOPICS))
        controller = stack.enter_context(listener.node_process("controller", _controller_params(
            **{"pid.kp": KP, "pid.ki": KI, "reference.amplitude_m": 0.01})))
        assert controller.wait_for_output("controller at", START_TIMEOUT_S), controller.output()
        plant = stack.enter_context(listener.node_process("plant", _plant_params(
            bench.port, status_period_s=0.2, **{"backend.timeout_s": 2.0})))
        events = Events(listener)
        assert listener.wait_until(lambda: bench.status()["command_V"] != 0.0, START_TIMEOUT_S), (
            plant.output()[-3000:], controller.output()[-3000:])
        assert listener.wait_until(lambda: _state(listener) == "armed", WAIT_S), _status(listener, "plant_status")
        _held_status(listener, False)

        # -- the fault bit, the stack armed
        mark = len(events.all())
        bench.inject("fault")
        fault = events.wait("bench_fault", mark, where=plant.output()[-3000:])
        assert fault["detail"] == "status bit 1 'fault' set" and fault["valve_follows"] is False, fault
        assert "valve neutral, disarmed, latched" in fault["action"]
        assert listener.wait_until(lambda: _state(listener) == "fault", WAIT_S)
        assert bench.status()["command_V"] == 0.0
        first = _held_status(listener, True)["last_stamp_ns"]
        refused = _call(listener, "reset")
        assert not refused.success and "the bench still reports fault (status bit 1 'fault' set)" in refused.message
        refused = _call(listener, "arm")
        assert not refused.success and refused.message.startswith("bench fault latched; reset")
        # the integral while held: ~2 s of steps (the piston stays, the reference moves on)
        _held_status(listener, True, first + 2_000_000_000)
        bench.request(clear="fault")
        events.wait("bench_fault_cleared", mark)
        last = _held_status(listener, True, first + 2_000_000_000)["last_stamp_ns"]
        assert _state(listener) == "fault" and bench.status()["command_V"] == 0.0    # cleared: still latched
        integrals = _integrals(listener, first, last)
        assert len(integrals) > 100 and max(integrals) - min(integrals) < 1e-9, (
            len(integrals), min(integrals, default=None), max(integrals, default=None))
        _rearmed_and_ramped_in(listener, events, bench, mark)
        _held_status(listener, False)

        # -- the e-stop bit
        mark = len(events.all())
        bench.inject("estop")
        estop = events.wait("bench_estop", mark, where=plant.output()[-3000:])
        assert estop["detail"] == "status bit 3 'estop' set"
        assert listener.wait_until(lambda: _state(listener) == "estop", WAIT_S)
        assert not _call(listener, "reset").success
        bench.request(clear="estop")
        events.wait("bench_estop_cleared", mark)
        assert bench.status()["command_V"] == 0.0
        _rearmed_and_ramped_in(listener, events, bench, mark)
        plant.stop(timeout=30.0)
        controller.stop(timeout=30.0)
