"""The recorder node over real DDS: a recorder process, a publisher in this test process.

Each test runs in a ROS domain of its own (distinct random ids, localhost discovery), starts
``python -m ehs_ros.nodes.recorder`` with ``--ros-args -p ...``, waits for it to match the
publisher (subscription count, bounded), publishes JointState messages whose position[0] is a
sequence number plus the two latched settings strings, and reads the bag back with rosbags
and the mcap reader. Counts are exact.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from collections.abc import Callable, Iterator

import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from ehs_ros import topics
from ehs_ros.bag import BagFormatError, header_stamp_ns, read_metadata, repair_bag

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(180)]

ROOT = Path(__file__).resolve().parents[1]
TS = get_typestore(Stores.ROS2_JAZZY)
JS_TOPIC = topics.topic_name("joint_state")
CONTROLLER_SETTINGS = topics.topic_name("controller_settings")
PLANT_SETTINGS = topics.topic_name("plant_settings")
JS_TYPE = topics.topic_type("joint_state")
CONTROLLER_JSON = {"law": "optimal_reaching", "gains": {"k1": 1.5, "k2": 40.0}, "tau_s": 0.001,
                   "derivative": "levant"}
PLANT_JSON = {"backend": "numba", "mode": "lockstep", "parameters_file": "plant_table1.yaml"}
_DOMAINS = random.sample(range(1, 101), 100)  # distinct per test of this module
DISCOVERY_TIMEOUT_S = 30.0
DRAIN_TIMEOUT_S = 30.0
EXIT_TIMEOUT_S = 30.0
RUN_ID = f"{os.getpid()}_{random.randrange(100_000)}"  # other runs of these tests may share a domain
PUBLISHER_NODE = f"test_publisher_{RUN_ID}"
RECORDER_NODE = f"recorder_{RUN_ID}"
PRIVACY_PROBE_S = 0.7  # long enough for localhost participant discovery to show a stranger


def wait_until(condition: Callable[[], bool], timeout_s: float, what: str,
               alive: subprocess.Popen | None = None,
               state: Callable[[], object] | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        seen = f" (last seen: {state()!r})" if state is not None else ""
        if alive is not None and alive.poll() is not None:
            raise AssertionError(
                f"recorder exited with {alive.returncode} while waiting for {what}{seen}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}{seen}")
        time.sleep(0.02)


@pytest.fixture
def domain_id(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> int:
    domain = _DOMAINS.pop()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_LOG_DIR", str(tmp_path / "ros_log"))
    return domain


class Publisher:
    """rclpy publishers in this process, on the contract's topics and QoS."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String

        self._rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(PUBLISHER_NODE, context=self.context)
        self.joint_state = self.node.create_publisher(
            JointState, JS_TOPIC, topics.topic_qos("joint_state"))
        self.settings = {
            name: self.node.create_publisher(String, name, topics.topic_qos(key))
            for name, key in ((CONTROLLER_SETTINGS, "controller_settings"),
                              (PLANT_SETTINGS, "plant_settings"))
        }
        self._msg = JointState(name=["cylinder"], position=[0.0], velocity=[0.0], effort=[0.0])
        self._string = String

    def publish_settings(self) -> None:
        self.settings[CONTROLLER_SETTINGS].publish(self._string(data=json.dumps(CONTROLLER_JSON)))
        self.settings[PLANT_SETTINGS].publish(self._string(data=json.dumps(PLANT_JSON)))

    def wait_for_recorder(self, recorder: subprocess.Popen, bag_dir: Path,
                          names: tuple[str, ...] = (JS_TOPIC, CONTROLLER_SETTINGS,
                                                    PLANT_SETTINGS)) -> None:
        """Both ends matched: our publishers see the recorder's subscriptions, and the recorder
        has registered the topics (it does so once its subscription matched a publisher), so
        no early sample falls into the window where only one side knows the other."""
        publishers = [self.joint_state if n == JS_TOPIC else self.settings[n] for n in names]
        wait_until(lambda: all(p.get_subscription_count() >= 1 for p in publishers),
                   DISCOVERY_TIMEOUT_S, "the recorder's subscriptions", recorder)
        wait_until(lambda: set(names) <= registered_topics(bag_dir), DISCOVERY_TIMEOUT_S,
                   f"metadata.yaml to list {names}", recorder,
                   lambda: sorted(registered_topics(bag_dir)))
        self.assert_private_domain()

    def publish_joint_state(self, seq: int) -> int:
        """Publish sample ``seq`` stamped with the wall clock; returns the stamp (ns)."""
        stamp = time.time_ns()
        msg = self._msg
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        msg.position[0] = float(seq)
        msg.velocity[0] = 0.5 * seq
        msg.effort[0] = -1.0
        self.joint_state.publish(msg)
        return stamp

    def publish_burst(self, count: int, per_ms: int = 20) -> None:
        """``count`` samples at about ``per_ms`` per millisecond (well below the queue depth)."""
        for seq in range(count):
            self.publish_joint_state(seq)
            if seq % per_ms == per_ms - 1:
                time.sleep(0.001)

    def assert_private_domain(self) -> None:
        """Exact counts need a domain of our own: fail clearly if another process shares it."""
        names = set(self.node.get_node_names())
        assert names <= {PUBLISHER_NODE, RECORDER_NODE}, (
            f"ROS domain {os.environ.get('ROS_DOMAIN_ID')} is shared with other nodes: "
            f"{sorted(names)}; rerun (each test picks a random domain)")

    def close(self) -> None:
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)


@pytest.fixture
def publisher(domain_id: int, monkeypatch: pytest.MonkeyPatch) -> Iterator[Publisher]:
    """Publishers in a domain nobody else uses: other test runs on this machine pick random
    domains too, so a domain where a foreign node shows up within a moment is skipped."""
    from ehs_ros.domain_lock import DomainLock

    domain = domain_id
    lock = None
    for _attempt in range(8):
        lock = DomainLock.acquire(domain)   # no ehs-ros run or harness Listener picks it meanwhile
        if lock is None:
            domain = _DOMAINS.pop()
            continue
        pub = Publisher(domain)
        deadline = time.monotonic() + PRIVACY_PROBE_S
        while time.monotonic() < deadline and set(pub.node.get_node_names()) <= {PUBLISHER_NODE}:
            time.sleep(0.05)
        if set(pub.node.get_node_names()) <= {PUBLISHER_NODE}:
            break
        pub.close()
        lock.release()
        domain = _DOMAINS.pop()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))  # the recorder process joins this one
    try:
        yield pub
    finally:
        pub.close()
        if lock is not None:
            lock.release()


@contextmanager
def recorder_process(tmp_path: Path, *params: str) -> Iterator[subprocess.Popen]:
    """The recorder in its own process; killed at the end if a test left it running."""
    args = [sys.executable, "-m", "ehs_ros.nodes.recorder", "--ros-args",
            "-r", f"__node:={RECORDER_NODE}"]
    for param in params:
        args += ["-p", param]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])), PYTHONUNBUFFERED="1")
    log = (tmp_path / "recorder.log").open("wb")
    proc = subprocess.Popen(args, cwd=tmp_path, env=env, stdin=subprocess.DEVNULL,
                            stdout=log, stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=EXIT_TIMEOUT_S)
        log.close()


def log_of(tmp_path: Path) -> str:
    return (tmp_path / "recorder.log").read_text(errors="replace")


def registered_topics(bag_dir: Path) -> set[str]:
    try:
        return {t.topic_metadata.name for t in read_metadata(bag_dir).topics_with_message_count}
    except BagFormatError:
        return set()


def drained(bag_dir: Path, expected: int, proc: subprocess.Popen, publisher: Publisher) -> None:
    """Wait until metadata.yaml counts ``expected`` messages (it is rewritten every second)."""
    try:
        wait_until(lambda: metadata_count(bag_dir) >= expected, DRAIN_TIMEOUT_S,
                   f"metadata.yaml to count {expected} messages", proc,
                   lambda: metadata_count(bag_dir))
    finally:
        publisher.assert_private_domain()


def metadata_count(bag_dir: Path) -> int:
    try:
        return read_metadata(bag_dir).message_count
    except BagFormatError:
        return -1  # not written yet


def stop(proc: subprocess.Popen, sig: int, tmp_path: Path) -> None:
    proc.send_signal(sig)
    try:
        code = proc.wait(timeout=EXIT_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"recorder ignored {sig!r}:\n{log_of(tmp_path)}") from None
    assert code == 0, f"exit code {code} after {sig!r}:\n{log_of(tmp_path)}"


def read_bag(bag_dir: Path) -> tuple[dict[str, list], dict[str, int], int]:
    """Deserialized messages by topic, rosbags' per-topic counts and total."""
    by_topic: dict[str, list] = {}
    with Reader(bag_dir) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        total = reader.message_count
        for connection, _t, raw in reader.messages():
            by_topic.setdefault(connection.topic, []).append(
                TS.deserialize_cdr(raw, connection.msgtype))
    return by_topic, counts, total


def check_complete_bag(bag_dir: Path, samples: int) -> dict[str, list]:
    """Every sample once, in order; metadata.yaml counts equal what rosbags reads."""
    by_topic, counts, total = read_bag(bag_dir)
    assert [m.position[0] for m in by_topic[JS_TOPIC]] == [float(s) for s in range(samples)]
    assert counts[JS_TOPIC] == samples
    metadata = read_metadata(bag_dir)
    assert {t.topic_metadata.name: t.message_count
            for t in metadata.topics_with_message_count} == counts
    assert metadata.message_count == total == sum(len(v) for v in by_topic.values())
    assert sum(f.message_count for f in metadata.files) == total
    assert [f.path for f in metadata.files] == sorted(
        (p.name for p in bag_dir.glob("*.mcap")), key=lambda n: int(n.rsplit("_", 1)[1][:-5]))
    for info in metadata.files:  # closed properly: summary and statistics present
        with (bag_dir / info.path).open("rb") as stream:
            assert make_reader(stream).get_summary().statistics.message_count == \
                info.message_count
    return by_topic


def test_records_every_message_and_the_settings_then_stops_on_sigint(
        tmp_path: Path, publisher: Publisher) -> None:
    bag_dir = tmp_path / "bag"
    publisher.publish_settings()  # latched before the recorder exists: transient_local
    with recorder_process(tmp_path, f"output_dir:={bag_dir}") as proc:
        publisher.wait_for_recorder(proc, bag_dir)
        publisher.publish_burst(2000)
        drained(bag_dir, 2002, proc, publisher)
        stop(proc, signal.SIGINT, tmp_path)
    by_topic = check_complete_bag(bag_dir, 2000)
    assert [json.loads(m.data) for m in by_topic[CONTROLLER_SETTINGS]] == [CONTROLLER_JSON]
    assert [json.loads(m.data) for m in by_topic[PLANT_SETTINGS]] == [PLANT_JSON]
    custom = read_metadata(bag_dir).custom_data
    assert custom["controller.law"] == "optimal_reaching"
    assert json.loads(custom["controller.gains"]) == {"k1": 1.5, "k2": 40.0}
    assert custom["controller.tau_s"] == "0.001"
    assert custom["controller.derivative"] == "levant"
    assert custom["plant.parameters_file"] == "plant_table1.yaml"
    assert custom["plant.mode"] == "lockstep"
    import ehs_ros
    assert custom["ehs_ros.version"] == ehs_ros.__version__
    # offered QoS as the publishers offered it; rosbag2's times: publish_time the DDS source
    # timestamp (taken when the publisher wrote the message, after its header stamp was set),
    # log_time the DDS reception timestamp; the header stamp stays in the message
    topic = next(t.topic_metadata for t in read_metadata(bag_dir).topics_with_message_count
                 if t.topic_metadata.name == CONTROLLER_SETTINGS)
    assert [q.durability for q in topic.offered_qos_profiles] == ["transient_local"]
    assert topic.type_description_hash.startswith("RIHS01_")
    check_rosbag2_times(bag_dir / "bag_0.mcap", by_topic)
    assert "wrote 2002 messages" in log_of(tmp_path)


def check_rosbag2_times(mcap_path: Path, by_topic: dict[str, list]) -> None:
    """publish_time = the DDS source timestamp: taken when the publisher wrote the message,
    after it set the header stamp (both from this machine's clock); log_time = the DDS
    reception timestamp, after it; the header stamp stays in the message."""
    with mcap_path.open("rb") as stream:
        samples = [m for _s, c, m in make_reader(stream).iter_messages() if c.topic == JS_TOPIC]
    assert samples
    assert all(header_stamp_ns(m.data) < m.publish_time <= m.log_time for m in samples)
    assert all(m.log_time - header_stamp_ns(m.data) < 10_000_000_000 for m in samples)
    assert [header_stamp_ns(m.data) for m in samples] == [
        m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in by_topic[JS_TOPIC]]


def test_sigterm_finalizes_the_bag(tmp_path: Path, publisher: Publisher) -> None:
    bag_dir = tmp_path / "term"
    with recorder_process(tmp_path, f"output_dir:={bag_dir}", "executor:=single_threaded") as proc:
        publisher.publish_settings()
        publisher.wait_for_recorder(proc, bag_dir)
        publisher.publish_burst(500)
        drained(bag_dir, 502, proc, publisher)
        stop(proc, signal.SIGTERM, tmp_path)
    by_topic = check_complete_bag(bag_dir, 500)
    check_rosbag2_times(bag_dir / "term_0.mcap", by_topic)     # the same with this executor
    assert read_metadata(bag_dir).custom_data["controller.law"] == "optimal_reaching"


def test_split_by_size_produces_several_files_holding_every_message(
        tmp_path: Path, publisher: Publisher) -> None:
    bag_dir = tmp_path / "split"
    with recorder_process(tmp_path, f"output_dir:={bag_dir}", "max_bag_size_bytes:=20000",
                          f"topics:=['{JS_TOPIC}']") as proc:
        publisher.wait_for_recorder(proc, bag_dir, (JS_TOPIC,))
        publisher.publish_burst(2000)
        drained(bag_dir, 2000, proc, publisher)
        stop(proc, signal.SIGINT, tmp_path)
    check_complete_bag(bag_dir, 2000)
    metadata = read_metadata(bag_dir)
    assert len(metadata.files) >= 5
    assert all(f.message_count > 0 for f in metadata.files)
    assert [t.topic_metadata.name for t in metadata.topics_with_message_count] == [JS_TOPIC]


def test_sigkill_keeps_all_but_the_last_second_and_repair_makes_it_readable(
        tmp_path: Path, publisher: Publisher) -> None:
    bag_dir = tmp_path / "killed"
    stamps: list[int] = []
    with recorder_process(tmp_path, f"output_dir:={bag_dir}") as proc:
        publisher.publish_settings()
        publisher.wait_for_recorder(proc, bag_dir)
        start = time.monotonic()
        seq = 0
        killed_at = 0
        while time.monotonic() - start < 4.0:  # ~1 kHz; SIGKILL at 3 s while still publishing
            stamps.append(publisher.publish_joint_state(seq))
            seq += 1
            if not killed_at and time.monotonic() - start >= 3.0:
                killed_at = time.time_ns()
                proc.send_signal(signal.SIGKILL)
            time.sleep(0.001)
        assert proc.wait(timeout=EXIT_TIMEOUT_S) == -signal.SIGKILL
    stale = read_metadata(bag_dir)  # a killed recording still has metadata.yaml
    files = [bag_dir / f.path for f in stale.files]
    # the mcap reader reads each file up to its last complete chunk
    recovered = []
    for path in files:
        channels: dict[int, str] = {}
        with path.open("rb") as stream:
            try:
                for record in StreamReader(stream, validate_crcs=True).records:
                    if isinstance(record, Channel):
                        channels[record.id] = record.topic
                    elif isinstance(record, Message) and channels[record.channel_id] == JS_TOPIC:
                        recovered.append(TS.deserialize_cdr(record.data, JS_TYPE))
            except Exception:  # noqa: BLE001 - the cut end of the killed file
                pass
    seqs = [m.position[0] for m in recovered]
    assert seqs == [float(s) for s in range(len(seqs))], "not a gap-free prefix"
    published_before_kill = sum(1 for s in stamps if s <= killed_at)
    older_than_1s = sum(1 for s in stamps if s <= killed_at - 1_000_000_000)
    assert older_than_1s <= len(seqs) <= published_before_kill + 50  # lost <= the last ~1 s
    assert stale.message_count <= len(seqs) + 2  # + the two settings strings
    assert stale.message_count >= sum(1 for s in stamps if s <= killed_at - 2_000_000_000)

    report = repair_bag(bag_dir)
    assert not report.files[-1].intact
    by_topic, counts, total = read_bag(bag_dir)
    assert [m.position[0] for m in by_topic[JS_TOPIC]] == seqs
    repaired = read_metadata(bag_dir)
    assert {t.topic_metadata.name: t.message_count
            for t in repaired.topics_with_message_count if t.message_count} == counts
    assert repaired.message_count == total == len(seqs) + 2
    assert repaired.custom_data["plant.parameters_file"] == "plant_table1.yaml"


def test_invalid_parameter_exits_with_an_error_naming_it(tmp_path: Path, domain_id: int) -> None:
    with recorder_process(tmp_path, f"output_dir:={tmp_path / 'x'}",
                          "max_bag_size_bytes:=100") as proc:
        code = proc.wait(timeout=EXIT_TIMEOUT_S)
    assert code == 2
    assert "max_bytes=100" in log_of(tmp_path) and ">= 1024" in log_of(tmp_path)
    assert not (tmp_path / "x").exists()


def test_context_shutdown_closes_the_bag_like_rclpy_default_sigint(
        tmp_path: Path, domain_id: int) -> None:
    """Embedded in another program with rclpy's own signal handling, a SIGINT shuts the context
    down; the recorder closes its bag from the context's on_shutdown callback."""
    import rclpy
    from rclpy.parameter import Parameter

    from ehs_ros.nodes.recorder import Recorder

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = Recorder(context=context, parameter_overrides=[
        Parameter("output_dir", value=str(tmp_path / "embedded"))])
    try:
        rclpy.shutdown(context=context)  # what rclpy's default SIGINT handler does
        bag_file = tmp_path / "embedded" / "embedded_0.mcap"
        with bag_file.open("rb") as stream:
            assert make_reader(stream).get_summary() is not None  # closed: summary written
        assert node.close().message_count == 0  # idempotent
        assert read_metadata(tmp_path / "embedded").custom_data["ehs_ros.version"]
    finally:
        node.destroy_node()


def test_a_topic_outside_topics_yaml_is_recorded_once_its_publisher_appears(
        tmp_path: Path, publisher: Publisher) -> None:
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    bag_dir = tmp_path / "other"
    chatter = publisher.node.create_publisher(String, "/other/chatter", QoSProfile(
        depth=50, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
    with recorder_process(tmp_path, f"output_dir:={bag_dir}", "topics:=['/other/chatter']",
                          "discovery_period_s:=0.2") as proc:
        wait_until(lambda: chatter.get_subscription_count() >= 1, DISCOVERY_TIMEOUT_S,
                   "the recorder to subscribe to /other/chatter", proc)
        wait_until(lambda: "/other/chatter" in registered_topics(bag_dir), DISCOVERY_TIMEOUT_S,
                   "metadata.yaml to list /other/chatter", proc)
        for i in range(30):
            chatter.publish(String(data=f"hello {i}"))
        drained(bag_dir, 30, proc, publisher)
        stop(proc, signal.SIGINT, tmp_path)
    by_topic, counts, total = read_bag(bag_dir)
    assert [m.data for m in by_topic["/other/chatter"]] == [f"hello {i}" for i in range(30)]
    assert counts == {"/other/chatter": 30} and total == 30
    (topic,) = [t.topic_metadata for t in read_metadata(bag_dir).topics_with_message_count]
    assert topic.type == "std_msgs/msg/String"
    assert [q.reliability for q in topic.offered_qos_profiles] == ["reliable"]


# ------------------------------------------------------------------ the loop protocol

class LoopPublishers:
    """Plays plant and controller: every per-step topic, both settings, both statuses."""

    PER_STEP = ("joint_state", "chamber_pressure_a", "chamber_pressure_b", "valve_voltage",
                "diagnostics", "clock")

    def __init__(self, publisher: Publisher) -> None:
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import FluidPressure, JointState
        from std_msgs.msg import String

        from ehs_ros.loop.step_diagnostics import StepDiagnosticsEncoder

        node = publisher.node
        self.node = node
        self.pubs = {key: node.create_publisher(topics.message_class(topics.topic_type(key)),
                                                topics.topic_name(key), topics.topic_qos(key))
                     for key in self.PER_STEP + ("plant_status", "controller_status") if key != "joint_state"}
        self.pubs["joint_state"] = publisher.joint_state     # one publisher per topic (two: not complete)
        self.settings = publisher.settings
        self.js = JointState(name=["cylinder"], position=[0.0], velocity=[0.0], effort=[0.0])
        self.valve = JointState(name=["servo_valve"], position=[], velocity=[], effort=[0.0])
        self.pressure = FluidPressure()
        self.clock = Clock()
        self.diag = StepDiagnosticsEncoder(("t_s", "e_m", "u_V"))   # stamped like the controller's
        self.string = String
        self.progress: list[dict] = []
        spec = topics.topic("recorder_progress")
        self.progress_sub = node.create_subscription(
            String, spec.name, lambda m: self.progress.append(json.loads(m.data)),
            topics.topic_qos("recorder_progress"))
        self.counts = {key: 0 for key in self.PER_STEP}

    def spin_for(self, seconds: float) -> None:
        import rclpy

        deadline = time.monotonic() + seconds
        executor = rclpy.executors.SingleThreadedExecutor(context=self.node.context)
        executor.add_node(self.node)
        try:
            while time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.01)
        finally:
            executor.remove_node(self.node)

    def wait_progress(self, condition: Callable[[dict], bool], what: str, proc: subprocess.Popen) -> dict:
        deadline = time.monotonic() + DISCOVERY_TIMEOUT_S
        while time.monotonic() < deadline:
            self.spin_for(0.05)
            if self.progress and condition(self.progress[-1]):
                return self.progress[-1]
            if proc.poll() is not None:
                break
        raise AssertionError(f"no progress with {what}; last: {self.progress[-1:]!r}")

    def publish_sample(self, k: int, tau_ns: int, keys=PER_STEP) -> None:
        sec, nanosec = divmod(k * tau_ns, 1_000_000_000)
        for key in keys:
            if key == "diagnostics":
                msg = self.diag.encode(k * tau_ns, (k * tau_ns * 1e-9, 0.0, 0.0))
            elif key == "clock":
                self.clock.clock.sec, self.clock.clock.nanosec = sec, nanosec
                msg = self.clock
            else:
                msg = {"joint_state": self.js, "valve_voltage": self.valve}.get(key, self.pressure)
                msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
            self.pubs[key].publish(msg)
            self.counts[key] += 1

    def publish_paced(self, ks, tau_ns: int, proc: subprocess.Popen, window: int = 50, keys=PER_STEP) -> None:
        """Publish samples like the lockstep plant: k only while k*tau - through_ns <= window*tau
        (docs/loop_protocol.md), so no queue (/clock: depth 100) can overflow whatever the load."""
        for k in ks:
            deadline = time.monotonic() + DISCOVERY_TIMEOUT_S
            while True:
                through = self.progress[-1]["through_ns"] if self.progress else None
                if (k - window) * tau_ns <= (-tau_ns if through is None else through):
                    break
                assert time.monotonic() < deadline and proc.poll() is None, (
                    f"the recorder's watermark stays at {through} (sample {k})")
                self.spin_for(0.002)
            self.publish_sample(k, tau_ns, keys)

    def publish_settings(self, controller: dict, plant: dict) -> None:
        self.settings[CONTROLLER_SETTINGS].publish(self.string(data=json.dumps(controller)))
        self.settings[PLANT_SETTINGS].publish(self.string(data=json.dumps(plant)))

    def publish_statuses(self) -> None:
        plant = {topics.topic_name(k): self.counts[k] for k in
                 ("joint_state", "chamber_pressure_a", "chamber_pressure_b", "clock")}
        controller = {topics.topic_name(k): self.counts[k] for k in ("valve_voltage", "diagnostics")}
        self.pubs["plant_status"].publish(self.string(data=json.dumps(
            {"node": "/plant", "published": plant, "final": True})))
        self.pubs["controller_status"].publish(self.string(data=json.dumps(
            {"node": "/controller", "identity": "/controller#abc", "published": controller,
             "final": True})))


def test_progress_watermark_completeness_and_settings_history(tmp_path: Path, publisher: Publisher) -> None:
    tau = 1_000_000
    loop = LoopPublishers(publisher)
    bag_dir = tmp_path / "loop"
    with recorder_process(tmp_path, f"output_dir:={bag_dir}") as proc:
        first = loop.wait_progress(lambda p: True, "any progress", proc)
        assert first["node"] == f"/{RECORDER_NODE}"
        plant_json = {"mode": "lockstep", "tau_s": 1e-3, "samples": 260}
        revision0 = {**CONTROLLER_JSON, "revision": 0, "effective_after_stamp_ns": None}
        loop.publish_settings(revision0, plant_json)
        ready = loop.wait_progress(lambda p: p["ready"], "ready", proc)
        assert ready["missing"] == [] and ready["through_ns"] is None
        loop.spin_for(0.3)   # the recorder's own subscriptions matched ours too (both ends)
        loop.publish_paced(range(200), tau, proc)
        at = loop.wait_progress(lambda p: p["through_ns"] == 199 * tau, "through_ns = 199 ms", proc)
        assert at["written"][JS_TOPIC] == 200
        revision1 = {**CONTROLLER_JSON, "law": "levant", "revision": 1, "effective_after_stamp_ns": 199 * tau}
        loop.settings[CONTROLLER_SETTINGS].publish(loop.string(data=json.dumps(revision1)))
        # diagnostics lose samples 200..209: the watermark stops at 199 ms, the rest goes on
        # (not paced: the watermark stays at 199 ms; 60 samples fit every queue)
        for k in range(200, 260):
            keys = LoopPublishers.PER_STEP if not 200 <= k <= 209 else tuple(
                x for x in LoopPublishers.PER_STEP if x != "diagnostics")
            loop.publish_sample(k, tau, keys)
            if k % 10 == 9:
                time.sleep(0.005)
        loop.counts["diagnostics"] += 10     # "published" by the controller, lost on the way
        loop.wait_progress(lambda p: p["written"][JS_TOPIC] == 260, "260 joint states written", proc)
        assert loop.progress[-1]["through_ns"] == 199 * tau
        loop.publish_statuses()
        loop.spin_for(0.5)
        publisher.assert_private_domain()
        stop(proc, signal.SIGINT, tmp_path)
    metadata = read_metadata(bag_dir)
    names = {t.topic_metadata.name for t in metadata.topics_with_message_count}
    assert topics.topic_name("recorder_progress") not in names        # its own topic: never recorded
    assert topics.topic_name("plant_status") in names
    record = json.loads(metadata.custom_data["ehs_ros.completeness"])
    assert record["complete"] is False
    diag = record["topics"][topics.topic_name("diagnostics")]
    assert diag["missing_ranges"] == [[200 * tau, 209 * tau]]
    assert diag["published"] == 260 and diag["written"] == 250
    for key in ("joint_state", "chamber_pressure_a", "chamber_pressure_b", "valve_voltage", "clock"):
        entry = record["topics"][topics.topic_name(key)]
        assert entry["published"] == entry["written"] == 260 and entry["missing_ranges"] == [], key
    history = json.loads(metadata.custom_data["controller.settings_history"])
    assert history == [revision0, revision1]
    assert "BAG INCOMPLETE" in log_of(tmp_path)

    from ehs_ros.runs import read_run

    run = read_run(bag_dir)
    assert run.complete is False
    assert run.completeness["topics"][topics.topic_name("diagnostics")]["missing_ranges"] == [[200 * tau, 209 * tau]]
    assert run.settings_history == [revision0, revision1]
    assert run.completeness_summary().startswith("INCOMPLETE")


def test_a_bag_without_a_completeness_record_reads_as_unknown(tmp_path: Path) -> None:
    from ehs_ros.bag import BagWriter
    from ehs_ros.runs import read_run

    with BagWriter(tmp_path / "old"):
        pass
    run = read_run(tmp_path / "old")
    assert run.complete is None and run.completeness is None
    assert run.completeness_summary().startswith("unknown")


def test_the_recorder_drains_after_sigint_until_the_final_statuses(tmp_path: Path,
                                                                   publisher: Publisher) -> None:
    """Messages published after the recorder's SIGINT, before the final statuses, are kept:
    it closes the bag only once both statuses are final (and nothing arrives for a moment)."""
    tau = 1_000_000
    loop = LoopPublishers(publisher)
    bag_dir = tmp_path / "drain"
    with recorder_process(tmp_path, f"output_dir:={bag_dir}", "drain_timeout_s:=60") as proc:
        loop.publish_settings(CONTROLLER_JSON, {"mode": "lockstep", "tau_s": 1e-3})
        loop.wait_progress(lambda p: p["ready"], "ready", proc)
        loop.spin_for(0.3)
        loop.publish_paced(range(100), tau, proc)
        loop.wait_progress(lambda p: p["through_ns"] == 99 * tau, "through_ns = 99 ms", proc)
        proc.send_signal(signal.SIGINT)
        loop.publish_paced(range(100, 400), tau, proc)   # the tail, after the stop request
        assert proc.poll() is None, "the recorder closed before the final statuses"
        loop.publish_statuses()
        code = proc.wait(timeout=EXIT_TIMEOUT_S)
    assert code == 0, log_of(tmp_path)
    record = json.loads(read_metadata(bag_dir).custom_data["ehs_ros.completeness"])
    assert record["complete"] is True, record["problems"]
    assert record["topics"][JS_TOPIC]["written"] == 400
    assert record["through_ns"] == 399 * tau


def test_without_final_statuses_the_drain_is_bounded(tmp_path: Path, publisher: Publisher) -> None:
    loop = LoopPublishers(publisher)
    bag_dir = tmp_path / "bounded"
    with recorder_process(tmp_path, f"output_dir:={bag_dir}", "drain_timeout_s:=1.0") as proc:
        loop.publish_settings(CONTROLLER_JSON, {"mode": "lockstep", "tau_s": 1e-3})
        loop.wait_progress(lambda p: p["ready"], "ready", proc)
        loop.pubs["plant_status"].publish(loop.string(data=json.dumps(
            {"node": "/plant", "published": {JS_TOPIC: 0}, "final": False})))
        loop.spin_for(0.5)
        stop(proc, signal.SIGINT, tmp_path)      # ends within EXIT_TIMEOUT_S despite no final status
    assert "stopped before draining" in log_of(tmp_path)
    assert json.loads(read_metadata(bag_dir).custom_data["ehs_ros.completeness"])["complete"] is False
