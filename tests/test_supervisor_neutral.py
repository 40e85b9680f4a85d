"""The supervisor's neutral phases without ROS (ehs_ros/loop/supervisor.py): the ramp-in after
each of them, the bench's status conditions (fault, e-stop, not ready) as safety inputs, and
whether the valve follows the controller (what the controller's anti-windup reads)."""

from __future__ import annotations

import math

import pytest

from ehs_ros.config import ConfigError
from ehs_ros.loop.supervisor import (Endpoint, Ramp, Supervisor, SupervisorConfig, config_for_plant,
                                     default_neutral_ramp_V_per_s, hydraulic_natural_frequency_hz)
from ehs_ros.model import PlantParameters

MS = 1_000_000
TOKEN = 4_503_599_627_370_497             # the pairing token of the one controller (exact as a float64)
CTRL = float(TOKEN)                       # its commands carry it (effort[1] on the wire)
PLANT = PlantParameters()
RATE = 1000.0                                  # V/s: 1 V per ms


def paired(config: SupervisorConfig) -> Supervisor:
    """A supervisor paired with one controller whose commands carry CTRL (the pairing rules
    themselves: tests/test_supervisor.py)."""
    sup = Supervisor(config, token_source=lambda: TOKEN)
    assert sup.pair(0, [Endpoint("/controller", "01")]).ok
    return sup


def ramped(**kwargs) -> Supervisor:
    return paired(config_for_plant(PLANT, neutral_ramp_V_per_s=RATE, **kwargs))


def applied(sup: Supervisor, t0_ms: int, n: int, u: float) -> list[float]:
    out = []
    for k in range(n):
        v = sup.command((t0_ms + k) * MS, CTRL, u)
        assert v is not None
        out.append(v)
    return out


def test_the_default_ramp_rate_is_full_scale_in_ten_hydraulic_periods():
    f_h = hydraulic_natural_frequency_hz(PLANT)
    assert f_h == pytest.approx(73.6, abs=0.05)          # Table 1 at y = 0 (~460 rad/s, docs/performance.md)
    assert default_neutral_ramp_V_per_s(PLANT) == pytest.approx(100.0 * f_h / 10)


def test_arming_ramps_the_command_in_from_zero_and_then_follows():
    sup = ramped()
    assert sup.arm(0).ok
    out = applied(sup, 10, 150, 60.0)
    assert out[0] == 0.0                                   # the first command after the phase: 0 V
    assert out[1:5] == pytest.approx([1.0, 2.0, 3.0, 4.0])  # then 1 V per ms
    assert max(b - a for a, b in zip(out, out[1:])) <= 1.0 + 1e-9   # never a jump
    assert out[-1] == 60.0 and out.index(60.0) == 60
    assert sup.counters["ramp_ins"] == 1 and sup.counters["ramp_limited"] == 60


def test_a_bang_bang_command_grows_inside_the_ramp_envelope():
    sup = ramped()
    sup.arm(0)
    out = [sup.command(k * MS, CTRL, 100.0 if k % 2 else -100.0) for k in range(120)]
    assert all(abs(u) <= k * 1.0 + 1e-9 for k, u in enumerate(out))
    assert abs(out[-1]) == 100.0                           # the ramp is over at the valve limit
    assert not sup.ramp.active


def test_without_a_ramp_rate_the_first_command_goes_through():
    sup = paired(config_for_plant(PLANT))
    sup.arm(0)
    assert sup.command(MS, CTRL, 60.0) == 60.0 and sup.counters["ramp_ins"] == 0


@pytest.mark.parametrize("neutral", ["disarm", "estop", "watchdog", "not_finite"])
def test_every_neutral_phase_is_followed_by_a_ramp_in(neutral):
    sup = ramped(stale_timeout_ns=3 * MS)
    sup.arm(0)
    assert sup.command(0, CTRL, 0.0, stamp_ns=0) == 0.0
    stamps = iter(range(1, 10_000))

    def cmd(t_ms: int, u: float) -> float | None:
        return sup.command(t_ms * MS, CTRL, u, stamp_ns=t_ms * MS - next(stamps) % 1)

    for t in range(1, 200):                               # ramped in, now following at 50 V
        cmd(t, 50.0)
    assert cmd(200, 50.0) == 50.0
    if neutral == "disarm":
        sup.disarm(201 * MS)
        assert sup.arm(300 * MS).ok
    elif neutral == "estop":
        sup.estop(201 * MS)
        assert sup.reset(250 * MS).ok and sup.arm(300 * MS).ok
    elif neutral == "watchdog":
        assert sup.watchdog(300 * MS) is not None          # no fresh command: neutral
    else:
        assert cmd(250, math.nan) == 0.0
    first, second = cmd(400, 50.0), cmd(401, 50.0)
    assert (first, second) == (0.0, pytest.approx(1.0))
    assert sup.counters["ramp_ins"] == 2


def test_the_ramp_to_neutral_falls_at_the_rate_and_stops_at_zero():
    ramp = Ramp(1000.0)
    assert ramp.toward_neutral(-30.0, 0, 10 * MS) == pytest.approx(-20.0)
    assert ramp.toward_neutral(30.0, 0, 30 * MS) == 0.0 and ramp.toward_neutral(30.0, 0, 31 * MS) == 0.0
    assert ramp.bound(5 * MS) == math.inf                  # no ramp-in running: no bound
    ramp.begin(0)
    assert ramp.bound(5 * MS) == pytest.approx(5.0) and ramp.limit(5 * MS, -9.0, 100.0) == (-5.0, True)


def test_a_bad_ramp_rate_is_refused_with_one_line():
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(ConfigError, match=r"neutral_ramp_V_per_s=.*must be a finite number >= 0"):
            SupervisorConfig(neutral_ramp_V_per_s=bad)


# ---------------------------------------------------------------------- bench status
FAULT = {"fault": "status bit 1 'fault' set"}
ESTOP = {"estop": "status bit 3 'estop' set"}
NOT_READY = {"not_ready": "status bit 0 'ready' clear"}


def running(**kwargs) -> Supervisor:
    sup = paired(config_for_plant(PLANT, **kwargs))
    sup.bench_conditions(0, {})
    assert sup.arm(0).ok and sup.command(MS, CTRL, 20.0) == 20.0 and sup.valve_follows
    return sup


@pytest.mark.parametrize("bit,state", [(FAULT, "fault"), (ESTOP, "estop")])
def test_a_fault_or_estop_bit_latches_neutral_and_disarmed_until_a_reset_after_it_cleared(bit, state):
    sup = running()
    sup.bench_conditions(2 * MS, bit)
    assert sup.state == state and not sup.armed and not sup.valve_follows
    meaning = next(iter(bit))
    event = [e for e in sup.events if e.event == f"bench_{meaning}"]
    assert len(event) == 1 and event[0].detail == bit[meaning] and "latched" in event[0].action
    assert event[0].valve_follows is False and sup.counters[f"bench_{meaning}"] == 1
    assert sup.command(3 * MS, CTRL, 20.0) == 0.0                       # the controller's command: neutral
    for t in range(3, 10):                                             # the bit stays: one event only
        sup.bench_conditions(t * MS, bit)
    assert sup.counters[f"event.bench_{meaning}"] == 1
    assert not sup.arm(10 * MS).ok                                     # latched: no arm
    verdict = sup.reset(11 * MS)
    assert not verdict.ok and "still reports" in verdict.reason and bit[meaning] in verdict.reason
    sup.bench_conditions(12 * MS, {})                                  # the bit cleared ...
    assert sup.state == state and not sup.arm(13 * MS).ok              # ... still latched
    assert [e.event for e in sup.events][-1] == "arm_refused"
    assert sup.reset(14 * MS).ok and sup.state == "disarmed"           # reset: disarmed, not armed
    assert sup.command(15 * MS, CTRL, 20.0) == 0.0
    assert sup.arm(16 * MS).ok and sup.valve_follows


def test_a_fault_pulse_while_disarmed_latches_too():
    sup = paired(config_for_plant(PLANT))
    sup.bench_conditions(0, FAULT)
    sup.bench_conditions(MS, {})
    assert sup.state == "fault" and not sup.arm(2 * MS).ok and sup.reset(3 * MS).ok and sup.arm(4 * MS).ok


def test_the_estop_service_is_not_reset_while_the_bench_reports_a_fault():
    sup = running()
    sup.estop(2 * MS)
    sup.bench_conditions(3 * MS, FAULT)
    assert sup.state == "estop" and not sup.reset(4 * MS).ok
    sup.bench_conditions(5 * MS, {})
    assert sup.reset(6 * MS).ok


def test_not_ready_while_armed_is_neutral_then_ramps_in_or_disarms_without_a_latch():
    sup = ramped()
    sup.bench_conditions(0, {})
    assert sup.arm(0).ok and applied(sup, 1, 2, 20.0) == [0.0, pytest.approx(1.0)]
    sup.bench_conditions(2 * MS, {})                                   # ready after the arm
    sup.bench_conditions(3 * MS, NOT_READY)                            # a blip (the bench's watchdog)
    assert sup.armed and not sup.valve_follows and sup.events[-1].event == "bench_not_ready"
    assert sup.command(4 * MS, CTRL, 20.0) == 0.0                       # neutral while not ready
    sup.bench_conditions(500 * MS, {})                                 # back within 1 s: follows, ramps in
    assert sup.armed and sup.valve_follows and sup.events[-1].event == "bench_ready"
    assert sup.command(501 * MS, CTRL, 20.0) == 0.0 and sup.command(502 * MS, CTRL, 20.0) == pytest.approx(1.0)
    sup.bench_conditions(600 * MS, NOT_READY)                          # not ready for 1 s: disarmed
    sup.bench_conditions(1_599 * MS, NOT_READY)
    assert sup.armed
    sup.bench_conditions(1_600 * MS, NOT_READY)
    assert sup.state == "disarmed" and sup.events[-1].event == "disarmed"
    assert not sup.reset(1_601 * MS).ok                                # nothing latched
    sup.bench_conditions(1_700 * MS, {})
    assert sup.arm(1_701 * MS).ok and sup.valve_follows                # ready again: arm is enough


def test_not_ready_right_after_the_arm_waits_for_the_bench_to_enable():
    """The arm enables the amplifier: the bench reports ready a few readings later (also when
    the arm comes before the first sample, as the realtime plant's auto_arm does)."""
    sup0 = paired(config_for_plant(PLANT))
    assert sup0.arm(0).ok
    sup0.bench_conditions(MS, NOT_READY)
    assert sup0.armed and [e.event for e in sup0.events] == ["paired", "armed"]
    sup = paired(config_for_plant(PLANT))
    sup.bench_conditions(0, NOT_READY)                                 # disarmed, amplifier off: normal
    assert sup.state == "disarmed" and [e.event for e in sup.events] == ["paired"] and sup.arm(MS).ok
    sup.bench_conditions(2 * MS, NOT_READY)
    assert sup.armed and not sup.valve_follows                         # armed, not yet following
    assert [e.event for e in sup.events] == ["paired", "armed"]
    sup.bench_conditions(3 * MS, {})
    assert sup.valve_follows
    sup2 = paired(config_for_plant(PLANT))
    sup2.bench_conditions(0, NOT_READY)
    sup2.arm(0)
    sup2.bench_conditions(1_999 * MS, NOT_READY)
    assert sup2.armed and [e.event for e in sup2.events] == ["paired", "armed"]
    sup2.bench_conditions(2_000 * MS, NOT_READY)                       # never ready within the grace
    assert sup2.events[-1].event == "bench_not_ready"
    sup2.bench_conditions(3_000 * MS, NOT_READY)
    assert sup2.state == "disarmed"


def test_valve_follows_goes_with_the_stale_command_watchdog_and_is_in_every_event():
    sup = running(stale_timeout_ns=3 * MS)
    sup.command(10 * MS, CTRL, 1.0, stamp_ns=10 * MS)
    assert sup.watchdog(20 * MS) is not None and not sup.valve_follows
    assert sup.events[-1].event == "no_fresh_command" and sup.events[-1].valve_follows is False
    sup.command(21 * MS, CTRL, 1.0, stamp_ns=21 * MS)
    assert sup.valve_follows and sup.events[-1].event == "commands_back" and sup.events[-1].valve_follows
    seqs = [e.seq for e in sup.events]
    assert seqs == list(range(1, len(seqs) + 1)) and sup.status()["events"] == seqs[-1]
    assert sup.status()["valve_follows"] is True


def test_the_sim_backend_reports_the_conditions_a_test_sets():
    from ehs_ros.backends import BackendConfig
    from ehs_ros.backends.sim import SimBackend
    from ehs_ros.validation import check_period

    backend = SimBackend(BackendConfig(plant=PLANT, period=check_period(1e-3)))
    assert backend.take_conditions() == {}
    backend.conditions.update(FAULT)
    sup = running()
    sup.bench_conditions(2 * MS, backend.take_conditions())
    assert sup.state == "fault"


# ---------------------------------------------------------------------- anti-windup
def test_the_valve_follows_tracker_takes_the_newest_of_events_and_status():
    import json

    from ehs_ros.loop.controller_step import ValveFollows

    vf = ValveFollows()
    assert vf.follows and vf.on_message("not json") is None
    assert vf.on_message(json.dumps({"event": "bench_fault", "valve_follows": False, "seq": 5})) is False
    # an older status (4 events) arriving late changes nothing
    assert vf.on_message(json.dumps({"supervisor": {"valve_follows": True, "events": 4}})) is None
    assert not vf.follows
    assert vf.on_message(json.dumps({"supervisor": {"valve_follows": True, "events": 7}})) is True
