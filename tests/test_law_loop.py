"""The law-specialized closed loop and control step from numba's disk cache (ehs_ros.law_loop):
the same bits as the kernel they wrap, loaded (not compiled) by a second process, compiled again
when a source changes."""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ehs_ros import kernel_cache, law_loop, simulator
from ehs_ros.control import N_DIAG, Controller, ControllerSettings, control_step
from ehs_ros.differentiator import STATE_SIZE as RED_STATE_SIZE
from ehs_ros.laws import MEMORY_SIZE, get_law, law_names
from ehs_ros.metrics import RunningSummary
from ehs_ros.model import PlantParameters
from ehs_ros.validation import check_period


def _settings(law: str, source: str = "ideal") -> simulator.SimulationSettings:
    return simulator.SimulationSettings(
        ControllerSettings(law=law, period=check_period(1e-4), derivative_source=source,
                           activation_delay_s=0.01),
        plant=PlantParameters(), duration_s=0.4, max_substep_s=5e-5)


def _run(settings: simulator.SimulationSettings, direct: bool, record: bool) -> list[np.ndarray]:
    """Every output of one run through the cached law loop or the plain _closed_loop_chunk."""
    loop, args = simulator._loop_arguments(settings)
    if direct:
        kernel = get_law(settings.controller.law).kernel
        loop = lambda *a: simulator._closed_loop_chunk(kernel, *a)  # noqa: E731
    n = settings.n_steps
    if record:
        out = np.zeros((n, len(simulator.COLUMNS)))
        meas = np.zeros((n, len(simulator.MEAS_COLUMNS)))
        loop(*args, 0, n, settings.n_substeps, 1, out, meas, 0, None, None)
        return [out, meas, *args]
    plant = settings.plant
    summary = RunningSummary(window_start_s=0.05, tolerance_m=1e-4, tau_s=settings.controller.tau_s,
                             activation_s=0.01, steady_from_s=0.2, stroke_min_m=plant.stroke_min_m,
                             stroke_max_m=plant.stroke_max_m)
    metric_p = (summary.window_start_s, summary.tolerance_m, summary.activation_s, summary.steady_from_s,
                summary.stroke_min_m, summary.stroke_max_m)
    loop(*args, 0, n, settings.n_substeps, 1, None, None, 0, summary.acc, metric_p)
    return [summary.acc, *args]


def _bits(arrays: list) -> list[bytes]:
    return [np.asarray(a, dtype=np.float64).tobytes() for a in arrays]


@pytest.mark.parametrize("law", law_names())
def test_the_cached_law_loop_gives_the_bits_of_the_loop_it_wraps(law):
    settings = _settings(law, "differentiator" if law == "levant" else "ideal")
    assert _bits(_run(settings, direct=False, record=False)) == _bits(_run(settings, direct=True, record=False))


def test_the_cached_law_loop_records_the_bits_of_the_loop_it_wraps():
    settings = _settings("optimal_reaching", "model")
    assert _bits(_run(settings, direct=False, record=True)) == _bits(_run(settings, direct=True, record=True))


def test_the_templates_take_their_kernels_arguments_after_the_law():
    loop_args = list(inspect.signature(simulator._closed_loop_chunk.py_func).parameters)
    assert list(inspect.signature(law_loop._loop_template).parameters) == loop_args[1:]
    step_args = list(inspect.signature(control_step.py_func).parameters)
    assert list(inspect.signature(law_loop._step_template).parameters) == step_args[1:]


def _step_run(law: str, source: str, direct: bool) -> list[np.ndarray]:
    """u and every state array over 3000 random measurements, through law_step or the plain
    control_step with the law's kernel as its first argument."""
    settings = ControllerSettings(law=law, derivative_source=source, activation_delay_s=0.01)
    plant = PlantParameters()
    kernel = get_law(law).kernel
    step = law_loop.law_step(law)
    law_p, memory, ref, ctrl = settings.packed_law(), np.zeros(MEMORY_SIZE), settings.reference.packed(), \
        settings.packed_ctrl()
    plant_p, red, diag = plant.packed(), np.zeros(RED_STATE_SIZE), np.zeros(N_DIAG)
    rng = np.random.default_rng(1)
    meas_all = rng.normal(size=(3000, 5)) * [0.01, 0.1, 1e5, 1e5, 100.0] + [0.0, 0.0, 5e6, 5e6, 0.0]
    u = np.zeros(len(meas_all))
    diags = np.zeros((len(meas_all), N_DIAG))
    for k, meas in enumerate(meas_all):
        t = k * 1e-3
        if direct:
            u[k] = control_step(kernel, law_p, memory, t, meas, ref, plant_p, ctrl, red, settings.tau_s, diag)
        else:
            u[k] = step(law_p, memory, t, meas, ref, plant_p, ctrl, red, settings.tau_s, diag)
        diags[k] = diag
    return [u, diags, memory, red]


@pytest.mark.parametrize("law", law_names())
@pytest.mark.parametrize("source", ["ideal", "model", "differentiator"])
def test_the_cached_control_step_gives_the_bits_of_control_step(law, source):
    assert _bits(_step_run(law, source, direct=False)) == _bits(_step_run(law, source, direct=True))


def test_the_controller_steps_through_the_cached_control_step():
    controller = Controller(ControllerSettings(law="pid"), PlantParameters())
    assert controller.step_arguments()[0] is law_loop.law_step("pid")


_CHILD = r"""
import json, sys
import numpy as np
from ehs_ros import law_loop
if sys.argv[1] == "changed":
    law_loop.kernel_fingerprint = lambda kernel: "another source"
from ehs_ros.campaign.runner import compiled_loops, run_config, warm_up
from ehs_ros.campaign.spec import parse_spec
warm_up(["pid"])
spec = parse_spec({"name": "c", "laws": ["pid"], "scenario": 1, "duration_s": 0.3, "tau_s": 1e-4}, "c.yaml", "x")
outcome = run_config(spec.runs[0].config)
print(json.dumps({"stats": law_loop.cache_stats(), "loops": compiled_loops(), "outcome": outcome}))
"""


_STEP_CHILD = r"""
import json, sys
import numpy as np
from ehs_ros import law_loop
if sys.argv[1] == "changed":
    law_loop.kernel_fingerprint = lambda kernel: "another source"
from ehs_ros.control import Controller, ControllerSettings
from ehs_ros.model import PlantParameters
from ehs_ros.loop.controller_step import bound_step
from ehs_ros.nodes.controller import warm_up
warm_up(["pid", "levant"], PlantParameters())
step = bound_step(Controller(ControllerSettings(law="levant"), PlantParameters()))
u = [step(k * 1e-3, np.array([0.01 * k, 0.0, 5e6, 4e6, 0.0])) for k in range(50)]
print(json.dumps({"stats": law_loop.cache_stats("control_step"), "u": [x.hex() for x in u]}))
"""


def _child(cache_dir: Path, mode: str, code: str = _CHILD) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir))
    out = subprocess.run([sys.executable, "-c", code, mode], env=env, capture_output=True, text=True,
                         timeout=600, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_a_second_process_loads_the_law_loop_from_the_disk_cache_and_a_source_change_compiles_it(tmp_path):
    first = _child(tmp_path, "fresh")
    assert first["stats"] == {"pid": {"hits": 0, "misses": 1}}          # an empty cache: compiled
    second = _child(tmp_path, "fresh")
    assert second["stats"] == {"pid": {"hits": 1, "misses": 0}}         # loaded, not compiled
    assert second["outcome"] == first["outcome"] and second["loops"] == first["loops"] == 1
    changed = _child(tmp_path, "changed")
    assert changed["stats"] == {"pid": {"hits": 0, "misses": 1}}        # stale code is not loaded
    assert changed["outcome"] == first["outcome"]


@pytest.mark.slow
def test_a_second_process_loads_the_controllers_step_from_the_disk_cache_and_a_source_change_compiles_it(
        tmp_path):
    first = _child(tmp_path, "fresh", _STEP_CHILD)
    compiled = {"pid": {"hits": 0, "misses": 1}, "levant": {"hits": 0, "misses": 1}}
    assert first["stats"] == compiled                                           # an empty cache
    second = _child(tmp_path, "fresh", _STEP_CHILD)
    assert second["stats"] == {"pid": {"hits": 1, "misses": 0}, "levant": {"hits": 1, "misses": 0}}
    assert second["u"] == first["u"]
    changed = _child(tmp_path, "changed", _STEP_CHILD)
    assert changed["stats"] == compiled                                         # stale code is not loaded
    assert changed["u"] == first["u"]


def test_the_fingerprint_covers_every_kernel_source_and_the_law_file(tmp_path):
    files = kernel_cache.source_files()
    names = {f.name for f in files}
    assert {"simulator.py", "model.py", "control.py", "metrics.py", "differentiator.py", "numerics.py",
            "levant.py", "optimal_reaching.py", "_common.py"} <= names
    copies = []
    for i, f in enumerate(files):
        copy = tmp_path / f"{i}.py"
        copy.write_bytes(f.read_bytes())
        copies.append(copy)
    before = kernel_cache.hash_files(copies)
    copies[-1].write_bytes(copies[-1].read_bytes() + b"\n# changed\n")
    assert kernel_cache.hash_files(copies) != before
