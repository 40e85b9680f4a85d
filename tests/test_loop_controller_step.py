"""The controller's step bound once (ehs_ros/loop/controller_step.py) against Controller.step."""

from __future__ import annotations

import numpy as np
import pytest

from ehs_ros.control import Controller, ControllerSettings
from ehs_ros.laws import law_names
from ehs_ros.loop.controller_step import bound_step
from ehs_ros.model import PlantParameters


@pytest.fixture(scope="module")
def plant() -> PlantParameters:
    return PlantParameters.from_yaml("plant_table1.yaml")


def _measurements(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    scale = np.array([0.01, 0.1, 1e5, 1e5, 100.0])
    offset = np.array([0.0, 0.0, 5e6, 5e6, 0.0])
    return rng.normal(size=(n, 5)) * scale + offset


@pytest.mark.parametrize("law", law_names())
@pytest.mark.parametrize("source", ["ideal", "model", "differentiator"])
def test_bound_step_is_bit_identical_to_controller_step_across_a_switch(plant, law, source):
    settings = ControllerSettings(law=law, derivative_source=source)
    other = ControllerSettings(law="levant" if law != "levant" else "pid", derivative_source=source,
                               activation_delay_s=0.01)
    reference, bound = Controller(settings, plant), Controller(settings, plant)
    step = bound_step(bound)
    meas = np.zeros(5)
    for i, row in enumerate(_measurements(600)):
        if i == 300:                                   # a run-time law switch: the step rebinds
            reference.switch(other)
            bound.switch(other)
        meas[:] = row
        a, b = reference.step(i * 1e-3, row.copy()), step(i * 1e-3, meas)
        assert a == b or (np.isnan(a) and np.isnan(b)), (i, a, b)
        assert np.array_equal(reference.diag, bound.diag)
    assert np.array_equal(reference.memory, bound.memory)
    assert np.array_equal(reference.red_state, bound.red_state)


def test_a_buffer_the_compiled_code_cannot_take_goes_through_controller_step(plant):
    """An int or strided array would be reinterpreted by the compiled code: it is refused
    there and handled by Controller.step (which converts it or raises) instead."""
    reference, bound = Controller(ControllerSettings(), plant), Controller(ControllerSettings(), plant)
    step = bound_step(bound)
    good = np.array([0.01, 0.0, 5e6, 5e6, 0.0])
    strided = np.zeros(10)
    strided[::2] = good
    assert step(0.0, strided[::2]) == reference.step(0.0, good.copy())
    assert step(1e-3, good) == reference.step(1e-3, good.copy())
    ints = np.array([1, 0, 5_000_000, 5_000_000, 0], dtype=np.int64)
    assert step(2e-3, ints) == reference.step(2e-3, ints.astype(float))
