"""The replay node over real DDS: a replay process, the project's recorder process, and a
probe (an rclpy node in this process) on a private ROS domain per test.

Timing is asserted loosely (the machine is busy): never early against the recorded schedule,
spans compared from the receive times, no wall-clock durations.
"""

from __future__ import annotations

import os
import random
import threading
import time
from pathlib import Path
from typing import Any
from collections.abc import Mapping, Sequence

import numpy as np
import pytest

from _bags import (
    JS_TOPIC,
    STRING_TOPIC,
    T0,
    TS,
    joint_state_cdr,
    schedule,
    seq_of,
    write_project_bag,
    write_rosbags,
    write_rosbags_split,
)
from ehs_ros.bag.reader import open_bag
from ehs_ros.nodes._harness import NodeProcess, random_domain_id

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(240)]

MS = 1_000_000
UNIQUE = f"{os.getpid()}_{random.randrange(16 ** 6):06x}"
REPLAY_NODE = f"replay_{UNIQUE}"
TIMEOUT_S = 60.0


class Probe:
    """Subscriptions (raw) and service/parameter clients of the replay node, in this process,
    on a ROS domain where no other node is seen."""

    def __init__(self, topics: Sequence[str], clock: bool = False) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String

        for _ in range(8):
            self.domain_id = random_domain_id()
            self.context = Context()
            rclpy.init(context=self.context, domain_id=self.domain_id,
                       signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
            self.node = rclpy.create_node(f"probe_{UNIQUE}", context=self.context)
            time.sleep(0.7)
            others = [n for n, _ in self.node.get_node_names_and_namespaces() if n != self.node.get_name()]
            if not others:
                break
            self.node.destroy_node()
            rclpy.try_shutdown(context=self.context)
        else:
            raise RuntimeError("no free ROS domain")
        self.received: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}  # (publish ns, CDR)
        self.clock: list[tuple[int, int]] = []
        qos = QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        best = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
        types = {JS_TOPIC: JointState}
        self.subscriptions = {}
        for topic in topics:
            cls = types.get(topic, String)
            rows = self.received[topic]
            def on_message(data, info, rows=rows):
                # the DDS source timestamp: when the replay published it (robust to a slow probe)
                rows.append((info["source_timestamp"], data))
            self.subscriptions[topic] = self.node.create_subscription(
                cls, topic, on_message, qos, raw=True)   # reliable: a best_effort publisher would not match
        if clock:
            self.node.create_subscription(
                Clock, "/clock", lambda m: self.clock.append((time.time_ns(), m.clock.sec * 10**9 + m.clock.nanosec)),
                best)
        self._clients: dict[str, Any] = {}
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def replay(self, bag: Path, *params: str, ros_args: Sequence[str] = ()) -> NodeProcess:
        parameters = {"bag": str(bag)}
        for p in params:
            name, value = p.split(":=", 1)
            parameters[name] = value
        process = NodeProcess("replay", None, self.domain_id,
                              extra_ros_args=["-r", f"__node:={REPLAY_NODE}", *ros_args])
        process.command += [arg for name, value in parameters.items() for arg in ("-p", f"{name}:={value}")]
        return process

    def seqs(self, topic: str = JS_TOPIC) -> list[int]:
        return [seq_of(data) for _, data in self.received[topic]]

    def wait_until(self, predicate, timeout: float = TIMEOUT_S, what: str = "", process=None) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}" +
                                     (f"\n--- replay output:\n{process.output()}" if process else ""))
            time.sleep(0.02)

    def wait_matched(self, topics: Sequence[str], process: NodeProcess,
                     subscribers: Mapping[str, int] | None = None) -> None:
        """Both sides of the match: our readers see the replay's writers, and the replay's
        writers have matched ``subscribers`` readers per topic (default: ours, one each; the
        two sides match independently, and a message sent before its writer matched a reader
        never reaches that reader)."""
        import json

        self.wait_until(lambda: all(self.subscriptions[t].get_publisher_count() for t in topics),
                        what=f"publishers of {topics}", process=process)
        wanted = {**{t: 1 for t in topics}, **(subscribers or {})}
        seen: dict[str, int] = {}

        def writers_matched() -> bool:
            seen.update(json.loads(self.call("subscribers").message))
            return all(seen.get(t, 0) >= n for t, n in wanted.items())

        self.wait_until(writers_matched, what=f"the replay's publishers to match {wanted} (seen {seen})",
                        process=process)

    def call(self, service: str, timeout: float = 30.0) -> Any:
        from std_srvs.srv import Trigger

        name = f"/{REPLAY_NODE}/{service}"
        client = self._clients.get(name)
        if client is None:
            client = self._clients[name] = self.node.create_client(Trigger, name)
        assert client.wait_for_service(timeout_sec=timeout), f"no service {name}"
        # A request sent before the server has matched our response reader can lose its answer
        # (a known rmw race): an idempotent request is sent again; play_next never is.
        attempts = 1 if service == "play_next" else 3
        for attempt in range(attempts):
            future = client.call_async(Trigger.Request())
            deadline = time.monotonic() + (timeout if attempt == attempts - 1 else 10.0)
            while not future.done() and time.monotonic() < deadline:
                time.sleep(0.01)
            if future.done():
                return future.result()
            client.remove_pending_request(future)
        raise AssertionError(f"{name}: no answer")

    def set_parameter(self, name: str, value: float, timeout: float = 30.0) -> Any:
        return self.set_parameters({name: value}, timeout)[0]

    def set_parameters(self, values: Mapping[str, float], timeout: float = 30.0) -> list[Any]:
        """One set_parameters request (as ``ros2 param load`` sends a file's values); the results."""
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        service = f"/{REPLAY_NODE}/set_parameters"
        client = self._clients.get(service)
        if client is None:
            client = self._clients[service] = self.node.create_client(SetParameters, service)
        assert client.wait_for_service(timeout_sec=timeout)
        request = SetParameters.Request(parameters=[Parameter(name=name, value=ParameterValue(
            type=ParameterType.PARAMETER_DOUBLE, double_value=float(value))) for name, value in values.items()])
        for attempt in range(3):   # idempotent: sent again if the answer was lost (see call)
            future = client.call_async(request)
            deadline = time.monotonic() + (timeout if attempt == 2 else 10.0)
            while not future.done() and time.monotonic() < deadline:
                time.sleep(0.01)
            if future.done():
                return list(future.result().results)
            client.remove_pending_request(future)
        raise AssertionError(f"{service}: no answer")

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self._thread.join(5)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def probe_factory():
    probes = []

    def make(topics=(JS_TOPIC, STRING_TOPIC), clock=False) -> Probe:
        probes.append(Probe(topics, clock))
        return probes[-1]
    yield make
    for p in probes:
        p.close()


def finish(process: NodeProcess, timeout: float = TIMEOUT_S, expect_code: int = 0) -> str:
    try:
        code = process.wait(timeout)
    except Exception:
        process.stop()
        raise AssertionError(f"replay did not end:\n{process.output()}") from None
    output = process.output()
    assert code == expect_code, output
    assert "Traceback" not in output, output
    return output


def recorded_messages(bag_dir: Path) -> list[tuple[str, int, bytes]]:
    with open_bag(bag_dir) as bag:
        return [(m.topic, m.log_time_ns, m.data) for m in bag.messages()]


# ---------------------------------------------------------------- tests
def test_record_replay_rerecord_gives_the_same_messages_in_order_on_schedule(tmp_path, probe_factory):
    """A bag as the recorder writes it is replayed into the project's recorder node: the
    re-recorded bag holds the same CDR bytes in the same order, never early, close in time."""
    source = write_project_bag(tmp_path / "source", schedule(1000, period_ns=MS, every_string=50))
    original = recorded_messages(source)
    probe = probe_factory(topics=(JS_TOPIC,))
    out = tmp_path / "rerecorded"
    recorder = NodeProcess("recorder", {"output_dir": str(out), "topics": f"['{JS_TOPIC}', '{STRING_TOPIC}']",
                                        "queue_depth": 5000}, probe.domain_id,
                           extra_ros_args=["-r", f"__node:=recorder_{UNIQUE}"])
    replay = probe.replay(source, "start_paused:=true", "quiet:=true")
    with recorder, replay:
        # the recorder registers a topic in metadata.yaml once it matched its publisher
        from ehs_ros.bag import read_metadata

        def registered() -> set[str]:
            try:
                return {t.topic_metadata.name for t in read_metadata(out).topics_with_message_count}
            except Exception:
                return set()
        probe.wait_until(lambda: registered() >= {JS_TOPIC, STRING_TOPIC}, what="the recorder to match",
                         process=replay)
        probe.wait_matched([JS_TOPIC], replay, {JS_TOPIC: 2, STRING_TOPIC: 1})   # + the recorder's
        assert probe.call("is_paused").success
        assert probe.call("resume").success
        finish(replay)
        probe.wait_until(lambda: len(probe.received[JS_TOPIC]) >= 1000, what="all joint states")
        time.sleep(1.5)                        # metadata/flush period of the recorder
        assert recorder.stop() == 0, recorder.output()
    again = recorded_messages(out)
    assert [t for t, _, _ in again] == [t for t, _, _ in original]
    for (_, _, sent), (_, _, got) in zip(original, again):
        # the same bytes; DDS pads a payload to a multiple of 4 with zeros
        assert got[:len(sent)] == sent and got[len(sent):] == bytes(len(got) - len(sent)) and \
            len(got) - len(sent) < 4, (sent, got)
    # never early: the replay's publish times (DDS source timestamps seen by the probe)
    sent = np.array([t for topic, t, _ in original if topic == JS_TOPIC], dtype=np.int64)
    published = np.array([t for t, _ in probe.received[JS_TOPIC]], dtype=np.int64)
    assert probe.seqs() == list(range(1000))
    early = (published - published[0]) - (sent - sent[0])
    assert early.min() > -1 * MS, f"a message went out {-early.min()} ns before its recorded time"
    # close in time at the recorder (its receive times, offset removed)
    lag = np.array([(b - again[0][1]) - (a - original[0][1]) for (_, a, _), (_, b, _) in zip(original, again)])
    assert np.median(np.abs(lag - np.median(lag))) < 20 * MS, np.percentile(lag, [1, 50, 99])


def test_rate_offset_and_topic_filter(tmp_path, probe_factory):
    source = write_project_bag(tmp_path / "source", schedule(1000, period_ns=MS))
    probe = probe_factory()
    replay = probe.replay(source, "rate:=2.0", "start_offset_s:=0.5", f"topics:=['{JS_TOPIC}']",
                          "delay_s:=0.3", "start_paused:=true", "quiet:=true")
    with replay:
        probe.wait_matched([JS_TOPIC], replay)
        probe.call("resume")
        finish(replay)
        probe.wait_until(lambda: len(probe.received[JS_TOPIC]) >= 500, what="500 joint states")
    assert probe.seqs() == list(range(500, 1000))
    assert probe.received[STRING_TOPIC] == []
    published = np.array([t for t, _ in probe.received[JS_TOPIC]], dtype=float)
    # publish time per bag time over windows of 250 messages (0.25 s of bag): 0.5 at rate 2,
    # robust to a stall of the busy machine in a few of them
    ratio = (published[250:] - published[:-250]) / (250 * MS)
    assert 0.35 < np.median(ratio) < 0.75, np.percentile(ratio, [5, 50, 95])


def test_loop_and_stop_service(tmp_path, probe_factory):
    source = write_project_bag(tmp_path / "source", schedule(50, period_ns=2 * MS, every_string=0))
    probe = probe_factory(topics=(JS_TOPIC,))
    replay = probe.replay(source, "loop:=true", "start_paused:=true", "quiet:=true")
    with replay:
        probe.wait_matched([JS_TOPIC], replay)
        probe.call("resume")
        probe.wait_until(lambda: len(probe.received[JS_TOPIC]) >= 130, what="three loops", process=replay)
        assert probe.call("stop").success
        finish(replay)
    seqs = probe.seqs()
    assert seqs[:130] == (list(range(50)) * 3)[:130]


def test_pause_resume_play_next_seek_and_clock(tmp_path, probe_factory):
    source = write_project_bag(tmp_path / "source", schedule(1000, period_ns=MS, every_string=0))
    probe = probe_factory(topics=(JS_TOPIC,), clock=True)
    replay = probe.replay(source, "start_paused:=true", "clock:=50.0", "quiet:=true")
    with replay:
        probe.wait_matched([JS_TOPIC], replay)
        assert probe.call("is_paused").success
        assert probe.call("play_next").success
        probe.wait_until(lambda: probe.seqs() == [0], what="the first message")
        result = probe.set_parameter("seek_s", 0.5)
        assert result.successful, result.reason
        assert probe.call("play_next").success
        probe.wait_until(lambda: probe.seqs() == [0, 500], what="the message at 0.5 s")
        probe.wait_until(lambda: len(probe.clock) >= 5, what="/clock while paused")
        time.sleep(0.2)
        paused_clock = {c for _, c in probe.clock[-3:]}
        assert paused_clock == {T0 + 500 * MS}, paused_clock     # frozen at the step
        assert probe.set_parameter("rate", 4.0).successful                     # set_rate
        refused = probe.set_parameter("rate", -1.0)
        assert not refused.successful and "rate" in refused.reason, refused
        assert not probe.call("resume").message.startswith("already")
        assert not probe.call("is_paused").success
        assert not probe.call("play_next").success               # not paused
        finish(replay)
        probe.wait_until(lambda: len(probe.seqs()) >= 501, what="the rest")
    assert probe.seqs() == [0] + list(range(500, 1000))
    clocks = [c for _, c in probe.clock]
    assert clocks == sorted(clocks)
    assert clocks[0] == T0 and T0 + 900 * MS <= clocks[-1] <= T0 + 999 * MS


def test_a_parameter_load_with_the_values_in_use_neither_seeks_nor_re_anchors(tmp_path, probe_factory):
    """`ros2 param load /replay` (a dump: every settable parameter at its value in use) must not
    seek back to seek_s; only a change of seek_s seeks."""
    source = write_project_bag(tmp_path / "source", schedule(1000, period_ns=MS, every_string=0))
    probe = probe_factory(topics=(JS_TOPIC,))
    replay = probe.replay(source, "start_paused:=true", "quiet:=true")
    with replay:
        probe.wait_matched([JS_TOPIC], replay)
        assert probe.set_parameter("seek_s", 0.5).successful
        assert probe.call("play_next").success
        assert probe.call("play_next").success
        probe.wait_until(lambda: len(probe.seqs()) >= 2, what="two messages after the seek")
        results = probe.set_parameters({"rate": 1.0, "seek_s": 0.5})      # the values in use
        assert all(r.successful for r in results), [r.reason for r in results]
        assert probe.call("play_next").success
        probe.wait_until(lambda: len(probe.seqs()) >= 3, what="the next message")
        assert probe.seqs() == [500, 501, 502]                           # not 500 again
        assert probe.set_parameter("seek_s", 0.25).successful             # a change seeks
        assert probe.call("play_next").success
        probe.wait_until(lambda: len(probe.seqs()) >= 4, what="the message at 0.25 s")
        assert probe.seqs() == [500, 501, 502, 250]
        assert probe.call("seek").success                                 # the service seeks again
        assert probe.call("play_next").success
        probe.wait_until(lambda: len(probe.seqs()) >= 5, what="the message at 0.25 s again")
        assert probe.seqs() == [500, 501, 502, 250, 250]
        assert probe.call("stop").success
        finish(replay)


@pytest.mark.parametrize("kind", ["rosbags-v8-sqlite3", "rosbags-v9-mcap-split", "rosbags-v9-zstd-message"])
def test_third_party_bags_replay_with_qos_overrides_and_remapping(tmp_path, probe_factory, kind):
    messages = schedule(100, period_ns=5 * MS, every_string=10)
    if kind == "rosbags-v8-sqlite3":
        source = write_rosbags(tmp_path / "bag", messages, version=8, storage="sqlite3")
    elif kind == "rosbags-v9-mcap-split":
        source = write_rosbags_split(tmp_path / "bag", messages, parts=3)
    else:
        source = write_rosbags(tmp_path / "bag", messages, compression="message")
    overrides = tmp_path / "qos.yaml"
    overrides.write_text(f"{JS_TOPIC}:\n  reliability: reliable\n  depth: 1000\n")
    probe = probe_factory(topics=(JS_TOPIC, "/remapped"))
    replay = probe.replay(source, f"qos_profile_overrides_path:={overrides}", "start_paused:=true",
                          ros_args=["-r", f"{STRING_TOPIC}:=/remapped"])
    with replay:
        probe.wait_matched([JS_TOPIC, "/remapped"], replay)
        probe.call("resume")
        output = finish(replay)
        probe.wait_until(lambda: len(probe.received[JS_TOPIC]) >= 100 and len(probe.received["/remapped"]) >= 1,
                         what="the messages")
    assert probe.seqs() == list(range(100))
    # /chatter is latched (transient_local) in the bag: the probe, volatile, gets all 10 live
    probe.wait_until(lambda: len(probe.received["/remapped"]) >= 10, what="the strings")
    assert [TS.deserialize_cdr(d, "std_msgs/msg/String").data for _, d in probe.received["/remapped"]] == \
        [f"msg {k}" for k in range(0, 100, 10)]
    assert "reliable/volatile/depth 1000" in output, output      # the override applied
    assert "/0.495 s" in output and "msg/s" in output             # progress lines (bag time / length)


def test_unknown_type_is_skipped_with_one_message(tmp_path, probe_factory):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg("float64 pressure_pa\nstring label", "acme_msgs/msg/Gauge"))
    path = tmp_path / "bag"
    with Writer(path, version=9) as writer:
        gauge = writer.add_connection("/gauge", "acme_msgs/msg/Gauge", typestore=store)
        js = writer.add_connection(JS_TOPIC, "sensor_msgs/msg/JointState", typestore=store)
        for k in range(20):
            t = T0 + k * 5 * MS
            writer.write(gauge, t, bytes(store.serialize_cdr(
                store.types["acme_msgs/msg/Gauge"](pressure_pa=1.0 * k, label="x"), "acme_msgs/msg/Gauge")))
            writer.write(js, t + 1, joint_state_cdr(k, t))
    probe = probe_factory(topics=(JS_TOPIC,))
    replay = probe.replay(path, "start_paused:=true")
    with replay:
        probe.wait_matched([JS_TOPIC], replay)
        probe.call("resume")
        output = finish(replay, expect_code=1)          # a topic not played: not a silent exit 0
        probe.wait_until(lambda: len(probe.received[JS_TOPIC]) >= 20, what="joint states")
    assert probe.seqs() == list(range(20))
    assert output.count("acme_msgs/msg/Gauge is not installed") == 1, output
    assert "20 messages not delivered: exit 1" in output, output


def test_truncated_bag_is_a_clear_error_and_best_effort_plays_the_readable_part(tmp_path, probe_factory):
    source = write_project_bag(tmp_path / "run", schedule(2000, period_ns=MS // 4, every_string=0),
                               chunk_size_bytes=4096)
    (mcap,) = source.glob("*.mcap")
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    probe = probe_factory(topics=(JS_TOPIC,))
    with probe.replay(source) as replay:
        code = replay.wait(TIMEOUT_S)
        output = replay.output()
    assert code == 2, output
    assert "Traceback" not in output
    (line,) = [text for text in output.splitlines() if "error" in text]
    assert str(mcap) in line and "truncated" in line, output

    replay = probe.replay(source, "best_effort:=true", "start_paused:=true", "quiet:=true")
    with replay:
        probe.wait_matched([JS_TOPIC], replay)
        probe.call("resume")
        output = finish(replay, expect_code=1)          # the unreadable part is counted, exit 1
    assert "best effort" in output and "truncated" in output, output
    assert "UNREADABLE in the bag" in output and "not delivered: exit 1" in output, output
    probe.wait_until(lambda: len(probe.received[JS_TOPIC]) > 0, what="the readable part")
    time.sleep(0.5)
    seqs = probe.seqs()
    assert 0 < len(seqs) < 2000 and seqs == list(range(len(seqs)))


def test_bad_parameters_give_one_line(tmp_path, probe_factory):
    source = write_project_bag(tmp_path / "source", schedule(10))
    probe = probe_factory(topics=(JS_TOPIC,))
    for params, text in ((("rate:=-2.0",), "rate"), (("start_offset_s:=100.0",), "start_offset_s"),
                         (("qos_profile_overrides_path:=/nonexistent.yaml",), "qos_profile_overrides_path")):
        with probe.replay(source, *params) as replay:
            code = replay.wait(TIMEOUT_S)
            output = replay.output()
        assert code == 2 and text in output and "Traceback" not in output, output
    process = NodeProcess("replay", None, probe.domain_id, extra_ros_args=["-r", f"__node:={REPLAY_NODE}"])
    with process:
        assert process.wait(TIMEOUT_S) == 2
        assert "parameter bag is required" in process.output()


def test_cli_front_end_plays_as_fast_as_possible(tmp_path, probe_factory):
    import sys

    source = write_rosbags(tmp_path / "bag", schedule(300, period_ns=10 * MS, every_string=10))
    probe = probe_factory(topics=(JS_TOPIC, STRING_TOPIC))
    overrides = tmp_path / "qos.yaml"
    overrides.write_text(f"{JS_TOPIC}:\n  reliability: reliable\n  depth: 1000\n")
    process = NodeProcess("replay", None, probe.domain_id)
    process.command = [sys.executable, "-m", "ehs_ros.cli", "replay", str(source), "--rate", "0",
                       "--exclude-topics", STRING_TOPIC, "--start-paused", "--node-name", REPLAY_NODE,
                       "--qos-profile-overrides-path", str(overrides)]
    with process:
        probe.wait_matched([JS_TOPIC], process)
        probe.call("resume")
        finish(process)
        probe.wait_until(lambda: len(probe.received[JS_TOPIC]) >= 300, what="300 joint states")
    assert probe.seqs() == list(range(300))
    assert probe.received[STRING_TOPIC] == []
    published = [t for t, _ in probe.received[JS_TOPIC]]
    assert (published[-1] - published[0]) < 0.5 * 2.99e9      # far faster than the 3 s recorded


def test_namespace_plays_one_loop_only_and_a_wrong_one_is_refused(tmp_path, probe_factory):
    # JS_TOPIC (/ehs/plant/joint_state) is the loop of namespace /ehs; /chatter belongs to none
    source = write_project_bag(tmp_path / "source", schedule(200, period_ns=MS))
    probe = probe_factory()
    with probe.replay(source, "namespace:=/rig9") as replay:
        code = replay.wait(TIMEOUT_S)
        output = replay.output()
    assert code == 2 and "no loop in namespace '/rig9'; loops found in: /ehs" in output, output
    assert "Traceback" not in output
    replay = probe.replay(source, "namespace:=/ehs", "rate:=0.0", "start_paused:=true", "quiet:=true")
    with replay:
        probe.wait_matched([JS_TOPIC], replay)
        probe.call("resume")
        finish(replay)
        probe.wait_until(lambda: len(probe.received[JS_TOPIC]) >= 200, what="200 joint states")
    assert probe.seqs() == list(range(200))
    assert probe.received[STRING_TOPIC] == []           # not a topic of the loop


def test_rate_zero_delivers_every_message_to_a_reliable_subscriber_and_strict_counts_the_rest(
        tmp_path, probe_factory):
    """As fast as possible into a reliable subscriber, 3000 messages recorded with depth 10:
    the replay waits for the acknowledgements whenever its history is full, so every message
    arrives (it used to publish faster than the subscriber acknowledged and overwrite messages
    it never got). A topic whose type is
    not installed is not delivered: its count is in the final line, and ``strict`` makes it
    exit 1 (issue 18, case 5)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from _bags import INFINITE

    n = 3000
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg("float64 pressure_pa", "acme_msgs/msg/Gauge"))
    reliable = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE,
                   INFINITE, INFINITE, QosLiveliness.AUTOMATIC, INFINITE, False)
    path = tmp_path / "bag"
    with Writer(path, version=9) as writer:
        gauge = writer.add_connection("/gauge", "acme_msgs/msg/Gauge", typestore=store)
        js = writer.add_connection(JS_TOPIC, "sensor_msgs/msg/JointState", typestore=store,
                                   offered_qos_profiles=[reliable])
        for k in range(n):
            t = T0 + k * MS
            writer.write(js, t, joint_state_cdr(k, t))
            if k % 150 == 0:
                writer.write(gauge, t + 1, bytes(store.serialize_cdr(
                    store.types["acme_msgs/msg/Gauge"](pressure_pa=1.0 * k), "acme_msgs/msg/Gauge")))
    probe = probe_factory(topics=(JS_TOPIC,))
    replay = probe.replay(path, "rate:=0.0", "start_paused:=true", "quiet:=true", "strict:=true")
    with replay:
        probe.wait_matched([JS_TOPIC], replay)
        probe.call("resume")
        code = replay.wait(TIMEOUT_S)
        output = replay.output()
        probe.wait_until(lambda: len(probe.received[JS_TOPIC]) >= n, what=f"{n} joint states", process=replay)
    assert probe.seqs() == list(range(n))
    assert code == 1 and "Traceback" not in output, output
    (line,) = [text for text in output.splitlines() if f"played {n} messages" in text]
    assert f"{n} acknowledged by every matched subscriber" in line, output
    assert "NOT PLAYED (/gauge: 20, type acme_msgs/msg/Gauge not installed)" in line, output
    assert "strict: 20 messages not delivered: exit 1" in line, output
