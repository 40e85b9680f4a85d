"""The plant's safety supervisor and the loop protocol over DDS, against hostile conditions:
a rogue second controller, a stalled (SIGSTOP) realtime controller, a 1e6 V command, a
controller killed with SIGKILL, a plant state that blows up, a recorder that is not ready or
falls behind (the test process plays the fake recorder), and the arm/disarm/e-stop/reset
services. Each test runs on its own ROS domain and topic prefix (tests/test_nodes_loop.py).
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest

from ehs_ros.backends import BackendConfig
from ehs_ros.backends.sim import SimBackend
from ehs_ros.model import N_MEASUREMENTS, PlantParameters
from ehs_ros.nodes._harness import Listener, valve_command
from ehs_ros.nodes.controller import DIAGNOSTIC_FIELDS
from ehs_ros.validation import check_period

from test_nodes_loop import START_TIMEOUT_S, _offline, _scenario2_controller, _start_controller
from test_nodes_protocol import pair

pytestmark = [pytest.mark.ros]

COL = {name: i for i, name in enumerate(DIAGNOSTIC_FIELDS)}
STATUS_TOPICS = ("joint_state", "valve_voltage", "diagnostics", "plant_status", "safety_events", "plant_settings")


def _final_status(listener: Listener, key: str = "plant_status", timeout: float = 20.0) -> dict:
    assert listener.wait_until(lambda: (listener.latest_json(key) or {}).get("final") is True, timeout), (
        listener.latest_json(key))
    return listener.latest_json(key)


def _events(listener: Listener, name: str) -> list[dict]:
    return [e for e in listener.json_rows("safety_events") if e["event"] == name]


class _Rogue(threading.Thread):
    """A second controller: answers the latest sample the listener saw with +100 V and a
    made-up pairing token."""

    def __init__(self, listener: Listener, token: float = 7.0):
        super().__init__(daemon=True)
        self.listener = listener
        self.publisher = listener.publisher("valve_voltage")
        self.token = token
        self.sent = 0
        self.halt = threading.Event()

    def run(self) -> None:
        joints = self.listener.rows["joint_state"]
        last = None
        while not self.halt.is_set():
            if joints and joints[-1][0] != last:
                last = joints[-1][0]
                self.publisher.publish(valve_command(last, 100.0, self.token))
                self.sent += 1
            time.sleep(0.0002)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_second_controller_is_refused_named_and_disarms_and_its_commands_never_act(scenario):
    """A second publisher on the command topic mid-run: its commands (a made-up token) are
    refused, it is named in a safety event, the valve goes neutral and the plant disarms (the
    lockstep plant steps on, neutral); up to then the trajectory is the offline one."""
    tau, duration = 1e-3, 6.0
    n_samples = int(round(duration / tau)) + 1
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=STATUS_TOPICS))
        _start_controller(stack, listener, _scenario2_controller(scenario, tau, "ideal"))
        plant = stack.enter_context(listener.node_process("plant", {
            "tau_s": tau, "duration_s": duration, "exit_when_done": True, "wait_for_subscribers": 2}))
        assert listener.wait_until(lambda: listener.count("joint_state") > 20, START_TIMEOUT_S), plant.output()
        rogue = _Rogue(listener)
        stack.callback(rogue.halt.set)
        assert listener.wait_until(lambda: rogue.publisher.get_subscription_count() >= 1, 20.0)
        rogue.start()
        assert plant.wait(timeout=START_TIMEOUT_S + n_samples / 100.0) == 0, plant.output()
        rogue.halt.set()
        status = _final_status(listener)
        assert listener.wait_until(lambda: listener.count("diagnostics") >= n_samples, 30.0)
        time.sleep(0.2)
        joint = listener.array("joint_state")
        seconds = _events(listener, "second_publisher")
    assert rogue.sent > 0
    counters = status["supervisor"]["counters"]
    assert counters["second_publisher"] >= 1 and status["supervisor"]["state"] == "disarmed"
    first = seconds[0]
    assert first["action"] == "valve neutral, disarmed"
    # Named (the graph may know the endpoint a moment before its node's name: then once more).
    assert any(f"/{listener.prefix}/ehs_listener" in e["value"] and f"/{listener.prefix}/controller (paired)"
               in e["value"] for e in seconds), seconds
    assert "second publisher(s) on the command topic" in plant.output()
    assert "safety: second_publisher: valve neutral, disarmed" in plant.output()
    # Up to the sample current at the disarm, every applied command was the paired controller's.
    offline = _offline(scenario, tau, "ideal", duration)
    _, first_index = np.unique(joint[:, 0], return_index=True)
    joint = joint[np.sort(first_index)]
    k = int(np.searchsorted(joint[:, 0], first["stamp_ns"]))
    assert k > 20
    assert np.array_equal(joint[:k + 1, 1], offline.y[:k + 1])


@pytest.mark.timeout(200)
def test_arming_is_refused_while_another_node_publishes_on_the_command_topic():
    from std_srvs.srv import Trigger

    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "plant_status", "safety_events")))
        # Two nodes publish commands: the listener and a second node in the same context.
        import rclpy
        other = rclpy.create_node("other_controller", namespace=f"/{listener.prefix}", context=listener.context)
        stack.callback(other.destroy_node)
        from sensor_msgs.msg import JointState

        from ehs_ros import topics
        other_pub = other.create_publisher(JointState, listener.topic_name("valve_voltage"),
                                           topics.topic_qos("valve_voltage"))
        valve = listener.publisher("valve_voltage")
        plant = stack.enter_context(listener.node_process("plant", {}))
        assert plant.wait_for_output("not starting: arming refused", START_TIMEOUT_S), plant.output()
        assert "2 publishers on the command topic" in plant.output()
        assert listener.count("joint_state") == 0
        client = listener.node.create_client(Trigger, f"/{listener.prefix}/plant/arm")
        assert client.wait_for_service(timeout_sec=20.0)
        answer = listener.call(lambda: client.call_async(Trigger.Request()), timeout=10.0)
        assert not answer.success and "2 publishers on the command topic" in answer.message
        assert f"/{listener.prefix}/other_controller" in answer.message
        ok, message = listener.pair()                                 # pairing is refused too
        assert not ok and "2 publishers on the command topic" in message, message
        # The second publisher leaves: the plant arms (auto_arm), pairs and starts.
        other.destroy_publisher(other_pub)
        pair(listener)
        assert listener.wait_until(lambda: listener.count("joint_state") >= 1, 30.0), plant.output()
        assert valve.get_subscription_count() >= 1


@pytest.mark.timeout(200)
def test_a_1e6_volt_command_is_saturated_and_a_rogue_identity_does_not_advance_the_plant():
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "plant_status", "safety_events")))
        valve = listener.publisher("valve_voltage")
        plant = stack.enter_context(listener.node_process("plant", {"lockstep_resend_s": 0.3}))
        joints = listener.rows["joint_state"]
        token = pair(listener, START_TIMEOUT_S)
        assert listener.wait_until(lambda: len(joints) >= 1, START_TIMEOUT_S), plant.output()
        assert listener.wait_until(lambda: valve.get_subscription_count() >= 1, 20.0)
        valve.publish(valve_command(0, 1e6, token))                   # saturated to 100 V
        assert listener.wait_until(lambda: any(r[0] == 1_000_000 for r in joints), 10.0), plant.output()
        valve.publish(valve_command(1_000_000, 5.0, token - 1))       # right stamp, wrong token
        assert plant.wait_for_output("publishing the sample again", 10.0), plant.output()
        assert not any(r[0] == 2_000_000 for r in joints)
        valve.publish(valve_command(1_000_000, -1e6, token))
        assert listener.wait_until(lambda: any(r[0] == 2_000_000 for r in joints), 10.0), plant.output()
        assert plant.stop() == 0
        status = _final_status(listener)
        saturated = _events(listener, "command_saturated")
    counters = status["supervisor"]["counters"]
    assert counters["saturated"] == 2 and counters["refused_token"] == 1
    assert saturated[0]["value"] == 1e6 and saturated[0]["action"] == "saturated to 100 V"
    assert status["state"] == "stopped" and status["published"]
    # Offline: the plant held +100 V over [0, tau] and -100 V over [tau, 2 tau].
    backend = SimBackend(BackendConfig(PlantParameters.from_yaml("plant_table1.yaml"), check_period(1e-3)))
    meas = np.empty(N_MEASUREMENTS)
    expected = {}
    for t_ns, u in ((0, 100.0), (1_000_000, -100.0), (2_000_000, None)):
        backend.sample(t_ns, meas)
        expected[t_ns] = (t_ns, meas[0], meas[1], meas[4])
        if u is not None:
            backend.apply(t_ns, u)
    got = {r[0]: r[:4] for r in joints}
    assert [got[t] for t in expected] == list(expected.values())


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_lockstep_plant_whose_controller_is_killed_gives_up_with_the_valve_neutral():
    timeout_s = 3.0
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=STATUS_TOPICS))
        controller = _start_controller(stack, listener, {"law": "optimal_reaching"})
        plant = stack.enter_context(listener.node_process("plant", {"wait_for_subscribers": 2,
                                                                    "controller_timeout_s": timeout_s}))
        assert listener.wait_until(lambda: listener.count("diagnostics") > 200, START_TIMEOUT_S), plant.output()
        controller.process.kill()                                    # SIGKILL: no goodbye
        controller.process.wait(timeout=10)
        killed = time.monotonic()
        assert plant.wait(timeout=timeout_s + 60.0) == 1, plant.output()
        waited = time.monotonic() - killed
        status = _final_status(listener)
    output = plant.output()
    assert "fault: no command for t = " in output
    assert (f"from the paired controller within controller_timeout_s = {timeout_s:g} s; "
            "valve neutral (u = 0 V)") in output
    assert waited >= timeout_s - 0.5                                  # it did wait for the controller
    assert status["state"] == "fault" and status["final"] is True


@pytest.mark.timeout(200)
def test_a_plant_state_that_blows_up_stops_the_run_naming_the_state(tmp_path: Path):
    plant_file = tmp_path / "tiny_mass.yaml"
    text = Path("msgs_config/plant_table1.yaml").read_text().replace("m_kg: 320.0", "m_kg: 1.0e-300")
    assert "1.0e-300" in text
    plant_file.write_text(text)
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "plant_status", "safety_events")))
        valve = listener.publisher("valve_voltage")
        plant = stack.enter_context(listener.node_process("plant", {"parameters_file": str(plant_file)}))
        joints = listener.rows["joint_state"]
        token = pair(listener, START_TIMEOUT_S)
        assert listener.wait_until(lambda: len(joints) >= 1, START_TIMEOUT_S), plant.output()
        valve.publish(valve_command(0, 0.0, token))
        assert plant.wait(timeout=30.0) == 1, plant.output()
        status = _final_status(listener)
        faults = _events(listener, "state_fault")
    assert "fault: plant state y_m = nan not finite at t = 0.001000000 s; valve neutral (u = 0 V)" in plant.output()
    assert all(math.isfinite(v) for r in joints for v in r[1:4])       # no NaN was ever published
    assert [r[0] for r in joints] == [0]
    assert faults and faults[0]["action"] == "valve neutral, run stopped" and status["state"] == "fault"


@pytest.mark.timeout(200)
def test_the_plant_waits_for_the_recorder_and_stays_within_its_window():
    """The test process is the recorder (publishes recorder_progress) and the controller."""
    window, tau_ns = 5, 1_000_000
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "plant_status")))
        valve = listener.publisher("valve_voltage")
        progress = listener.publisher("recorder_progress")
        joints = listener.rows["joint_state"]
        answered: set[int] = set()
        halt = threading.Event()
        stack.callback(halt.set)
        token: list[float] = []

        def controller() -> None:                                      # answer every new stamp with 0 V
            while not halt.is_set():
                for row in list(joints):
                    if row[0] not in answered and token:
                        answered.add(row[0])
                        valve.publish(valve_command(row[0], 0.0, token[0]))
                time.sleep(0.001)

        def say(ready: bool, through_k: int | None) -> None:
            from std_msgs.msg import String
            import json
            progress.publish(String(data=json.dumps({
                "node": "/fake_recorder", "ready": ready, "missing": [] if ready else ["/controller/valve_voltage"],
                "through_ns": None if through_k is None else through_k * tau_ns, "written": {}})))

        threading.Thread(target=controller, daemon=True).start()
        say(False, None)
        plant = stack.enter_context(listener.node_process("plant", {"recorder_window": window,
                                                                    "lockstep_resend_s": 1.0}))
        assert listener.wait_until(lambda: listener.latest_json("plant_status") is not None, START_TIMEOUT_S), (
            plant.output())
        token.append(pair(listener))
        assert plant.wait_for_output("starting lockstep", 30.0), plant.output()
        time.sleep(2.0)
        assert len(joints) == 0, "sample 0 went out before the recorder was ready"
        say(True, None)
        # Ready (its subscriptions matched) is not yet "holds sample 0": sample 0 is re-sent
        # (every lockstep_resend_s) and sample 1 waits until the recorder holds sample 0.
        assert listener.wait_until(lambda: len(joints) >= 2, 20.0), plant.output()
        assert {r[0] for r in joints} == {0}, "the plant went past sample 0 before the recorder held it"
        say(True, 0)
        assert listener.wait_until(lambda: len(joints) >= window + 2, 20.0), plant.output()
        time.sleep(1.5)
        assert sorted({r[0] for r in joints}) == [k * tau_ns for k in range(window + 1)]   # 0..W, then it waits
        say(True, 10)
        assert listener.wait_until(lambda: max(r[0] for r in joints) == (10 + window) * tau_ns, 20.0)
        time.sleep(1.5)
        assert max(r[0] for r in joints) == (10 + window) * tau_ns        # k*tau - through <= W*tau
        say(False, 10)                                                     # a publisher left: no new sample
        time.sleep(0.3)
        say(False, 100)
        time.sleep(1.5)
        assert max(r[0] for r in joints) == (10 + window) * tau_ns
        say(True, 100)
        assert listener.wait_until(lambda: max(r[0] for r in joints) == (100 + window) * tau_ns, 20.0)
        assert plant.returncode is None
        stamps = [r[0] for r in joints]
    assert stamps.count(0) >= 2 and stamps[:stamps.count(0)] == [0] * stamps.count(0)   # the re-sent sample 0
    stamps = stamps[stamps.count(0) - 1:]
    assert stamps == sorted(set(stamps)), "a sample was published twice or out of order"


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_realtime_commands_older_than_the_stale_timeout_are_never_applied_after_a_controller_stall():
    """SIGSTOP the realtime controller for 1.5 s, then SIGCONT: the valve went neutral after
    the stale timeout (its default), no applied command was older than it, and the loop resumed."""
    from ehs_ros.nodes.parameters import stale_timeout_default_s

    tau = 1e-3
    stale = stale_timeout_default_s(tau)
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=STATUS_TOPICS))
        controller = _start_controller(stack, listener, {"mode": "realtime", "reference.offset_m": 0.0})
        plant = stack.enter_context(listener.node_process("plant", {"mode": "realtime", "wait_for_subscribers": 2}))
        assert listener.wait_until(lambda: listener.count("diagnostics") > 1000, START_TIMEOUT_S + 20), (
            plant.output(), controller.output())
        os.kill(controller.process.pid, signal.SIGSTOP)
        try:
            time.sleep(1.5)
        finally:
            os.kill(controller.process.pid, signal.SIGCONT)
        resumed = listener.count("valve_voltage")
        assert listener.wait_until(lambda: listener.count("valve_voltage") > resumed + 500, 30.0), controller.output()
        before = listener.latest_json("plant_status")
        assert plant.stop() == 0
        status = _final_status(listener)
        valve = listener.array("valve_voltage")
    supervisor = status["supervisor"]
    counters = supervisor["counters"]
    assert supervisor["stale_timeout_s"] == pytest.approx(stale)
    assert 0 < supervisor["applied_command_age_max_s"] <= stale
    assert counters["watchdog_neutral"] >= 1 and counters["applied"] > 1000
    assert f"no fresh valve command within stale_timeout_s = {stale:g} s" in plant.output()
    assert before is not None and status["realtime"]["commands_received"] >= before["realtime"]["commands_received"]
    # The controller did send commands during its catch-up that were older than the timeout
    # when the listener got them, or it did not: either way none was applied (age max above).
    late = (valve[:, 2] - valve[:, 0]) * 1e-9
    assert np.all(np.isfinite(late))


class _FakeRecorder(threading.Thread):
    """Plays the recorder's progress: ready while the controller's topics are matched,
    through_ns = the last stamp k*tau such that every stamp <= it was received on joint_state,
    valve_voltage and diagnostics. Records, for each first joint_state of a stamp, the
    watermark it had published then."""

    def __init__(self, listener: Listener, tau_ns: int):
        super().__init__(daemon=True)
        self.listener = listener
        self.tau_ns = tau_ns
        self.publisher = listener.publisher("recorder_progress")
        self.halt = threading.Event()
        self.published_through: int | None = None
        self.ahead: list[tuple[int, int | None]] = []     # (sample stamp, watermark when it came)

    def through(self) -> int | None:
        rows = self.listener.rows
        joint = {r[0] for r in list(rows["joint_state"])}
        valve = {r[0] for r in list(rows["valve_voltage"])}
        diag = {int(round(r[COL["t_s"]] * 1e9)) for r in list(rows["diagnostics"])}
        k = -1
        while (k + 1) * self.tau_ns in joint and (k + 1) * self.tau_ns in valve and (k + 1) * self.tau_ns in diag:
            k += 1
        return None if k < 0 else k * self.tau_ns

    def run(self) -> None:
        import json

        from std_msgs.msg import String
        seen = 0
        while not self.halt.is_set():
            joints = self.listener.rows["joint_state"]
            for row in list(joints[seen:]):
                self.ahead.append((row[0], self.published_through))
            seen = len(joints)
            ready = self.listener.matched("valve_voltage") >= 1 and self.listener.matched("diagnostics") >= 1
            through = self.through()
            self.publisher.publish(String(data=json.dumps({"node": "/fake_recorder", "ready": ready, "missing": [],
                                                           "through_ns": through, "written": {}})))
            self.published_through = through
            time.sleep(0.005)


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_a_restarted_lockstep_controller_is_refused_until_an_explicit_arm_and_no_sample_goes_unrecorded():
    """kill -9 the controller mid-run, start a new one (the same node name): its pairing
    request is refused, naming the paired controller, and the plant waits (resending); the
    operator's explicit ~/arm switches to it: it is paired, the plant holds the current sample
    until the (fake) recorder has it, and every sample it published has its command and
    diagnostics (nothing lost across the restart); the plant never ran more than
    recorder_window samples ahead of the watermark."""
    from std_srvs.srv import Trigger

    window, tau_ns = 5, 1_000_000
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=STATUS_TOPICS))
        recorder = _FakeRecorder(listener, tau_ns)
        stack.callback(recorder.halt.set)
        recorder.start()
        first = _start_controller(stack, listener, {"law": "optimal_reaching"})
        plant = stack.enter_context(listener.node_process("plant", {
            "wait_for_subscribers": 2, "recorder_window": window, "controller_timeout_s": 120.0,
            "lockstep_resend_s": 0.3}))
        assert listener.wait_until(lambda: listener.count("diagnostics") > 300, START_TIMEOUT_S), plant.output()
        first.process.kill()
        first.process.wait(timeout=10)
        before = listener.count("diagnostics")
        second = _start_controller(stack, listener, {"law": "optimal_reaching"})
        assert second.wait_for_output("pairing refused by the plant: the plant is paired with "
                                      f"/{listener.prefix}/controller", 60.0), second.output()
        assert "then arm the plant explicitly (its ~/arm service)" in second.output()
        last = max(r[0] for r in listener.rows["joint_state"])
        time.sleep(1.0)
        assert max(r[0] for r in listener.rows["joint_state"]) == last   # it does not take over: no step
        client = listener.node.create_client(Trigger, f"/{listener.prefix}/plant/arm")
        assert client.wait_for_service(timeout_sec=20.0)
        answers = []

        def arm() -> bool:
            answers.append(listener.call(lambda: client.call_async(Trigger.Request()), timeout=10.0))
            return bool(answers[-1].success)

        # The killed controller's endpoint stays in the graph until its DDS lease runs out:
        # arming is refused until then (two publishers), then it switches.
        assert listener.wait_until(arm, 90.0, poll=1.0), answers[-1].message
        assert all("2 publishers on the command topic" in a.message for a in answers[:-1]), answers
        assert listener.wait_until(lambda: listener.count("diagnostics") > before + 300, 60.0), (
            plant.output(), second.output())
        assert plant.stop() == 0
        status = _final_status(listener)
        recorder.halt.set()
        time.sleep(0.3)
        through = recorder.through()
        joint = {r[0] for r in listener.rows["joint_state"]}
        tokens = {t for t in listener.valve_tokens if t is not None}
        unpaired = _events(listener, "unpaired")
        paired = _events(listener, "paired")
    assert len(tokens) == 2                                       # two pairings answered
    assert len(paired) == 2 and len(unpaired) == 1 and "explicit arm" in unpaired[0]["detail"]
    assert status["supervisor"]["counters"]["refused_pair"] >= 1
    assert "safety: unpaired:" in plant.output()
    # Every published sample up to the last window is complete: stamp, command, diagnostics.
    last = max(joint)
    assert through is not None and through >= last - window * tau_ns
    assert joint == set(range(0, last + 1, tau_ns))
    # The window held, across the restart too.
    assert all(through_then is None and stamp < window * tau_ns
               or through_then is not None and stamp - through_then <= (window + 1) * tau_ns
               for stamp, through_then in recorder.ahead)


@pytest.mark.timeout(300)
def test_arm_estop_reset_and_disarm_services():
    """auto_arm false: nothing moves until ~/arm; ~/estop latches (arming refused with the
    reason) until ~/reset; a refused request answers success=False with the reason."""
    from std_srvs.srv import Trigger

    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "plant_status", "safety_events")))
        valve = listener.publisher("valve_voltage")
        joints = listener.rows["joint_state"]
        answered: set[int] = set()
        halt = threading.Event()
        stack.callback(halt.set)

        plant = stack.enter_context(listener.node_process("plant", {"auto_arm": False, "status_period_s": 0.2}))
        token = pair(listener, START_TIMEOUT_S)

        def controller() -> None:                                      # answer every new stamp with 50 V
            while not halt.is_set():
                for row in list(joints):
                    if row[0] not in answered:
                        answered.add(row[0])
                        valve.publish(valve_command(row[0], 50.0, token))
                time.sleep(0.002)

        threading.Thread(target=controller, daemon=True).start()
        assert plant.wait_for_output("disarmed: waiting for an arm request", START_TIMEOUT_S), plant.output()

        def call(name: str):
            client = listener.node.create_client(Trigger, f"/{listener.prefix}/plant/{name}")
            assert client.wait_for_service(timeout_sec=20.0), name
            return listener.call(lambda: client.call_async(Trigger.Request()), timeout=10.0)

        def state() -> str:
            return (listener.latest_json("plant_status") or {}).get("supervisor", {}).get("state")

        time.sleep(1.0)
        assert len(joints) == 0                                       # not armed: not started
        answer = call("reset")
        assert not answer.success and answer.message == "nothing to reset (state disarmed)"
        assert call("arm").success
        assert listener.wait_until(lambda: len(joints) > 100, 30.0), plant.output()
        assert listener.wait_until(lambda: state() == "armed", 10.0)
        assert call("estop").success
        assert listener.wait_until(lambda: state() == "estop", 10.0)
        answer = call("arm")
        assert not answer.success and answer.message == "e-stop latched; reset first"
        n = len(joints)
        assert listener.wait_until(lambda: len(joints) > n + 100, 30.0)    # lockstep goes on, valve neutral
        assert call("reset").success
        assert listener.wait_until(lambda: state() == "disarmed", 10.0)
        assert call("arm").success and call("disarm").success
        assert listener.wait_until(lambda: state() == "disarmed", 10.0)
        assert plant.stop() == 0
        status = _final_status(listener)
        events = [e["event"] for e in listener.json_rows("safety_events")]
    counters = status["supervisor"]["counters"]
    assert counters["commands_while_disarmed"] > 100 and counters["refused_arm"] == 1
    assert counters["refused_reset"] == 1
    assert events == ["paired", "reset_refused", "armed", "estop", "arm_refused", "reset", "armed", "disarmed"]


@pytest.mark.timeout(300)
def test_a_disarmed_realtime_plant_publishes_its_sensors_and_applies_nothing_until_armed():
    from std_srvs.srv import Trigger

    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=("joint_state", "plant_status", "safety_events")))
        valve = listener.publisher("valve_voltage")
        joints = listener.rows["joint_state"]
        identity = f"/{listener.prefix}/ehs_listener"
        halt = threading.Event()
        stack.callback(halt.set)
        plant = stack.enter_context(listener.node_process("plant", {
            "mode": "realtime", "auto_arm": False, "status_period_s": 0.2, "stale_timeout_s": 0.05,
            "realtime_priority": 0}))
        token = pair(listener, START_TIMEOUT_S)

        def controller() -> None:                                      # answer the latest sample, 20 V
            last = None
            while not halt.is_set():
                if joints and joints[-1][0] != last:
                    last = joints[-1][0]
                    valve.publish(valve_command(last, 20.0, token))
                time.sleep(0.0002)

        threading.Thread(target=controller, daemon=True).start()
        assert listener.wait_until(lambda: len(joints) > 300, START_TIMEOUT_S), plant.output()

        def status() -> dict:
            return listener.latest_json("plant_status") or {}

        assert listener.wait_until(lambda: status().get("supervisor", {}).get("counters", {}).get(
            "commands_while_disarmed", 0) > 100, 20.0), status()
        disarmed = status()["supervisor"]
        assert disarmed["state"] == "disarmed" and disarmed["counters"].get("applied", 0) == 0
        y_disarmed = [r[1] for r in list(joints)]
        client = listener.node.create_client(Trigger, f"/{listener.prefix}/plant/arm")
        assert client.wait_for_service(timeout_sec=20.0)
        assert listener.call(lambda: client.call_async(Trigger.Request()), timeout=10.0).success
        assert listener.wait_until(lambda: status().get("supervisor", {}).get("counters", {}).get(
            "applied", 0) > 100, 20.0), status()
        assert plant.stop() == 0
        final = _final_status(listener)
        y_all = [r[1] for r in list(joints)]
    # Disarmed, the piston did not move under the 20 V commands (only the d1 disturbance acts,
    # a few micrometres); armed, +20 V drove it away.
    assert max(abs(y) for y in y_disarmed) < 1e-3
    assert max(abs(y) for y in y_all) > 2e-3
    assert final["supervisor"]["paired_controller"] == identity
