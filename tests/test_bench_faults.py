"""Issue 8's fault list on the virtual bench, over real TCP on loopback, with the recorder: every
safety event must be in the recorded bag, and the bag complete (``ehs_ros.completeness``) or
incomplete for exactly the causes the test makes on purpose, named.

The loop is the real one: the virtual bench (a Modbus TCP server in this process, faults
injected through its API as the control port would), the plant node on ``backend:=modbus``, the
controller node (pid, derivative source ``model``) and the recorder node, each its own process
on the harness's private domain and topic prefix; the test process plays the operator (the
~/arm, ~/disarm, ~/estop and ~/reset services) and, where the item asks for it, a hostile
second publisher on the command topic.

``test_one_loop_through_the_fault_list`` shares one loop across the faults that leave it
recoverable (each re-armed through ~/arm), in this order: tracking; frozen sensor; spiked
reading; overpressure; e-stop latched until reset; server dropped (neutral, reconnect, disarmed
until re-armed); a second publisher with a copied token (neutral, disarmed, never applied;
arming refused while it is there); controller killed (neutral within the stale timeout). Its bag
is incomplete for those two causes: two publishers on the command topic, and the killed
controller's final status never came. ``test_the_soft_stroke_limit_puts_the_valve_neutral`` runs its own
loop (a trip there leaves the piston outside the limit, so arming stays refused). No timing is
asserted; waits are generous.
"""

from __future__ import annotations

import json
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ehs_ros.bag import read_metadata
from ehs_ros.bag.reader import open_bag
from ehs_ros.nodes._harness import Listener, NodeProcess
from ehs_ros.nodes.controller import DIAGNOSTIC_FIELDS
from ehs_ros.runs import read_run
from ehs_ros.virtual_bench import spawn

from test_backend_nodes import RATE_HZ, _controller_params, _plant_params, trigger_request
from ehs_ros.nodes._harness import valve_command

pytestmark = [pytest.mark.ros, pytest.mark.slow]

START_TIMEOUT_S = 120.0
WAIT_S = 60.0
TOPICS = ("joint_state", "diagnostics", "plant_status", "safety_events", "valve_voltage")
COL = {name: i for i, name in enumerate(DIAGNOSTIC_FIELDS)}
#: Events a busy machine may cause on its own: a DDS delay beyond the stale timeout (the ramp to
#: neutral then ends in neutral_reached, fcfa529), a host stall beyond the bench's watchdog (the
#: bench not ready for a moment while armed, a372d07).
BENIGN = {"armed", "paired", "stale_command", "no_fresh_command", "neutral_reached", "commands_back",
          "bench_not_ready", "bench_ready"}


# ---------------------------------------------------------------------- the bench
class Bench:
    """``ehs-ros virtual-bench`` in its own process (as a real bench is: a stall of this test
    process is not a stall of the bench), driven through its JSON-lines control port."""

    def __init__(self) -> None:
        import socket

        self.process, ready = spawn()
        self.port = int(ready["port"])
        self._socket = socket.create_connection((ready["host"], int(ready["control_port"])), timeout=30.0)
        self._file = self._socket.makefile("rw")

    def request(self, **request: Any) -> dict:
        self._file.write(json.dumps(request) + "\n")
        self._file.flush()
        reply = json.loads(self._file.readline())
        assert reply["ok"], reply
        return reply

    def inject(self, kind: str, signal: str | None = None, value: float | None = None,
               duration_s: float | None = None) -> None:
        given = {"signal": signal, "value": value, "duration_s": duration_s}
        self.request(inject=kind, **{k: v for k, v in given.items() if v is not None})

    def status(self) -> dict:
        return self.request(status=True)["status"]

    def __enter__(self) -> Bench:
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            self._socket.close()
        finally:
            self.process.terminate()
            self.process.wait(30)


# ---------------------------------------------------------------------- the loop
def _start_loop(stack: ExitStack, bench: Bench, bag_dir: Path, **plant_extra: Any
                ) -> tuple[Listener, NodeProcess, NodeProcess, NodeProcess]:
    """Recorder first (it must hear sample 0), then the controller, then the plant, which waits
    for its three joint_state readers (recorder, controller, this listener)."""
    listener = stack.enter_context(Listener(topics=TOPICS))
    recorder = stack.enter_context(listener.node_process("recorder", {"output_dir": str(bag_dir)}))
    assert recorder.wait_for_output("recording", START_TIMEOUT_S), recorder.output()
    controller = stack.enter_context(listener.node_process("controller", _controller_params()))
    assert controller.wait_for_output("controller at", START_TIMEOUT_S), controller.output()
    plant = stack.enter_context(listener.node_process("plant", _plant_params(
        bench.port, wait_for_subscribers=3, status_period_s=0.2,
        # A stall of this busy machine is not a bench failure here (the drop is a TCP reset).
        **{"backend.timeout_s": 2.0, **plant_extra})))
    return listener, recorder, controller, plant


def _stop_loop(plant: NodeProcess, controller: NodeProcess | None, recorder: NodeProcess) -> str:
    """The order that loses nothing: plant, controller, then the recorder (it drains)."""
    assert plant.stop(timeout=30.0) in (0, -2, 130), plant.output()[-3000:]
    if controller is not None:
        controller.stop(timeout=30.0)
    assert recorder.stop(timeout=60.0) == 0, recorder.output()[-3000:]
    return recorder.output()


class Events:
    """The plant's safety events as the listener heard them, waited for by name."""

    def __init__(self, listener: Listener):
        self.listener = listener

    def all(self) -> list[dict]:
        return self.listener.json_rows("safety_events")

    def named(self, name: str) -> list[dict]:
        return [e for e in self.all() if e["event"] == name]

    def wait(self, name: str, after: int = 0, timeout: float = WAIT_S, where: str = "") -> dict:
        """The first event ``name`` among the events after index ``after``."""
        def found() -> dict | None:
            return next((e for e in self.all()[after:] if e["event"] == name), None)
        assert self.listener.wait_until(lambda: found() is not None, timeout), (name, self.all()[after:], where)
        return found()


def _state(listener: Listener) -> str | None:
    return (listener.latest_json("plant_status") or {}).get("supervisor", {}).get("state")


def _call(listener: Listener, service: str):
    from std_srvs.srv import Trigger

    client = listener.node.create_client(Trigger, f"/{listener.prefix}/plant/{service}")
    assert client.wait_for_service(timeout_sec=30.0), f"no {service} service"
    return listener.call(lambda: client.call_async(trigger_request()), 30.0)


def _rearm(listener: Listener, events: Events, plant: NodeProcess, bench: Bench) -> None:
    """~/arm until it succeeds (the sensors may need a moment to be valid again), then wait for
    the valve to move again."""
    answers = []

    def armed() -> bool:
        answer = _call(listener, "arm")
        answers.append(answer.message)
        return answer.success

    assert listener.wait_until(armed, WAIT_S, poll=0.3), (answers[-5:], plant.output()[-3000:])
    assert listener.wait_until(lambda: bench.status()["command_V"] != 0.0, WAIT_S), (
        plant.output()[-2000:], listener.latest_json("plant_status"))


def _samples_flow(listener: Listener, n: int = 50) -> None:
    before = listener.count("joint_state")
    assert listener.wait_until(lambda: listener.count("joint_state") > before + n, WAIT_S)


# ---------------------------------------------------------------------- the bag
def _bag_events(bag_dir: Path) -> list[dict]:
    with open_bag(bag_dir) as bag:
        names = [t for t in bag.topics if t.endswith("/plant/safety_events")]
        assert len(names) == 1, list(bag.topics)
        return [json.loads(bag.deserialize(m).data) for m in bag.messages(names)]


def _check_bag(bag_dir: Path, recorder_log: str, problems: tuple[str, ...] = ()
               ) -> tuple[Any, list[dict]]:
    """The bag's completeness record, from both the plant's and the controller's counts: complete,
    or (``problems``) incomplete for exactly those causes, one problem line starting with each,
    in that order; no per-step sample missing either way. Returns the run and its safety events."""
    record = json.loads(read_metadata(bag_dir).custom_data["ehs_ros.completeness"])
    assert record["complete"] is (not problems), (record["problems"], recorder_log[-3000:])
    assert len(record["problems"]) == len(problems), (record["problems"], problems)
    for line, cause in zip(record["problems"], problems):
        assert line.startswith(cause), (line, cause)
    assert record["mode"] == "realtime" and len(record["status_sources"]) >= 2
    run = read_run(bag_dir)
    assert run.complete is (not problems)
    topics = record["topics"]
    for key in ("joint_state", "valve_voltage"):
        entry = next(v for k, v in topics.items() if k.endswith(f"/{key}"))
        assert entry["missing"] == 0 and entry["written"] > 0, (key, entry)
    return run, _bag_events(bag_dir)


# ---------------------------------------------------------------------- the tests
@pytest.mark.timeout(900)
def test_one_loop_through_the_fault_list(tmp_path: Path) -> None:
    bag_dir = tmp_path / "faults"
    heard: list[dict] = []
    with ExitStack() as stack:
        bench = stack.enter_context(Bench())
        listener, recorder, controller, plant = _start_loop(stack, bench, bag_dir)
        events = Events(listener)
        # -- 0: the closed loop over Modbus tracks the reference (checked on the bag below).
        assert listener.wait_until(lambda: listener.count("diagnostics") > 4 * RATE_HZ, START_TIMEOUT_S), (
            plant.output()[-3000:], controller.output()[-3000:])
        tracked_until = listener.array("diagnostics")[-1, COL["t_s"]]
        start = [e["event"] for e in events.all()]
        # (the pairing may come before the listener hears the plant's events)
        assert "armed" in start and set(start) <= BENIGN, (events.all(), plant.output()[-3000:])

        # -- 1: a frozen sensor is detected: neutral, disarmed, samples withheld; back, re-armed.
        mark = len(events.all())
        bench.inject("freeze", "pressure_a", duration_s=0.8)
        frozen = events.wait("sensor_fault", mark, where=plant.output()[-3000:])
        assert "pressure_a frozen" in frozen["detail"] and frozen["action"].startswith("valve neutral, disarmed")
        events.wait("sensors_valid", mark)
        assert listener.wait_until(lambda: bench.status()["command_V"] == 0.0, WAIT_S)   # neutral, still disarmed
        _rearm(listener, events, plant, bench)

        # -- 2: a spiked reading is detected.
        mark = len(events.all())
        bench.inject("spike", "position", value=0.05)
        spiked = events.wait("sensor_fault", mark, where=plant.output()[-3000:])
        assert "position spike" in spiked["detail"] or "position jump" in spiked["detail"], spiked
        events.wait("sensors_valid", mark)
        _rearm(listener, events, plant, bench)

        # -- 3: an overpressure (P1 read ~5 MPa above supply, inside the transducer's range, for
        # 0.4 s: no sensor fault, a pressure beyond the limit) -> neutral, disarmed.
        mark = len(events.all())
        p1 = bench.status()["P1_Pa"]
        bench.inject("spike", "pressure_a", value=19.0e6 - p1, duration_s=0.4)
        over = events.wait("pressure_limit", mark, where=plant.output()[-3000:])
        assert over["action"] == "valve neutral, disarmed" and over["value"] > 14.0e6, over
        assert "pressure P1" in over["detail"] and "for 3 consecutive sample(s)" in over["detail"]
        before = events.all()[mark:]
        before = before[:before.index(over)]
        assert "sensor_fault" not in [e["event"] for e in before], before       # a limit, not a sensor fault
        assert listener.wait_until(lambda: bench.status()["command_V"] == 0.0, WAIT_S)
        _rearm(listener, events, plant, bench)

        # -- 4: the e-stop latches neutral until reset.
        mark = len(events.all())
        assert _call(listener, "estop").success
        events.wait("estop", mark)
        assert listener.wait_until(lambda: bench.status()["command_V"] == 0.0, WAIT_S)
        refused = _call(listener, "arm")
        assert not refused.success and refused.message == "e-stop latched; reset first"
        _samples_flow(listener)
        assert bench.status()["command_V"] == 0.0                              # still latched
        assert _call(listener, "reset").success
        events.wait("reset", mark)
        _rearm(listener, events, plant, bench)

        # -- 5: the server drops the connection mid-run: neutral, disarmed, reconnected, and
        # disarmed until re-armed.
        mark = len(events.all())
        bench.inject("drop", duration_s=1.0)
        lost = events.wait("disarmed", mark, where=plant.output()[-3000:])
        assert "connection lost" in lost["detail"], lost
        assert plant.wait_for_output("connection back; disarmed until re-armed", WAIT_S), plant.output()[-3000:]
        _samples_flow(listener)
        time.sleep(0.5)
        assert bench.status()["command_V"] == 0.0 and _state(listener) == "disarmed"
        assert (listener.latest_json("plant_status") or {})["backend"]["connection_losses"] >= 1
        _rearm(listener, events, plant, bench)

        # -- 6: a second publisher with the paired controller's token, copied from the wire, and
        #       1e6 V commands (case 3 of issue 18): named, valve neutral, disarmed; never applied.
        mark = len(events.all())
        (token,) = [t for t in listener.valve_tokens if t is not None]
        saturated = (listener.latest_json("plant_status") or {})["supervisor"]["counters"].get("saturated", 0)
        rogue = listener.publisher("valve_voltage")
        assert listener.wait_until(lambda: rogue.get_subscription_count() >= 1, WAIT_S)

        def spoofed() -> bool:
            rows = listener.rows["joint_state"]
            if rows:
                rogue.publish(valve_command(rows[-1][0], 1e6, token))
            return bool(events.named("second_publisher"))

        assert listener.wait_until(spoofed, WAIT_S, poll=0.005), events.all()[mark:]
        second = events.named("second_publisher")[0]
        assert second["action"] == "valve neutral, disarmed", second
        assert listener.wait_until(lambda: bench.status()["command_V"] == 0.0, WAIT_S)
        time.sleep(0.5)
        status = listener.latest_json("plant_status")
        assert status["supervisor"]["counters"].get("saturated", 0) == saturated, status   # no 1e6 V applied

        # -- 7: while a second node publishes on the command topic, arming is refused.
        assert _call(listener, "disarm").success
        answer = _call(listener, "arm")
        assert not answer.success and f"/{listener.prefix}/ehs_listener" in answer.message, answer.message
        listener.node.destroy_publisher(rogue)
        _rearm(listener, events, plant, bench)

        # -- 8: the controller killed (SIGKILL) -> valve neutral within the stale timeout.
        mark = len(events.all())
        controller.process.kill()
        controller.process.wait(timeout=30)
        lapse = events.wait("no_fresh_command", mark, where=plant.output()[-3000:])
        assert lapse["action"].startswith("valve neutral") and lapse["action"].endswith("until a fresh command")
        assert listener.wait_until(lambda: bench.status()["command_V"] == 0.0, WAIT_S)
        assert "no fresh valve command within stale_timeout_s = 0.1 s: valve neutral" in plant.output()
        time.sleep(0.5)
        heard = events.all()
        recorder_log = _stop_loop(plant, None, recorder)
        assert bench.status()["command_V"] == 0.0 and bench.status()["enabled"] is False   # left neutral, disabled

    # Incomplete on purpose, for the two causes this test makes and no other: the controller was
    # killed (its final status never came, e1b62a0) and the rogue of items 6-7 published on the
    # command topic beside it (mixed_publishers, eaaa08c).
    prefix = f"/{listener.prefix}"
    run, recorded = _check_bag(bag_dir, recorder_log, problems=(
        f"the controller's final status never arrived: it died or was killed ({prefix}/controller#",
        f"{prefix}/controller/valve_voltage: 2 publishers at once ({prefix}/controller, {prefix}/ehs_listener)"))
    record = json.loads(read_metadata(bag_dir).custom_data["ehs_ros.completeness"])
    assert record["mixed_publishers"] == {f"{prefix}/controller/valve_voltage": [
        f"{prefix}/controller", f"{prefix}/ehs_listener"]}, record["mixed_publishers"]
    # Every event the plant published is in the bag, in order (the final ones after the listener
    # stopped looking too).
    assert recorded[:len(heard)] == heard
    names = [e["event"] for e in recorded]
    for name in ("sensor_fault", "sensors_valid", "pressure_limit", "estop", "arm_refused", "reset", "disarmed",
                 "second_publisher", "no_fresh_command"):
        assert name in names, (name, names)
    assert names.count("armed") >= 7                                          # start + 6 re-arms
    details = " | ".join(e["detail"] for e in recorded)
    for text in ("pressure_a frozen", "connection lost", "e-stop latched; reset first", "ehs_listener"):
        assert text in details, text
    # The loop tracked before the first fault: pid over Modbus at 250 Hz within a few mm of the
    # 50 mm swing (an open loop is off by ~32 mm).
    diag = run.diagnostics
    t, e = np.asarray(diag["t_s"]), np.asarray(diag["e_m"])
    window = (t > 2.0) & (t <= tracked_until)
    assert window.sum() > RATE_HZ and np.median(np.abs(e[window])) < 1e-2


@pytest.mark.timeout(600)
def test_the_soft_stroke_limit_puts_the_valve_neutral(tmp_path: Path) -> None:
    """A soft stroke limit inside the reference's swing (+-50 mm around 0): the piston crosses
    it, the valve goes neutral and the plant disarms; arming is refused while the piston is
    outside; the bag holds the event and is complete."""
    bag_dir = tmp_path / "stroke"
    with ExitStack() as stack:
        bench = stack.enter_context(Bench())
        listener, recorder, controller, plant = _start_loop(stack, bench, bag_dir, soft_stroke_max_m=0.02)
        events = Events(listener)
        trip = events.wait("stroke_limit", 0, START_TIMEOUT_S, where=plant.output()[-3000:])
        assert trip["action"] == "valve neutral, disarmed" and trip["value"] > 0.02, trip
        assert listener.wait_until(lambda: bench.status()["command_V"] == 0.0, WAIT_S)
        _samples_flow(listener)
        assert bench.status()["y_m"] > 0.0                           # resting near the limit, not tracking back
        if bench.status()["y_m"] > 0.02:
            answer = _call(listener, "arm")
            assert not answer.success and "outside the soft stroke limits" in answer.message, answer.message
        time.sleep(0.5)
        heard = events.all()
        recorder_log = _stop_loop(plant, controller, recorder)
    _, recorded = _check_bag(bag_dir, recorder_log)
    assert recorded[:len(heard)] == heard
    names = [e["event"] for e in recorded if e["event"] not in BENIGN - {"armed", "paired"}]
    assert "stroke_limit" in names and set(names[:names.index("stroke_limit")]) <= {"armed", "paired"}, names
