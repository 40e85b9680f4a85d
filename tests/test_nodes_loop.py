"""The plant and controller nodes as separate processes, talking over DDS.

Each test runs on its own ROS domain (a random one, 1-100, on which the listener sees no other
node) with discovery limited to this machine, and inside a private namespace and topic prefix
(``Listener.node_process``), so a concurrent run on the same domain cannot interfere;
the nodes are ``python -m ehs_ros.nodes.<name> --ros-args -p ...`` subprocesses, the test
process listens through :class:`ehs_ros.nodes._harness.Listener`. Every wait has a timeout
and every subprocess is stopped (SIGINT, then SIGKILL) in ``finally``.
"""

from __future__ import annotations

import json
import re
import math
import time
from contextlib import ExitStack

import numpy as np
import pytest

from ehs_ros.backends import backend_names
from ehs_ros.control import ControllerSettings
from ehs_ros.model import PlantParameters
from ehs_ros.nodes._harness import Listener, NodeProcess, random_domain_id
from ehs_ros.nodes.controller import DIAGNOSTIC_FIELDS
from ehs_ros.simulator import SimulationSettings, simulate
from ehs_ros.validation import check_period

pytestmark = [pytest.mark.ros]

START_TIMEOUT_S = 90.0          # process start + numba load/compile on a loaded 2-core machine
COL = {name: i for i, name in enumerate(DIAGNOSTIC_FIELDS)}


def _scenario2_controller(scenario, tau_s: float, source: str, law: str = "optimal_reaching") -> dict:
    s2 = scenario("scenario_2")
    return {"law": law, "tau_s": tau_s, "derivative_source": source,
            "reference.amplitude_m": s2["amplitude_m"], "reference.frequency_rad_per_s": s2["frequency_rad_per_s"],
            "reference.offset_m": s2["offset_m"], "activation_delay_s": s2["activation_delay_s"]}


def _offline(scenario, tau_s: float, source: str, duration_s: float, law: str = "optimal_reaching"):
    s2 = scenario("scenario_2")
    return simulate(SimulationSettings(ControllerSettings(
        law=law, period=check_period(tau_s), derivative_source=source, reference=s2["reference"],
        activation_delay_s=s2["activation_delay_s"]), PlantParameters.from_yaml("plant_table1.yaml"),
        duration_s=duration_s))


def _start_controller(stack: ExitStack, listener: Listener, params: dict) -> NodeProcess:
    controller = stack.enter_context(listener.node_process("controller", params))
    assert controller.wait_for_output("controller at", START_TIMEOUT_S), controller.output()
    assert listener.wait_until(lambda: listener.matched("diagnostics") >= 1, 30.0), "diagnostics not discovered"
    # and the other end: the controller's writers matched the listener's readers (its status says)
    heard = [key for key in ("valve_voltage", "diagnostics") if key in listener.subscriptions]
    assert listener.wait_for_subscribers("controller_status", heard, 30.0), (
        listener.latest_json("controller_status"), controller.output())
    return controller


def _run_lockstep(scenario, tau_s: float, source: str, duration_s: float):
    n_samples = int(round(duration_s / tau_s)) + 1
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "diagnostics", "controller_settings",
                                                        "plant_settings")))
        controller = _start_controller(stack, listener, _scenario2_controller(scenario, tau_s, source))
        plant = stack.enter_context(listener.node_process("plant", {
            "tau_s": tau_s, "duration_s": duration_s, "exit_when_done": True, "wait_for_subscribers": 2}))
        assert plant.wait(timeout=START_TIMEOUT_S + n_samples / 200.0) == 0, plant.output()
        assert "done: t = " in plant.output()
        assert listener.wait_until(lambda: listener.count("diagnostics") >= n_samples, 30.0), (
            listener.count("diagnostics"), controller.output())
        time.sleep(0.2)
        return (_first_per_stamp(listener.array("diagnostics"), COL["t_s"]),
                _first_per_stamp(listener.array("joint_state"), 0), dict(listener.settings),
                plant.output(), controller.output())


def _first_per_stamp(rows: np.ndarray, column: int) -> np.ndarray:
    """The rows without repeats of a stamp (a re-sent sample repeats its joint state, and the
    controller its command and diagnostics row), first copy kept, in arrival order. Checks
    that every copy is identical."""
    if rows.size == 0:
        return rows
    _, first = np.unique(rows[:, column], return_index=True)
    kept = rows[np.sort(first)]
    by_stamp = {row[column]: row for row in kept}
    volatile = [COL["compute_s"], COL["period_s"]] if rows.shape[1] == len(DIAGNOSTIC_FIELDS) else [-1]
    for row in rows:                           # copies agree (except wall-clock fields)
        a, b = np.delete(row, volatile), np.delete(by_stamp[row[column]], volatile)
        assert np.array_equal(a, b, equal_nan=True), (row, by_stamp[row[column]])
    return kept


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_lockstep_across_processes_equals_the_offline_simulator_at_1khz(scenario):
    """Scenario 2 (OR, ideal source) at tau = 1 ms for 1.5 s: the loop over DDS gives the
    offline simulator's e(t), u(t) and y(t) -- the same kernels in the same order."""
    tau, duration = 1e-3, 1.5
    diag, joint, settings, plant_log, _ = _run_lockstep(scenario, tau, "ideal", duration)
    offline = _offline(scenario, tau, "ideal", duration)
    n = len(offline.t)
    assert diag.shape == (n + 1, len(DIAGNOSTIC_FIELDS))   # samples 0..N, N = duration/tau
    assert joint.shape[0] == n + 1
    assert np.array_equal(diag[:n, COL["t_s"]], offline.t)
    assert np.array_equal(joint[:n, 0], np.round(offline.t * 1e9))
    e_ros, e_sim = diag[:n, COL["e_m"]], offline.e
    assert np.max(np.abs(e_ros - e_sim)) <= 1e-12 * np.max(np.abs(e_sim))
    assert np.array_equal(e_ros, e_sim), "expected bit-identical errors (same code, same order)"
    assert np.array_equal(diag[:n, COL["u_V"]], offline.u)
    assert np.array_equal(joint[:n, 1], offline.y)
    # The loop tracks: scenario 2 starts 35 mm off the reference at the activation (0.5 s);
    # 0.1 s later |e| stays below a0*tau^3 = 50*alpha_r*tau^3 = 3.5 mm (laws.md, tau = 1 ms).
    t = diag[:, COL["t_s"]]
    e = diag[:, COL["e_m"]]
    assert abs(e[np.searchsorted(t, 0.5)]) > 0.03
    assert np.max(np.abs(e[t >= 0.6])) < 50 * 70000.0 * tau ** 3
    # In lockstep the stamps are simulated time: latency is not defined, the period is wall time.
    assert np.all(np.isnan(diag[:, COL["latency_s"]]))
    assert np.all(diag[1:, COL["period_s"]] > 0) and np.all(diag[:, COL["compute_s"]] > 0)
    controller_settings = json.loads(settings["controller_settings"])
    assert controller_settings["law"] == "optimal_reaching" and controller_settings["tau_s"] == tau
    assert controller_settings["reference"]["offset_m"] == 0.02 and controller_settings["mode"] == "lockstep"
    plant_settings = json.loads(settings["plant_settings"])
    assert plant_settings["parameters"] == PlantParameters.from_yaml("plant_table1.yaml").as_dict()
    assert plant_settings["mode"] == "lockstep" and plant_settings["samples"] == n + 1
    assert "0 resends, 0 commands ignored, 0 refused" in plant_log
    assert re.search(r"; process CPU [0-9.]+ us per step", plant_log), plant_log   # read by bench_lockstep.py


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_lockstep_at_10khz_with_the_model_source_equals_the_simulator(scenario):
    """tau = 0.1 ms, model source: the controller needs y, y_dot, P1, P2 of one stamp from
    three topics and must pair them by stamp."""
    tau, duration = 1e-4, 0.6
    diag, joint, _, _, _ = _run_lockstep(scenario, tau, "model", duration)
    offline = _offline(scenario, tau, "model", duration)
    n = len(offline.t)
    assert diag.shape[0] == n + 1
    assert np.array_equal(diag[:n, COL["t_s"]], offline.t)
    assert np.max(np.abs(diag[:n, COL["e_m"]] - offline.e)) <= 1e-12 * np.max(np.abs(offline.e))
    assert np.array_equal(diag[:n, COL["e_m"]], offline.e)
    assert np.array_equal(diag[:n, COL["u_V"]], offline.u)
    assert np.array_equal(joint[:n, 1], offline.y)


# ---------------------------------------------------------------------- start-up refusals
def _start_failure(node: str, params: dict) -> tuple[int, str]:
    with NodeProcess(node, params, random_domain_id()) as process:
        code = process.wait(timeout=START_TIMEOUT_S)
        return code, process.output()


@pytest.mark.timeout(200)
def test_the_controller_status_names_what_its_per_step_publishers_matched():
    """``subscribers`` in controller_status: the writers' end of discovery, which a test waits
    for instead of sleeping (Listener.wait_for_subscribers)."""
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("diagnostics",)))
        controller = _start_controller(stack, listener, {"law": "optimal_reaching"})
        status = listener.latest_json("controller_status")
        assert status["subscribers"] == {listener.topic_name("diagnostics"): 1,
                                         listener.topic_name("valve_voltage"): 0}, status
        assert not listener.wait_for_subscribers("controller_status", ("valve_voltage",), 1.5)
        assert controller.returncode is None


@pytest.mark.timeout(200)
def test_controller_refuses_an_unknown_law_at_start():
    code, output = _start_failure("controller", {"law": "super_twisting"})
    assert code == 2, output
    assert ("controller: error: parameter law='super_twisting': must be one of levant, optimal_reaching, pid, "
            "quasi_continuous") in output


@pytest.mark.timeout(200)
@pytest.mark.parametrize("params,message", [
    ({"optimal_reaching.KM": 500.0}, "law 'optimal_reaching': KM=500.0 must be >= Km=1000.0"),
    ({"mode": "fast"}, "parameter mode='fast': must be one of lockstep, realtime"),
])
def test_controller_refuses_invalid_parameters_at_start(params, message):
    code, output = _start_failure("controller", params)
    assert code == 2 and f"controller: error: {message}" in output, output


@pytest.mark.timeout(300)
@pytest.mark.parametrize("params,message", [
    ({"backend": "fieldbus"}, f"parameter backend='fieldbus': must be one of {', '.join(backend_names())}"),
    ({"mode": "batch"}, "parameter mode='batch': must be one of lockstep, realtime"),
    ({"rate_hz": -100.0}, "parameter rate_hz=-100.0: must be > 0 [Hz]"),
    ({"rate_hz": 0}, "parameter rate_hz=0: must be > 0 [Hz]"),
    ({"parameters_file": "no_such_plant.yaml"},
     "parameter parameters_file: config file 'no_such_plant.yaml' not found"),
    ({"y0_m": 0.3}, "plant parameter y0_m=0.3: must lie in the stroke [-0.25, 0.25] m"),
    ({"recorder_window": 100}, "parameter recorder_window=100 must be below the per-step topics' queue depth 100"),
    ({"stale_timeout_s": 0.0}, "parameter stale_timeout_s=0.0: must be > 0 [s]"),
    ({"valve_limit_V": -10.0}, "parameter valve_limit_V=-10.0: must be in (0, 100] [V]"),
    ({"auto_arm": "sometimes"}, "parameter auto_arm='sometimes': must be true or false"),
    ({"soft_stroke_min_m": 0.3}, "soft stroke limits [0.3, 0.225] m: the minimum must be below the maximum"),
])
def test_plant_refuses_invalid_parameters_at_start(params, message):
    code, output = _start_failure("plant", params)
    assert code == 2 and f"plant: error: {message}" in output, output


# ---------------------------------------------------------------------- run-time parameters
def _set(listener: Listener, client, **values):
    from rclpy.parameter import Parameter
    response = listener.call(lambda: client.set_parameters([Parameter(k, value=v) for k, v in values.items()]),
                             timeout=10.0)
    return response.results[0]


def _get(listener: Listener, client, name: str):
    response = listener.call(lambda: client.get_parameters([name]), timeout=10.0)
    from rclpy.parameter import parameter_value_to_python
    return parameter_value_to_python(response.values[0])


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_run_time_parameters_refuse_bad_values_and_switch_laws_safely():
    """Against a running lockstep loop: an unknown law and an invalid gain are refused with
    the ConfigError text and change nothing; switching law (with u_max_V = 40 V below
    alpha = 100 V) keeps every |u| <= 40 V, republishes the settings and never stalls."""
    from rclpy.parameter_client import AsyncParameterClient
    u_max = 40.0
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=Listener.TOPICS + ("controller_status",)))
        controller = _start_controller(stack, listener, {"law": "levant", "u_max_V": u_max,
                                                          "reference.offset_m": 0.02})
        plant = stack.enter_context(listener.node_process("plant", {"wait_for_subscribers": 2}))
        assert listener.wait_until(lambda: listener.count("diagnostics") > 200, START_TIMEOUT_S), plant.output()
        client = AsyncParameterClient(listener.node, "controller")
        assert client.wait_for_services(timeout_sec=20.0)

        result = _set(listener, client, law="sliding_mode_9000")
        assert not result.successful
        assert result.reason == ("parameter law='sliding_mode_9000': must be one of levant, optimal_reaching, pid, "
                                 "quasi_continuous")
        assert _get(listener, client, "law") == "levant"
        result = _set(listener, client, **{"levant.alpha": -5.0})
        assert not result.successful
        # outside the descriptor's range [0, inf]: refused by rclpy, naming the range and the value
        assert result.reason == "Parameter levant.alpha out of range Min: 0.0, Max: inf, value: -5.0"
        result = _set(listener, client, **{"levant.alpha": 0.0})      # in the range, not > 0: the node's check
        assert not result.successful
        assert result.reason == "parameter levant.alpha=0.0: must be > 0 [V]"
        assert _get(listener, client, "levant.alpha") == 100.0
        result = _set(listener, client, mode="realtime")
        assert not result.successful and "read-only" in result.reason
        assert json.loads(listener.settings["controller_settings"])["law"] == "levant"

        laws = ["optimal_reaching", "quasi_continuous", "pid", "levant", "optimal_reaching"]
        for law in laws:
            before = listener.count("diagnostics")
            result = _set(listener, client, law=law)
            assert result.successful, result.reason
            assert listener.wait_until(
                lambda law=law: json.loads(listener.settings["controller_settings"])["law"] == law, 10.0)
            assert listener.wait_until(lambda before=before: listener.count("diagnostics") > before + 300, 60.0), \
                controller.output()
        assert _get(listener, client, "law") == "optimal_reaching"
        # A law switch in lockstep may load that law's kernel long enough for the plant to
        # re-send a sample: the controller then repeats its row; keep the first of each stamp.
        diag = _first_per_stamp(listener.array("diagnostics"), COL["t_s"])
        u = diag[:, COL["u_V"]]
        assert np.all(np.isfinite(u))
        assert np.max(np.abs(u)) <= u_max
        assert np.max(np.abs(u)) == u_max          # the clamp was reached: the bound is what held u
        t = diag[:, COL["t_s"]]
        assert np.array_equal(np.diff(t) > 0, np.ones(len(t) - 1, bool)), "a sample was answered twice or lost"
        history = [json.loads(row[0]) for row in listener.rows["controller_settings"]]
        published = [h["law"] for h in history]
        assert published[-len(laws):] == laws
        # Settings history: revision 0 is the initial one; each change names the stamp of the
        # last sample answered with the previous settings.
        assert [h["revision"] for h in history] == list(range(len(history)))
        assert history[0]["effective_after_stamp_ns"] is None
        after = [h["effective_after_stamp_ns"] for h in history[1:]]
        assert all(isinstance(a, int) and a > 0 for a in after) and after == sorted(after)
        assert len({h["identity"] for h in history}) == 1
        assert plant.returncode is None and controller.returncode is None
        assert listener.wait_until(lambda: listener.latest_json("controller_status") is not None, 10.0)
        assert controller.stop() == 0
        assert listener.wait_until(lambda: listener.latest_json("controller_status")["final"] is True, 20.0)
        status = listener.latest_json("controller_status")
    valve_topic = listener.topic_name("valve_voltage")
    assert status["identity"] == history[0]["identity"] and status["settings_revision"] == len(history) - 1
    assert status["published"][valve_topic] == status["steps"] + status["repeated"] >= len(diag)


# ---------------------------------------------------------------------- real time
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_real_time_loop_at_1khz_reports_jitter_and_latency_and_goes_neutral_without_commands():
    """3 s of real time at 1 kHz (thread timing): the diagnostics carry the period and the
    sensor-to-command latency of every step; the loop tracks; when the controller stops,
    the plant's watchdog puts the valve in neutral. Bounds are loose: the machine is shared
    (bench/bench_realtime.py measures the real numbers)."""
    tau = 1e-3
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=Listener.TOPICS + ("controller_status",)))
        controller = _start_controller(stack, listener, {"mode": "realtime", "reference.offset_m": 0.0})
        # The stale timeout is the default (3 periods, at least 20 ms), then a ramp to neutral.
        plant = stack.enter_context(listener.node_process("plant", {"mode": "realtime", "wait_for_subscribers": 2}))
        assert listener.wait_until(lambda: listener.count("diagnostics") > 3000, START_TIMEOUT_S + 20), (
            plant.output(), controller.output())
        assert controller.stop() == 0
        assert plant.wait_for_output("no fresh valve command within stale_timeout_s", 10.0), plant.output()
        assert plant.wait_for_output("neutral_reached: the ramp ended: u = 0 V", 10.0), plant.output()
        assert listener.wait_until(lambda: (listener.latest_json("controller_status") or {}).get("final"), 20.0)
        status = listener.latest_json("controller_status")
        diag = listener.array("diagnostics")
        joint = listener.array("joint_state")
        valve = listener.array("valve_voltage")
    # compute_on_arrival (default): most steps are taken when the sample arrives, not on the tick.
    assert status["arrival_steps"] > status["steps"] / 2, status
    period = diag[1:, COL["period_s"]]
    latency = diag[:, COL["latency_s"]]
    assert np.all(np.isfinite(period)) and np.all(np.isfinite(latency))
    assert abs(np.median(period) - tau) < 0.05 * tau
    assert np.all(latency > 0)
    assert np.median(latency) < 2 * tau          # stepped on arrival, the tick 0.3 tau after the samples
    assert np.all(diag[:, COL["compute_s"]] > 0)
    # Real-time t runs from the first measurement; steps are about tau apart in t as well.
    assert abs(np.median(np.diff(diag[:, COL["t_s"]])) - tau) < 0.05 * tau
    # Most plant samples were answered (the first 20 only align the controller's clock).
    answered = set(valve[:, 0].astype(np.int64))
    stamps = joint[:, 0].astype(np.int64)
    window = stamps[(stamps >= valve[0, 0]) & (stamps <= valve[-1, 0])]
    assert np.mean([s in answered for s in window]) > 0.8
    # Commands answer measurements: their stamps are plant stamps (all but the few joint
    # states this busy test process may have dropped from its own queue).
    commanded = valve[:, 0].astype(np.int64)
    known = np.isin(commanded, stamps)
    assert np.mean(known) > 0.99, (np.mean(known), commanded[~known][:20], len(stamps), len(commanded))
    # Tracking (scenario 1 reference from rest on it): median |e| in the second half well
    # below the 50 mm amplitude with real-time sampling and delays. The median, because a
    # stall of this shared VM (tens of ms, both processes frozen, the plant then integrating
    # the elapsed time at the held +-100 V) gives a short large excursion, as it would on a
    # real bench.
    e = diag[:, COL["e_m"]]
    assert np.median(np.abs(e[len(e) // 2:])) < 5e-3
    assert math.isclose(np.max(np.abs(diag[:, COL["u_V"]])), 100.0)
