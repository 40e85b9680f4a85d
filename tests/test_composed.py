"""The composed loop (ehs_ros/nodes/composed.py) and its in-process channel (ehs_ros/loop/channel.py).

- The channel without ROS: sinks get a message when it is published, readers in FIFO order
  from dispatch, a reader that publishes queues (no recursion), dispatch yields on its budget.
- A composed lockstep bag equals a multi-process lockstep bag (same samples, commands and
  diagnostics), both equal the offline simulator bit for bit, and both are complete.
- An observer outside the process gets the per-step topics on DDS.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ehs_ros.loop.channel import Channel
from ehs_ros.validation import check_period

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------- the channel, no ROS
def test_sinks_get_each_message_at_once_readers_in_order_from_dispatch():
    wakes = []
    channel = Channel(wake=lambda: wakes.append(1))
    seen: list[tuple[str, int]] = []
    channel.subscribe("/a", lambda m: seen.append(("sink", m)), sink=True)
    channel.subscribe("/a", lambda m: seen.append(("reader", m)))
    publish = channel.add_publisher("/a")
    publish(1)
    publish(2)
    assert seen == [("sink", 1), ("sink", 2)]
    assert wakes == [1]                        # woken once: the queue went from empty to not empty
    assert channel.pending == 2
    assert channel.dispatch() is False
    assert seen[2:] == [("reader", 1), ("reader", 2)]
    assert (channel.publisher_count("/a"), channel.subscription_count("/a"), channel.published("/a")) == (1, 2, 2)
    assert channel.publisher_count("/none") == 0 and channel.subscription_count("/none") == 0


def test_a_ping_pong_of_readers_runs_iteratively_and_yields_on_its_budget():
    """Two readers answering each other for 100,000 rounds (far beyond the recursion limit):
    the loop is iterative; with a zero budget dispatch returns after a slice, True (more)."""
    channel = Channel()
    ping, pong = channel.add_publisher("/ping"), channel.add_publisher("/pong")
    rounds = []

    def on_ping(k: int) -> None:
        rounds.append(k)
        if k < 100_000:
            pong(k + 1)

    channel.subscribe("/ping", on_ping)
    channel.subscribe("/pong", ping)
    ping(0)
    assert channel.dispatch(budget_s=0.0) is True          # yielded after one slice
    assert 0 < len(rounds) < 100_000
    while channel.dispatch(budget_s=1.0):
        pass
    assert rounds == list(range(100_001)) and channel.pending == 0


def test_a_reader_that_fails_leaves_the_rest_queued():
    channel = Channel()
    got = []

    def bad(m: int) -> None:
        if m == 2:
            raise RuntimeError("boom")
        got.append(m)

    channel.subscribe("/a", bad)
    for m in (1, 2, 3):
        channel.publish("/a", m)
    with pytest.raises(RuntimeError):
        channel.dispatch()
    assert got == [1] and channel.pending == 1
    channel.dispatch()
    assert got == [1, 3]


def test_a_publisher_hands_each_message_encoded_once_and_counts_follow_the_subscriptions():
    channel = Channel()
    encoded: list[int] = []

    def encode(m: int) -> bytes:
        encoded.append(m)
        return str(m).encode()

    sink_got: list[bytes] = []
    reader_got: list[bytes] = []
    sink = sink_got.append
    publish = channel.add_publisher("/a", encode)
    topic = channel.topic("/a")
    assert topic.subscription_count == 0
    publish(1)                                         # nobody: encoded, counted, dropped
    channel.subscribe("/a", sink, sink=True)
    channel.subscribe("/a", reader_got.append)
    assert topic.subscription_count == channel.subscription_count("/a") == 2
    publish(2)
    assert encoded == [1, 2] and sink_got == [b"2"] and channel.pending == 1
    channel.dispatch()
    assert reader_got == [b"2"]
    channel.unsubscribe("/a", sink)
    assert topic.subscription_count == 1 and channel.published("/a") == 2


def test_a_gated_reader_is_handed_only_what_is_published_while_its_gate_is_open():
    channel = Channel()
    open_ = [False]
    got: list[int] = []
    channel.subscribe("/p", got.append, when=lambda: open_[0])
    publish = channel.add_publisher("/p")
    assert channel.subscription_count("/p") == 1
    publish(1)
    assert channel.pending == 0                      # not even queued
    open_[0] = True
    publish(2)
    open_[0] = False                                 # checked when published, not when handed
    channel.dispatch()
    assert got == [2]
    channel.unsubscribe("/p", got.append)
    open_[0] = True
    publish(3)
    assert channel.pending == 0 and channel.subscription_count("/p") == 0


# ---------------------------------------------------------------- the recorder's in-process sink
def _per_step_messages(k: int) -> dict[str, bytes]:
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import FluidPressure, JointState

    from ehs_ros.loop.step_diagnostics import StepDiagnosticsEncoder
    from ehs_ros.nodes import _cdr

    stamp = k * 1_000_000
    joint = JointState(name=["cylinder"], position=[k * 1e-3], velocity=[0.5], effort=[-1.0])
    joint.header.stamp.sec, joint.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    valve = JointState(name=["servo_valve", "pairing_token"], effort=[k * 0.01, 12345.0])
    valve.header.stamp = joint.header.stamp
    pressure = FluidPressure(fluid_pressure=1e6 + k)
    pressure.header.stamp = joint.header.stamp
    clock = Clock(clock=joint.header.stamp)
    return {"joint_state": _cdr.serialize_joint_state(joint),
            "chamber_pressure_a": _cdr.serialize_fluid_pressure(pressure),
            "chamber_pressure_b": _cdr.serialize_fluid_pressure(pressure), "clock": _cdr.serialize_clock(clock),
            "valve_voltage": _cdr.serialize_joint_state(valve),
            "diagnostics": StepDiagnosticsEncoder().encode(stamp, [k * 1e-3] * 9)}


@pytest.mark.ros
def test_the_recorder_s_sink_records_what_its_dds_callback_records(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """The composed loop's recorder sink (held, written in batches) gives the bag and the
    completeness record the DDS callback gives message by message (times aside); a DDS message
    arriving meanwhile is written after the held ones (arrival order), and close writes what
    is still held. A sink after close writes nothing."""
    import json

    import rclpy
    from rclpy.parameter import Parameter

    from mcap.reader import make_reader
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from ehs_ros.bag import read_metadata
    from ehs_ros.loop.completeness import CUSTOM_DATA_KEY, PER_STEP_KEYS
    from ehs_ros.nodes import recorder as recorder_module
    from ehs_ros.nodes._harness import random_domain_id
    from ehs_ros.nodes.recorder import Recorder

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setattr(recorder_module, "SINK_BATCH", 40)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=random_domain_id())
    settings = json.dumps({"mode": "lockstep", "tau_s": 0.001, "samples": 200})
    settings_cdr = serialize_message(String(data=settings))
    bags = {}
    try:
        for via_sink in (False, True):
            out = tmp_path / ("sink" if via_sink else "dds")
            node = Recorder(context=context, parameter_overrides=[Parameter("output_dir", value=str(out))])
            try:
                by_key = {t.key: t for t in node._topics.values()}
                node._make_callback(by_key["plant_settings"])(settings_cdr)
                write = {key: (node.make_sink if via_sink else node._make_callback)(by_key[key])
                         for key in PER_STEP_KEYS}
                for k in range(201):
                    for key, data in _per_step_messages(k).items():
                        write[key](data)
                    if via_sink and k == 100:
                        node.write_pending()
                    if k == 150:              # a DDS message while in-process ones are held
                        node._make_callback(by_key["controller_settings"])(settings_cdr)
                settings_topic = by_key["controller_settings"].name
                per_step = [by_key[key].name for key in PER_STEP_KEYS]
                node.close()
                if via_sink:
                    write["joint_state"](_per_step_messages(201)["joint_state"])
                    node.write_pending()
            finally:
                node.destroy_node()
            with (next(out.glob("*.mcap"))).open("rb") as stream:       # in file order
                reader = make_reader(stream)
                messages = [(channel.topic, message.data)
                            for _, channel, message in reader.iter_messages(log_time_order=False)]
            bags[via_sink] = (messages, json.loads(read_metadata(out).custom_data[CUSTOM_DATA_KEY]))
    finally:
        rclpy.try_shutdown(context=context)
    dds, sink = bags[False], bags[True]
    assert len(dds[0]) == 2 + 6 * 201
    assert [topic for topic, _ in dds[0]].index(settings_topic) == 1 + 6 * 151
    assert sink[0] == dds[0]
    assert sink[1] == dds[1]
    for name in per_step:
        entry = sink[1]["topics"][name]
        assert entry["written"] == 201 and entry["missing"] == 0, (name, entry)


# ---------------------------------------------------------------- the composed loop over ROS
def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return env


def _run(tmp_path: Path, out: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ehs_ros.cli", "run", "--out", str(tmp_path / out), "--no-figure",
                           "--duration", "1.0", *args], env=_env(), capture_output=True, text=True, timeout=300,
                          cwd=tmp_path)


@pytest.mark.ros
@pytest.mark.slow
def test_a_composed_lockstep_bag_equals_a_multi_process_bag_and_the_offline_simulator(tmp_path: Path) -> None:
    from ehs_ros.control import ControllerSettings
    from ehs_ros.reproduction import load_scenarios
    from ehs_ros.runs import read_run
    from ehs_ros.simulator import SimulationSettings, simulate

    composed = _run(tmp_path, "composed", "--composed")
    assert composed.returncode == 0, composed.stdout + composed.stderr
    assert "composed (one process)" in composed.stdout
    processes = _run(tmp_path, "processes", "--no-composed")
    assert processes.returncode == 0, processes.stdout + processes.stderr
    assert "separate processes" in processes.stdout
    a, b = read_run(tmp_path / "composed"), read_run(tmp_path / "processes")
    samples = 1001
    for run in (a, b):
        assert run.complete is True, run.completeness
        for key in ("joint_state", "valve_voltage", "diagnostics"):
            assert run.message_counts[key] == samples, (key, run.message_counts)
        assert len(run.chamber_pressure["stamp_ns"]) == samples
    # Same samples, same commands, same diagnostics (but the timing columns), bit for bit.
    for field in ("stamp_ns", "y_m", "y_dot_m_per_s", "net_force_N"):
        np.testing.assert_array_equal(a.joint_state[field], b.joint_state[field], err_msg=field)
    for field in ("stamp_ns", "P1_Pa", "P2_Pa"):
        np.testing.assert_array_equal(a.chamber_pressure[field], b.chamber_pressure[field], err_msg=field)
    for field in ("stamp_ns", "u_V"):
        np.testing.assert_array_equal(a.valve_voltage[field], b.valve_voltage[field], err_msg=field)
    for field in ("t_s", "e_m", "e_dot_m_per_s", "e_ddot_m_per_s2", "u_V", "y_d_m"):
        np.testing.assert_array_equal(a.diagnostics[field], b.diagnostics[field], err_msg=field)
    assert a.controller_settings["law"] == b.controller_settings["law"] == "optimal_reaching"
    # ... and the offline simulator's.
    scenario = load_scenarios()["2"]
    offline = simulate(SimulationSettings(
        ControllerSettings(law="optimal_reaching", period=check_period(1e-3), reference=scenario.reference,
                           activation_delay_s=scenario.activation_delay_s), duration_s=1.0 + 1e-3))
    np.testing.assert_array_equal(a.diagnostics["e_m"], offline.e[:samples])
    np.testing.assert_array_equal(a.diagnostics["u_V"], offline.u[:samples])
    np.testing.assert_array_equal(a.joint_state["y_m"], offline.y[:samples])
    np.testing.assert_array_equal(a.chamber_pressure["P1_Pa"], offline.P1[:samples])
    # The completeness record counts what the in-process channel delivered.
    record = a.completeness
    assert record["complete"] is True
    (joint,) = [name for name in record["topics"] if name.endswith("plant/joint_state")]
    assert record["topics"][joint]["published"] == record["topics"][joint]["written"] == samples


@pytest.mark.ros
@pytest.mark.slow
def test_a_composed_run_with_the_model_derivative_source_equals_the_offline_simulator(tmp_path: Path) -> None:
    """With derivative_source model the controller also reads both chamber pressures (its
    in-process readers gated on that source): the composed bag is complete and the offline
    simulator's, bit for bit."""
    from ehs_ros.control import ControllerSettings
    from ehs_ros.reproduction import load_scenarios
    from ehs_ros.runs import read_run
    from ehs_ros.simulator import SimulationSettings, simulate

    done = _run(tmp_path, "model", "--composed", "--derivative-source", "model")
    assert done.returncode == 0, done.stdout + done.stderr
    run = read_run(tmp_path / "model")
    samples = 1001
    assert run.complete is True, run.completeness
    assert run.message_counts["diagnostics"] == samples
    scenario = load_scenarios()["2"]
    offline = simulate(SimulationSettings(
        ControllerSettings(law="optimal_reaching", period=check_period(1e-3), reference=scenario.reference,
                           activation_delay_s=scenario.activation_delay_s, derivative_source="model"),
        duration_s=1.0 + 1e-3))
    np.testing.assert_array_equal(run.diagnostics["e_dot_m_per_s"], offline.e_dot[:samples])
    np.testing.assert_array_equal(run.diagnostics["u_V"], offline.u[:samples])
    np.testing.assert_array_equal(run.joint_state["y_m"], offline.y[:samples])
    ideal = simulate(SimulationSettings(
        ControllerSettings(law="optimal_reaching", period=check_period(1e-3), reference=scenario.reference,
                           activation_delay_s=scenario.activation_delay_s), duration_s=1.0 + 1e-3))
    assert not np.array_equal(ideal.u[:samples], offline.u[:samples])     # the source mattered


@pytest.mark.ros
def test_composed_refuses_realtime_with_one_line(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "ehs_ros.cli", "run", "--composed", "--mode", "realtime",
                           "--out", str(tmp_path / "bag")], env=_env(), capture_output=True, text=True, timeout=60,
                          cwd=tmp_path)
    assert done.returncode == 2
    assert "--composed runs lockstep only" in done.stderr and "Traceback" not in done.stderr


@pytest.mark.ros
@pytest.mark.slow
def test_an_observer_outside_the_process_gets_the_per_step_topics_on_dds(tmp_path: Path) -> None:
    """A listener on the domain (like ros2 topic echo) receives joint_state, valve_voltage and
    diagnostics from a composed run; the bag is complete and in-process delivery is unchanged.
    501 samples: below the topics' reliable queue depth (1000), so a slow listener loses none."""
    from ehs_ros.nodes._harness import Listener
    from ehs_ros.runs import read_run

    with Listener(topics=("joint_state", "valve_voltage", "diagnostics")) as listener:
        params = {"duration_s": 0.5, "exit_when_done": True, "wait_for_subscribers": 3,
                  "output_dir": str(tmp_path / "bag")}
        node = listener.node_process("composed", params).start()
        try:
            assert node.wait(timeout=240) == 0, node.output()
        finally:
            node.stop()
        listener.wait_until(lambda: listener.count("diagnostics") >= 501, 10.0)
        assert listener.count("joint_state") == 501, node.output()
        assert listener.count("valve_voltage") == 501
        assert listener.count("diagnostics") == 501
        assert "per-step messages also on DDS" in node.output()
    run = read_run(tmp_path / "bag", namespace=None)
    assert run.complete is True, run.completeness
    assert run.message_counts["joint_state"] == 501


@pytest.mark.ros
@pytest.mark.slow
def test_a_rogue_controller_on_the_domain_never_reaches_the_composed_plant(tmp_path: Path) -> None:
    """Once the composed loop runs, full-scale commands published on the domain's
    valve_voltage topic by another node, stamped with every sample of the run, never reach
    the plant: its command input is in-process only, so they are not even refused (a plant
    process would refuse and count them). The trajectory stays the offline simulator's."""
    import json
    import threading

    from sensor_msgs.msg import JointState

    from ehs_ros.bag.reader import open_bag
    from ehs_ros.control import ControllerSettings
    from ehs_ros.nodes._harness import Listener
    from ehs_ros.runs import read_run
    from ehs_ros.simulator import SimulationSettings, simulate

    duration, samples = 3.0, 3001
    with Listener(topics=()) as listener:
        params = {"duration_s": duration, "exit_when_done": True, "output_dir": str(tmp_path / "bag")}
        node = listener.node_process("composed", params).start()
        stop = threading.Event()
        sent = [0]

        def attack() -> None:
            rogue = listener.publisher("valve_voltage")   # after arming: arming is refused with it
            msg = JointState(name=["servo_valve", "pairing_token"], effort=[100.0, 1.0])
            k = 0
            while not stop.is_set():
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * 1_000_000, 1_000_000_000)
                rogue.publish(msg)
                sent[0] += 1
                k = (k + 1) % samples
                if not k:
                    stop.wait(0.001)

        thread = threading.Thread(target=attack, daemon=True)
        try:
            assert node.wait_for_output("starting lockstep", 180.0), node.output()
            thread.start()
            assert node.wait(timeout=300) == 0, node.output()
        finally:
            stop.set()
            node.stop()
            thread.join(timeout=5.0)
    assert sent[0] > 0
    run = read_run(tmp_path / "bag")
    assert run.complete is True, run.completeness
    offline = simulate(SimulationSettings(ControllerSettings(law="optimal_reaching", period=check_period(1e-3)),
                                          duration_s=duration + 1e-3))
    np.testing.assert_array_equal(run.diagnostics["u_V"], offline.u[:samples])
    np.testing.assert_array_equal(run.joint_state["y_m"], offline.y[:samples])
    with open_bag(tmp_path / "bag") as reader:
        (name,) = [t for t in reader.topics if t.endswith("plant/status")]
        status = json.loads(reader.deserialize(list(reader.messages(topics=[name]))[-1]).data)
    assert status["final"] and status["state"] == "done"
    refused = {k: v for k, v in status["supervisor"]["counters"].items() if k.startswith("refused") and v}
    assert refused == {}, status["supervisor"]
    assert status["supervisor"]["refused_commands"] == {} and status["ignored_commands"] == 0
    assert status["supervisor"]["counters"].get("second_publisher", 0) == 0


# ---------------------------------------------------------------- the per-node hand-off, no ROS
class _UnconfiguredNode:
    """The part of an rclpy node NodeParameters reads before anything is declared."""

    def __init__(self, overrides: dict[str, object]) -> None:
        self._parameter_overrides = overrides

    def add_pre_set_parameters_callback(self, _callback: object) -> None:
        pass

    def has_parameter(self, _name: str) -> bool:
        return False


def test_each_composed_node_tolerates_its_companions_keys_and_nothing_more() -> None:
    """A global -p of the composed process reaches all three nodes: each is told which keys its
    two companions declare (no process-wide table); a key no node has is refused by each."""
    from ehs_ros.nodes import parameters
    from ehs_ros.nodes._params import EMBEDDED, NodeParameters
    from ehs_ros.nodes.composed import companion_processes

    processes = companion_processes()
    own = {"plant": parameters.plant_specs(), "controller": parameters.controller_specs(),
           "recorder": parameters.recorder_specs()}
    given = {"law": 1, "duration_s": 1, "output_dir": 1, "backend.port": 1, "no_such_key": 1}
    unknown = {role: NodeParameters(_UnconfiguredNode(given), specs, processes[role]).unknown()
               for role, specs in own.items()}
    # (nothing is declared on the stand-in: a node's own keys would be declared by then)
    assert unknown["plant"] == ["backend.port", "duration_s", "no_such_key"]   # backend.* is its own: checked
    assert unknown["controller"] == ["law", "no_such_key"]
    assert unknown["recorder"] == ["no_such_key", "output_dir"]
    assert NodeParameters(_UnconfiguredNode(given), own["plant"], EMBEDDED).unknown() == sorted(given)
    for role, process in processes.items():
        assert not process.owned
        assert process.companion_keys == {s.name for other, specs in own.items() if other != role for s in specs}
