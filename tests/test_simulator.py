"""The offline closed loop (plant + control_step + ZOH) and the uncertain-chain simulator.

Bounds on the hydraulic loop are stated with their physical origin and the value measured
when the test was written (tau and max substep given with every number, as laws.md asks).
"""

from __future__ import annotations

import math
import mmap
import pickle
from pathlib import Path

import numpy as np
import pytest

from ehs_ros import metrics
from ehs_ros.control import Controller, ControllerSettings, sample_time
from ehs_ros.model import N_MEASUREMENTS, PlantParameters, new_cache, plant_advance, plant_measure
from ehs_ros.simulator import (CHAIN_COLUMNS, COLUMNS, MEAS_COLUMNS, SimulationSettings, record_array, simulate,
                               simulate_chain, simulate_in_pieces, warm_up)
from ehs_ros.validation import check_period

ALPHA_R = 70000.0


def _settings(scenario: dict, duration_s: float, **controller) -> SimulationSettings:
    controller.setdefault("law", "optimal_reaching")
    ctrl = ControllerSettings(reference=scenario["reference"],
                              activation_delay_s=scenario["activation_delay_s"], **controller)
    return SimulationSettings(ctrl, duration_s=duration_s)


# ============================================================================ scenario 2
def test_scenario2_optimal_reaching_converges_within_0p1s_of_activation(scenario):
    """y_d = 0.05 sin(0.2 pi t) + 0.02, controller on at 0.5 s, tau = 1e-5 s, RK4 substep 1e-5 s.
    The plant rests at y = 0 while y_d(0.5) = 0.0355 m: OR must bring |e| below 1e-4 m for good
    within 0.1 s (the paper: converged at 0.55 s). Measured: 0.5377 s; mean |e| after 0.55 s
    5e-10 m (the paper reports 8.1e-11 m at an unstated step)."""
    s2 = scenario("scenario_2")
    result = simulate(_settings(s2, 1.5, period=check_period(1e-5)))
    t, e, u = result.t, result.e, result.u
    assert np.all(u[t < 0.5] == 0.0)
    assert abs(e[np.searchsorted(t, 0.5)]) > 0.03
    t_conv = metrics.convergence_time(t, e, 1e-4, t_from=0.5)
    assert 0.5 < t_conv <= 0.6, t_conv
    assert metrics.mean_abs_error(t, e, 0.6) < 1e-8
    assert np.all(np.abs(u) <= 100.0)


# ============================================================================ scenario 1
@pytest.fixture(scope="module")
def scenario1_runs(scenario):
    """OR on scenario 1 at tau = 1e-4 s (RK4 substep 1e-5 s), 3 s, for each derivative source."""
    s1 = scenario("scenario_1")
    return {source: simulate(_settings(s1, 3.0, period=check_period(1e-4), derivative_source=source))
            for source in ("ideal", "model", "differentiator")}


def _steady(result, t_from: float = 1.0) -> np.ndarray:
    return np.abs(result.e[result.t >= t_from])


def test_scenario1_ideal_derivatives_track_at_the_sampled_accuracy(scenario1_runs):
    """Ideal (e', e'') as the paper's simulation feeds them. Sampled accuracy of OR: the
    worst-case constant over starts on the nominal chain is a0 ~ 200 alpha_r (test_laws), i.e.
    200*70000*(1e-4)^3 = 1.4e-5 m. Measured after 1 s: 2.7e-6 m."""
    assert _steady(scenario1_runs["ideal"]).max() <= 200 * ALPHA_R * 1e-4 ** 3


def test_scenario1_model_derivatives_pay_for_the_unknown_disturbance(scenario1_runs):
    """The model source computes e'' from P1, P2, y' without d1 (|d1| <= 31.25 m/s^2). A bias
    delta in e'' moves the third-order sliding set by ~delta^3/alpha_r^2 in e (homogeneity
    weights 3 : 1): 31.25^3/70000^2 = 6.2e-6 m; plus the sampled band. Measured 7.6e-6 m;
    asserted <= 3e-5 m and worse than ideal on average (mean 2.2e-6 vs 5.1e-7 m)."""
    model, ideal = scenario1_runs["model"], scenario1_runs["ideal"]
    assert _steady(model).max() <= 3e-5
    assert metrics.mean_abs_error(model.t, model.e, 1.0) > 2.0 * metrics.mean_abs_error(ideal.t, ideal.e, 1.0)


def test_scenario1_differentiator_source_tracks_within_its_estimation_error(scenario1_runs):
    """From e alone, L = 330000 m/s^3 >= C + alpha*KM: e'' is known to ~mu2*L*tau ~ 3.3*33 = 110
    m/s^2, which maps to ~110^3/alpha_r^2 = 2.7e-4 m in e. Measured 1.2e-4 m after 1 s; asserted
    <= 5e-4 m, i.e. 1 % of the 0.05 m reference amplitude, and finite everywhere."""
    result = scenario1_runs["differentiator"]
    assert np.all(np.isfinite(result.data))
    assert _steady(result).max() <= 5e-4
    assert _steady(result).max() > _steady(scenario1_runs["ideal"]).max()


def test_scenario1_states_stay_physical(scenario1_runs):
    for result in scenario1_runs.values():
        plant = result.settings.plant
        assert np.all((plant.Pr_Pa <= result.P1) & (plant.Ps_Pa >= result.P1))
        assert np.all((plant.Pr_Pa <= result.P2) & (plant.Ps_Pa >= result.P2))
        assert np.all(np.abs(result.u) <= 100.0)
        assert np.abs(result.y - result.y_d).max() == pytest.approx(np.abs(result.e).max(), rel=1e-12)


# ============================================================================ recording
def test_decimate_records_every_nth_sample_bit_for_bit(scenario):
    s1 = scenario("scenario_1")
    full = simulate(_settings(s1, 0.05, period=check_period(1e-4)))
    thinned = simulate(SimulationSettings(full.settings.controller, duration_s=0.05, decimate=7))
    assert len(full.t) == 500
    assert len(thinned.t) == math.ceil(500 / 7)
    assert np.array_equal(thinned.data, full.data[::7])


def test_chunks_and_progress_do_not_change_the_run(scenario):
    class Progress:
        def __init__(self):
            self.calls = []

        def update(self, n):
            self.calls.append(n)

    settings = _settings(scenario("scenario_2"), 0.6, period=check_period(1e-4))
    progress = Progress()
    chunked = simulate(settings, progress=progress, chunks=5)
    assert np.array_equal(chunked.data, simulate(settings).data)
    assert len(progress.calls) == 5 and sum(progress.calls) == settings.n_steps


def _vm_flags(address: int) -> list[str] | None:
    """The VmFlags of the mapping of this process holding ``address`` (/proc/self/smaps)."""
    smaps = Path("/proc/self/smaps")
    if not smaps.exists():
        return None
    inside = False
    for line in smaps.read_text().splitlines():
        head = line.split()[0]
        if "-" in head and not head.endswith(":"):
            lo, hi = (int(x, 16) for x in head.split("-"))
            inside = lo <= address < hi
        elif inside and line.startswith("VmFlags:"):
            return line.split()[1:]
    return None


def test_a_large_record_is_not_advised_for_huge_pages():
    """record_array: a large record lives in 4 KiB pages (VmFlags 'nh', never 'hg'), a small one
    is a plain numpy array; both are writable C-contiguous float64 and pickle like any array."""
    big = record_array(60_000, len(COLUMNS))                # 4.3 MiB, above numpy's huge-page size
    small = record_array(10, len(MEAS_COLUMNS))
    for array, rows, cols in ((big, 60_000, len(COLUMNS)), (small, 10, len(MEAS_COLUMNS))):
        assert array.shape == (rows, cols) and array.dtype == np.float64
        assert array.flags.c_contiguous and array.flags.writeable
        array[:] = 1.5
        assert np.array_equal(pickle.loads(pickle.dumps(array)), array)
    assert small.flags.owndata
    flags = _vm_flags(big.__array_interface__["data"][0])
    if flags is None or not hasattr(mmap, "MADV_NOHUGEPAGE"):
        pytest.skip("no /proc/self/smaps VmFlags or no MADV_NOHUGEPAGE on this system")
    assert "nh" in flags and "hg" not in flags


def test_a_large_recorded_run_equals_the_run_in_small_pieces(scenario):
    """A run whose record is above the huge-page size (simulate, record_array's mapping) gives
    the same samples bit for bit as the same run recorded in small numpy buffers, and its
    arrays outlive the call (views of the mapping keep it alive)."""
    settings = _settings(scenario("scenario_1"), 0.6, period=check_period(1e-5))
    assert settings.n_steps * len(COLUMNS) * 8 > 4 << 20
    result = simulate(settings, measurements=True)
    pieces = np.concatenate([piece.copy() for piece in simulate_in_pieces(settings, piece_samples=4096)])
    assert np.array_equal(result.data, pieces)
    y = result.y
    del result
    assert np.array_equal(y, pieces[:, COLUMNS.index("y")])


class _SlowPages:
    """Stands in for libc's madvise in simulator._RecordPages: records the byte ranges it was
    asked to fault in (relative to each mapping), slowly, so a loop that ran ahead would show."""

    def __init__(self, fail: bool = False):
        self.ranges: list[tuple[int, int]] = []
        self.fail = fail

    def __call__(self, address: int, length: int, advice: int) -> int:
        import time
        time.sleep(0.002)
        self.ranges.append((address, address + length))
        return -1 if self.fail else 0

    def covers(self, lo: int, hi: int) -> bool:
        return any(a <= lo and hi <= b for a, b in self.ranges)


@pytest.mark.parametrize("fail, decimate", [(False, 1), (True, 1), (False, 3)])
def test_the_loop_never_writes_rows_whose_pages_are_not_faulted_in(scenario, monkeypatch, fail, decimate):
    """simulate() faults a large record's pages in on a second thread (simulator._RecordPages)
    and runs the loop piece by piece behind it: every call of the loop finds every row it will
    write already faulted in (with a slow stand-in for madvise), the record equals the one of
    a run in small numpy buffers bit for bit, and the thread is gone after the run. Where the
    kernel refuses the advice (fail: Linux < 5.14) the run goes on and gives the same record."""
    import threading

    from ehs_ros import simulator

    slow = _SlowPages(fail=fail)
    monkeypatch.setattr(simulator, "_libc_madvise", lambda: slow)
    monkeypatch.setattr(simulator, "_PAGE_PIECE_BYTES", 1 << 20 if decimate == 1 else 1 << 18)
    monkeypatch.setattr(simulator, "_SMALL_RECORD_BYTES", 1 << 20)      # decimate 3: a 1.4 MB record
    settings = _settings(scenario("scenario_1"), 0.6, period=check_period(1e-5))
    settings = SimulationSettings(settings.controller, duration_s=0.6, decimate=decimate)
    real = simulator.law_loop(settings.controller.law)      # the loop simulate() calls
    calls = []

    def checked(*args):
        k0, k1, decimate, out, row = args[9], args[10], args[12], args[13], args[15]
        last_row = (k1 - 1) // decimate
        base = out.__array_interface__["data"][0]
        row_bytes = out.shape[1] * 8
        if not fail:
            assert slow.covers(base + row * row_bytes, base + (last_row + 1) * row_bytes), (k0, k1)
        calls.append((k0, k1))
        return real(*args)

    monkeypatch.setattr(simulator, "law_loop", lambda law: checked)
    result = simulate(settings, measurements=True, chunks=3)
    assert len(calls) > 5 and calls[0][0] == 0 and calls[-1][1] == settings.n_steps
    assert all(a[1] == b[0] for a, b in zip(calls[:-1], calls[1:]))
    assert (len(slow.ranges) == 1) if fail else (len(slow.ranges) >= 4)       # 4.3 MB in 1 MiB pieces
    monkeypatch.setattr(simulator, "law_loop", lambda law: real)
    pieces = np.concatenate([piece.copy() for piece in simulate_in_pieces(settings, piece_samples=4096)])
    assert np.array_equal(result.data, pieces)
    assert not [t for t in threading.enumerate() if t.name == "ehs-record-pages"]


def test_a_failing_run_stops_the_page_thread(scenario, monkeypatch):
    """A run that fails mid-way (here the progress callback raises) raises to the caller and
    leaves no page-faulting thread behind."""
    import threading

    class Broken:
        def update(self, n):
            raise KeyboardInterrupt

    settings = _settings(scenario("scenario_1"), 0.6, period=check_period(1e-5))
    with pytest.raises(KeyboardInterrupt):
        simulate(settings, progress=Broken(), chunks=4)
    assert not [t for t in threading.enumerate() if t.name == "ehs-record-pages"]


def test_the_integrator_option(scenario):
    """SimulationSettings.integrator: rk4 by default; rk3 and rk2 are other integrations of the
    same loop (different bits, the same trajectory to well within the tracking error: OR on
    scenario 1 at tau = 1e-5 s, 0.3 s, max |y - y_rk4| measured 3.3e-9 m for both, the size of
    OR's own error there; the bang-bang u differs in some samples, each moving P1 by ~1e4 Pa);
    an unknown name is refused with the allowed ones."""
    from ehs_ros.config import ConfigError

    base = _settings(scenario("scenario_1"), 0.3, period=check_period(1e-5))
    assert base.integrator == "rk4"
    rk4 = simulate(base)
    assert np.array_equal(rk4.data, simulate(SimulationSettings(base.controller, duration_s=0.3,
                                                                integrator="rk4")).data)
    for name in ("rk3", "rk2"):
        other = simulate(SimulationSettings(base.controller, duration_s=0.3, integrator=name))
        assert not np.array_equal(other.data, rk4.data)
        assert np.max(np.abs(other.y - rk4.y)) < 1e-7
        assert np.max(np.abs(other.P1 - rk4.P1)) < 2e5         # measured 4.3e4 Pa (rk2): 0.3 % of Ps
    with pytest.raises(ConfigError, match="integrator.*rk4, rk3, rk2"):
        SimulationSettings(base.controller, integrator="euler")


def test_sample_times_are_integer_nanoseconds(scenario):
    settings = _settings(scenario("scenario_1"), 0.01, period=check_period(3e-5))
    result = simulate(settings)
    tau_ns = settings.controller.tau_ns
    assert tau_ns == 30000
    expected = np.array([sample_time(k, tau_ns) for k in range(settings.n_steps)])
    assert np.array_equal(result.t, expected)
    assert result.data.shape == (settings.n_steps, len(COLUMNS))


@pytest.mark.parametrize("source", ["ideal", "model", "differentiator"])
def test_controller_and_plant_kernels_in_lockstep_reproduce_simulate(scenario, source):
    """What the ROS nodes do (one sample at a time through Controller and plant_advance)
    reproduces the compiled offline loop bit for bit."""
    s2 = scenario("scenario_2")
    settings = SimulationSettings(ControllerSettings(
        law="optimal_reaching", period=check_period(1e-4), derivative_source=source, reference=s2["reference"],
        activation_delay_s=0.01), duration_s=0.05)
    offline = simulate(settings)
    plant = settings.plant
    p = plant.packed()
    x = plant.initial_state()
    cache = new_cache()
    meas = np.empty(N_MEASUREMENTS)
    controller = Controller(settings.controller, plant)
    tau_ns = settings.controller.tau_ns
    u_log, e_log = [], []
    for k in range(settings.n_steps):
        t = sample_time(k, tau_ns)
        plant_measure(t, x, p, meas, cache)
        u = controller.step(t, meas)
        u_log.append(u)
        e_log.append(controller.diag[0])
        plant_advance(t, sample_time(k + 1, tau_ns), x, u, settings.n_substeps, p, cache)
    assert np.array_equal(np.array(u_log), offline.u)
    assert np.array_equal(np.array(e_log), offline.e)


def test_switching_law_keeps_u_within_the_current_limit(scenario):
    """Controller.switch between samples: levant -> OR -> QC with u_max 30 V -> PID with
    u_max 50 V; every output stays finite and within the limit in force."""
    s1 = scenario("scenario_1")
    plant = PlantParameters()
    p = plant.packed()
    base = ControllerSettings(law="levant", period=check_period(1e-4), reference=s1["reference"])
    plan = {300: base.with_changes(law="optimal_reaching", gains={}),
            600: base.with_changes(law="quasi_continuous", gains={}, u_max_V=30.0),
            900: base.with_changes(law="pid", gains={"kp": 2000.0, "kd": 20.0}, u_max_V=50.0)}
    controller = Controller(base, plant)
    x = plant.initial_state()
    cache = new_cache()
    meas = np.empty(N_MEASUREMENTS)
    limit = 100.0
    seen = set()
    for k in range(1200):
        if k in plan:
            controller.switch(plan[k])
            limit = plan[k].output_limit()
        t = sample_time(k, base.tau_ns)
        plant_measure(t, x, p, meas, cache)
        u = controller.step(t, meas)
        assert math.isfinite(u) and abs(u) <= limit, (k, u, limit)
        seen.add(abs(u) == limit)
        plant_advance(t, sample_time(k + 1, base.tau_ns), x, u, 10, p, cache)
    assert limit == 50.0 and controller.settings.law == "pid"
    assert True in seen                  # the limit was actually reached, so the check bites


def test_switch_resets_the_differentiator_only_when_its_inputs_change():
    plant = PlantParameters()
    settings = ControllerSettings(law="optimal_reaching", period=check_period(1e-4), derivative_source="differentiator")
    controller = Controller(settings, plant)
    meas = np.array([0.001, 0.0, *plant.initial_pressures(), 0.0])
    for k in range(5):
        controller.step(sample_time(k, settings.tau_ns), meas)
    before = controller.red_state.copy()
    assert before[3] == 1.0
    controller.switch(settings.with_changes(law="levant", gains={}))
    assert np.array_equal(controller.red_state, before)
    controller.switch(settings.with_changes(law="levant", gains={}, derivative_source="ideal"))
    assert np.all(controller.red_state == 0.0)


def test_output_limit_is_the_smaller_of_alpha_and_u_max():
    assert ControllerSettings(law="optimal_reaching").output_limit() == 100.0
    assert ControllerSettings(law="optimal_reaching", u_max_V=10.0).output_limit() == 10.0
    assert ControllerSettings(law="levant", gains={"alpha": 5.0}, u_max_V=10.0).output_limit() == 5.0


# ============================================================================ the chain
@pytest.mark.parametrize("d", [0.02, -0.004])
def test_chain_integration_is_exact_under_zero_order_hold(d):
    """Until the first switch, OR applies a constant jerk -sgn(d)*alpha_r on the nominal chain,
    so e(t) = d - sgn(d)*alpha_r*t^3/6 exactly (the chain integrates the held jerk exactly)."""
    T = (32.0 * abs(d) / ALPHA_R) ** (1.0 / 3.0)
    out = simulate_chain("optimal_reaching", None, (d, 0.0, 0.0), 1e-5, T)
    assert out.shape[1] == len(CHAIN_COLUMNS)
    t = out[:, 0]
    first = t < T / 4 - 1e-5
    jerk = -math.copysign(ALPHA_R, d)
    assert np.allclose(out[first, 1], d + jerk * t[first] ** 3 / 6, rtol=1e-12, atol=1e-18)
    assert np.allclose(out[first, 2], jerk * t[first] ** 2 / 2, rtol=1e-12, atol=1e-18)
    assert np.allclose(out[first, 3], jerk * t[first], rtol=1e-12, atol=1e-15)
    assert np.all(out[first, 4] == -math.copysign(100.0, d))


def test_chain_default_gain_is_nominal_for_optimal_reaching_and_one_otherwise():
    """g_mid defaults to alpha_r/alpha = 700 for OR (so alpha*g = alpha_r) and 1 for others."""
    out = simulate_chain("optimal_reaching", None, (1.0, 0.0, 0.0), 1e-4, 2e-4)
    assert out[1, 3] == pytest.approx(-700.0 * 100.0 * 1e-4, rel=1e-12)
    out = simulate_chain("levant", None, (1.0, 0.0, 0.0), 1e-4, 2e-4)
    assert out[1, 3] == pytest.approx(-1.0 * 100.0 * 1e-4, rel=1e-12)


def test_warm_up_is_callable_for_every_law():
    warm_up()
