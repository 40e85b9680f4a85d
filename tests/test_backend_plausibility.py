"""Sensor plausibility checks (ehs_ros.backends.plausibility): frozen, spike, jump. No I/O."""

from __future__ import annotations

import math

import pytest

from ehs_ros.backends.plausibility import DEFAULT_LIMITS, Limits, PlausibilityChecker, parse_limits
from ehs_ros.config import ConfigError

MS = 1_000_000


def _feed(checker, series, name="pressure_a", period_ns=2 * MS, start_ns=0):
    found = []
    for k, value in enumerate(series):
        raw = (int(value),) if math.isfinite(value) else (0,)
        found.append(checker.check(start_ns + k * period_ns, {name: value}, {name: raw}))
    return found


def test_a_flickering_sensor_is_not_frozen_a_stuck_one_is():
    c = PlausibilityChecker({"pressure_a": Limits(frozen_after_s=0.1)})
    live = [5e6 + (k % 3) for k in range(200)]
    assert not any(_feed(c, live))
    c.reset()
    stuck = _feed(c, [5e6] * 100)                          # 0.2 s of bit-identical readings
    first = next(k for k, f in enumerate(stuck) if f)
    assert stuck[first] == ("pressure_a frozen",) and first == 51        # > 0.1 s after the last change
    assert c.counts["pressure_a frozen"] == len(stuck) - first


def test_an_isolated_outlier_is_a_spike_named_one_reading_late():
    c = PlausibilityChecker({"pressure_b": Limits(spike_threshold=1e6)})
    series = [9e6, 9.01e6, 9.02e6, 14e6, 9.04e6, 9.05e6]
    found = _feed(c, series, "pressure_b")
    assert found[4] == ("pressure_b spike",) and sum(map(bool, found)) == 1


def test_a_step_is_not_a_spike_and_a_fast_jump_is_named():
    c = PlausibilityChecker({"position": Limits(spike_threshold=0.005, max_rate=5.0)})
    step = [0.0, 0.0, 0.0, 0.004, 0.004, 0.004]            # within the threshold: nothing
    assert not any(_feed(c, step, "position"))
    c.reset()
    found = _feed(c, [0.0, 0.001, 0.05, 0.051, 0.052], "position")   # 49 mm in 2 ms: > 5 m/s
    assert found[2] == ("position jump",) and not any(found[3:])


def test_nan_readings_reset_the_history():
    c = PlausibilityChecker({"pressure_a": Limits(spike_threshold=1e6)})
    assert not any(_feed(c, [5e6, math.nan, 9e6, math.nan, 5e6]))


def test_limits_from_the_map_section():
    limits = parse_limits("m.yaml", {"pressure_a": {"frozen_after_s": 0.5}})
    assert limits["pressure_a"] == Limits(frozen_after_s=0.5, spike_threshold=1e6, max_rate=6e9)
    assert limits["position"] == DEFAULT_LIMITS["position"]
    for data, message in [({"force": {}}, r"plausibility.force: unknown signal"),
                          ({"position": {"slope": 1}}, r"unknown key 'slope'"),
                          ({"position": {"max_rate": -1}}, r"max_rate=-1: must be a number >= 0"),
                          ({"position": 3}, r"plausibility.position: must be a mapping")]:
        with pytest.raises(ConfigError, match=message):
            parse_limits("m.yaml", data)


def test_a_chattering_valve_is_not_a_spike_with_the_physical_defaults():
    """+-100 V bang-bang at 500 Hz swings a chamber pressure by ~3 MPa per poll, up and down:
    real hydraulics, not a sensor fault (the defaults allow up to 6e9 Pa/s)."""
    c = PlausibilityChecker(period_s=2e-3)
    chatter = [6e6 + (3e6 if k % 2 else 0.0) + 1e3 * (k % 3) for k in range(200)]
    assert not any(_feed(c, chatter))
    c.reset()
    glitch = [6e6] * 5 + [20e6] + [6e6] * 5            # 14 MPa for one reading: beyond the physics
    found = _feed(c, [v + 1e3 * (k % 3) for k, v in enumerate(glitch)])
    assert "pressure_a jump" in found[5] and "pressure_a spike" in found[6]


def test_no_outlier_test_across_a_gap_in_the_readings():
    c = PlausibilityChecker({"pressure_a": Limits(spike_threshold=1e6)}, period_s=2e-3)
    times = [0, 2, 4, 20, 22, 24]                      # ms: a 16 ms gap before the outlier's neighbour
    values = [5e6, 5e6, 9e6, 5e6, 5e6, 5e6]
    found = [c.check(t * MS, {"pressure_a": v}, {"pressure_a": (int(v) + t,)}) for t, v in zip(times, values)]
    assert not any(found)


def test_a_slow_reply_does_not_make_real_motion_a_jump():
    """The reading's time is the midpoint of request and reply; after a 30 ms reply the two
    readings may be 32 ms apart: 70 mm at 2.2 m/s is possible then, not a jump."""
    c = PlausibilityChecker({"position": Limits(spike_threshold=0.002, max_rate=3.0)}, period_s=2e-3)
    assert c.check(0, {"position": 0.0}, {"position": (0,)}, (-1 * MS, 1 * MS)) == ()
    # Request at 1 ms, reply at 31 ms (midpoint 16 ms), then the next one at 31..33 ms.
    assert c.check(16 * MS, {"position": 0.0}, {"position": (1,)}, (1 * MS, 31 * MS)) == ()
    assert c.check(32 * MS, {"position": 0.070}, {"position": (2,)}, (31 * MS, 33 * MS)) == ()
    assert c.check(34 * MS, {"position": 0.230}, {"position": (3,)}, (33 * MS, 35 * MS)) == ("position jump",)
