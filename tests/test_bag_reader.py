"""ehs_ros.bag.reader: any rosbag2 bag, read back raw. No DDS.

Bags come from rosbags' Writer (third party: versions 8 and 9, mcap and sqlite3, zstd per
file and per message, split into several files, older metadata versions) and from the
project's BagWriter; then truncated, corrupted, stripped of metadata.yaml.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from _bags import (
    JOINT_STATE,
    JS_TOPIC,
    STRING,
    STRING_TOPIC,
    T0,
    schedule,
    seq_of,
    write_project_bag,
    write_rosbags,
    write_rosbags_split,
)
from ehs_ros.bag import BagFormatError
from ehs_ros.bag.reader import BagReadError, RawMessage, open_bag

N = 300
MESSAGES = schedule(N)          # 300 JointStates at 1 kHz + 30 Strings


def expected(messages=MESSAGES, topics=None, start=None, end=None):
    return [(topic, t, data) for topic, t, data in messages
            if (topics is None or topic in topics) and (start is None or t >= start)
            and (end is None or t < end)]


def read_all(bag, **kwargs):
    return [(m.topic, m.log_time_ns, m.data) for m in bag.messages(**kwargs)]


@pytest.mark.parametrize("version", [8, 9])
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_rosbags_writer_bags_read_back_exactly(tmp_path: Path, version: int, storage: str) -> None:
    bag_dir = write_rosbags(tmp_path / "bag", MESSAGES, version=version, storage=storage)
    with open_bag(bag_dir) as bag:
        assert bag.storage_identifier == storage
        assert bag.metadata is not None and bag.metadata.version == version
        topics = bag.topics
        assert list(topics) == sorted([JS_TOPIC, STRING_TOPIC])
        js, chatter = topics[JS_TOPIC], topics[STRING_TOPIC]
        assert (js.type, js.message_count) == (JOINT_STATE, N)
        assert (chatter.type, chatter.message_count) == (STRING, N // 10)
        assert bag.message_count == N + N // 10
        assert [q.reliability for q in js.offered_qos_profiles] == ["best_effort"]
        assert [(q.reliability, q.durability, q.depth) for q in chatter.offered_qos_profiles] == \
            [("reliable", "transient_local", 1)]
        assert js.definition_encoding == "ros2msg" and "float64[] position" in js.message_definition
        assert js.type_description_hash.startswith("RIHS01_")
        assert bag.start_time_ns == T0 and bag.end_time_ns == T0 + (N - 1) * 1_000_000
        assert read_all(bag) == expected()
        assert bag.problems == []


def test_topic_filter_and_time_bounds(tmp_path: Path) -> None:
    bag_dir = write_rosbags(tmp_path / "bag", MESSAGES)
    start, end = T0 + 100_000_000, T0 + 200_000_000
    with open_bag(bag_dir) as bag:
        assert read_all(bag, topics=[STRING_TOPIC]) == expected(topics={STRING_TOPIC})
        assert read_all(bag, start_ns=start, end_ns=end) == expected(start=start, end=end)
        assert read_all(bag, topics=[JS_TOPIC], start_ns=start) == \
            expected(topics={JS_TOPIC}, start=start)
        assert read_all(bag, topics=["/not/in/bag"]) == []
        assert read_all(bag, start_ns=end, end_ns=start) == []
        # iterating twice gives the same (a player loops)
        assert read_all(bag) == read_all(bag)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_split_bag_of_a_third_party_writer_reads_in_log_time_order(tmp_path: Path, storage: str) -> None:
    bag_dir = write_rosbags_split(tmp_path / "split", MESSAGES, parts=3, storage=storage)
    assert len(list(bag_dir.glob("split_*"))) == 3
    with open_bag(bag_dir) as bag:
        assert len(bag.files) == 3
        assert bag.topics[JS_TOPIC].message_count == N
        got = read_all(bag)
        assert got == expected()
        assert [t for _, t, _ in got] == sorted(t for _, t, _ in got)


def test_project_writer_split_bag_with_publish_times(tmp_path: Path) -> None:
    bag_dir = write_project_bag(tmp_path / "own", MESSAGES, max_bytes=4096, publish_offset_ns=7)
    with open_bag(bag_dir) as bag:
        assert len(bag.files) > 3, bag.files
        assert read_all(bag) == expected()
        with_publish = list(bag.messages(publish_time=True))
        assert [(m.topic, m.log_time_ns, m.data) for m in with_publish] == expected()
        assert all(m.publish_time_ns == m.log_time_ns - 7 for m in with_publish)
        assert all(m.publish_time_ns is None for m in bag.messages())  # the fast path
        assert [seq_of(m.data) for m in bag.messages(topics=[JS_TOPIC])] == list(range(N))
        first = next(iter(bag.messages(topics=[JS_TOPIC])))
        assert isinstance(first, RawMessage)
        assert bag.deserialize(first).position[0] == 0.0


@pytest.mark.parametrize("storage,mode", [("sqlite3", "file"), ("sqlite3", "message"),
                                          ("mcap", "file"), ("mcap", "message")])
def test_zstd_compressed_bags(tmp_path: Path, storage: str, mode: str) -> None:
    bag_dir = write_rosbags(tmp_path / "bag", MESSAGES, storage=storage, compression=mode)
    if mode == "file":
        assert list(bag_dir.glob("*.zstd"))
    with open_bag(bag_dir) as bag:
        assert read_all(bag) == expected()


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_without_metadata_yaml_and_a_single_storage_file(tmp_path: Path, storage: str) -> None:
    bag_dir = write_rosbags(tmp_path / "bag", MESSAGES, storage=storage)
    (bag_dir / "metadata.yaml").unlink()
    with open_bag(bag_dir) as bag:
        assert bag.metadata is None
        assert bag.topics[JS_TOPIC].message_count == N
        assert read_all(bag) == expected()
    (storage_file,) = [p for p in bag_dir.iterdir()]
    with open_bag(storage_file) as bag:
        assert read_all(bag) == expected()
        assert [q.reliability for q in bag.topics[JS_TOPIC].offered_qos_profiles] == ["best_effort"]


def test_split_bag_without_metadata_yaml_orders_files_by_index(tmp_path: Path) -> None:
    bag_dir = write_project_bag(tmp_path / "own", MESSAGES, max_bytes=4096)
    (bag_dir / "metadata.yaml").unlink()
    with open_bag(bag_dir) as bag:
        assert [p.name for p in bag.files] == [f"own_{i}.mcap" for i in range(len(bag.files))]
        assert read_all(bag) == expected()


@pytest.mark.parametrize("version", [4, 5, 6, 7])
def test_older_metadata_versions(tmp_path: Path, version: int) -> None:
    """metadata.yaml as rosbag2 wrote it before Jazzy: QoS as a YAML string with rmw enum
    integers; no type hash (< 7), no custom_data (< 6), no files list (< 5)."""
    bag_dir = write_rosbags(tmp_path / "bag", MESSAGES, version=8, storage="sqlite3")
    path = bag_dir / "metadata.yaml"
    doc = yaml.safe_load(path.read_text())
    info = doc["rosbag2_bagfile_information"]
    info["version"] = version
    info.pop("ros_distro", None)
    for topic in info["topics_with_message_count"]:
        qos = yaml.safe_load(topic["topic_metadata"]["offered_qos_profiles"])
        assert isinstance(qos[0]["reliability"], int)  # v8 writes rmw integers
        if version < 7:
            topic["topic_metadata"].pop("type_description_hash", None)
    if version < 6:
        info.pop("custom_data", None)
    if version < 5:
        info.pop("files", None)
    path.write_text(yaml.safe_dump(doc))
    with open_bag(bag_dir) as bag:
        assert bag.metadata.version == version
        assert [q.reliability for q in bag.topics[JS_TOPIC].offered_qos_profiles] == ["best_effort"]
        assert read_all(bag) == expected()


# ---------------------------------------------------------------- damaged bags
def many_chunk_bag(tmp_path: Path) -> Path:
    return write_project_bag(tmp_path / "run", schedule(2000), chunk_size_bytes=4096)


def test_truncated_mcap_is_a_clear_error_and_best_effort_reads_the_prefix(tmp_path: Path) -> None:
    bag_dir = many_chunk_bag(tmp_path)
    (mcap,) = bag_dir.glob("*.mcap")
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagReadError) as info:
        open_bag(bag_dir)
    assert info.value.path == mcap and "truncated" in info.value.problem
    assert str(mcap) in str(info.value)
    assert isinstance(info.value, BagFormatError)
    with open_bag(bag_dir, best_effort=True) as bag:
        got = read_all(bag)
        assert bag.problems and "truncated" in bag.problems[0]
    full = expected(schedule(2000))
    assert 0 < len(got) < len(full)
    assert got == full[: len(got)]          # the readable part, in order, nothing invented


def test_corrupted_chunk_is_a_clear_error_and_best_effort_skips_only_it(tmp_path: Path) -> None:
    bag_dir = many_chunk_bag(tmp_path)
    (mcap,) = bag_dir.glob("*.mcap")
    data = bytearray(mcap.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(64)   # zero a stretch inside a chunk: CRC mismatch
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagReadError) as info, open_bag(bag_dir) as bag:
        read_all(bag)
    assert info.value.path == mcap and "corrupt" in info.value.problem, info.value
    with open_bag(bag_dir, best_effort=True) as bag:
        got = read_all(bag)
        assert bag.problems, "best effort must say what it skipped"
        assert bag.message_count == len(got)
    full = expected(schedule(2000))
    assert 0 < len(got) < len(full)
    kept = set(got)
    assert got == [m for m in full if m in kept]   # in order, nothing invented
    assert got[-1] == full[-1]                     # the chunks after the damaged one too


@pytest.mark.parametrize("damage", ["empty", "garbage", "truncated"])
def test_damaged_sqlite3_is_a_clear_error(tmp_path: Path, damage: str) -> None:
    bag_dir = write_rosbags(tmp_path / "bag", MESSAGES, storage="sqlite3")
    (db,) = bag_dir.glob("*.db3")
    data = db.read_bytes()
    db.write_bytes({"empty": b"", "garbage": b"not sqlite at all" * 100,
                    "truncated": data[: len(data) // 3]}[damage])
    with pytest.raises(BagReadError) as info, open_bag(bag_dir) as bag:
        read_all(bag)
    assert info.value.path == db, info.value


def test_missing_file_garbage_metadata_and_not_a_bag(tmp_path: Path) -> None:
    with pytest.raises(BagReadError, match="does not exist"):
        open_bag(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BagReadError, match="not a bag"):
        open_bag(empty)
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(BagReadError, match="not a bag"):
        open_bag(text)

    split = write_project_bag(tmp_path / "split", MESSAGES, max_bytes=4096)
    files = sorted(split.glob("*.mcap"))
    files[1].unlink()
    with pytest.raises(BagReadError, match="missing") as info:
        open_bag(split)
    assert info.value.path == files[1]
    with open_bag(split, best_effort=True) as bag:   # the other files still play
        got = read_all(bag)
        assert any("missing" in p for p in bag.problems)
    assert 0 < len(got) < len(MESSAGES)

    bag_dir = write_rosbags(tmp_path / "bag", MESSAGES)
    (bag_dir / "metadata.yaml").write_text("rosbag2_bagfile_information: [this is: not: metadata")
    with pytest.raises(BagReadError, match="metadata"):
        open_bag(bag_dir)
    with open_bag(bag_dir, best_effort=True) as bag:  # reads the files without it
        assert read_all(bag) == expected()


def test_copied_bag_directory_under_another_name(tmp_path: Path) -> None:
    """rosbag2 bags are often renamed: files are found through metadata.yaml, not the name."""
    bag_dir = write_project_bag(tmp_path / "a", MESSAGES, max_bytes=4096)
    moved = tmp_path / "b"
    shutil.copytree(bag_dir, moved)
    with open_bag(moved) as bag:
        assert read_all(bag) == expected()


def _records(data: bytes, start: int):
    """(offset, opcode, length) of the MCAP records from ``start`` (the framing walked here)."""
    pos = start
    while pos + 9 <= len(data):
        opcode, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        yield pos, opcode, length
        if opcode == 0x02:      # footer
            return
        pos += 9 + length


def _summary_start(data: bytes) -> int:
    footer = len(data) - 8 - 9 - 20            # closing magic, footer record (8 + 8 + 4 bytes)
    assert data[footer] == 0x02
    return int.from_bytes(data[footer + 9:footer + 17], "little")


def test_a_damaged_statistics_record_is_read_by_scanning_with_a_warning(tmp_path: Path, capsys) -> None:
    """The summary's Statistics record zeroed (it then says 0 messages): the reader scans the
    data section instead, reads every message, and says so in one line (issue 18, case 5)."""
    from ehs_ros.cli import main

    bag_dir = many_chunk_bag(tmp_path)
    (mcap,) = bag_dir.glob("*.mcap")
    data = bytearray(mcap.read_bytes())
    pos, _op, length = next(r for r in _records(bytes(data), _summary_start(bytes(data))) if r[1] == 0x0B)
    data[pos + 9:pos + 9 + length] = bytes(length)
    mcap.write_bytes(bytes(data))
    full = expected(schedule(2000))
    with open_bag(bag_dir) as bag:
        assert bag.message_count == len(full)
        assert bag.topics[JS_TOPIC].message_count == sum(1 for m in full if m[0] == JS_TOPIC)
        assert read_all(bag) == full
        (warning,) = bag.problems
        assert "damaged summary" in warning and "\n" not in warning
    assert main(["replay", str(bag_dir), "--info"]) == 0
    out = capsys.readouterr().out
    assert f"messages:  {len(full)}\n" in out and "damaged summary" in out


def test_a_chunk_whose_crc_fails_is_refused_or_skipped_with_a_warning(tmp_path: Path, capsys) -> None:
    """Only the stored CRC of a chunk changed (its data still decompresses): strict refuses the
    file naming the chunk; best effort and ``--info --best-effort`` count only the other chunks."""
    from ehs_ros.cli import main

    bag_dir = many_chunk_bag(tmp_path)
    (mcap,) = bag_dir.glob("*.mcap")
    data = bytearray(mcap.read_bytes())
    chunks = [r for r in _records(bytes(data), 8) if r[1] == 0x06]
    pos = chunks[len(chunks) // 2][0]
    data[pos + 9 + 24:pos + 9 + 28] = bytes(b ^ 0xFF for b in data[pos + 9 + 24:pos + 9 + 28])  # uncompressed_crc
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagReadError, match="CRC mismatch") as info:
        open_bag(bag_dir)
    assert info.value.path == mcap
    with open_bag(bag_dir, best_effort=True) as bag:
        got = read_all(bag)
        (problem,) = bag.problems
        assert "CRC mismatch" in problem and bag.message_count == len(got)
        assert bag.unreadable == {str(mcap): len(expected(schedule(2000))) - len(got)}
    full = expected(schedule(2000))
    assert 0 < len(got) < len(full) and got[-1] == full[-1]
    assert main(["replay", str(bag_dir), "--info"]) == 2
    assert "CRC mismatch" in capsys.readouterr().err
    assert main(["replay", str(bag_dir), "--info", "--best-effort"]) == 0
    out = capsys.readouterr().out
    assert f"messages:  {len(got)}\n" in out and "CRC mismatch" in out


def write_relative_names_bag(path: Path, messages) -> Path:
    """A bag whose topics are stored as relative names ("ehs/plant/joint_state", "chatter"), as
    older rosbag2 versions wrote them (rosbags' Writer stores the names it is given)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from _bags import BEST_EFFORT, RELIABLE_LATCHED, TS

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {JS_TOPIC: writer.add_connection(JS_TOPIC[1:], JOINT_STATE, typestore=TS,
                                                 offered_qos_profiles=[BEST_EFFORT]),
                 STRING_TOPIC: writer.add_connection(STRING_TOPIC[1:], STRING, typestore=TS,
                                                     offered_qos_profiles=[RELIABLE_LATCHED])}
        for topic, t, data in messages:
            writer.write(conns[topic], t, data)
    return path


@pytest.mark.parametrize("best_effort", [False, True])
def test_relative_topic_names_read_as_rosbag2_plays_them(tmp_path: Path, best_effort: bool) -> None:
    """rosbag2 resolves a stored relative name against the player's namespace ("/" + name at
    the root): strict mode accepts the bag, and every message plays under that name, through
    the topic selection of the replay too (issue 18, case 5)."""
    from ehs_ros.replay import Player, PlayOptions, select_topics

    bag_dir = write_relative_names_bag(tmp_path / "rel", MESSAGES)
    assert "name: ehs/plant/joint_state" in (bag_dir / "metadata.yaml").read_text()
    with open_bag(bag_dir, best_effort=best_effort) as bag:
        assert sorted(bag.topics) == sorted([JS_TOPIC, STRING_TOPIC]) and not bag.problems
        assert bag.topics[JS_TOPIC].message_count == N
        assert read_all(bag) == expected()
        assert read_all(bag, topics=[JS_TOPIC], publish_time=True) == expected(topics=[JS_TOPIC])
        chosen, missing = select_topics(bag.topics, PlayOptions(rate=0.0))
        assert sorted(chosen) == sorted(bag.topics) and not missing
        got = []
        status = Player(bag, got.append, PlayOptions(rate=0.0)).run()
    assert status.published == len(got) == len(MESSAGES)
    assert [(m.topic, m.log_time_ns, m.data) for m in got] == expected()
