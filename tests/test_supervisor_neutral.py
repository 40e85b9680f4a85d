"""The supervisor's neutral phases without ROS (ehs_ros/loop/supervisor.py): the ramp-in after
each of them, the bench's status conditions (fault, e-stop, not ready) as safety inputs, and
whether the valve follows the controller (what the controller's anti-windup reads)."""

from __future__ import annotations

import math

import pytest

from ehs_ros.config import ConfigError
from ehs_ros.loop.supervisor import (Ramp, Supervisor, SupervisorConfig, config_for_plant,
                                     default_neutral_ramp_V_per_s, hydraulic_natural_frequency_hz)
from ehs_ros.model import PlantParameters

MS = 1_000_000
CTRL = "/controller#a1b2"
PLANT = PlantParameters()
RATE = 1000.0                                  # V/s: 1 V per ms


def ramped(**kwargs) -> Supervisor:
    return Supervisor(config_for_plant(PLANT, neutral_ramp_V_per_s=RATE, **kwargs))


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
    sup = Supervisor(config_for_plant(PLANT))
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
