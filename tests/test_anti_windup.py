"""Anti-windup for every law (ehs_ros/control.py Controller.hold): while the valve does not
follow, no law's state winds up."""

from __future__ import annotations

import numpy as np
import pytest

from ehs_ros.control import Controller, ControllerSettings, Reference
from ehs_ros.laws import law_names
from ehs_ros.loop.controller_step import bound_step
from ehs_ros.model import M_Y, N_MEASUREMENTS, PlantParameters
from ehs_ros.validation import check_period

PLANT = PlantParameters()
PERIOD = check_period(1e-3)


def _pid() -> Controller:
    settings = ControllerSettings(law="pid", gains={"kp": 1000.0, "ki": 2000.0}, period=PERIOD,
                                  derivative_source="model", reference=Reference(amplitude_m=0.0, offset_m=0.0))
    return Controller(settings, PLANT)


@pytest.mark.parametrize("bound", [False, True])
def test_a_neutral_valve_for_3_s_does_not_wind_the_pid_integral(bound):
    """The bench holds the valve at 0 V with the piston 20 mm off its reference: held, the
    integral (and so u) stays where it was; free, it winds (the hostile test's -70 V)."""
    meas = np.zeros(N_MEASUREMENTS)
    meas[M_Y] = 0.02
    ctrl = _pid()
    step = bound_step(ctrl) if bound else ctrl.step
    u0 = step(0.0, meas)
    ctrl.hold = True
    held = [step(k * 1e-3, meas) for k in range(1, 3001)]
    assert ctrl.memory[0] == pytest.approx(0.02e-3)                    # the first step's e*tau only
    assert max(held) == min(held) == pytest.approx(u0 - 2000.0 * 0.02e-3)
    ctrl.hold = False
    free = [step(3.0 + k * 1e-3, meas) for k in range(1, 3001)]
    assert free[-1] < -70.0                                           # what holding prevents


@pytest.mark.parametrize("law", law_names())
def test_every_law_s_memory_is_held_while_the_valve_does_not_follow(law):
    settings = ControllerSettings(law=law, period=PERIOD, derivative_source="differentiator")
    ctrl = Controller(settings, PLANT)
    meas = np.zeros(N_MEASUREMENTS)
    meas[M_Y] = 0.01
    ctrl.step(0.0, meas)
    before = ctrl.memory.copy()
    red_before = ctrl.red_state.copy()
    ctrl.hold = True
    for k in range(1, 500):
        meas[M_Y] = 0.01 + 1e-4 * k
        ctrl.step(k * 1e-3, meas)
    assert np.array_equal(ctrl.memory, before), law
    assert not np.array_equal(ctrl.red_state, red_before)             # the differentiator keeps tracking e
