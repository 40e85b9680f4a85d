"""Repair / reindex a bag directory: a killed recording, a truncated or corrupted file, a lost metadata.yaml.

``repair_bag(bag_dir)`` does what ``ros2 bag reindex`` does for metadata.yaml, plus what a
killed MCAP writer leaves undone, and says exactly what could not be saved:

1. Every ``*.mcap`` file of the directory is checked by :func:`ehs_ros.bag.verify.scan_file`
   (every chunk CRC-checked; see that module). The directory and its files may have any name:
   a renamed bag directory keeps files named after its old name.
2. An intact file is kept as it is. Any other file is rewritten as a complete MCAP file from
   everything readable in it: header, schemas, channels, ``rosbag2`` metadata records,
   attachments and the messages of every good chunk, including the chunks after a corrupted
   one. What was lost is reported per file: the damaged byte ranges, the messages lost (where
   the file's message indexes or summary still count them) and their log-time span.
3. metadata.yaml is rebuilt from the files: topics from the channels (type, QoS, type hash),
   message counts and time spans from the messages the files really hold, custom_data and
   ros_distro from the old metadata.yaml (if readable) or from the files' ``rosbag2`` records.

Nothing of the original is changed until everything new is written: the new files go to
temporary ``<name>.repairing`` files in the target directory (after a free-space check), are
read back and verified, and only then renamed into place. A failure (a full disk, an I/O error,
Ctrl-C) removes every temporary file and leaves the bag as it was. In place, each rewritten
original is kept as ``<file>.damaged`` (unless ``keep_damaged=False``); with ``output_dir`` the
repaired bag is written to a new directory and the original is not touched at all.

Command line: ``ehs-ros repair BAG [--output DIR] [--check] [--no-backup]``, also
``python -m ehs_ros.bag.repair``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.records import Channel, Schema
from mcap.writer import CompressionType, Writer

from ..loop import completeness
from .errors import BagError, BagFormatError, RepairError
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
    dump_metadata,
    parse_metadata,
)
from .qos import parse_qos_profiles
from .verify import (
    BagHealth,
    Damage,
    FileHealth,
    FileScan,
    iter_attachments,
    iter_messages,
    metadata_problems,
    scan_file,
    storage_files,
    verify_bag,
)
from .writer import LIBRARY

DAMAGED_SUFFIX = ".damaged"
TEMP_SUFFIX = ".repairing"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}
SPACE_MARGIN_BYTES = 1 << 20  # beyond the estimate: metadata.yaml, summaries, file-system slack


@dataclass(frozen=True, slots=True)
class FileReport:
    """What repair found in one storage file and what it did."""

    path: Path                      # the file in the repaired bag
    intact: bool                    # kept unchanged (True) or rewritten (False)
    message_count: int              # messages the repaired file holds
    damaged_copy: Path | None = None  # the original of a rewritten file, if kept
    error: str = ""                 # the first reason the original was not intact
    status: str = "intact"          # of the original: intact | incomplete | damaged | unreadable
    messages_lost: int | None = 0   # None: the original does not say how many
    damage: tuple[Damage, ...] = ()
    problems: tuple[str, ...] = ()
    lost_by_topic: tuple[tuple[str, int], ...] = ()
    lost_exact: bool = True         # False: messages_lost is a lower bound

    def describe(self) -> str:
        if self.intact:
            return f"{self.path.name}: {self.message_count} messages, intact"
        if self.status == "incomplete":
            lost = ("messages lost: the ones the recorder had not yet flushed when it stopped "
                    "(not in the file)")
        else:
            lost = ("messages lost: " + ("unknown" if self.messages_lost is None else
                                         f"{'' if self.lost_exact else 'at least '}{self.messages_lost}"))
            if self.lost_by_topic:
                lost += " (" + ", ".join(f"{t}: {c}" for t, c in self.lost_by_topic) + ")"
        lines = [f"{self.path.name}: {self.message_count} messages kept, REWRITTEN "
                 f"(original {self.status}); {lost}"]
        lines += [f"  - {p}" for p in self.problems]
        lines += [f"  - lost {d.describe()}" for d in self.damage]
        if self.damaged_copy is not None:
            lines.append(f"  - original kept as {self.damaged_copy}")
        return "\n".join(lines)


@dataclass(frozen=True, slots=True)
class RepairReport:
    """The outcome of :func:`repair_bag`."""

    bag_dir: Path                   # the bag that was read
    files: tuple[FileReport, ...]
    metadata: BagMetadata
    output_dir: Path | None = None  # where the repaired bag is (None: in place)
    metadata_problems: tuple[str, ...] = ()  # what was wrong with the old metadata.yaml
    changed: bool = True            # False: the bag was intact, nothing written
    #: "repaired: N of M messages lost" as marked in the bag (custom_data ehs_ros.repaired);
    #: "" when nothing was lost
    marker: str = ""

    @property
    def message_count(self) -> int:
        return self.metadata.message_count

    @property
    def rewritten(self) -> tuple[FileReport, ...]:
        return tuple(report for report in self.files if not report.intact)

    @property
    def messages_lost(self) -> int | None:
        """Messages known lost over all files; None if some file does not say."""
        counts = [f.messages_lost for f in self.files if not f.intact]
        return None if any(c is None for c in counts) else sum(c or 0 for c in counts)

    @property
    def target_dir(self) -> Path:
        return self.output_dir or self.bag_dir

    def describe(self) -> str:
        lines = [f.describe() for f in self.files]
        lines += [f"old metadata.yaml: {p}" for p in self.metadata_problems]
        topics = len(self.metadata.topics_with_message_count)
        if not self.changed:
            lines.append(f"{self.bag_dir}: intact, {self.message_count} messages in {topics} "
                         "topics; nothing changed")
        else:
            lost = self.messages_lost
            lines.append(f"{self.target_dir}: {self.message_count} messages in {topics} topics; "
                         f"{len(self.rewritten)} of {len(self.files)} files rewritten, "
                         f"messages lost: {'unknown' if lost is None else lost}; "
                         "metadata.yaml rebuilt")
            if self.marker:
                lines.append(f"bag marked {self.marker!r}; its completeness record says "
                             "incomplete")
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# building the new bag


class _Topics:
    """Topic metadata and message counts gathered over all files of the bag."""

    def __init__(self) -> None:
        self.metadata: dict[str, TopicMetadata] = {}
        self.counts: dict[str, int] = {}

    def add_channel(self, channel: Channel, schema: Schema | None) -> None:
        if channel.topic in self.metadata:
            return
        self.metadata[channel.topic] = TopicMetadata(
            name=channel.topic,
            type=schema.name if schema is not None else "",
            serialization_format=channel.message_encoding,
            offered_qos_profiles=parse_qos_profiles(channel.metadata.get(CHANNEL_QOS_KEY, "")),
            type_description_hash=channel.metadata.get(CHANNEL_TYPE_HASH_KEY, ""),
        )
        self.counts.setdefault(channel.topic, 0)

    def count(self, topic: str, n: int = 1) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + n


def _rewrite(source: Path, scan: FileScan, target: Path) -> tuple[int, int, int, dict[str, int]]:
    """Write everything readable of ``source`` into the new complete MCAP file ``target``.

    Returns (messages, first log time, last log time, messages by topic).
    """
    header = scan.header
    compression = _COMPRESSION.get(scan.compression, CompressionType.NONE)
    count, first, last = 0, NO_START_TIME_NS, -1
    by_topic: dict[str, int] = {}
    with target.open("xb") as out:
        writer = Writer(out, compression=compression)
        writer.start(profile=(header.profile if header else "") or PROFILE,
                     library=(header.library if header else "") or LIBRARY)
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data)
                      for sid, s in sorted(scan.schemas.items())}
        channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding,
                                                    schema_ids.get(c.schema_id, 0),
                                                    dict(c.metadata))
                       for cid, c in sorted(scan.channels.items())}
        for record in scan.metadata:
            writer.add_metadata(record.name, dict(record.metadata))
        for attachment in iter_attachments(source, scan):
            writer.add_attachment(attachment.create_time, attachment.log_time, attachment.name,
                                  attachment.media_type, attachment.data)
        for message in iter_messages(source, scan):
            writer.add_message(channel_ids[message.channel_id], message.log_time, message.data,
                               message.publish_time, message.sequence)
            topic = scan.channels[message.channel_id].topic
            by_topic[topic] = by_topic.get(topic, 0) + 1
            count += 1
            first, last = min(first, message.log_time), max(last, message.log_time)
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    return count, first, last, by_topic


def _stats_of_intact(scan: FileScan) -> tuple[int, int, int]:
    """(messages, first, last log time) of an intact file, from its good records."""
    count, first, last = 0, NO_START_TIME_NS, -1
    for message in iter_messages(scan.health.path, scan):
        count += 1
        first, last = min(first, message.log_time), max(last, message.log_time)
    return count, first, last


def _custom_data_and_distro(old: BagMetadata | None,
                            records: list[str]) -> tuple[dict[str, str], str]:
    if old is not None:
        return dict(old.custom_data), old.ros_distro
    for text in reversed(records):  # the newest record of the last file first
        try:
            recorded = parse_metadata(f"rosbag2_bagfile_information:\n{_indent(text)}")
            return dict(recorded.custom_data), recorded.ros_distro
        except BagFormatError:
            continue
    return {}, ROS_DISTRO


def _indent(text: str) -> str:
    return "\n".join("  " + line for line in text.splitlines())


def _free_name(path: Path) -> Path:
    """``path`` if free, else ``path.1``, ``path.2``... (never overwrite an older backup)."""
    candidate, n = path, 0
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.name}.{n}")
    return candidate


def _check_output_dir(bag_dir: Path, output_dir: Path) -> None:
    if output_dir.resolve() == bag_dir.resolve():
        raise BagFormatError(f"--output {output_dir}: is the bag itself; omit --output to "
                             "repair in place")
    if output_dir.exists():
        if not output_dir.is_dir():
            raise BagFormatError(f"--output {output_dir}: exists and is not a directory; give "
                                 "a new directory")
        if any(output_dir.iterdir()):
            raise BagFormatError(f"--output {output_dir}: exists and is not empty; give a new "
                                 "or empty directory")
    parent = output_dir.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise BagFormatError(f"--output {output_dir}: cannot create it ({parent} is not a "
                             "writable directory)")


def _check_space(target_dir: Path, needed: int, in_place: bool) -> None:
    free = shutil.disk_usage(target_dir).free
    if needed + SPACE_MARGIN_BYTES > free:
        hint = ("; nothing was changed. Free some space, or write the repaired bag to another "
                "disk with --output DIR") if in_place else "; nothing was written"
        raise RepairError(f"not enough free space in {target_dir}: the repair needs about "
                          f"{needed + SPACE_MARGIN_BYTES} bytes, {free} are free{hint}")


def repair_bag(bag_dir: str | Path, *, output_dir: str | Path | None = None,
               keep_damaged: bool = True) -> RepairReport:
    """Repair ``bag_dir`` in place, or into the new directory ``output_dir`` (see module doc).

    Raises BagFormatError (not a bag directory, bad ``output_dir``) or RepairError (no space,
    I/O error: nothing of the original changed, no temporary file left).
    """
    bag_dir = Path(bag_dir)
    if not bag_dir.is_dir():
        raise BagFormatError(f"bag directory {str(bag_dir)!r} does not exist or is not a directory")
    out_dir = None if output_dir is None else Path(output_dir)
    if out_dir is not None:
        _check_output_dir(bag_dir, out_dir)
    paths = storage_files(bag_dir)
    if not paths:
        raise BagFormatError(f"{bag_dir} holds no storage file; allowed: a directory with "
                             "<name>_<N>.mcap files and metadata.yaml")
    scans = [scan_file(p) for p in paths]
    old_metadata, meta_problems = metadata_problems(bag_dir, [s.health for s in scans])
    health = BagHealth(bag_dir, tuple(s.health for s in scans), tuple(meta_problems))
    target = out_dir or bag_dir
    in_place = out_dir is None

    topics = _Topics()
    rosbag2_records: list[str] = []
    for scan in scans:
        for channel in scan.channels.values():
            topics.add_channel(channel, scan.schemas.get(channel.schema_id))
        rosbag2_records += [r.metadata[METADATA_RECORD_KEY] for r in scan.metadata
                            if r.name == METADATA_RECORD_NAME and METADATA_RECORD_KEY in r.metadata]

    if health.intact and in_place:
        files = []
        for scan in scans:
            count, first, last = _stats_of_intact(scan)
            files.append(_file_info(scan.health.path.name, count, first, last))
            for topic, n in scan.health.messages_by_topic:
                topics.count(topic, n)
        metadata = _bag_metadata(topics, files, old_metadata, rosbag2_records)
        return RepairReport(bag_dir, tuple(FileReport(s.health.path, True, s.health.messages)
                                           for s in scans), metadata, None, (), changed=False)

    needed = sum(s.health.size_bytes for s in scans if in_place is False or not s.health.intact)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    temps: list[Path] = []
    created_out = out_dir is not None
    try:
        _check_space(target, needed, in_place)
        plan: list[tuple[FileScan, Path, Path]] = []  # (scan, temporary file, final path)
        infos: list[FileInformation] = []
        for scan in scans:
            name = scan.health.path.name
            tmp = target / f"{name}{TEMP_SUFFIX}"
            if tmp.exists():
                tmp.unlink()  # a leftover of an older, killed repair: ours to replace
            if scan.health.intact:
                count, first, last = _stats_of_intact(scan)
                for topic, n in scan.health.messages_by_topic:
                    topics.count(topic, n)
                if in_place:
                    infos.append(_file_info(name, count, first, last))
                    continue
                temps.append(tmp)
                shutil.copyfile(scan.health.path, tmp)
            else:
                temps.append(tmp)
                count, first, last, by_topic = _rewrite(scan.health.path, scan, tmp)
                for topic, n in by_topic.items():
                    topics.count(topic, n)
                check = scan_file(tmp).health
                if not check.intact or check.messages != count:
                    raise RepairError(f"the rewritten {name} does not read back intact "
                                      f"({check.status}); nothing was changed")
            infos.append(_file_info(name, count, first, last))
            plan.append((scan, tmp, target / name))
        metadata = _bag_metadata(topics, infos, old_metadata, rosbag2_records)
        metadata, marker = _mark_repaired(metadata, [s.health for s in scans], old_metadata)
        meta_tmp = target / f"{METADATA_FILE_NAME}{TEMP_SUFFIX}"
        temps.append(meta_tmp)
        with meta_tmp.open("w", encoding="utf-8") as stream:
            stream.write(dump_metadata(metadata))
            stream.flush()
            os.fsync(stream.fileno())
    except BaseException as exc:
        for tmp in temps:
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass
        if created_out and out_dir is not None and not any(out_dir.iterdir()):
            out_dir.rmdir()
        if isinstance(exc, OSError):
            where = f" {exc.filename}" if exc.filename else ""
            raise RepairError(f"cannot write{where}: {exc.strerror or exc}; nothing was changed, "
                              "no partial file left" + (" (write the repaired bag elsewhere "
                                                        "with --output DIR)" if in_place else "")
                              ) from None
        raise

    # Everything is written: only renames from here on (they need no space).
    reports: list[FileReport] = []
    for scan, tmp, final in plan:
        h = scan.health
        damaged_copy = None
        if in_place and not h.intact and keep_damaged:
            damaged_copy = _free_name(final.with_name(final.name + DAMAGED_SUFFIX))
            _keep_original(final, damaged_copy)
        os.replace(tmp, final)  # atomic: the bag never lacks the file
        if h.intact:
            continue
        reports.append(FileReport(
            final, False, _count_of(infos, final.name), damaged_copy,
            error=(h.problems + tuple(d.describe() for d in h.damage) + ("",))[0],
            status=h.status, messages_lost=h.messages_lost, damage=h.damage, problems=h.problems,
            lost_by_topic=h.lost_by_topic, lost_exact=h.lost_exact))
    meta_final = target / METADATA_FILE_NAME
    if in_place and keep_damaged and meta_final.exists() and old_metadata is None:
        _keep_original(meta_final, _free_name(meta_final.with_name(METADATA_FILE_NAME + DAMAGED_SUFFIX)))
    os.replace(meta_tmp, meta_final)
    by_name = {r.path.name: r for r in reports}
    ordered = tuple(by_name.get(s.health.path.name) or FileReport(
        target / s.health.path.name, True, s.health.messages) for s in scans)
    return RepairReport(bag_dir, ordered, metadata, out_dir, tuple(meta_problems), changed=True,
                        marker=marker)


def _mark_repaired(metadata: BagMetadata, files: list[FileHealth],
                   old: BagMetadata | None) -> tuple[BagMetadata, str]:
    """``metadata`` with the completeness record rewritten from what the repair kept, and the
    bag marked ``repaired: N of M messages lost`` (custom_data), when anything was lost.

    The loss per topic is the larger of what the files say (their summary statistics, else the
    lost chunks' message indexes) and what the bag said before (the old metadata.yaml's and
    the recorder's record's counts, which a file that lost its summary cannot contradict).
    """
    kept = {t.topic_metadata.name: t.message_count for t in metadata.topics_with_message_count}
    from_files: dict[str, int] = {}
    exact, unknown = True, False
    for health in files:
        if health.intact:
            continue
        exact &= health.lost_exact
        unknown |= health.messages_lost is None
        for topic, n in health.lost_by_topic:
            from_files[topic] = from_files.get(topic, 0) + n
    custom = dict(metadata.custom_data)
    record = _json_dict(custom.get(completeness.CUSTOM_DATA_KEY))
    before: dict[str, int] = {}
    if old is not None:
        before = {t.topic_metadata.name: t.message_count for t in old.topics_with_message_count}
    recorded = record.get("topics") if record is not None else None
    for name, entry in (recorded.items() if isinstance(recorded, dict) else ()):
        written = entry.get("recorded", entry.get("written")) if isinstance(entry, dict) else None
        if isinstance(written, int) and not isinstance(written, bool):
            before[name] = max(before.get(name, 0), written)
    lost: dict[str, int] = {}
    for name in set(kept) | set(from_files) | set(before):
        n = max(from_files.get(name, 0), before.get(name, 0) - kept.get(name, 0))
        if n > from_files.get(name, 0):
            exact = False   # the files cannot count this loss: the old counts are all we have
        if n > 0:
            lost[name] = n
    if unknown and lost:
        exact, unknown = False, False   # a lower bound, from the old counts
    if not lost and not unknown:
        return metadata, ""
    new_record = completeness.record_after_repair(record, kept, lost, exact, unknown)
    marker = str(new_record["repaired"]["text"])
    custom[completeness.CUSTOM_DATA_KEY] = json.dumps(new_record, sort_keys=True,
                                                      separators=(",", ":"))
    custom[completeness.REPAIRED_KEY] = marker
    return metadata.with_custom_data(custom), marker


def _json_dict(text: str | None) -> dict[str, Any] | None:
    try:
        value = json.loads(text) if text else None
    except ValueError:
        return None
    return value if isinstance(value, dict) else None


def _keep_original(path: Path, backup: Path) -> None:
    """Make ``backup`` name the original ``path`` without a moment where ``path`` is missing:
    a hard link (no space needed), else (a file system without links) a rename."""
    try:
        os.link(path, backup)
    except OSError:
        os.replace(path, backup)


def _count_of(infos: list[FileInformation], name: str) -> int:
    return next(i.message_count for i in infos if i.path == name)


def _file_info(name: str, count: int, first: int, last: int) -> FileInformation:
    return FileInformation(path=name, starting_time_ns=first if count else NO_START_TIME_NS,
                           duration_ns=last - first if count else 0, message_count=count)


def _bag_metadata(topics: _Topics, files: list[FileInformation], old: BagMetadata | None,
                  rosbag2_records: list[str]) -> BagMetadata:
    if old is not None:  # topics the old metadata knew but no file has a channel for
        for info in old.topics_with_message_count:
            topics.metadata.setdefault(info.topic_metadata.name, info.topic_metadata)
    custom_data, distro = _custom_data_and_distro(old, rosbag2_records)
    starts = [f.starting_time_ns for f in files if f.message_count]
    ends = [f.starting_time_ns + f.duration_ns for f in files if f.message_count]
    return BagMetadata(
        topics_with_message_count=tuple(
            TopicInformation(meta, topics.counts.get(name, 0))
            for name, meta in topics.metadata.items()),
        files=tuple(files),
        starting_time_ns=min(starts) if starts else NO_START_TIME_NS,
        duration_ns=max(ends) - min(starts) if starts else 0,
        custom_data=custom_data,
        ros_distro=distro,
    )


reindex_bag = repair_bag  # the name ``ros2 bag reindex`` users look for


# ---------------------------------------------------------------------------------------------
# command line (``ehs-ros repair`` and ``python -m ehs_ros.bag.repair``)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag_dir", type=Path, metavar="BAG",
                        help="bag directory (metadata.yaml and .mcap files; any name)")
    parser.add_argument("--output", type=Path, default=None, metavar="DIR",
                        help="write the repaired bag to this new directory; the original is "
                             "not touched (default: repair in place)")
    parser.add_argument("--check", action="store_true",
                        help="only verify: print the bag's health, exit 0 if intact, 1 if not")
    parser.add_argument("--no-backup", action="store_true",
                        help=f"in place, do not keep rewritten originals as <file>{DAMAGED_SUFFIX}")


def run(args: argparse.Namespace) -> int:
    """Verify or repair; raises BagError subclasses (the caller prints one line)."""
    if args.check:
        if args.output is not None:
            raise BagFormatError("--check and --output: --check writes nothing; give one of them")
        health = verify_bag(args.bag_dir)
        print(health.describe())
        return 0 if health.intact else 1
    report = repair_bag(args.bag_dir, output_dir=args.output, keep_damaged=not args.no_backup)
    print(report.describe())
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ehs_ros.bag.repair",
        description="Verify a bag, salvage every readable chunk of its .mcap files, report what "
                    "was lost and rebuild metadata.yaml.")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except BagError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
