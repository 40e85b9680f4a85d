"""Each node alone against the test process playing the other one, and the default loop.

The lockstep contract: the plant answers only the command stamped with its current sample,
re-sends an unanswered sample, and goes neutral on a non-finite command; the controller
answers every stamp once (a repeated stamp gets the same command again, without a second
control step), ignores older stamps, and starts over when the plant does (stamp 0). Each test
runs on its own ROS domain and topic prefix (see tests/test_nodes_loop.py).
"""

from __future__ import annotations

import json
import math
from contextlib import ExitStack

import numpy as np
import pytest

from ehs_ros.backends import BackendConfig
from ehs_ros.backends.sim import SimBackend
from ehs_ros.control import Controller, ControllerSettings
from ehs_ros.model import N_MEASUREMENTS, PlantParameters
from ehs_ros.nodes._harness import Listener, pairing_token, valve_command
from ehs_ros.nodes._params import set_stamp
from ehs_ros.nodes.controller import DIAGNOSTIC_FIELDS
from ehs_ros.validation import check_period

pytestmark = [pytest.mark.ros]

START_TIMEOUT_S = 90.0
COL = {name: i for i, name in enumerate(DIAGNOSTIC_FIELDS)}


def pair(listener: Listener, timeout: float = 30.0) -> float:
    """Pair with the plant as a controller does (its valve_voltage publisher made before): the
    token. Asked again until the plant's graph shows the publisher."""
    answer: list[str] = []

    def granted() -> bool:
        ok, message = listener.pair()
        answer[:] = [message]
        return ok

    assert listener.wait_until(granted, timeout, poll=0.1), answer
    return pairing_token(answer[0])


@pytest.mark.timeout(200)
def test_lockstep_plant_waits_for_its_stamp_resends_and_goes_neutral_on_nan():
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "plant_settings")))
        valve = listener.publisher("valve_voltage")
        plant = stack.enter_context(listener.node_process("plant", {"lockstep_resend_s": 0.3}))
        joints = listener.rows["joint_state"]
        token = pair(listener, START_TIMEOUT_S)           # the lockstep plant starts once paired
        # Paired already: the same endpoint asking again (its answer lost) gets the same token; a
        # restarted controller (a new endpoint) is refused: tests/test_nodes_safety.py.
        ok, message = listener.pair()
        assert ok and pairing_token(message) == token, message

        def _command(stamp_ns: int, u: float, token: float | None = token):
            return valve_command(stamp_ns, u, token)

        assert listener.wait_until(lambda: len(joints) >= 1, START_TIMEOUT_S), plant.output()
        assert joints[0][0] == 0
        # A spoofed token (and none at all) answering sample 0: refused, the sample not advanced.
        valve.publish(_command(0, 100.0, token + 1))
        valve.publish(_command(0, 100.0, None))
        assert plant.wait_for_output("safety: command_refused: command ignored (not the pairing token", 5.0)
        # A command for another stamp is ignored; after 0.3 s the same sample comes again.
        valve.publish(_command(1_000_000, 10.0))
        assert listener.wait_until(lambda: len(joints) >= 2, 5.0), plant.output()
        assert joints[1][:4] == joints[0][:4]
        assert plant.wait_for_output("publishing the sample again", 5.0)
        # NaN answering sample 0: refused, the valve neutral for [0, tau], sample 1 follows.
        valve.publish(_command(0, math.nan))
        assert listener.wait_until(lambda: any(r[0] == 1_000_000 for r in joints), 5.0), plant.output()
        assert plant.wait_for_output("safety: command_not_finite: valve neutral for this command", 5.0)
        valve.publish(_command(1_000_000, 50.0))
        assert listener.wait_until(lambda: any(r[0] == 2_000_000 for r in joints), 5.0), plant.output()
        settings = json.loads(listener.settings["plant_settings"])
        assert plant.returncode is None
    # The same sequence offline: sample(0), neutral, sample(tau), apply(tau, 50 V), sample(2 tau).
    backend = SimBackend(BackendConfig(PlantParameters.from_yaml("plant_table1.yaml"), check_period(1e-3)))
    expected = []
    meas = np.empty(N_MEASUREMENTS)
    for t_ns, u in ((0, 0.0), (1_000_000, 50.0), (2_000_000, None)):
        backend.sample(t_ns, meas)
        expected.append((t_ns, meas[0], meas[1], meas[4]))
        if u is not None:
            backend.apply(t_ns, u)
    got = {r[0]: r[:4] for r in joints}
    assert [got[t] for t in (0, 1_000_000, 2_000_000)] == expected
    assert settings["mode"] == "lockstep" and settings["backend"] == "sim" and settings["tau_s"] == 1e-3


@pytest.mark.timeout(200)
def test_lockstep_controller_answers_each_stamp_once_and_starts_over_at_stamp_0():
    from sensor_msgs.msg import JointState
    measurement = (0.004, -0.01, 5.1e6, 9.2e6, 120.0)          # y, y_dot, P1, P2, F_net
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("valve_voltage", "diagnostics")))
        joint_pub = listener.publisher("joint_state")
        controller = stack.enter_context(listener.node_process("controller", {"law": "optimal_reaching"}))
        assert controller.wait_for_output("controller at", START_TIMEOUT_S), controller.output()
        assert listener.wait_until(lambda: joint_pub.get_subscription_count() >= 1
                                   and listener.matched("valve_voltage") >= 1, 30.0)

        def publish(stamp_ns: int) -> None:
            y, v, _, _, f = measurement
            msg = JointState(name=["cylinder"], position=[y], velocity=[v], effort=[f])
            set_stamp(msg.header.stamp, stamp_ns)
            joint_pub.publish(msg)

        commands = listener.rows["valve_voltage"]
        publish(0)
        assert listener.wait_until(lambda: len(commands) >= 1, 10.0), controller.output()
        publish(0)
        assert listener.wait_until(lambda: len(commands) >= 2, 10.0), controller.output()
        publish(1_000_000)
        assert listener.wait_until(lambda: len(commands) >= 3, 10.0), controller.output()
        publish(500_000)                      # older than the last answered stamp: ignored
        publish(0)                            # stamp 0 again: the plant started a new run
        assert listener.wait_until(lambda: len(commands) >= 4, 10.0), controller.output()
        assert listener.wait_until(lambda: listener.count("diagnostics") >= 4, 10.0)
        diag = listener.array("diagnostics")
        tokens = dict(listener.valve_tokens)
        assert controller.stop() == 0
        assert "stopping after 3 steps (1 repeated stamps)" in controller.output()
        assert "the plant started a new run (stamp 0): controller state reset" in controller.output()
    # The offline controller on the same measurements (P1, P2 unused by the ideal source).
    offline = Controller(ControllerSettings(law="optimal_reaching"), PlantParameters.from_yaml("plant_table1.yaml"))
    meas = np.array([measurement[0], measurement[1], math.nan, math.nan, measurement[4]])
    u0 = offline.step(0.0, meas)
    u1 = offline.step(1e-3, meas)
    assert [(c[0], c[1]) for c in commands] == [(0, u0), (0, u0), (1_000_000, u1), (0, u0)]
    # A repeated stamp republishes the same diagnostics row too (a reader may have missed it).
    assert diag.shape[0] == 4 and list(diag[:, COL["t_s"]]) == [0.0, 0.0, 1e-3, 0.0]
    assert list(diag[:, COL["u_V"]]) == [u0, u0, u1, u0]
    assert np.array_equal(diag[0], diag[1], equal_nan=True)
    assert math.isnan(diag[0, COL["period_s"]]) and diag[2, COL["period_s"]] > 0
    # No plant to pair with: every command carries no token (NaN), which a plant refuses.
    assert tokens == {None: 4}


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_default_loop_tracks_with_only_the_law_given():
    """plant (all defaults: lockstep, 1 kHz, Table 1) and controller with only
    ``-p law:=optimal_reaching``: scenario 1's reference is tracked from the start."""
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("diagnostics", "controller_settings")))
        controller = stack.enter_context(listener.node_process("controller", {"law": "optimal_reaching"}))
        assert controller.wait_for_output("controller at", START_TIMEOUT_S), controller.output()
        assert listener.wait_until(lambda: listener.matched("diagnostics") >= 1, 30.0)
        plant = stack.enter_context(listener.node_process("plant", {}))
        assert listener.wait_until(lambda: listener.count("diagnostics") >= 3000, START_TIMEOUT_S), plant.output()
        diag = listener.array("diagnostics")[:3000]
        settings = json.loads(listener.settings["controller_settings"])
    t, e, u = diag[:, COL["t_s"]], diag[:, COL["e_m"]], diag[:, COL["u_V"]]
    assert np.allclose(t, np.arange(3000) * 1e-3, rtol=0, atol=1e-12)
    # |e| <= a0*tau^3 = 50*alpha_r*tau^3 = 3.5 mm (laws.md) against a 50 mm amplitude reference.
    assert np.max(np.abs(e[1000:])) < 50 * 70000.0 * 1e-9
    assert np.max(np.abs(u)) == 100.0
    assert settings["law"] == "optimal_reaching" and settings["gains"] == {
        "alpha": 100.0, "Km": 1000.0, "KM": 3000.0, "C": 30000.0}
    assert settings["reference"]["amplitude_m"] == 0.05 and settings["activation_delay_s"] == 0.0
