"""ehs_ros.bag: rosbag2 (Jazzy) bag directories in MCAP, crash safety and repair. No DDS here.

Messages are serialized with rosbags' own Jazzy typestore, so the writer is checked against a
reader it shares no code with; metadata.yaml is compared line by line with the layout
ROS 2 Jazzy's rosbag2 writes.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
import yaml
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from rosbags.rosbag2 import Reader, ReaderError
from rosbags.typesys import Stores, get_typestore

from ehs_ros.bag import (
    BagConfigError,
    BagFormatError,
    BagStateError,
    BagWriter,
    BagWriterOptions,
    FlushPolicy,
    QosDuration,
    QosProfileRecord,
    SplitPolicy,
    TopicMetadata,
    UnknownTopicError,
    header_stamp_ns,
    load_message_definition,
    parse_metadata,
    read_metadata,
    repair_bag,
    serialize_qos_profiles,
    starts_with_header,
)
from ehs_ros.bag.msgdef import share_directory
from ehs_ros.bag.yaml_style import dump

ROOT = Path(__file__).resolve().parents[1]
TS = get_typestore(Stores.ROS2_JAZZY)
JOINT_STATE = "sensor_msgs/msg/JointState"
STRING = "std_msgs/msg/String"
JS_TOPIC = "/ehs/plant/joint_state"
SETTINGS_TOPIC = "/ehs/controller/settings"
T0 = 1_700_000_000_000_000_000  # log times of the synthetic bags (ns since epoch)


def joint_state_cdr(seq: int, stamp_ns: int | None = None) -> bytes:
    """A JointState like the plant's: position[0] carries ``seq``; stamp defaults to T0+seq us."""
    types = TS.types
    stamp_ns = T0 + seq * 1000 if stamp_ns is None else stamp_ns
    msg = types[JOINT_STATE](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                       nanosec=stamp_ns % 10**9),
            frame_id=""),
        name=["cylinder"], position=np.array([float(seq)]), velocity=np.array([0.5]),
        effort=np.array([-1.0]))
    return bytes(TS.serialize_cdr(msg, JOINT_STATE))


def string_cdr(text: str) -> bytes:
    return bytes(TS.serialize_cdr(TS.types[STRING](data=text), STRING))


class FakeClock:
    """Monotonic clock the writer's flush deadlines read; tests move it by hand."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def read_rosbags(bag_dir: Path) -> tuple[dict[str, list], dict[str, int], int]:
    """(messages by topic, deserialized; per-topic counts rosbags reports; total it reports)."""
    by_topic: dict[str, list] = {}
    with Reader(bag_dir) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        total = reader.message_count
        for connection, _timestamp, raw in reader.messages():
            by_topic.setdefault(connection.topic, []).append(
                TS.deserialize_cdr(raw, connection.msgtype))
    return by_topic, counts, total


def stream_messages(path: Path) -> tuple[list, str]:
    """Messages of an .mcap read linearly up to the first unreadable record, and that error."""
    messages, error = [], ""
    with path.open("rb") as stream:
        try:
            for record in StreamReader(stream, validate_crcs=True).records:
                if type(record).__name__ == "Message":
                    messages.append(record)
        except Exception as exc:  # noqa: BLE001 - truncated file: the point of the test
            error = type(exc).__name__
    return messages, error


# -- metadata.yaml and MCAP layout -------------------------------------------------------------


def test_metadata_yaml_has_the_jazzy_layout(tmp_path: Path) -> None:
    qos = QosProfileRecord(history="unknown", depth=0, reliability="reliable",
                           durability="volatile")
    bag_dir = tmp_path / "run"
    with BagWriter(bag_dir, BagWriterOptions(custom_data={"ehs_ros.version": "0.1.0"})) as bag:
        handle = bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE, offered_qos_profiles=(qos,),
                                             type_description_hash="RIHS01_abc"))
        for seq in range(3):
            bag.write(handle, joint_state_cdr(seq), T0 + seq * 1000)
    expected = textwrap.dedent(f"""\
        rosbag2_bagfile_information:
          version: 9
          storage_identifier: mcap
          duration:
            nanoseconds: 2000
          starting_time:
            nanoseconds_since_epoch: {T0}
          message_count: 3
          topics_with_message_count:
            - topic_metadata:
                name: /ehs/plant/joint_state
                type: sensor_msgs/msg/JointState
                serialization_format: cdr
                offered_qos_profiles:
                  - history: unknown
                    depth: 0
                    reliability: reliable
                    durability: volatile
                    deadline:
                      sec: 9223372036
                      nsec: 854775807
                    lifespan:
                      sec: 9223372036
                      nsec: 854775807
                    liveliness: automatic
                    liveliness_lease_duration:
                      sec: 9223372036
                      nsec: 854775807
                    avoid_ros_namespace_conventions: false
                type_description_hash: RIHS01_abc
              message_count: 3
          compression_format: ""
          compression_mode: ""
          relative_file_paths:
            - run_0.mcap
          files:
            - path: run_0.mcap
              starting_time:
                nanoseconds_since_epoch: {T0}
              duration:
                nanoseconds: 2000
              message_count: 3
          custom_data:
            ehs_ros.version: 0.1.0
          ros_distro: jazzy""")
    assert (bag_dir / "metadata.yaml").read_text() == expected
    assert sorted(p.name for p in bag_dir.iterdir()) == ["metadata.yaml", "run_0.mcap"]


def test_empty_bag_metadata_matches_rosbag2_defaults(tmp_path: Path) -> None:
    with BagWriter(tmp_path / "empty"):
        pass
    text = (tmp_path / "empty" / "metadata.yaml").read_text()
    assert "nanoseconds_since_epoch: 9223372036854775807" in text  # no message: max()
    assert "  topics_with_message_count: []\n" in text
    assert "  custom_data: ~\n" in text  # rosbag2's empty map is a null node
    with Reader(tmp_path / "empty") as reader:
        assert reader.message_count == 0


def test_mcap_file_has_the_rosbag2_profile_schema_and_channel_metadata(tmp_path: Path) -> None:
    qos = (QosProfileRecord(history="keep_last", depth=1000, deadline=QosDuration(0, 0)),)
    with BagWriter(tmp_path / "b") as bag:
        handle = bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE, offered_qos_profiles=qos,
                                             type_description_hash="RIHS01_x"))
        bag.write(handle, joint_state_cdr(0), T0)
    with (tmp_path / "b" / "b_0.mcap").open("rb") as stream:
        reader = make_reader(stream)
        header, summary = reader.get_header(), reader.get_summary()
        rosbag2_records = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
    assert header.profile == "ros2"
    (schema,) = summary.schemas.values()
    (channel,) = summary.channels.values()
    assert (schema.name, schema.encoding) == (JOINT_STATE, "ros2msg")
    assert channel.message_encoding == "cdr" and channel.topic == JS_TOPIC
    assert channel.metadata == {"offered_qos_profiles": serialize_qos_profiles(qos),
                                "topic_type_hash": "RIHS01_x"}
    assert channel.metadata["offered_qos_profiles"] == textwrap.dedent("""\
        - history: keep_last
          depth: 1000
          reliability: reliable
          durability: volatile
          deadline:
            sec: 0
            nsec: 0
          lifespan:
            sec: 9223372036
            nsec: 854775807
          liveliness: automatic
          liveliness_lease_duration:
            sec: 9223372036
            nsec: 854775807
          avoid_ros_namespace_conventions: false""")
    assert summary.statistics.message_count == 1 and summary.chunk_indexes
    # one record at open, one at close, as rosbag2's update_metadata() writes them
    assert len(rosbag2_records) == 2
    final = yaml.safe_load(rosbag2_records[-1].metadata["serialized_metadata"])
    assert final["message_count"] == 1 and final["version"] == 9


def test_schema_is_the_rosbag2_concatenated_definition() -> None:
    def msg(pkg: str, name: str) -> str:
        return (share_directory(pkg) / "msg" / f"{name}.msg").read_text()

    sep = "=" * 80
    expected = (msg("sensor_msgs", "JointState")
                + f"\n{sep}\nMSG: std_msgs/Header\n" + msg("std_msgs", "Header")
                + f"\n{sep}\nMSG: builtin_interfaces/Time\n" + msg("builtin_interfaces", "Time"))
    definition = load_message_definition(JOINT_STATE)
    assert definition.text == expected
    assert definition.encoding == "ros2msg"
    assert definition.type_description_hash.startswith("RIHS01_")
    # unqualified field types resolve in the message's own package, sorted, each once
    multi = load_message_definition("std_msgs/msg/Float64MultiArray").text
    assert [line for line in multi.splitlines() if line.startswith("MSG: ")] == [
        "MSG: std_msgs/MultiArrayLayout", "MSG: std_msgs/MultiArrayDimension"]


def test_header_stamp_is_read_from_cdr_without_deserializing() -> None:
    assert starts_with_header(JOINT_STATE) and starts_with_header("sensor_msgs/msg/FluidPressure")
    assert not starts_with_header(STRING) and not starts_with_header("rosgraph_msgs/msg/Clock")
    stamp = 1_234_567_890_123_456_789
    assert header_stamp_ns(joint_state_cdr(7, stamp_ns=stamp)) == stamp
    assert header_stamp_ns(b"\x00\x01\x00\x00") is None  # too short
    assert header_stamp_ns(b"\x00\x09" + bytes(10)) is None  # not CDR


def test_yaml_style_quotes_what_would_not_read_back_as_the_same_string() -> None:
    values = ["plain", "1.0", "yes", "null", "~", "", "a: b", "#x", '{"k": [1, 2]}', "two\nlines",
              "tab\there", "ünïcödé", " lead", "-1", "2026-01-01", "true", "/ehs/plant/x"]
    text = dump({"custom_data": {f"k{i}": v for i, v in enumerate(values)}})
    assert yaml.safe_load(text)["custom_data"] == {f"k{i}": v for i, v in enumerate(values)}
    assert "k0: plain" in text and "k16: /ehs/plant/x" in text
    assert 'k1: "1.0"' in text and 'k5: ""' in text
    assert dump({"a": {}, "b": [], "c": None, "d": False}) == "a: ~\nb: []\nc: ~\nd: false"


# -- reading back --------------------------------------------------------------------------------


def test_rosbags_reads_every_message_and_metadata_counts_match(tmp_path: Path) -> None:
    custom = {"controller.gains": '{"k1":1.5,"k2":[1,2]}', "controller.tau_s": "0.001",
              "plant.parameters_file": "plant_table1.yaml", "ehs_ros.version": "0.1.0"}
    bag_dir = tmp_path / "bag"
    with BagWriter(bag_dir, BagWriterOptions(custom_data=custom)) as bag:
        js = bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE))
        settings = bag.add_topic(TopicMetadata(SETTINGS_TOPIC, STRING))
        bag.write(settings, string_cdr('{"law": "x"}'), T0)
        for seq in range(2000):
            data = joint_state_cdr(seq)
            bag.write(js, data, T0 + 10 + seq * 1000, header_stamp_ns(data))
    by_topic, counts, total = read_rosbags(bag_dir)
    assert [m.position[0] for m in by_topic[JS_TOPIC]] == [float(s) for s in range(2000)]
    assert [m.data for m in by_topic[SETTINGS_TOPIC]] == ['{"law": "x"}']
    assert counts == {JS_TOPIC: 2000, SETTINGS_TOPIC: 1} and total == 2001
    metadata = read_metadata(bag_dir)
    assert {t.topic_metadata.name: t.message_count
            for t in metadata.topics_with_message_count} == counts
    assert metadata.message_count == 2001 and metadata.files[0].message_count == 2001
    assert metadata.custom_data == custom
    with Reader(bag_dir) as reader:  # rosbags keeps custom_data on its directory reader
        recorded = getattr(getattr(reader.storage, "metadata", None), "custom", custom)
        assert recorded == custom
    # publish_time carries the header stamp, log_time the receive time
    with (bag_dir / "bag_0.mcap").open("rb") as stream:
        msgs = [m for _s, c, m in make_reader(stream).iter_messages() if c.topic == JS_TOPIC]
    assert msgs[5].publish_time == T0 + 5 * 1000 and msgs[5].log_time == T0 + 10 + 5 * 1000


def test_split_by_size_keeps_every_message_across_files(tmp_path: Path) -> None:
    bag_dir = tmp_path / "split"
    options = BagWriterOptions(split=SplitPolicy(max_bytes=16 * 1024))
    with BagWriter(bag_dir, options) as bag:
        js = bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE))
        for seq in range(2000):
            bag.write(js, joint_state_cdr(seq), T0 + seq * 1000)
    metadata = read_metadata(bag_dir)
    names = [f.path for f in metadata.files]
    assert len(names) >= 8
    assert names == [f"split_{i}.mcap" for i in range(len(names))]
    assert sorted(p.name for p in bag_dir.glob("*.mcap")) == sorted(names)
    seen: list[float] = []
    for info in metadata.files:
        with (bag_dir / info.path).open("rb") as stream:
            reader = make_reader(stream)
            assert reader.get_summary().statistics.message_count == info.message_count
            seen += [TS.deserialize_cdr(m.data, JOINT_STATE).position[0]
                     for _s, _c, m in reader.iter_messages()]
        size = (bag_dir / info.path).stat().st_size
        # split once the file reaches the limit; the closing summary (schema text repeated,
        # indexes) and the rosbag2 records (which list every file) come on top, as in rosbag2
        assert size < 2 * 16 * 1024
        if info is not metadata.files[-1]:
            assert size >= 16 * 1024
    assert seen == [float(s) for s in range(2000)]
    assert sum(f.message_count for f in metadata.files) == metadata.message_count == 2000
    by_topic, counts, total = read_rosbags(bag_dir)
    assert len(by_topic[JS_TOPIC]) == 2000 and total == 2000


def test_split_by_duration_uses_receive_time(tmp_path: Path) -> None:
    bag_dir = tmp_path / "dur"
    with BagWriter(bag_dir, BagWriterOptions(split=SplitPolicy(max_duration_s=2.5))) as bag:
        js = bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE))
        for seq in range(101):  # 10 s of receive time at 10 Hz
            bag.write(js, joint_state_cdr(seq), T0 + seq * 100_000_000)
    files = read_metadata(bag_dir).files
    assert [f.message_count for f in files] == [26, 26, 26, 23]
    assert all(f.duration_ns <= 2_500_000_000 for f in files)
    assert files[1].starting_time_ns == T0 + 26 * 100_000_000


# -- crash safety --------------------------------------------------------------------------------


def test_open_chunk_is_flushed_every_half_second_without_closing(tmp_path: Path) -> None:
    clock = FakeClock()
    bag = BagWriter(tmp_path / "live", clock=clock)
    js = bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE))
    for seq in range(10):
        bag.write(js, joint_state_cdr(seq), T0 + seq)
    path = tmp_path / "live" / "live_0.mcap"
    assert stream_messages(path)[0] == []  # still in the open (unflushed) chunk
    assert read_metadata(tmp_path / "live").message_count == 0
    clock.now += 0.6
    bag.tick()  # no new message: the timer path alone must flush
    messages, error = stream_messages(path)
    assert len(messages) == 10 and error  # readable prefix, then the end of a cut file
    assert read_metadata(tmp_path / "live").message_count == 0  # metadata period is 1 s
    clock.now += 0.5
    bag.write(js, joint_state_cdr(10), T0 + 10)  # the write path flushes too
    assert len(stream_messages(path)[0]) == 11
    assert read_metadata(tmp_path / "live").message_count == 11
    bag.close()
    messages, error = stream_messages(path)
    assert len(messages) == 11 and error == ""  # complete file: read to the closing magic


KILLED_WRITER = """
import os, signal, sys, time
sys.path.insert(0, sys.argv[1])
from tests.test_bag_writer import joint_state_cdr
from ehs_ros.bag import BagWriter, BagWriterOptions, SplitPolicy, TopicMetadata
bag = BagWriter(sys.argv[2], BagWriterOptions(split=SplitPolicy(max_bytes=int(sys.argv[3]))))
js = bag.add_topic(TopicMetadata("/ehs/plant/joint_state", "sensor_msgs/msg/JointState"))
bag.set_custom_data({"controller.law": "optimal_reaching"})
start = time.monotonic()
seq = 0
while time.monotonic() - start < 2.0:  # ~2 s of data at ~2 kHz, then die mid-recording
    bag.write(js, joint_state_cdr(seq, stamp_ns=time.time_ns()), time.time_ns())
    seq += 1
    if seq % 20 == 0:
        time.sleep(0.01)
print(seq, time.time_ns(), flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


@pytest.mark.parametrize("max_bytes", [0, 40_000], ids=["one_file", "split"])
def test_sigkill_loses_at_most_the_last_half_second_and_repair_restores_the_bag(
        tmp_path: Path, max_bytes: int) -> None:
    bag_dir = tmp_path / "killed"
    proc = subprocess.run(
        [sys.executable, "-c", KILLED_WRITER, str(ROOT), str(bag_dir), str(max_bytes)],
        capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    written, killed_at_ns = map(int, proc.stdout.split())
    before_repair = read_metadata(bag_dir)
    files = [bag_dir / f.path for f in before_repair.files]
    assert files and all(f.is_file() for f in files)
    with pytest.raises(ReaderError):  # the last file has no summary/footer yet
        read_rosbags(bag_dir)

    stamps: list[int] = []
    for path in files:
        messages, _error = stream_messages(path)
        stamps += [header_stamp_ns(m.data) for m in messages]
    seqs = []
    for path in files:
        seqs += [TS.deserialize_cdr(m.data, JOINT_STATE).position[0]
                 for m in stream_messages(path)[0]]
    assert seqs == [float(s) for s in range(len(seqs))]  # a gap-free prefix
    lost = written - len(seqs)
    assert 0 <= lost < written
    assert killed_at_ns - stamps[-1] <= 600_000_000  # flushed at least every 0.5 s
    # metadata.yaml is at most ~1 s stale and never claims more than the files hold
    assert before_repair.message_count <= len(seqs)
    stale_ns = killed_at_ns - (stamps[before_repair.message_count - 1]
                               if before_repair.message_count else 0)
    assert stale_ns <= 1_100_000_000

    report = repair_bag(bag_dir)
    assert [r.intact for r in report.files][-1] is False
    assert all(r.intact for r in report.files[:-1])
    assert report.files[-1].damaged_copy is not None and report.files[-1].damaged_copy.is_file()
    by_topic, counts, total = read_rosbags(bag_dir)
    assert [m.position[0] for m in by_topic[JS_TOPIC]] == seqs
    assert counts == {JS_TOPIC: len(seqs)} and total == len(seqs)
    after = read_metadata(bag_dir)
    assert after.message_count == len(seqs) == report.message_count
    assert sum(f.message_count for f in after.files) == len(seqs)
    assert after.custom_data["controller.law"] == "optimal_reaching"
    # a second run finds a complete bag and changes nothing in the counts
    again = repair_bag(bag_dir)
    assert all(r.intact for r in again.files) and again.metadata == after


def test_reindex_rebuilds_a_lost_metadata_yaml(tmp_path: Path) -> None:
    bag_dir = tmp_path / "re"
    with BagWriter(bag_dir, BagWriterOptions(split=SplitPolicy(max_bytes=8192),
                                             custom_data={"k": "v"})) as bag:
        js = bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE))
        st = bag.add_topic(TopicMetadata(SETTINGS_TOPIC, STRING))
        bag.write(st, string_cdr("{}"), T0)
        for seq in range(500):
            bag.write(js, joint_state_cdr(seq), T0 + 1 + seq)
    original = read_metadata(bag_dir)
    (bag_dir / "metadata.yaml").unlink()
    report = repair_bag(bag_dir)
    assert all(r.intact for r in report.files)
    rebuilt = read_metadata(bag_dir)
    assert rebuilt.files == original.files
    assert rebuilt.topics_with_message_count == original.topics_with_message_count
    assert (rebuilt.starting_time_ns, rebuilt.duration_ns) == (
        original.starting_time_ns, original.duration_ns)
    assert rebuilt.custom_data == {"k": "v"}  # from the files' rosbag2 records
    assert read_rosbags(bag_dir)[2] == 501


def test_repair_cli_reports_and_exits_zero(tmp_path: Path) -> None:
    with BagWriter(tmp_path / "c") as bag:
        bag.write(bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE)), joint_state_cdr(0), T0)
    proc = subprocess.run([sys.executable, "-m", "ehs_ros.bag.repair", str(tmp_path / "c")],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert "c_0.mcap: 1 messages, intact" in proc.stdout
    missing = subprocess.run([sys.executable, "-m", "ehs_ros.bag.repair", str(tmp_path / "no")],
                             capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert missing.returncode == 2 and "does not exist" in missing.stderr  # usage error


# -- errors name the bad value and what is allowed ---------------------------------------------


def test_errors_name_the_value_and_what_is_allowed(tmp_path: Path) -> None:
    with pytest.raises(BagConfigError, match=r"max_bytes=100 .*allowed: 0 .* >= 1024"):
        SplitPolicy(max_bytes=100)
    with pytest.raises(BagConfigError, match=r"max_duration_s=-1 .*allowed"):
        SplitPolicy(max_duration_s=-1)
    with pytest.raises(BagConfigError, match=r"chunk_flush_period_s=0 .*> 0"):
        FlushPolicy(chunk_flush_period_s=0)
    with pytest.raises(BagConfigError, match=r"reliability='sometimes'.*'reliable'"):
        QosProfileRecord(reliability="sometimes")
    with pytest.raises(BagConfigError, match=r"topic name 'x' .*'/'"):
        TopicMetadata("x", JOINT_STATE)
    with pytest.raises(BagConfigError, match=r"compression='gzip'.*'lz4', 'none', 'zstd'"):
        BagWriter(tmp_path / "z", BagWriterOptions(compression="gzip"))
    (tmp_path / "exists").mkdir()
    with pytest.raises(BagConfigError, match=r"already exists"):
        BagWriter(tmp_path / "exists")
    bag = BagWriter(tmp_path / "e")
    with pytest.raises(BagConfigError, match=r"custom_data\['a'\]=1 .*str"):
        bag.set_custom_data({"a": 1})  # type: ignore[dict-item]
    with pytest.raises(UnknownTopicError, match=r"'/nope' was not added"):
        bag.write("/nope", b"", T0)
    bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE))
    with pytest.raises(BagConfigError, match=r"already added"):
        bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE))
    bag.close()
    with pytest.raises(BagStateError, match=r"closed"):
        bag.write(JS_TOPIC, joint_state_cdr(0), T0)
    with pytest.raises(BagFormatError, match=r"rosbag2_bagfile_information"):
        parse_metadata("a: 1")
    with pytest.raises(BagFormatError, match=r"no storage file"):
        repair_bag(tmp_path / "exists")


def test_the_fast_message_appender_writes_the_library_s_bytes(tmp_path: Path) -> None:
    """McapFile appends messages without mcap's record objects (_MessageAppender); the file
    must be byte for byte the one the library's Writer.add_message writes (chunks split,
    statistics, message indexes, summary), messages out of time order included."""
    import random

    from ehs_ros.bag.mcap_file import ChannelSpec, McapFile, _MessageAppender

    def write(path: Path, fast: bool) -> bytes:
        file = McapFile(path, library="test", chunk_size=4096)
        if fast:
            assert isinstance(getattr(file._add, "__self__", None), _MessageAppender)
        else:
            file._add = file._writer.add_message
        definition = load_message_definition("sensor_msgs/msg/JointState")
        channels = [file.add_channel(ChannelSpec(f"/t{i}", definition)) for i in range(3)]
        rng = random.Random(7)
        for _ in range(2000):
            file.add_message(rng.choice(channels), bytes(rng.randrange(300)), 10**9 + rng.randrange(10**6),
                             rng.randrange(10**9))
        file.close(fsync=False)
        return path.read_bytes()

    fast, library = write(tmp_path / "fast.mcap", True), write(tmp_path / "library.mcap", False)
    assert len(fast) > 100_000 and fast == library


@pytest.mark.parametrize("channel_order", ["random", "periodic"])
def test_a_batch_of_messages_makes_the_file_of_one_message_at_a_time(tmp_path: Path, channel_order: str) -> None:
    """McapFile.add_messages (the composed loop's recorder) gives the bytes add_message gives
    for each message, in batches of every size, chunks closing inside a batch included; its
    message indexes (one struct.pack) are the library's bytes. Channels in random order, or
    repeating (the composed loop's per-step topics, with a break now and then: the index
    entries are then cut by slices)."""
    import random

    from ehs_ros.bag.mcap_file import ChannelSpec, McapFile

    def write(path: Path, batched: bool, library: bool = False) -> bytes:
        file = McapFile(path, library="test", chunk_size=4096)
        if library:
            file._add = file._writer.add_message
            file._add_columns = None
        else:
            assert file._add_columns is not None
        definition = load_message_definition("sensor_msgs/msg/JointState")
        channels = [file.add_channel(ChannelSpec(f"/t{i}", definition)) for i in range(3)]
        rng = random.Random(11)
        order = [rng.choice(channels) for _ in range(3000)] if channel_order == "random" else \
            [channels[i % 3] if i % 997 else channels[0] for i in range(3000)]
        messages = [(channel, bytes(rng.randrange(300)), 10**9 + rng.randrange(10**6),
                     rng.randrange(10**9)) for channel in order]
        if batched:
            i = 0
            while i < len(messages):
                n = rng.choice((0, 1, 2, 7, 50, 400))
                chunk = messages[i:i + n]
                file.add_messages(*(list(column) for column in zip(*chunk))) if chunk else \
                    file.add_messages([], [], [], [])
                i += n
        else:
            for channel, data, log_time, publish_time in messages:
                file.add_message(channel, data, log_time, publish_time)
        assert file.message_count == len(messages)
        assert (file.first_log_time_ns, file.last_log_time_ns) == (min(m[2] for m in messages),
                                                                   max(m[2] for m in messages))
        size = file.size_bytes
        file.close(fsync=False)
        return path.read_bytes(), size

    one, one_size = write(tmp_path / "one.mcap", False)
    batch, batch_size = write(tmp_path / "batch.mcap", True)
    library, _ = write(tmp_path / "library.mcap", False, library=True)
    library_batch, _ = write(tmp_path / "library_batch.mcap", True, library=True)
    assert len(one) > 100_000 and one == batch == library == library_batch
    assert one_size == batch_size


@pytest.mark.parametrize("split", [False, True])
def test_write_batch_makes_the_bag_of_write(tmp_path: Path, split: bool) -> None:
    """BagWriter.write_batch (publish_time = log_time) writes the bag write() writes: the same
    files, counts, times and metadata.yaml, split into files too (the periodic chunk flush is
    due after a batch, as after a message); an unknown handle is refused with nothing written."""
    policy = SplitPolicy(max_bytes=20_000) if split else SplitPolicy()

    def write(name: str, batched: bool) -> tuple[list[bytes], str]:
        clock = FakeClock()
        bag = BagWriter(tmp_path / name / "bag", BagWriterOptions(split=policy), clock=clock)
        js = bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE))
        other = bag.add_topic(TopicMetadata("/ehs/plant/other", JOINT_STATE))
        items = [((js, other)[k % 3 == 0], joint_state_cdr(k), T0 + k * 1000 - (k % 5) * 3000) for k in range(1200)]
        # The flush deadline is checked after each write: after the whole batch for write_batch.
        if batched:
            for i in range(0, len(items), 64):
                clock.now += 0.2
                bag.write_batch(items[i:i + 64])
        else:
            for i, (handle, data, log_time) in enumerate(items):
                if i % 64 == 63:
                    clock.now += 0.2
                bag.write(handle, data, log_time)
        if batched:
            stranger = BagWriter(tmp_path / f"{name}-other").add_topic(TopicMetadata("/a", JOINT_STATE))
            stranger = type(stranger)(9, "/a")
            count = bag.message_count
            with pytest.raises(UnknownTopicError, match="does not belong"):
                bag.write_batch([(js, joint_state_cdr(0), T0), (stranger, joint_state_cdr(0), T0)])
            assert bag.message_count == count and bag.metadata().topics_with_message_count[0].message_count == 800
        bag.close()
        files = [p.read_bytes() for p in sorted((tmp_path / name / "bag").glob("*.mcap"))]
        return files, (tmp_path / name / "bag" / "metadata.yaml").read_text()

    one, batch = write("one", False), write("batch", True)
    assert (len(one[0]) > 1) == split
    assert one == batch


def test_header_stamps_of_a_batch_are_those_of_each_message() -> None:
    import random
    import struct

    from ehs_ros.bag.cdr import header_stamps_ns

    rng = random.Random(3)
    for _ in range(2000):
        datas = []
        for _ in range(rng.randrange(0, 6)):
            kind = rng.random()
            if kind < 0.7:
                data = b"\x00\x01\x00\x00" + struct.pack("<iI", rng.randrange(-2, 5), rng.choice(
                    [0, 5, 999_999_999, 1_000_000_000])) + bytes(rng.randrange(0, 5))
            elif kind < 0.8:
                data = b"\x00\x00\x00\x00" + struct.pack(">iI", rng.randrange(-2, 5), rng.randrange(0, 10**9))
            else:
                data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 14)))
            datas.append(data)
        assert header_stamps_ns(datas) == [header_stamp_ns(d) for d in datas], datas
    assert header_stamps_ns([joint_state_cdr(3)] * 3) == [T0 + 3000] * 3


def test_the_periodic_metadata_rewrite_does_not_fsync_but_close_does(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """metadata.yaml is rewritten every second from the write path without fsync (a killed
    process loses nothing by it); the file's start and close still fsync."""
    import os

    synced: list[int] = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real(fd))[1])
    clock = FakeClock()
    bag = BagWriter(tmp_path / "bag", clock=clock)
    at_start = len(synced)
    assert at_start >= 1                                  # metadata.yaml listing the first file
    handle = bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE))
    for k in range(5):
        clock.now += 1.1
        bag.write(handle, joint_state_cdr(k), T0 + k)
        assert read_metadata(tmp_path / "bag").message_count == k + 1   # rewritten, readable
    assert len(synced) == at_start
    bag.close()
    assert len(synced) >= at_start + 2                    # the .mcap and the final metadata.yaml


@given(st.lists(st.integers(0, 5), max_size=60), st.integers(1, 8), st.integers(0, 40))
def test_index_entries_are_grouped_by_channel_in_order(prefix: list[int], period: int, repeats: int) -> None:
    """The message index entries of a batch, by channel in order of first appearance: the
    slices taken for a periodic batch give what one pass per channel gives, for any batch."""
    from itertools import compress

    from ehs_ros.bag.mcap_file import _entries_by_channel

    for ids in (prefix, list(range(period)) * repeats, list(range(period)) * repeats + prefix,
                [7 - i % period for i in range(repeats)]):
        entries = [(1000 + i, 10 * i) for i in range(len(ids))]
        expected = [(c, list(compress(entries, [x == c for x in ids]))) for c in dict.fromkeys(ids)]
        assert [(c, list(e)) for c, e in _entries_by_channel(ids, entries)] == expected
