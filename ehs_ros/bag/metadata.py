"""rosbag2 bag metadata (``metadata.yaml``, version 9 as ROS 2 Jazzy writes it).

The layout follows rosbag2_storage's yaml-cpp encoding: top key ``rosbag2_bagfile_information``
with, in this order, version, storage_identifier, duration{nanoseconds},
starting_time{nanoseconds_since_epoch}, message_count, topics_with_message_count
[{topic_metadata{name, type, serialization_format, offered_qos_profiles,
type_description_hash}, message_count}], compression_format, compression_mode,
relative_file_paths, files [{path, starting_time, duration, message_count}], custom_data,
ros_distro. A bag without messages has starting_time 2**63-1, as rosbag2 writes it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from collections.abc import Mapping

import yaml

from .._atomic import write_text_atomic
from ..config import yaml_error_text
from .errors import BagConfigError, BagFormatError
from .qos import QosProfileRecord, parse_qos_profiles, qos_profiles_to_list
from .yaml_style import dump

METADATA_FILE_NAME = "metadata.yaml"
METADATA_VERSION = 9
STORAGE_IDENTIFIER = "mcap"
SERIALIZATION_FORMAT = "cdr"
ROS_DISTRO = "jazzy"
NO_START_TIME_NS = 2**63 - 1  # std::chrono::nanoseconds::max(): "no message yet"
ROOT_KEY = "rosbag2_bagfile_information"


@dataclass(frozen=True, slots=True)
class TopicMetadata:
    """What rosbag2 knows of a topic: name, type, encoding, offered QoS, RIHS01 type hash."""

    name: str
    type: str
    serialization_format: str = SERIALIZATION_FORMAT
    offered_qos_profiles: tuple[QosProfileRecord, ...] = ()
    type_description_hash: str = ""

    def __post_init__(self) -> None:
        if not self.name.startswith("/"):
            raise BagConfigError(f"topic name {self.name!r} is invalid; allowed: starts with '/'")
        if self.type.count("/") != 2:
            raise BagConfigError(
                f"type {self.type!r} of topic {self.name!r} is invalid; allowed: 'pkg/msg/Name'"
            )

    def to_mapping(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "type": self.type,
            "serialization_format": self.serialization_format,
            "offered_qos_profiles": qos_profiles_to_list(self.offered_qos_profiles),
            "type_description_hash": self.type_description_hash,
        }


@dataclass(frozen=True, slots=True)
class TopicInformation:
    """A topic and how many of its messages the bag holds."""

    topic_metadata: TopicMetadata
    message_count: int = 0


@dataclass(frozen=True, slots=True)
class FileInformation:
    """One storage file of the bag (relative path) with its time span and message count."""

    path: str
    starting_time_ns: int = NO_START_TIME_NS
    duration_ns: int = 0
    message_count: int = 0


@dataclass(frozen=True, slots=True)
class BagMetadata:
    """The content of metadata.yaml."""

    topics_with_message_count: tuple[TopicInformation, ...] = ()
    files: tuple[FileInformation, ...] = ()
    starting_time_ns: int = NO_START_TIME_NS
    duration_ns: int = 0
    custom_data: Mapping[str, str] = field(default_factory=dict)
    version: int = METADATA_VERSION
    storage_identifier: str = STORAGE_IDENTIFIER
    compression_format: str = ""
    compression_mode: str = ""
    ros_distro: str = ROS_DISTRO

    @property
    def message_count(self) -> int:
        return sum(topic.message_count for topic in self.topics_with_message_count)

    @property
    def relative_file_paths(self) -> tuple[str, ...]:
        return tuple(info.path for info in self.files)

    def with_custom_data(self, custom_data: Mapping[str, str]) -> BagMetadata:
        return replace(self, custom_data=dict(custom_data))

    def to_mapping(self) -> dict[str, Any]:
        """The mapping under ``rosbag2_bagfile_information``, keys in rosbag2's order."""
        return {
            "version": self.version,
            "storage_identifier": self.storage_identifier,
            "duration": {"nanoseconds": self.duration_ns},
            "starting_time": {"nanoseconds_since_epoch": self.starting_time_ns},
            "message_count": self.message_count,
            "topics_with_message_count": [
                {"topic_metadata": info.topic_metadata.to_mapping(),
                 "message_count": info.message_count}
                for info in self.topics_with_message_count
            ],
            "compression_format": self.compression_format,
            "compression_mode": self.compression_mode,
            "relative_file_paths": list(self.relative_file_paths),
            "files": [
                {"path": info.path,
                 "starting_time": {"nanoseconds_since_epoch": info.starting_time_ns},
                 "duration": {"nanoseconds": info.duration_ns},
                 "message_count": info.message_count}
                for info in self.files
            ],
            "custom_data": {key: self.custom_data[key] for key in sorted(self.custom_data)},
            "ros_distro": self.ros_distro,
        }


def dump_metadata(metadata: BagMetadata) -> str:
    """metadata.yaml text (rosbag2's ``MetadataIo::write_metadata`` layout)."""
    return dump({ROOT_KEY: metadata.to_mapping()})


def dump_serialized_metadata(metadata: BagMetadata) -> str:
    """The ``serialized_metadata`` value rosbag2's MCAP storage keeps in a ``rosbag2`` record."""
    return dump(metadata.to_mapping())


def write_metadata(bag_dir: str | Path, metadata: BagMetadata, *, fsync: bool = True) -> Path:
    """Write ``<bag_dir>/metadata.yaml`` atomically (temporary file, fsync unless ``fsync`` is
    False, os.replace)."""
    bag_dir = Path(bag_dir)
    target = bag_dir / METADATA_FILE_NAME
    # mode 0644: mkstemp makes 0600; a bag is read by other users and tools
    write_text_atomic(target, dump_metadata(metadata), mode=0o644, prefix=".metadata.", suffix=".yaml.tmp",
                      fsync=fsync)
    return target


def absolute_name(name: str) -> str:
    """A topic name as stored in a bag, as rosbag2 plays it: older rosbag2 versions stored
    relative names (no leading ``/``), which its player resolves against its own namespace,
    the root: ``"/" + name``."""
    return name if name.startswith("/") or not name else "/" + name


def parse_metadata(text: str, source: str = METADATA_FILE_NAME) -> BagMetadata:
    """Parse metadata.yaml text (any version rosbag2 reads: 4..9)."""
    try:
        document = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise BagFormatError(f"{source}: not valid YAML {yaml_error_text(exc)}") from None
    if not isinstance(document, Mapping) or not isinstance(document.get(ROOT_KEY), Mapping):
        raise BagFormatError(f"{source}: top level must be a mapping with key {ROOT_KEY!r}")
    raw = document[ROOT_KEY]
    try:
        topics = tuple(
            TopicInformation(
                TopicMetadata(
                    name=absolute_name(item["topic_metadata"]["name"]),
                    type=item["topic_metadata"]["type"],
                    serialization_format=item["topic_metadata"]["serialization_format"],
                    offered_qos_profiles=parse_qos_profiles(
                        item["topic_metadata"].get("offered_qos_profiles")),
                    type_description_hash=item["topic_metadata"].get("type_description_hash")
                    or "",
                ),
                int(item["message_count"]),
            )
            for item in raw.get("topics_with_message_count") or ()
        )
        files = tuple(
            FileInformation(
                path=str(item["path"]),
                starting_time_ns=int(item["starting_time"]["nanoseconds_since_epoch"]),
                duration_ns=int(item["duration"]["nanoseconds"]),
                message_count=int(item["message_count"]),
            )
            for item in raw.get("files") or ()
        )
        if not files:  # versions < 5 list only relative_file_paths
            files = tuple(FileInformation(str(p)) for p in raw.get("relative_file_paths") or ())
        custom = raw.get("custom_data") or {}
        return BagMetadata(
            topics_with_message_count=topics,
            files=files,
            starting_time_ns=int(raw["starting_time"]["nanoseconds_since_epoch"]),
            duration_ns=int(raw["duration"]["nanoseconds"]),
            custom_data={str(k): str(v) for k, v in custom.items()},
            version=int(raw["version"]),
            storage_identifier=str(raw["storage_identifier"]),
            compression_format=str(raw.get("compression_format") or ""),
            compression_mode=str(raw.get("compression_mode") or ""),
            ros_distro=str(raw.get("ros_distro") or ROS_DISTRO),
        )
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise BagFormatError(f"{source}: missing or invalid field: {exc!r}") from None


def read_metadata(bag_dir: str | Path) -> BagMetadata:
    """Read ``<bag_dir>/metadata.yaml``."""
    path = Path(bag_dir) / METADATA_FILE_NAME
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise BagFormatError(f"cannot read {path}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise BagFormatError(f"{path}: not UTF-8 text (byte {exc.start}): not a metadata.yaml") from None
    return parse_metadata(text, str(path))
