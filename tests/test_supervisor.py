"""The safety supervisor's rules, without ROS (ehs_ros/loop/supervisor.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ehs_ros.backends.modbus import ModbusBackend
from ehs_ros.backends.register_map import load_register_map
from ehs_ros.backends.sim import SimBackend
from ehs_ros.config import ConfigError
from ehs_ros.loop.supervisor import (PRESSURE_DEBOUNCE_SAMPLES, STATE_ARMED, STATE_DISARMED, STATE_ESTOP, TOKEN_LIMIT,
                                     UNNAMED, Endpoint, Supervisor, SupervisorConfig, config_for_plant,
                                     node_matches)
from ehs_ros.model import PlantParameters

MS = 1_000_000
TOKEN = 4_503_599_627_370_497             # > 2**52: exact as a float64, as the wire carries it
CTRL = float(TOKEN)                       # the paired controller's commands carry it
ROGUE = float(TOKEN + 2)                  # a guessed or made-up token
CONTROLLER = Endpoint("/controller", "01")
PLANT = PlantParameters()
NOMINAL = (0.0, 0.0, 5e6, 9e6, 0.0)          # y, y_dot, P1, P2, F_net


def paired(**kwargs) -> Supervisor:
    sup = Supervisor(config_for_plant(PLANT, **kwargs), token_source=lambda: TOKEN)
    pairing = sup.pair(0, [CONTROLLER])
    assert pairing.ok and pairing.token == TOKEN
    return sup


def armed(**kwargs) -> Supervisor:
    sup = paired(**kwargs)
    assert sup.arm(0, [CONTROLLER]).ok
    return sup


def test_node_names_match_fully_qualified_or_bare():
    assert node_matches("/ns/controller", "controller") and node_matches("/controller", "/controller")
    assert not node_matches("/ns/controller", "/controller") and not node_matches("/ns/ctrl", "controller")


def test_the_default_token_is_a_random_integer_exact_as_a_float64():
    tokens = set()
    for _ in range(20):
        sup = Supervisor(config_for_plant(PLANT))
        pairing = sup.pair(0, [CONTROLLER])
        assert pairing.ok and isinstance(pairing.token, int) and 1 <= pairing.token < TOKEN_LIMIT
        assert float(pairing.token) == pairing.token                 # exact on the wire (effort[1])
        tokens.add(pairing.token)
    assert len(tokens) == 20


def test_starts_disarmed_and_applies_nothing_until_paired_and_armed():
    sup = Supervisor(config_for_plant(PLANT), token_source=lambda: TOKEN)
    assert sup.state == STATE_DISARMED
    assert sup.command(0, CTRL, 5.0) is None                        # nothing paired: counted only
    assert sup.counters["commands_unpaired"] == 1 and sup.paired is None and not sup.events
    assert sup.pair(MS, [CONTROLLER]).ok and sup.paired == "/controller"
    assert sup.command(2 * MS, CTRL, 5.0) == 0.0                    # paired, disarmed: neutral
    assert sup.counters["commands_while_disarmed"] == 1
    assert sup.arm(3 * MS, [CONTROLLER]).ok and sup.state == STATE_ARMED
    assert sup.command(4 * MS, CTRL, 5.0) == 5.0


def test_a_missing_or_wrong_token_is_refused_counted_and_reported():
    sup = armed()
    assert sup.command(0, CTRL, 1.0) == 1.0
    for k in range(5):
        assert sup.command(k * MS, ROGUE, 50.0) is None              # a wrong token
    assert sup.command(5 * MS, None, 50.0) is None                  # none at all
    assert sup.command(6 * MS, math.nan, 50.0) is None              # NaN: an unpaired controller's
    assert sup.command(7 * MS, CTRL, 2.0) == 2.0
    assert sup.counters["refused_token"] == 7
    status = sup.status()
    assert status["refused_commands"] == {"wrong_token": 5, "missing_token": 2}
    assert status["paired_controller"] == "/controller" and status["pairing"] == sup.pairing_id
    refusals = [e for e in sup.events if e.event == "command_refused"]
    assert [e.value for e in refusals] == ["wrong_token", "missing_token"]    # one event per kind (rate-limited)
    assert "not the pairing token of the paired controller (paired: /controller)" in refusals[0].detail
    assert str(TOKEN) not in json.dumps([e.as_dict() for e in sup.events])   # the secret is never reported
    json.dumps([e.as_dict() for e in sup.drain_events()])          # every event is JSON-ready
    assert sup.events == []


def test_a_copied_identity_of_the_old_wire_does_nothing():
    """The old wire's identity was header.frame_id; a command without the token is refused."""
    sup = armed()
    assert sup.command(0, None, 1e6) is None and sup.counters["applied"] == 0
    assert sup.counters["refused_token"] == 1


def test_pairing_needs_exactly_one_publisher_and_a_configured_name():
    sup = Supervisor(config_for_plant(PLANT))
    refused = sup.pair(0, [])
    assert not refused.ok and refused.token is None and "no (named) publisher on the command topic yet" in \
        refused.reason
    assert not sup.pair(0, [Endpoint(UNNAMED, "05")]).ok         # discovered, its node not named yet
    assert sup.counters["pair_requests_early"] == 2 and not sup.events
    refused = sup.pair(0, [CONTROLLER, Endpoint("/controller", "02")])
    assert not refused.ok and "2 publishers on the command topic (/controller, /controller)" in refused.reason
    sup = Supervisor(config_for_plant(PLANT, controller="controller"))
    assert not sup.pair(0, [Endpoint("/rogue", "03")]).ok
    assert sup.pair(0, [Endpoint("/ns/controller", "04")]).ok and sup.paired == "/ns/controller"
    assert sup.counters["refused_pair"] == 1


def test_a_restarted_controller_is_refused_until_an_explicit_arm_switches():
    sup = armed()
    restarted = Endpoint("/controller", "ff")                      # same node name, a new endpoint
    # The old one gone, the restarted one asks: refused, naming the paired one and the way out.
    refused = sup.pair(100 * MS, [restarted])
    assert not refused.ok and refused.token is None
    assert refused.reason.startswith("the plant is paired with /controller")
    assert "then arm the plant explicitly (its ~/arm service)" in refused.reason
    assert [e.event for e in sup.events].count("pair_refused") == 1
    assert sup.command(101 * MS, float(TOKEN + 1), 9.0) is None     # it has no token: refused
    # auto_arm (not explicit) does not switch either.
    sup.disarm(200 * MS)
    verdict = sup.arm(201 * MS, [restarted])
    assert not verdict.ok and "an explicit arm (~/arm) switches to it" in verdict.reason
    assert sup.paired == "/controller" and sup.command(202 * MS, CTRL, 1.0) == 0.0
    # The operator's explicit arm: the old token is revoked, the next request is granted.
    assert sup.arm(300 * MS, [restarted], switch=True).ok
    assert sup.paired is None and sup.command(301 * MS, CTRL, 1.0) is None
    new = Supervisor(config_for_plant(PLANT), token_source=lambda: TOKEN + 4)._token_source()
    sup._token_source = lambda: new
    pairing = sup.pair(302 * MS, [restarted])
    assert pairing.ok and pairing.token == new and sup.pairings == 2
    assert sup.command(303 * MS, float(new), 3.0) == 3.0
    assert sup.command(304 * MS, CTRL, 1.0) is None                 # the old token is now refused
    assert [e.event for e in sup.events if e.event in ("unpaired", "paired")] == ["paired", "unpaired", "paired"]
    # An explicit arm with the paired endpoint the one publisher keeps the pairing.
    sup.disarm(400 * MS)
    assert sup.arm(401 * MS, [restarted], switch=True).ok and sup.pairings == 2
    assert sup.command(402 * MS, float(new), 4.0) == 4.0


def test_a_second_publisher_is_named_recorded_and_disarms():
    sup = armed()
    assert sup.command(0, CTRL, 5.0) == 5.0
    second = Endpoint("/controller", "ee")
    sup.check_publishers(MS, [CONTROLLER, second], matched=2)
    assert sup.state == STATE_DISARMED and sup.counters["second_publisher"] == 1
    (event,) = [e for e in sup.events if e.event == "second_publisher"]
    assert event.action == "valve neutral, disarmed" and event.value == ["/controller", "/controller (paired)"]
    assert "2 publishers on the command topic" in event.detail and "re-arm (~/arm)" in event.detail
    assert sup.status()["second_publishers"] == ["/controller", "/controller (paired)"]
    # The same two again: not reported again; the paired controller's commands give neutral.
    sup.check_publishers(2 * MS, [CONTROLLER, second], matched=2)
    assert sup.counters["second_publisher"] == 1
    assert sup.command(3 * MS, CTRL, 5.0, publishers=2) == 0.0
    # Arming is refused while both publish; once one is left it may be re-armed.
    verdict = sup.arm(4 * MS, [CONTROLLER, second], switch=True)
    assert not verdict.ok and "2 publishers on the command topic (/controller, /controller)" in verdict.reason
    sup.check_publishers(5 * MS, [CONTROLLER])
    assert sup.status()["second_publishers"] == [] and sup.state == STATE_DISARMED     # not re-armed by itself
    assert sup.arm(6 * MS, [CONTROLLER], switch=True).ok and sup.command(7 * MS, CTRL, 5.0) == 5.0


def test_more_than_one_matched_publisher_at_a_command_disarms_before_it_is_applied():
    """The command reader's matched count may know of a publisher the graph shows later: a
    command that arrives then (a copied token) is not applied."""
    sup = armed()
    assert sup.command(0, CTRL, 1e6, publishers=2) == 0.0           # disarmed first: neutral
    assert sup.state == STATE_DISARMED and sup.counters["second_publisher"] == 1
    (event,) = [e for e in sup.events if e.event == "second_publisher"]
    assert event.value == ["(not in the graph yet)", "(not in the graph yet)"]


def test_arming_is_refused_while_more_than_one_publisher_is_on_the_command_topic():
    sup = Supervisor(config_for_plant(PLANT))
    verdict = sup.arm(0, ["/controller", "/rogue"])
    assert not verdict.ok and "2 publishers on the command topic (/controller, /rogue)" in verdict.reason
    assert sup.state == STATE_DISARMED and sup.counters["refused_arm"] == 1
    assert sup.arm(0, ["/controller"]).ok
    # Configured name: another publisher refuses arming.
    sup = Supervisor(config_for_plant(PLANT, controller="/controller"))
    verdict = sup.arm(0, ["/ns/controller"])
    assert not verdict.ok and "/ns/controller publishes on the command topic, not the controller" in verdict.reason


def test_commands_saturate_at_the_valve_limit_and_are_counted():
    sup = armed(valve_limit_V=10.0)
    assert sup.command(0, CTRL, 1e6) == 10.0
    assert sup.command(MS, CTRL, -1e6) == -10.0
    assert sup.command(2 * MS, CTRL, 10.0) == 10.0
    assert sup.counters["saturated"] == 2
    saturations = [e for e in sup.events if e.event == "command_saturated"]
    assert [e.value for e in saturations] == [1e6]                 # reported once, all counted


def test_slew_rate_limits_the_change_per_command():
    sup = armed(slew_rate_V_per_s=1000.0)          # 1 V per ms
    assert sup.command(0, CTRL, 0.0) == 0.0
    assert sup.command(MS, CTRL, 100.0) == pytest.approx(1.0)
    assert sup.command(3 * MS, CTRL, -100.0) == pytest.approx(-1.0)
    assert sup.counters["slew_limited"] == 2


def test_non_finite_command_is_neutral_for_that_command_and_reported():
    sup = armed()
    assert sup.command(0, CTRL, 5.0) == 5.0
    for bad in (math.nan, math.inf, -math.inf):
        assert sup.command(MS, CTRL, bad) == 0.0
    assert sup.counters["not_finite_command"] == 3
    assert sup.command(2 * MS, CTRL, 7.0) == 7.0                    # not latched
    record = [e for e in sup.events if e.event == "command_not_finite"][0].as_dict()
    assert record["value"] == "nan" and record["action"] == "valve neutral for this command"
    json.dumps(record)


def test_realtime_stale_commands_are_dropped_and_a_backlog_is_never_applied_in_turn():
    sup = armed(stale_timeout_ns=3 * MS)
    assert sup.command(10 * MS, CTRL, 1.0, stamp_ns=9 * MS) == 1.0      # 1 ms old
    # A stall: the backlog arrives 2 s late, oldest first: every one is too old.
    for k in range(10):
        assert sup.command(2000 * MS, CTRL, 100.0, stamp_ns=(10 + k) * MS) is None
    assert sup.counters["dropped_stale"] == 10
    # A fresh one, then an older one still within the timeout: the older is not applied.
    assert sup.command(2001 * MS, CTRL, 2.0, stamp_ns=2000 * MS) == 2.0
    assert sup.command(2001 * MS + 1, CTRL, 3.0, stamp_ns=1999 * MS) is None
    assert sup.command(2001 * MS + 2, CTRL, 3.0, stamp_ns=2000 * MS) is None   # same stamp again
    assert sup.counters["dropped_not_newer"] == 2
    assert sup.applied_age_max_ns == MS
    assert sup.status()["applied_command_age_max_s"] == pytest.approx(1e-3)


def test_watchdog_goes_neutral_once_when_no_fresh_command_comes_within_the_stale_timeout():
    sup = armed(stale_timeout_ns=3 * MS)
    assert sup.watchdog(100 * MS) is None                          # nothing applied yet: already neutral
    sup.command(10 * MS, CTRL, 50.0, stamp_ns=10 * MS)
    assert sup.watchdog(12 * MS) is None
    assert sup.watchdog(13 * MS) is None                           # exactly the timeout: still valid
    assert sup.watchdog(14 * MS) == 13 * MS                        # neutral from the expiry
    assert sup.watchdog(20 * MS) is None                           # once per lapse
    assert sup.counters["watchdog_neutral"] == 1
    sup.command(21 * MS, CTRL, 5.0, stamp_ns=21 * MS)
    assert any(e.event == "commands_back" for e in sup.events)
    assert sup.watchdog(30 * MS) == 24 * MS


def test_estop_latches_neutral_until_an_explicit_reset():
    sup = armed()
    sup.command(0, CTRL, 5.0)
    assert sup.estop(MS).ok and sup.state == STATE_ESTOP
    assert sup.command(2 * MS, CTRL, 5.0) == 0.0                   # neutral, whatever it asks
    verdict = sup.arm(3 * MS)
    assert not verdict.ok and "e-stop latched; reset first" in verdict.reason
    assert sup.disarm(3 * MS).ok and sup.state == STATE_ESTOP     # disarm does not release it
    assert sup.reset(4 * MS).ok and sup.state == STATE_DISARMED
    assert sup.command(5 * MS, CTRL, 5.0) == 0.0                   # still disarmed after the reset
    assert sup.arm(6 * MS).ok and sup.command(7 * MS, CTRL, 5.0) == 5.0
    assert not sup.reset(8 * MS).ok                                # nothing to reset


@pytest.mark.parametrize("y,p1,event", [(0.23, 5e6, "stroke_limit"), (-0.249, 5e6, "stroke_limit")])
def test_soft_stroke_limit_disarms_and_refuses_arming_until_back_in_range(y, p1, event):
    sup = armed()
    sup.command(0, CTRL, 5.0)
    assert sup.check_measurement(MS, y, 0.0, p1, 9e6, 0.0) is None       # not a fault
    assert sup.state == STATE_DISARMED and sup.events[-1].event == event
    assert sup.command(2 * MS, CTRL, 5.0) == 0.0
    verdict = sup.arm(3 * MS)
    assert not verdict.ok and "outside the soft stroke limits" in verdict.reason
    sup.check_measurement(4 * MS, *NOMINAL)
    assert sup.arm(5 * MS).ok


def test_pressure_limits_disarm_after_the_debounce_samples():
    sup = armed(pressure_limits_Pa=(None, 12e6))
    assert sup.config.pressure_debounce_samples == PRESSURE_DEBOUNCE_SAMPLES == 3
    for k in range(2):
        assert sup.check_measurement(k * MS, 0.0, 0.0, 12.5e6, 1e6, 0.0) is None
        assert sup.state == STATE_ARMED
        assert not sup.arm(k * MS).ok                                 # beyond now: arming refused
    assert sup.check_measurement(2 * MS, 0.0, 0.0, 12.5e6, 1e6, 0.0) is None
    assert sup.state == STATE_DISARMED and sup.events[-1].event == "pressure_limit"
    assert sup.events[-1].value == 12.5e6 and sup.events[-1].action == "valve neutral, disarmed"
    assert "pressure P1 = 1.25e+07 Pa outside the limits [0, 1.2e+07] Pa" in sup.events[-1].detail
    assert "for 3 consecutive sample(s)" in sup.events[-1].detail
    assert sup.counters["limit_trips"] == 1
    assert not sup.arm(3 * MS).ok
    sup.check_measurement(4 * MS, *NOMINAL)
    assert sup.arm(5 * MS).ok


def _bench(**kwargs) -> Supervisor:
    """Armed, on a bench: the Modbus map's transducer tolerance, no F_net, sensor faults."""
    tolerance = ModbusBackend.pressure_tolerance_Pa({})
    return armed(state_faults_stop_run=False, net_force_optional=True, pressure_tolerance_Pa=tolerance, **kwargs)


def test_the_bench_tolerance_is_the_maps_transducer_accuracy_plus_one_count():
    field = load_register_map().signals["pressure_a"]
    assert field.accuracy == 1.25e5
    assert ModbusBackend.pressure_tolerance_Pa({}) == pytest.approx(1.25e5 + 25e6 / 27648)
    assert _bench().config.pressure_tolerance_Pa == pytest.approx(1.25e5 + 25e6 / 27648)
    assert SimBackend.pressure_tolerance_Pa({}) == 0.0


def test_transducer_noise_at_the_rails_never_trips():
    """A piston resting against the supply and tank rails for 10 s at 500 Hz: readings around
    Ps and Pr within the transducer's accuracy (Gaussian, sigma = accuracy/3, clipped), plus an
    isolated glitch beyond it now and then (one or two samples): no trip, no event."""
    sup = _bench()
    tol = sup.config.pressure_tolerance_Pa
    acc = load_register_map().signals["pressure_a"].accuracy
    rng = np.random.default_rng(8)
    n = 5000
    p1 = PLANT.Ps_Pa + np.clip(rng.normal(0.0, acc / 3, n), -acc, acc)
    p2 = PLANT.Pr_Pa + np.clip(rng.normal(0.0, acc / 3, n), -acc, acc)
    for k in range(100, n, 450):                                       # glitches of 1 or 2 samples
        p1[k:k + 1 + (k // 450) % 2] = PLANT.Ps_Pa + 3 * tol
    assert np.max(p1) > PLANT.Ps_Pa + 0.9 * acc and np.min(p2) < PLANT.Pr_Pa - 0.9 * acc   # at the rails
    for k in range(n):
        assert sup.check_measurement(k * 2 * MS, 0.0, 0.0, p1[k], p2[k], math.nan) is None
    assert sup.state == STATE_ARMED and sup.counters["limit_trips"] == 0
    assert [e.event for e in sup.events] == ["paired", "armed"]


@pytest.mark.parametrize("p1,p2", [(14.5e6, 5e6), (16e6, 5e6), (5e6, 30e6), (5e6, -0.6e6)])
def test_a_real_overpressure_trips_within_the_debounce_samples(p1, p2):
    """Beyond the limit by more than the tolerance: the third sample trips, whatever the size
    (on a bench a load can drive a chamber above supply: a limit, not an impossible state)."""
    sup = _bench()
    sup.command(0, CTRL, 5.0)
    for k in range(1, 10):
        sup.check_measurement(k * MS, 0.0, 0.0, p1, p2, math.nan)
        if sup.state != STATE_ARMED:
            break
    assert k == PRESSURE_DEBOUNCE_SAMPLES
    assert sup.events[-1].event == "pressure_limit" and sup.sample_ok          # a limit, not a sensor fault
    assert sup.command((k + 1) * MS, CTRL, 5.0) == 0.0


def test_a_reading_back_inside_restarts_the_debounce_count():
    sup = _bench()
    high = PLANT.Ps_Pa + 2 * sup.config.pressure_tolerance_Pa
    for k, p in enumerate([high, high, PLANT.Ps_Pa, high, high, PLANT.Ps_Pa] * 20):
        sup.check_measurement(k * MS, 0.0, 0.0, p, 5e6, math.nan)
    assert sup.state == STATE_ARMED
    for k in range(3):
        sup.check_measurement((200 + k) * MS, 0.0, 0.0, high, 5e6, math.nan)
    assert sup.state == STATE_DISARMED and sup.events[-1].event == "pressure_limit"


@pytest.mark.parametrize("kwargs,message", [
    ({"pressure_tolerance_Pa": -1.0}, "pressure_tolerance_Pa=-1.0: must be a finite number >= 0"),
    ({"pressure_debounce_samples": 0}, "pressure_debounce_samples=0: must be a whole number >= 1"),
])
def test_bad_pressure_rule_settings_are_refused_by_name(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        SupervisorConfig(**kwargs)


@pytest.mark.parametrize("index,value,name", [(0, math.nan, "y_m"), (1, math.inf, "y_dot_m_per_s"),
                                              (2, math.nan, "P1_Pa"), (4, -math.inf, "F_net_N"),
                                              (0, 0.4, "y_m"), (3, 20e6, "P2_Pa")])
def test_a_non_finite_or_impossible_state_is_a_fault_naming_the_state(index, value, name):
    sup = armed()
    values = list(NOMINAL)
    values[index] = value
    message = sup.check_measurement(0, *values)
    assert message is not None and message.startswith(f"plant state {name} = {value!r}")
    assert sup.state == STATE_DISARMED and sup.events[-1].event == "state_fault"


def test_net_force_may_be_absent_on_a_backend_without_it():
    sup = armed(net_force_optional=True)
    assert sup.check_measurement(0, 0.0, 0.0, 5e6, 9e6, math.nan) is None
    assert sup.check_measurement(0, 0.0, 0.0, 5e6, 9e6, math.inf) is not None


def test_nominal_states_pass_and_defaults_follow_the_plant():
    sup = armed()
    c = sup.config
    assert (c.soft_stroke_min_m, c.soft_stroke_max_m) == pytest.approx((-0.225, 0.225))   # 5 % of the stroke
    assert (c.pressure_min_Pa, c.pressure_max_Pa) == (PLANT.Pr_Pa, PLANT.Ps_Pa)
    for y in (c.soft_stroke_min_m, 0.0, c.soft_stroke_max_m):
        assert sup.check_measurement(0, y, 0.3, PLANT.Ps_Pa, PLANT.Pr_Pa, 1e4) is None
    assert sup.state == STATE_ARMED and sup.event_count == 2          # only "paired", "armed"


@pytest.mark.parametrize("kwargs,message", [
    ({"valve_limit_V": 0.0}, "valve_limit_V=0.0: must be a finite number > 0 [V]"),
    ({"slew_rate_V_per_s": -1.0}, "slew_rate_V_per_s=-1.0: must be >= 0"),
    ({"soft_stroke_min_m": 0.1, "soft_stroke_max_m": 0.0}, "the minimum must be below the maximum"),
    ({"stroke_min_m": -0.1, "soft_stroke_min_m": -0.2, "soft_stroke_max_m": 0.0}, "must lie inside the stroke"),
])
def test_bad_limits_are_refused_by_name(kwargs, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        SupervisorConfig(**kwargs)


def test_on_a_bench_a_bad_sensor_value_disarms_and_withholds_the_sample_instead_of_stopping():
    sup = armed(state_faults_stop_run=False, net_force_optional=True)
    sup.command(0, CTRL, 5.0)
    # A lost connection: the backend serves NaN.
    assert sup.check_measurement(MS, math.nan, math.nan, math.nan, math.nan, math.nan) is None
    assert not sup.sample_ok and sup.state == STATE_DISARMED
    assert sup.command(2 * MS, CTRL, 5.0) == 0.0
    assert sup.check_measurement(3 * MS, math.nan, math.nan, math.nan, math.nan, math.nan) is None
    verdict = sup.arm(4 * MS)
    assert not verdict.ok and verdict.reason == "sensor fault: sensor y_m = nan not finite"
    # Back: published again, but disarmed until armed.
    assert sup.check_measurement(5 * MS, *NOMINAL) is None and sup.sample_ok
    assert sup.state == STATE_DISARMED and sup.arm(6 * MS).ok
    # A sensor fault the backend names (a frozen transducer).
    assert sup.check_measurement(7 * MS, *NOMINAL, sensor_faults=("pressure_a frozen",)) is None
    assert not sup.sample_ok and sup.state == STATE_DISARMED
    events = [e.event for e in sup.events]
    assert events == ["paired", "armed", "sensor_fault", "arm_refused", "sensors_valid", "armed", "sensor_fault"]
    assert sup.counters["sensor_faults"] == 2 and sup.counters["sensor_fault_samples"] == 3


# ---------------------------------------------------------------------- stale policy: hold, then ramp
def test_a_stale_command_is_held_to_the_timeout_then_ramps_to_neutral_within_the_bound():
    """Hold the last command up to the stale timeout after its sample, then fade it to 0 V at
    the ramp rate: neutral at stale timeout + |u| / rate, one neutral_reached event then."""
    sup = armed(stale_timeout_ns=20 * MS, stale_ramp_V_per_s=5000.0)     # 100 V in 20 ms
    assert sup.command(10 * MS, CTRL, 80.0, stamp_ns=10 * MS) == 80.0
    assert sup.watchdog(30 * MS) is None and sup.stale_ramp(30 * MS) is None       # held to the timeout
    assert sup.watchdog(31 * MS) == 30 * MS
    (cut,) = [e for e in sup.drain_events() if e.event == "no_fresh_command"]
    assert "valve neutral by a ramp from 80 V at 5000 V/s (within 0.016 s)" in cut.action
    assert sup.stale_ramp_end_ns() == 46 * MS                      # 30 ms + 80 V / 5000 V/s
    assert sup.stale_ramp(31 * MS) == pytest.approx(75.0)
    assert sup.stale_ramp(38 * MS) == pytest.approx(40.0)
    assert sup.stale_ramp(46 * MS) == 0.0                         # neutral at the bound
    (done,) = sup.drain_events()
    assert done.event == "neutral_reached" and done.value == pytest.approx(0.036)
    assert sup.stale_ramp(47 * MS) is None and sup.stale_ramp_end_ns() is None


def test_a_fresh_command_during_the_ramp_ends_it_and_a_negative_command_ramps_up_to_zero():
    sup = armed(stale_timeout_ns=20 * MS, stale_ramp_V_per_s=5000.0)
    sup.command(10 * MS, CTRL, -60.0, stamp_ns=10 * MS)
    assert sup.watchdog(31 * MS) == 30 * MS
    assert sup.stale_ramp(34 * MS) == pytest.approx(-40.0)
    assert sup.command(35 * MS, CTRL, -50.0, stamp_ns=34 * MS) == -50.0
    assert sup.stale_ramp(36 * MS) is None                         # the controller is back: no ramp
    assert [e.event for e in sup.drain_events()][-1] == "commands_back"
    sup.disarm(40 * MS)                                            # a neutral phase also ends a ramp
    assert sup.stale_ramp_end_ns() is None


def test_without_a_ramp_rate_the_valve_steps_to_neutral_as_before():
    sup = armed(stale_timeout_ns=3 * MS)
    sup.command(10 * MS, CTRL, 50.0, stamp_ns=10 * MS)
    assert sup.watchdog(14 * MS) == 13 * MS
    assert sup.stale_ramp_end_ns() is None and sup.stale_ramp(14 * MS) is None


def test_a_lapse_across_a_stall_of_the_plant_itself_is_a_host_stall_not_a_silent_controller():
    """The plant's ticks stopped (it missed ticks) from before the expiry to after it: the
    machine stalled the plant, which could not look; named host_stall, counted apart."""
    sup = armed(stale_timeout_ns=20 * MS, stale_ramp_V_per_s=5000.0)
    sup.command(10 * MS, CTRL, 50.0, stamp_ns=10 * MS)
    assert sup.watchdog(45 * MS, stalled_since_ns=25 * MS) == 30 * MS
    (event,) = [e for e in sup.drain_events() if e.event in ("host_stall", "no_fresh_command")]
    assert event.event == "host_stall" and "the plant's own ticks stopped for 0.02 s" in event.detail
    assert "valve neutral" in event.action                         # still a cut: the valve did not follow
    assert sup.counters["host_stall_neutral"] == 1 and sup.counters["watchdog_neutral"] == 1
    # a stall that began after the expiry does not excuse it: the controller was silent first
    sup.command(50 * MS, CTRL, 50.0, stamp_ns=50 * MS)
    assert sup.watchdog(80 * MS, stalled_since_ns=75 * MS) == 70 * MS
    assert [e.event for e in sup.drain_events()][-1] == "no_fresh_command"


def test_a_negative_or_infinite_ramp_rate_is_refused():
    for bad in (-1.0, math.inf):
        with pytest.raises(ConfigError, match="stale_ramp_V_per_s"):
            SupervisorConfig(stale_ramp_V_per_s=bad)


def test_a_fresh_command_during_the_ramp_to_neutral_ramps_in_from_where_the_valve_is():
    """With the ramp-in on, the controller coming back mid-fade neither steps the valve down to
    0 V nor up to its command: the ramp-in starts at the fade's |u| then."""
    sup = armed(stale_timeout_ns=20 * MS, stale_ramp_V_per_s=5000.0, neutral_ramp_V_per_s=1000.0)
    sup.command(1 * MS, CTRL, -60.0, stamp_ns=1 * MS)               # (the first command ramps in itself)
    sup.ramp.stop()
    sup.command(10 * MS, CTRL, -60.0, stamp_ns=10 * MS)
    assert sup.watchdog(31 * MS) == 30 * MS
    assert sup.stale_ramp(34 * MS) == pytest.approx(-40.0)
    assert sup.command(34 * MS, CTRL, -50.0, stamp_ns=33 * MS) == pytest.approx(-40.0)
    assert sup.command(35 * MS, CTRL, -50.0, stamp_ns=34 * MS) == pytest.approx(-41.0)   # 1000 V/s from there


def test_the_paired_endpoint_asking_again_gets_the_same_token_and_no_new_pairing():
    """A controller whose pairing answer was lost asks again: the paired endpoint, alone on the
    command topic, is answered with its token again (no event, no new pairing); any other
    endpoint is still refused."""
    sup = paired()
    first_id = sup.pairing_id
    events = len(sup.events)
    again = sup.pair(MS, [CONTROLLER])
    assert again.ok and again.token == TOKEN and sup.pairing_id == first_id and sup.pairings == 1
    assert len(sup.events) == events and sup.counters["pair_answers_repeated"] == 1
    assert not sup.pair(2 * MS, [Endpoint("/controller", "02")]).ok               # a restart: refused
    assert not sup.pair(3 * MS, [CONTROLLER, Endpoint("/rogue", "03")]).ok        # two publishers
