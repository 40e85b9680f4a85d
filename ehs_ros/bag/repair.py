"""Repair / reindex a bag directory, e.g. one whose recorder was killed (SIGKILL, OOM, power).

``repair_bag(bag_dir)`` does what ``ros2 bag reindex`` does for metadata.yaml, plus what a
killed MCAP writer leaves undone:

1. Every ``<name>_<N>.mcap`` of the directory (and every file the old metadata.yaml lists) is
   checked. A complete file (summary and footer) is kept as it is. An incomplete one is read
   linearly up to its last complete record (chunks are all-or-nothing, CRC-checked) and
   rewritten as a complete MCAP file with the same schemas, channels, messages and metadata
   records; the original is kept beside it as ``<file>.damaged`` unless ``keep_damaged=False``.
2. metadata.yaml is rebuilt from the files: topics from the channels (type, QoS, type hash),
   message counts and time spans from the messages the files really hold, custom_data and
   ros_distro from the old metadata.yaml (or from the files' ``rosbag2`` records).

After it, the bag opens with rosbag2 and rosbags, and metadata.yaml's counts equal the
messages a reader gets. Running it on an intact bag only rewrites metadata.yaml.

Command line: ``python -m ehs_ros.bag.repair BAG_DIR [--no-backup]``.
"""

from __future__ import annotations

import argparse
import os
import re
import struct
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from .errors import BagFormatError
from .mcap_file import (
    CHANNEL_QOS_KEY,
    CHANNEL_TYPE_HASH_KEY,
    METADATA_RECORD_KEY,
    METADATA_RECORD_NAME,
    PROFILE,
)
from .metadata import (
    METADATA_FILE_NAME,
    NO_START_TIME_NS,
    ROS_DISTRO,
    BagMetadata,
    FileInformation,
    TopicInformation,
    TopicMetadata,
    parse_metadata,
    write_metadata,
)
from .qos import parse_qos_profiles
from .writer import LIBRARY

DAMAGED_SUFFIX = ".damaged"
_READ_ERRORS = (McapError, EOFError, struct.error, ValueError, UnicodeDecodeError)


@dataclass(frozen=True, slots=True)
class FileReport:
    """What repair found in one storage file."""

    path: Path
    intact: bool
    message_count: int
    damaged_copy: Path | None = None  # the original of a rewritten file, if kept
    error: str = ""  # why the original could not be read to its end


@dataclass(frozen=True, slots=True)
class RepairReport:
    """The outcome of :func:`repair_bag`."""

    bag_dir: Path
    files: tuple[FileReport, ...]
    metadata: BagMetadata

    @property
    def message_count(self) -> int:
        return self.metadata.message_count

    @property
    def rewritten(self) -> tuple[FileReport, ...]:
        return tuple(report for report in self.files if not report.intact)


@dataclass(slots=True)
class _TopicScan:
    metadata: TopicMetadata
    count: int = 0


class _Scan:
    """Channels, counts and time spans gathered over all files of the bag."""

    def __init__(self) -> None:
        self.topics: dict[str, _TopicScan] = {}
        self.files: list[FileInformation] = []
        self.rosbag2_records: list[str] = []

    def add_channel(self, channel: Channel, schema: Schema | None) -> None:
        if channel.topic in self.topics:
            return
        self.topics[channel.topic] = _TopicScan(TopicMetadata(
            name=channel.topic,
            type=schema.name if schema is not None else "",
            serialization_format=channel.message_encoding,
            offered_qos_profiles=parse_qos_profiles(channel.metadata.get(CHANNEL_QOS_KEY, "")),
            type_description_hash=channel.metadata.get(CHANNEL_TYPE_HASH_KEY, ""),
        ))


def _file_index(path: Path, bag_name: str) -> int | None:
    match = re.fullmatch(re.escape(bag_name) + r"_(\d+)\.mcap", path.name)
    return int(match.group(1)) if match else None


def _storage_files(bag_dir: Path, old: BagMetadata | None) -> list[Path]:
    names = {p.name for p in bag_dir.glob("*.mcap") if _file_index(p, bag_dir.name) is not None}
    if old is not None:
        names.update(Path(p).name for p in old.relative_file_paths if (bag_dir / p).is_file())
    return sorted((bag_dir / n for n in names),
                  key=lambda p: (_file_index(p, bag_dir.name) is None,
                                 _file_index(p, bag_dir.name) or 0, p.name))


def _is_complete(path: Path) -> bool:
    """Footer, summary and statistics present (a file without statistics is rewritten)."""
    try:
        with path.open("rb") as stream:
            summary = make_reader(stream).get_summary()
            return summary is not None and summary.statistics is not None
    except _READ_ERRORS:
        return False


def _records(path: Path) -> Iterator[object]:
    """Records of an MCAP file in order (chunks opened), stopping at the end of valid data."""
    with path.open("rb") as stream:
        yield from StreamReader(stream, skip_magic=False, validate_crcs=True).records


def _scan_complete(path: Path, scan: _Scan) -> int:
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        stats = summary.statistics
        for channel in summary.channels.values():
            scan.add_channel(channel, summary.schemas.get(channel.schema_id))
        for channel_id, count in stats.channel_message_counts.items():
            scan.topics[summary.channels[channel_id].topic].count += count
        for record in reader.iter_metadata():
            if record.name == METADATA_RECORD_NAME and METADATA_RECORD_KEY in record.metadata:
                scan.rosbag2_records.append(record.metadata[METADATA_RECORD_KEY])
    count = stats.message_count
    scan.files.append(FileInformation(
        path=path.name,
        starting_time_ns=stats.message_start_time if count else NO_START_TIME_NS,
        duration_ns=stats.message_end_time - stats.message_start_time if count else 0,
        message_count=count,
    ))
    return count


def _rewrite_incomplete(path: Path, scan: _Scan, keep_damaged: bool) -> FileReport:
    """Copy the readable prefix of ``path`` into a complete MCAP file that replaces it."""
    tmp = path.with_name(path.name + ".repairing")
    schemas: dict[int, Schema] = {}
    channel_ids: dict[int, int] = {}
    schema_ids: dict[int, int] = {}
    topic_of: dict[int, str] = {}
    count, first, last, error = 0, NO_START_TIME_NS, -1, ""
    with tmp.open("wb") as out:
        writer = Writer(out, compression=CompressionType.NONE)
        started = False
        try:
            for record in _records(path):
                if isinstance(record, Header):
                    writer.start(profile=record.profile or PROFILE, library=record.library
                                 or LIBRARY)
                    started = True
                    continue
                if not started:
                    writer.start(profile=PROFILE, library=LIBRARY)
                    started = True
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel) and record.id not in channel_ids:
                    schema = schemas.get(record.schema_id)
                    if schema is not None and schema.id not in schema_ids:
                        schema_ids[schema.id] = writer.register_schema(
                            schema.name, schema.encoding, schema.data)
                    channel_ids[record.id] = writer.register_channel(
                        record.topic, record.message_encoding,
                        schema_ids.get(record.schema_id, 0), dict(record.metadata))
                    scan.add_channel(record, schema)
                    topic_of[record.id] = record.topic
                elif isinstance(record, Message) and record.channel_id in channel_ids:
                    writer.add_message(channel_ids[record.channel_id], record.log_time,
                                       record.data, record.publish_time, record.sequence)
                    scan.topics[topic_of[record.channel_id]].count += 1
                    count += 1
                    first, last = min(first, record.log_time), max(last, record.log_time)
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                    if record.name == METADATA_RECORD_NAME and METADATA_RECORD_KEY in \
                            record.metadata:
                        scan.rosbag2_records.append(record.metadata[METADATA_RECORD_KEY])
                elif isinstance(record, Footer):
                    break
        except _READ_ERRORS as exc:
            error = f"{type(exc).__name__}: {exc}"
        if not started:
            writer.start(profile=PROFILE, library=LIBRARY)
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    damaged: Path | None = None
    if keep_damaged:
        damaged = path.with_name(path.name + DAMAGED_SUFFIX)
        os.replace(path, damaged)
    os.replace(tmp, path)
    scan.files.append(FileInformation(
        path=path.name,
        starting_time_ns=first if count else NO_START_TIME_NS,
        duration_ns=last - first if count else 0,
        message_count=count,
    ))
    return FileReport(path, intact=False, message_count=count, damaged_copy=damaged, error=error)


def _old_metadata(bag_dir: Path) -> BagMetadata | None:
    path = bag_dir / METADATA_FILE_NAME
    if not path.is_file():
        return None
    try:
        return parse_metadata(path.read_text(encoding="utf-8"), str(path))
    except (BagFormatError, OSError):
        return None


def _custom_data_and_distro(old: BagMetadata | None, scan: _Scan) -> tuple[dict[str, str], str]:
    if old is not None:
        return dict(old.custom_data), old.ros_distro
    for text in reversed(scan.rosbag2_records):  # the newest record of the last file first
        try:
            recorded = parse_metadata(f"rosbag2_bagfile_information:\n{_indent(text)}")
            return dict(recorded.custom_data), recorded.ros_distro
        except BagFormatError:
            continue
    return {}, ROS_DISTRO


def _indent(text: str) -> str:
    return "\n".join("  " + line for line in text.splitlines())


def repair_bag(bag_dir: str | Path, *, keep_damaged: bool = True) -> RepairReport:
    """Make ``bag_dir`` a complete bag again and rebuild its metadata.yaml (see module doc)."""
    bag_dir = Path(bag_dir)
    if not bag_dir.is_dir():
        raise BagFormatError(f"bag directory {str(bag_dir)!r} does not exist")
    old = _old_metadata(bag_dir)
    paths = _storage_files(bag_dir, old)
    if not paths:
        raise BagFormatError(
            f"{bag_dir} holds no storage file; allowed: {bag_dir.name}_<N>.mcap files"
        )
    scan = _Scan()
    reports: list[FileReport] = []
    for path in paths:
        if _is_complete(path):
            reports.append(FileReport(path, intact=True, message_count=_scan_complete(path, scan)))
        else:
            reports.append(_rewrite_incomplete(path, scan, keep_damaged))
    if old is not None:  # topics the old metadata knew but no file has a channel for
        for info in old.topics_with_message_count:
            scan.topics.setdefault(info.topic_metadata.name, _TopicScan(info.topic_metadata))
    custom_data, distro = _custom_data_and_distro(old, scan)
    starts = [f.starting_time_ns for f in scan.files if f.message_count]
    ends = [f.starting_time_ns + f.duration_ns for f in scan.files if f.message_count]
    metadata = BagMetadata(
        topics_with_message_count=tuple(
            TopicInformation(t.metadata, t.count) for t in scan.topics.values()
        ),
        files=tuple(scan.files),
        starting_time_ns=min(starts) if starts else NO_START_TIME_NS,
        duration_ns=max(ends) - min(starts) if starts else 0,
        custom_data=custom_data,
        ros_distro=distro,
    )
    write_metadata(bag_dir, metadata)
    return RepairReport(bag_dir, tuple(reports), metadata)


reindex_bag = repair_bag  # the name ``ros2 bag reindex`` users look for


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ehs_ros.bag.repair",
        description="Complete the .mcap files of a killed recording and rebuild metadata.yaml.",
    )
    parser.add_argument("bag_dir", type=Path)
    parser.add_argument("--no-backup", action="store_true",
                        help=f"do not keep rewritten originals as <file>{DAMAGED_SUFFIX}")
    args = parser.parse_args(argv)
    try:
        report = repair_bag(args.bag_dir, keep_damaged=not args.no_backup)
    except BagFormatError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for file in report.files:
        state = "intact" if file.intact else f"rewritten ({file.error or 'no footer'})"
        print(f"{file.path.name}: {file.message_count} messages, {state}")
    print(f"{report.bag_dir}: {report.message_count} messages in "
          f"{len(report.metadata.topics_with_message_count)} topics; metadata.yaml rebuilt")
    return 0


if __name__ == "__main__":
    sys.exit(main())
