"""Bags for the reader and replay tests, written by two writers that share no code with the
reader: rosbags' Writer (a third-party rosbag2 writer: versions 8 and 9, mcap and sqlite3,
zstd compression) and the project's BagWriter. Not a test module (no test_ prefix)."""

from __future__ import annotations

import shutil
from pathlib import Path
from collections.abc import Sequence

import numpy as np
import yaml
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_JAZZY)
T0 = 1_700_000_000_000_000_000           # ns since the epoch
JS_TOPIC = "/ehs/plant/joint_state"
STRING_TOPIC = "/chatter"
JOINT_STATE = "sensor_msgs/msg/JointState"
STRING = "std_msgs/msg/String"
INFINITE = QosTime(9223372036, 854775807)
RELIABLE_LATCHED = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
                       INFINITE, INFINITE, QosLiveliness.AUTOMATIC, INFINITE, False)
BEST_EFFORT = Qos(QosHistory.KEEP_LAST, 10, QosReliability.BEST_EFFORT, QosDurability.VOLATILE,
                  INFINITE, INFINITE, QosLiveliness.AUTOMATIC, INFINITE, False)


def joint_state_cdr(seq: int, stamp_ns: int) -> bytes:
    """A JointState whose position[0] is ``seq`` (stamped ``stamp_ns``)."""
    types = TS.types
    msg = types[JOINT_STATE](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
            frame_id=""),
        name=["cylinder"], position=np.array([float(seq)]), velocity=np.array([0.5 * seq]),
        effort=np.array([-1.0]))
    return bytes(TS.serialize_cdr(msg, JOINT_STATE))


def string_cdr(text: str) -> bytes:
    return bytes(TS.serialize_cdr(TS.types[STRING](data=text), STRING))


def seq_of(data: bytes) -> int:
    return int(TS.deserialize_cdr(data, JOINT_STATE).position[0])


def schedule(count: int, period_ns: int = 1_000_000, every_string: int = 10) -> list[tuple[str, int, bytes]]:
    """(topic, log_time_ns, cdr) in time order: a JointState every period, a String every
    ``every_string`` periods (text = 'msg <k>')."""
    out = []
    for k in range(count):
        t = T0 + k * period_ns
        out.append((JS_TOPIC, t, joint_state_cdr(k, t)))
        if every_string and k % every_string == 0:
            out.append((STRING_TOPIC, t + 1, string_cdr(f"msg {k}")))
    return out


def write_rosbags(path: Path, messages: Sequence[tuple[str, int, bytes]], *, version: int = 9,
                  storage: str = "mcap", compression: str | None = None) -> Path:
    """A bag written by rosbags' Writer (``compression``: None, 'file' or 'message', zstd)."""
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    writer = Writer(path, version=version, storage_plugin=plugin)
    if compression:
        writer.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
    with writer:
        conns = {
            JS_TOPIC: writer.add_connection(JS_TOPIC, JOINT_STATE, typestore=TS,
                                            offered_qos_profiles=[BEST_EFFORT]),
            STRING_TOPIC: writer.add_connection(STRING_TOPIC, STRING, typestore=TS,
                                                offered_qos_profiles=[RELIABLE_LATCHED]),
        }
        for topic, t, data in messages:
            writer.write(conns[topic], t, data)
    return path


def write_rosbags_split(path: Path, messages: Sequence[tuple[str, int, bytes]], parts: int, *,
                        version: int = 9, storage: str = "mcap") -> Path:
    """A split bag: rosbags writes ``parts`` bags of consecutive slices; their storage files go
    into one directory as <name>_<i>.<ext>, with a metadata.yaml that lists them all (as
    rosbag2 writes a split recording)."""
    path.mkdir(parents=True)
    size = -(-len(messages) // parts)
    merged = None
    for i in range(parts):
        part_dir = path.parent / f".{path.name}.part{i}"
        write_rosbags(part_dir, messages[i * size:(i + 1) * size], version=version, storage=storage)
        meta = yaml.safe_load((part_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        (source,) = meta["relative_file_paths"]
        name = f"{path.name}_{i}{Path(source).suffix}"
        shutil.move(str(part_dir / Path(source).name), str(path / name))
        shutil.rmtree(part_dir)
        meta["relative_file_paths"] = [name]
        for f in meta.get("files", []):
            f["path"] = name
        if merged is None:
            merged = meta
            continue
        merged["relative_file_paths"] += meta["relative_file_paths"]
        merged["files"] += meta.get("files", [])
        end = max(merged["starting_time"]["nanoseconds_since_epoch"] + merged["duration"]["nanoseconds"],
                  meta["starting_time"]["nanoseconds_since_epoch"] + meta["duration"]["nanoseconds"])
        merged["duration"]["nanoseconds"] = end - merged["starting_time"]["nanoseconds_since_epoch"]
        merged["message_count"] += meta["message_count"]
        counts = {t["topic_metadata"]["name"]: t for t in merged["topics_with_message_count"]}
        for t in meta["topics_with_message_count"]:
            counts[t["topic_metadata"]["name"]]["message_count"] += t["message_count"]
    (path / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": merged}))
    return path


def write_project_bag(path: Path, messages: Sequence[tuple[str, int, bytes]], *, max_bytes: int = 0,
                      publish_offset_ns: int = 0, chunk_size_bytes: int = 768 * 1024) -> Path:
    """A bag written by ehs_ros.bag.BagWriter (split at ``max_bytes`` if > 0); publish time =
    log time - publish_offset_ns."""
    from ehs_ros.bag import BagWriter, BagWriterOptions, SplitPolicy, TopicMetadata

    options = BagWriterOptions(split=SplitPolicy(max_bytes=max_bytes, max_duration_s=0),
                               chunk_size_bytes=chunk_size_bytes)
    with BagWriter(path, options) as bag:
        handles = {JS_TOPIC: bag.add_topic(TopicMetadata(JS_TOPIC, JOINT_STATE)),
                   STRING_TOPIC: bag.add_topic(TopicMetadata(STRING_TOPIC, STRING))}
        for topic, t, data in messages:
            bag.write(handles[topic], data, t, t - publish_offset_ns)
    return path
