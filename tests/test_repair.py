"""Bag verification and repair under fault injection: truncation at many offsets, a corrupted
middle chunk, a lost channel record, 8-byte and empty files, garbage metadata.yaml, a renamed
directory, a full disk (a real tmpfs when this machine lets us mount one, and an injected ENOSPC
always), and ``--output``. Every repaired bag is read back with rosbags, which shares no code
with the writer or the repair. No DDS here."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import struct
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from ehs_ros import cli
from ehs_ros.bag import BagWriter, BagWriterOptions, RepairError, TopicMetadata, read_metadata
from ehs_ros.bag import repair as repair_module
from ehs_ros.bag.errors import BagFormatError
from ehs_ros.bag.repair import repair_bag
from ehs_ros.bag.verify import MAGIC, verify_bag

TS = get_typestore(Stores.ROS2_JAZZY)
JOINT_STATE = "sensor_msgs/msg/JointState"
STRING = "std_msgs/msg/String"
JS_TOPIC = "/ehs/plant/joint_state"
SETTINGS_TOPIC = "/ehs/controller/settings"
T0 = 1_700_000_000_000_000_000
N_MESSAGES = 1000


def joint_state_cdr(seq: int) -> bytes:
    types = TS.types
    stamp = T0 + seq * 1000
    msg = types[JOINT_STATE](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9),
            frame_id=""),
        name=["cylinder"], position=np.array([float(seq)]), velocity=np.array([0.5]),
        effort=np.array([-1.0]))
    return bytes(TS.serialize_cdr(msg, JOINT_STATE))


def write_bag(bag_dir: Path, compression: str = "none", n: int = N_MESSAGES) -> Path:
    """A bag of one settings message then ``n`` joint states (position[0] = seq), ~36 per chunk."""
    options = BagWriterOptions(chunk_size_bytes=4096, compression=compression,
                               custom_data={"controller.law": "levant"})
    with BagWriter(bag_dir, options) as bag:
        settings = bag.add_topic(TopicMetadata(SETTINGS_TOPIC, STRING))
        js = bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE))
        bag.write(settings, bytes(TS.serialize_cdr(TS.types[STRING](data="{}"), STRING)), T0)
        for seq in range(n):
            bag.write(js, joint_state_cdr(seq), T0 + 1 + seq)
    return bag_dir


def seqs_read_by_rosbags(bag_dir: Path) -> tuple[list[int], int]:
    """(joint-state seqs rosbags reads, total message count rosbags reports)."""
    seqs = []
    with Reader(bag_dir) as reader:
        total = reader.message_count
        for connection, _t, raw in reader.messages():
            if connection.topic == JS_TOPIC:
                seqs.append(int(TS.deserialize_cdr(raw, JOINT_STATE).position[0]))
    return seqs, total


def chunk_offsets(path: Path) -> list[tuple[int, int]]:
    """(offset, length) of each chunk record, found by walking the MCAP framing."""
    data, pos, found = path.read_bytes(), 8, []
    while pos + 9 <= len(data):
        opcode, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        if opcode == 0x06:
            found.append((pos, length))
        if opcode == 0x02:
            break
        pos += 9 + length
    return found


def flip(path: Path, offset: int, count: int = 4) -> None:
    data = bytearray(path.read_bytes())
    data[offset:offset + count] = bytes(b ^ 0xFF for b in data[offset:offset + count])
    path.write_bytes(bytes(data))


def digest(directory: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.iterdir()) if p.is_file()}


# -- an intact bag ------------------------------------------------------------------------------


def test_an_intact_bag_verifies_and_repair_changes_nothing(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "ok")
    health = verify_bag(bag)
    assert health.intact and health.messages == N_MESSAGES + 1
    assert "intact" in health.summary()
    before = digest(bag)
    report = repair_bag(bag)
    assert not report.changed and all(f.intact for f in report.files)
    assert digest(bag) == before


# -- a corrupted middle chunk -------------------------------------------------------------------


@pytest.mark.parametrize("compression", ["none", "zstd", "lz4"])
def test_corrupted_middle_chunk_is_found_and_every_other_chunk_salvaged(
        tmp_path: Path, compression: str) -> None:
    bag = write_bag(tmp_path / "mid", compression)
    path = bag / "mid_0.mcap"
    chunks = chunk_offsets(path)
    assert len(chunks) >= 5
    offset, length = chunks[len(chunks) // 2]
    flip(path, offset + 9 + length - length // 3)  # inside its (compressed) message data

    health = verify_bag(bag)
    assert not health.intact and "DAMAGED" in health.summary()
    (file_health,) = health.files
    assert file_health.status == "damaged" and file_health.bad_chunks == 1
    (damage,) = file_health.damage
    assert (damage.start, damage.end) == (offset, offset + 9 + length)
    lost = damage.messages_lost  # counted from the message indexes after the chunk
    assert lost is not None and 10 < lost < 100
    assert file_health.messages == N_MESSAGES + 1 - lost
    assert damage.log_time_span_ns is not None

    report = repair_bag(bag)
    (file_report,) = report.files
    assert not file_report.intact and file_report.messages_lost == lost
    assert file_report.lost_by_topic == ((JS_TOPIC, lost),)
    assert file_report.damaged_copy == bag / "mid_0.mcap.damaged"
    assert "REWRITTEN" in report.describe() and f"{lost} messages lost" in report.describe()
    seqs, total = seqs_read_by_rosbags(bag)
    # Exactly one contiguous run of samples is missing: the one chunk's, and only it.
    first_lost = (damage.log_time_span_ns[0] - T0 - 1)
    assert seqs == [s for s in range(N_MESSAGES) if not first_lost <= s < first_lost + lost]
    assert total == N_MESSAGES + 1 - lost == report.message_count
    custom = dict(read_metadata(bag).custom_data)
    assert custom.pop("ehs_ros.repaired") == f"repaired: {lost} of {N_MESSAGES + 1} messages lost"
    assert json.loads(custom.pop("ehs_ros.completeness"))["complete"] is False
    assert custom == {"controller.law": "levant"}
    assert verify_bag(bag).intact
    assert not repair_bag(bag).changed  # a second repair finds it whole


def test_lost_channel_record_is_recovered_from_the_summary_or_reported(tmp_path: Path) -> None:
    """The channels live in the first chunk; the summary repeats them. Without the summary
    (truncated file), the messages of a channel whose record is lost are reported lost."""
    bag = write_bag(tmp_path / "first")
    path = bag / "first_0.mcap"
    offset, length = chunk_offsets(path)[0]
    flip(path, offset + 9 + length - 20)
    health = verify_bag(bag).files[0]
    assert health.status == "damaged" and health.bad_chunks == 1
    assert dict(health.messages_by_topic)[JS_TOPIC] > 900  # channel from the summary
    repair_bag(bag)
    seqs, _total = seqs_read_by_rosbags(bag)
    assert len(seqs) == health.messages - dict(health.messages_by_topic).get(SETTINGS_TOPIC, 0)

    bag2 = write_bag(tmp_path / "nosummary")
    path2 = bag2 / "nosummary_0.mcap"
    offset, length = chunk_offsets(path2)[0]
    last_offset, last_length = chunk_offsets(path2)[-1]
    data = bytearray(path2.read_bytes()[:last_offset + 9 + last_length])  # no summary, no footer
    data[offset + 9 + length - 20] ^= 0xFF
    path2.write_bytes(bytes(data))
    health2 = verify_bag(bag2).files[0]
    assert health2.status == "damaged" and health2.messages == 0
    assert any("Channel record" in p for p in health2.problems)
    report = repair_bag(bag2)
    assert report.message_count == 0 and "Channel record" in report.describe()
    assert seqs_read_by_rosbags(bag2) == ([], 0)


# -- truncation -----------------------------------------------------------------------------------


def test_truncation_at_many_offsets_is_never_called_intact_and_repairs_to_a_gap_free_prefix(
        tmp_path: Path) -> None:
    source = write_bag(tmp_path / "src", n=300) / "src_0.mcap"
    data = source.read_bytes()
    offsets = sorted(set(range(0, 120)) | set(range(120, len(data), 487))
                     | {len(data) - k for k in (1, 8, 9, 30)})
    repaired = 0
    for cut in offsets:
        bag = tmp_path / f"cut{cut}"
        bag.mkdir()
        (bag / "src_0.mcap").write_bytes(data[:cut])
        health = verify_bag(bag)
        assert not health.intact, cut
        if cut % 5 and cut < len(data) - 30:  # repair a sample of them (each is a full rewrite)
            continue
        report = repair_bag(bag, output_dir=tmp_path / f"fixed{cut}")
        seqs, total = seqs_read_by_rosbags(tmp_path / f"fixed{cut}")
        assert seqs == list(range(len(seqs))), cut  # a gap-free prefix
        assert total == report.message_count == health.messages
        assert verify_bag(tmp_path / f"fixed{cut}").intact
        repaired += 1
    assert repaired > 20
    # Cut just before the closing magic: every message is there, the file is still not intact.
    bag = tmp_path / "nomagic"
    bag.mkdir()
    (bag / "nomagic_0.mcap").write_bytes(data[:-8])
    health = verify_bag(bag).files[0]
    assert health.status == "damaged" and health.messages == 301 and health.messages_lost == 0


def test_tiny_empty_and_garbage_files(tmp_path: Path) -> None:
    bag = tmp_path / "tiny"
    bag.mkdir()
    (bag / "tiny_0.mcap").write_bytes(MAGIC)
    (bag / "tiny_1.mcap").write_bytes(b"")
    (bag / "tiny_2.mcap").write_bytes(os.urandom(5000))
    (bag / "metadata.yaml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe garbage")
    health = verify_bag(bag)
    assert [f.status for f in health.files] == ["unreadable"] * 3
    assert "only the MCAP magic" in health.files[0].problems[0]
    assert "empty file" in health.files[1].problems[0]
    assert health.metadata_problems and "not UTF-8" in health.metadata_problems[0]
    report = repair_bag(bag)
    assert report.message_count == 0 and len(report.rewritten) == 3
    assert seqs_read_by_rosbags(bag) == ([], 0)
    assert (bag / "metadata.yaml.damaged").read_bytes().startswith(b"\x89PNG")
    assert verify_bag(bag).intact


# -- metadata.yaml and names ----------------------------------------------------------------------


@pytest.mark.parametrize("garbage", [
    b"\x00\x01\x02\xff binary",
    b"rosbag2_bagfile_information: {files: 3, topics_with_message_count: [1]}",
    b"rosbag2_bagfile_information:\n  custom_data: [a, b]\n  version: x",
    b": : : [",
], ids=["binary", "wrong_shape", "wrong_types", "not_yaml"])
def test_garbage_metadata_yaml_is_rebuilt_from_the_files(tmp_path: Path, garbage: bytes) -> None:
    bag = write_bag(tmp_path / "g", n=100)
    (bag / "metadata.yaml").write_bytes(garbage)
    health = verify_bag(bag)
    assert not health.intact and health.files[0].intact
    assert health.metadata_problems[0].startswith("unreadable")
    report = repair_bag(bag)
    assert report.rewritten == () and report.changed
    assert read_metadata(bag).custom_data == {"controller.law": "levant"}  # from rosbag2 records
    assert seqs_read_by_rosbags(bag) == (list(range(100)), 101)


def test_stale_metadata_counts_are_damage(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "stale", n=50)
    text = (bag / "metadata.yaml").read_text()
    (bag / "metadata.yaml").write_text(text.replace("message_count: 51", "message_count: 40"))
    health = verify_bag(bag)
    assert not health.intact and any("holds 51" in p for p in health.metadata_problems)
    repair_bag(bag)
    assert verify_bag(bag).intact


def test_a_renamed_bag_directory_is_repaired(tmp_path: Path) -> None:
    write_bag(tmp_path / "old_name", n=100)
    bag = tmp_path / "new_name"
    (tmp_path / "old_name").rename(bag)
    (bag / "metadata.yaml").unlink()
    report = repair_bag(bag)
    assert [f.path.name for f in report.files] == ["old_name_0.mcap"]
    assert [f.path for f in read_metadata(bag).files] == ["old_name_0.mcap"]
    assert seqs_read_by_rosbags(bag) == (list(range(100)), 101)


# -- where the result goes; full disk -------------------------------------------------------------


def test_output_dir_leaves_the_original_untouched(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "orig")
    path = bag / "orig_0.mcap"
    offset, length = chunk_offsets(path)[3]
    flip(path, offset + 9 + length // 2)
    before = digest(bag)
    out = tmp_path / "out" / "fixed"
    report = repair_bag(bag, output_dir=out)
    assert digest(bag) == before
    assert report.target_dir == out and verify_bag(out).intact
    assert sorted(p.name for p in out.iterdir()) == ["metadata.yaml", "orig_0.mcap"]
    assert len(seqs_read_by_rosbags(out)[0]) == N_MESSAGES - report.messages_lost
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    (tmp_path / "afile").write_text("x")
    for bad, reason in [(tmp_path / "full", "not empty"), (tmp_path / "afile", "not a directory"),
                        (bag, "is the bag itself")]:
        with pytest.raises(BagFormatError, match=reason):
            repair_bag(bag, output_dir=bad)
    assert digest(bag) == before


def _no_leftovers(directory: Path) -> None:
    assert not [p.name for p in directory.rglob("*") if p.name.endswith(".repairing")]


def test_enospc_while_writing_changes_nothing_and_leaves_no_partial_file(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A size-limited writer: the repaired file's writes fail with ENOSPC after 20 kB."""
    bag = write_bag(tmp_path / "nospace")
    path = bag / "nospace_0.mcap"
    path.write_bytes(path.read_bytes()[:-100])  # no footer: needs a rewrite
    before = digest(bag)
    real_open = Path.open

    class Full:
        def __init__(self, stream):
            self._stream, self._written = stream, 0

        def write(self, data):
            self._written += len(data)
            if self._written > 20_000:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self._stream.name))
            return self._stream.write(data)

        def __getattr__(self, name):
            return getattr(self._stream, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._stream.close()

    def limited_open(self, mode="r", *args, **kwargs):
        stream = real_open(self, mode, *args, **kwargs)
        return Full(stream) if self.name.endswith(".repairing") and "b" in mode else stream

    monkeypatch.setattr(Path, "open", limited_open)
    with pytest.raises(RepairError, match=r"No space left on device; nothing was changed.*--output"):
        repair_bag(bag)
    monkeypatch.undo()
    assert digest(bag) == before
    _no_leftovers(bag)
    assert cli.main(["repair", str(bag)]) == 0  # with space, it works


@pytest.fixture
def small_tmpfs(tmp_path: Path):
    """A 1 MiB tmpfs (root and a kernel that allows it), else the test is skipped: the
    ENOSPC-injection test above covers the same path everywhere."""
    mount_point = tmp_path / "tmpfs"
    mount_point.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount_point)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", str(mount_point)], check=False)


def test_full_disk_in_place_refuses_and_output_elsewhere_works(
        tmp_path: Path, small_tmpfs: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture) -> None:
    bag = small_tmpfs / f"bag{uuid.uuid4().hex[:6]}"
    shutil.copytree(write_bag(tmp_path / "src"), bag)
    path = next(bag.glob("*.mcap"))
    path.write_bytes(path.read_bytes()[:-200])
    (small_tmpfs / "filler").write_bytes(b"\0" * (shutil.disk_usage(small_tmpfs).free - 60_000))
    before = digest(bag)
    # The free-space check refuses up front ...
    assert cli.main(["repair", str(bag)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not enough free space" in err and "--output" in err
    assert digest(bag) == before
    # ... and if the estimate is fooled, the real ENOSPC is caught with the same guarantees.
    monkeypatch.setattr(repair_module, "_check_space", lambda *a: None)
    with pytest.raises(RepairError, match="No space left on device"):
        repair_bag(bag)
    assert digest(bag) == before
    _no_leftovers(small_tmpfs)
    monkeypatch.undo()
    out = tmp_path / "elsewhere"
    assert cli.main(["repair", str(bag), "--output", str(out)]) == 0
    assert digest(bag) == before and verify_bag(out).intact
    assert seqs_read_by_rosbags(out)[0] == list(range(len(seqs_read_by_rosbags(out)[0])))


# -- command line and read_run ----------------------------------------------------------------------


def test_cli_check_repair_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bag = write_bag(tmp_path / "c", n=200)
    assert cli.main(["repair", "--check", str(bag)]) == 0
    assert "intact" in capsys.readouterr().out
    offset, length = chunk_offsets(bag / "c_0.mcap")[2]
    flip(bag / "c_0.mcap", offset + 9 + length // 2)
    assert cli.main(["repair", "--check", str(bag)]) == 1
    out = capsys.readouterr().out
    assert "DAMAGED" in out and "CRC mismatch" in out and "messages lost" in out
    assert cli.main(["repair", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "REWRITTEN" in out and "original kept as" in out
    assert cli.main(["repair", "--check", str(bag)]) == 0
    capsys.readouterr()
    assert cli.main(["repair", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "does not exist" in err and "Traceback" not in err
    (tmp_path / "empty").mkdir()
    assert cli.main(["repair", str(tmp_path / "empty")]) == 2
    assert "no storage file" in capsys.readouterr().err


def test_python_m_entry_point_still_works(tmp_path: Path) -> None:
    import sys
    bag = write_bag(tmp_path / "m", n=10)
    proc = subprocess.run([sys.executable, "-m", "ehs_ros.bag.repair", "--check", str(bag)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "intact" in proc.stdout


def test_read_run_refuses_a_damaged_bag_and_names_the_repair_command(tmp_path: Path) -> None:
    pytest.importorskip("rclpy")
    from ehs_ros.runs import RunReadError, read_run

    bag = write_bag(tmp_path / "run", n=200)
    offset, length = chunk_offsets(bag / "run_0.mcap")[1]
    flip(bag / "run_0.mcap", offset + 9 + length // 2)
    with pytest.raises(RunReadError, match=rf"DAMAGED.*ehs-ros repair {bag}"):
        read_run(bag)


def test_a_chunk_cut_short_counts_none_of_its_messages(tmp_path: Path) -> None:
    """The inside of a truncated chunk is not taken message by message: no CRC vouches for it."""
    source = write_bag(tmp_path / "src") / "src_0.mcap"
    data = source.read_bytes()
    (off2, len2), (off3, len3) = chunk_offsets(source)[1:3]
    bag = tmp_path / "cut"
    bag.mkdir()
    (bag / "cut_0.mcap").write_bytes(data[:off3])            # up to the end of chunk 2's indexes
    whole_chunks = verify_bag(bag).files[0]
    assert whole_chunks.status == "incomplete" and whole_chunks.chunks == 2
    (bag / "cut_0.mcap").write_bytes(data[:off3 + 9 + len3 // 2])  # half of chunk 3
    cut = verify_bag(bag).files[0]
    assert cut.status == "damaged" and cut.messages == whole_chunks.messages
    (damage,) = cut.damage
    assert damage.what.startswith("truncated chunk") and damage.start == off3
    assert damage.messages_lost is None and damage.log_time_span_ns is not None


def test_an_interrupted_repair_changes_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C while the second file is rewritten: the first one's new copy is removed too."""
    bag = tmp_path / "two"
    write_bag(tmp_path / "a", n=100)
    write_bag(tmp_path / "b", n=100)
    bag.mkdir()
    for index, src in enumerate(("a", "b")):
        data = (tmp_path / src / f"{src}_0.mcap").read_bytes()
        (bag / f"two_{index}.mcap").write_bytes(data[:-50])
    before = digest(bag)
    real_rewrite = repair_module._rewrite
    calls = []

    def interrupted(source, scan, target):
        calls.append(source.name)
        if len(calls) == 2:
            target.write_bytes(b"partial")
            raise KeyboardInterrupt
        return real_rewrite(source, scan, target)

    monkeypatch.setattr(repair_module, "_rewrite", interrupted)
    with pytest.raises(KeyboardInterrupt):
        repair_bag(bag)
    assert calls == ["two_0.mcap", "two_1.mcap"]
    assert digest(bag) == before
    _no_leftovers(bag)


def test_a_bag_of_another_writer_verifies_intact_and_its_damage_is_found(tmp_path: Path) -> None:
    """rosbags' own rosbag2 writer (other file names, no metadata records, its own chunking)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    bag = tmp_path / "third_party"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection(JS_TOPIC, JOINT_STATE, typestore=TS)
        for seq in range(300):
            writer.write(connection, T0 + seq, joint_state_cdr(seq))
    health = verify_bag(bag)
    assert health.intact and health.messages == 300, health.describe()
    # rosbags stores no chunk CRC: the description says the content could not be checked.
    assert health.files[0].chunks_without_crc == health.files[0].chunks >= 1
    assert "without CRC" in health.describe()
    (path,) = bag.glob("*.mcap")
    offset, length = chunk_offsets(path)[0]
    data = path.read_bytes()
    compression_length = struct.unpack_from("<I", data, offset + 9 + 28)[0]
    first_inner_record = offset + 9 + 32 + compression_length + 8
    flip(path, first_inner_record + 1, 8)  # the length of the chunk's first record
    damaged = verify_bag(bag)
    assert not damaged.intact and damaged.files[0].bad_chunks == 1, damaged.describe()


def test_the_leftover_of_a_killed_repair_is_ignored_by_verify_and_replaced(tmp_path: Path) -> None:
    """kill -9 during a repair can leave a partial <file>.repairing; it is not part of the bag
    and the next repair replaces it."""
    bag = write_bag(tmp_path / "left", n=100)
    path = bag / "left_0.mcap"
    path.write_bytes(path.read_bytes()[:-40])
    (bag / "left_0.mcap.repairing").write_bytes(MAGIC + b"\x01partial")
    health = verify_bag(bag)
    assert [f.path.name for f in health.files] == ["left_0.mcap"]
    report = repair_bag(bag)
    assert report.message_count == 101
    _no_leftovers(bag)
    assert seqs_read_by_rosbags(bag) == (list(range(100)), 101)


# -- what the repaired bag says of itself -----------------------------------------------------

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "samples" / "quasi_continuous-s2"


def mcap_counts(path: Path) -> dict[str, int]:
    """Messages per topic, read with the mcap library (no code of ehs_ros)."""
    from mcap.reader import make_reader

    counts: dict[str, int] = {}
    with path.open("rb") as stream:
        for _schema, channel, _message in make_reader(stream).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def test_a_loss_across_a_chunk_and_its_indexes_is_counted_exactly_and_the_bag_says_incomplete(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """4 KiB zeroed across the end of a chunk and the start of its message indexes: the indexes
    that would count the lost chunk's messages are gone too. The repair still counts the loss
    exactly (the file's summary statistics), marks the bag "repaired: N of M messages lost",
    and read_run and compare say incomplete, with the counts (issue 18, case 4)."""
    from mcap.reader import make_reader

    from ehs_ros.runs import read_run

    if not SAMPLE.is_dir():
        pytest.skip("bags/samples not generated")
    bag = tmp_path / "damaged"
    shutil.copytree(SAMPLE, bag)
    (path,) = bag.glob("*.mcap")
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.chunk_indexes
    chunk = min(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    chunk_end = chunk.chunk_start_offset + chunk.chunk_length
    assert chunk.message_index_length > 4096  # the zeroed bytes end among its indexes
    data = bytearray(path.read_bytes())
    data[chunk_end - 2048:chunk_end + 2048] = bytes(4096)
    path.write_bytes(bytes(data))

    original = mcap_counts(next(SAMPLE.glob("*.mcap")))
    report = repair_bag(bag, output_dir=tmp_path / "fixed")
    kept = mcap_counts(tmp_path / "fixed" / path.name)
    true_lost = {t: n - kept.get(t, 0) for t, n in original.items() if n > kept.get(t, 0)}
    total, lost = sum(original.values()), sum(true_lost.values())
    assert lost > 0 and report.messages_lost == lost
    assert dict(report.files[0].lost_by_topic) == true_lost
    marker = f"repaired: {lost} of {total} messages lost"
    assert report.marker == marker and marker in report.describe()

    run = read_run(tmp_path / "fixed")
    assert run.custom_data["ehs_ros.repaired"] == marker
    assert run.complete is False
    assert run.completeness_summary().startswith(f"INCOMPLETE: {marker}")
    assert run.completeness["topics"]["/plant/joint_state"]["written"] == kept["/plant/joint_state"]
    code = cli.main(["compare", str(tmp_path / "fixed"), "--out", str(tmp_path / "cmp"), "--no-progress",
                     "--no-figures"])
    assert code == 0
    assert f"bag INCOMPLETE: {marker}" in capsys.readouterr().out
    (entry,) = json.loads((tmp_path / "cmp" / "compare.json").read_text())["runs"]
    assert entry["settings"]["completeness"].startswith(f"INCOMPLETE: {marker}")


def test_a_bag_cut_by_a_file_size_limit_is_incomplete_after_repair(tmp_path: Path) -> None:
    """The recorder counted every message and closed its record as complete, but the file was
    cut at the file-size limit: the repair counts the loss from those counts and the bag says
    incomplete (issue 18, cases 4 and 6)."""
    from ehs_ros.runs import completeness_summary

    bag = tmp_path / "cut"
    options = BagWriterOptions(chunk_size_bytes=4096, custom_data={"ehs_ros.completeness": json.dumps(
        {"complete": True, "problems": [], "warnings": [],
         "topics": {JS_TOPIC: {"published": N_MESSAGES, "written": N_MESSAGES}}})})
    with BagWriter(bag, options) as writer:
        js = writer.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE))
        for seq in range(N_MESSAGES):
            writer.write(js, joint_state_cdr(seq), T0 + 1 + seq)
    path = bag / "cut_0.mcap"
    offset, _length = chunk_offsets(path)[len(chunk_offsets(path)) // 2]
    path.write_bytes(path.read_bytes()[:offset])           # cut between two chunks
    report = repair_bag(bag)
    kept = mcap_counts(path)[JS_TOPIC]
    assert 0 < kept < N_MESSAGES
    marker = f"repaired: at least {N_MESSAGES - kept} of {N_MESSAGES} messages lost"
    assert report.marker == marker
    metadata = read_metadata(bag)
    record = json.loads(metadata.custom_data["ehs_ros.completeness"])
    assert record["complete"] is False
    assert record["topics"][JS_TOPIC] == {"published": N_MESSAGES, "written": kept,
                                          "recorded": N_MESSAGES, "lost_in_repair": N_MESSAGES - kept}
    assert completeness_summary(record).startswith(f"INCOMPLETE: {marker}")


def test_read_run_reads_a_bag_whose_summary_statistics_are_damaged_by_scanning_and_warns(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Only the summary's Statistics record is zeroed (it then says 0 messages): nothing is
    lost, so read_run (compare, evaluate) reads every sample by scanning the data section and
    says so in one line, instead of reading 0 or refusing the bag (issue 18, case 5)."""
    from ehs_ros.runs import read_run

    if not SAMPLE.is_dir():
        pytest.skip("bags/samples not generated")
    bag = tmp_path / "stats"
    shutil.copytree(SAMPLE, bag)
    (path,) = bag.glob("*.mcap")
    data = bytearray(path.read_bytes())
    footer = len(data) - 8 - 9 - 20
    pos = struct.unpack_from("<Q", data, footer + 9)[0]        # the summary's start
    while data[pos] != 0x0B:                                    # its Statistics record
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    length = struct.unpack_from("<Q", data, pos + 1)[0]
    data[pos + 9:pos + 9 + length] = bytes(length)
    path.write_bytes(bytes(data))
    run = read_run(bag)
    assert run.message_counts["joint_state"] == read_run(SAMPLE).message_counts["joint_state"] == 3001
    (warning,) = run.bag_warnings
    assert "damaged summary" in warning
    assert f"warning: {warning}\n" in capsys.readouterr().err
