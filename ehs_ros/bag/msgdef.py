"""Message definitions for MCAP schemas, resolved the way rosbag2 does it (without rclpy).

rosbag2's ``LocalMessageDefinitionSource`` stores a type's schema as encoding ``ros2msg`` and
text: the type's own ``.msg`` file verbatim, then for every dependency not seen yet (depth
first, each type's dependencies in sorted order) a newline, a line of 80 ``=``, a line
``MSG: <dependency as written in the field, e.g. std_msgs/Header>`` and that file's text.

``.msg`` files are looked up in ``<share>/<pkg>/msg/``: through the ament index when
AMENT_PREFIX_PATH is set, else in ``sys.prefix/share/<pkg>``. The RIHS01 type hash comes from
the ``<Name>.json`` type description that rosidl installs beside the ``.msg``.
"""

from __future__ import annotations

import functools
import json
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from .errors import MessageDefinitionNotFoundError

ENCODING_ROS2MSG = "ros2msg"
ENCODING_NONE = ""  # no definition available (rosbag2 says "unknown"; readers take "" as none)
DELIMITER = "=" * 80 + "\n"
MAX_RECURSION_DEPTH = 50

_TYPE_NAME = re.compile(r"^([a-zA-Z0-9_]+)/(?:msg/|srv/)?([a-zA-Z0-9_]+)$")
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
})
_FIELD_NAME = re.compile(r"[A-Za-z0-9_]+")
_HEADER_TYPES = frozenset({"std_msgs/Header", "std_msgs/msg/Header"})


@dataclass(frozen=True, slots=True)
class MessageDefinition:
    """An MCAP schema for a ROS 2 message type: name, encoding, full text, RIHS01 hash."""

    type_name: str
    encoding: str
    text: str
    type_description_hash: str = ""

    @classmethod
    def unavailable(cls, type_name: str) -> MessageDefinition:
        return cls(type_name, ENCODING_NONE, "", "")


def _split_type(type_name: str) -> tuple[str, str]:
    match = _TYPE_NAME.match(type_name)
    if not match:
        raise MessageDefinitionNotFoundError(
            f"message type {type_name!r} is not understood; allowed: 'pkg/msg/Name' or 'pkg/Name'"
        )
    return match.group(1), match.group(2)


def share_directory(package: str) -> Path:
    """``share/<package>``: the ament index's when AMENT_PREFIX_PATH is set, else sys.prefix's."""
    if os.environ.get("AMENT_PREFIX_PATH"):
        try:
            from ament_index_python.packages import get_package_share_directory

            return Path(get_package_share_directory(package))
        except (ImportError, LookupError, ValueError):
            pass  # not in the index: fall back to this interpreter's prefix
    return Path(sys.prefix) / "share" / package


def _msg_file(type_name: str, suffix: str) -> Path:
    package, name = _split_type(type_name)
    return share_directory(package) / "msg" / f"{name}{suffix}"


@functools.cache
def _read_msg(type_name: str) -> str:
    path = _msg_file(type_name, ".msg")
    try:
        return path.read_text(encoding="utf-8")
    except OSError:
        raise MessageDefinitionNotFoundError(
            f"no .msg definition for {type_name!r}: {path} does not exist"
        ) from None


def _dependencies(text: str, package: str) -> list[str]:
    found: set[str] = set()
    for match in _FIELD_TYPE.finditer(text):
        field_type = match.group(1)
        if field_type in _PRIMITIVES:
            continue
        found.add(field_type if "/" in field_type else f"{package}/{field_type}")
    return sorted(found)


def _full_text(type_name: str) -> str:
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise MessageDefinitionNotFoundError(
                f"reached max recursion depth resolving the definition of {type_name!r}"
            )
        text = _read_msg(name)
        result = text
        for dependency in _dependencies(text, _split_type(name)[0]):
            if dependency not in seen:
                seen.add(dependency)
                result += "\n" + DELIMITER + f"MSG: {dependency}\n" + append(dependency, depth - 1)
        return result

    return append(type_name, MAX_RECURSION_DEPTH)


@functools.cache
def type_description_hash(type_name: str) -> str:
    """The RIHS01 hash of ``pkg/msg/Name`` from its installed ``.json``, or "" if unknown."""
    try:
        path = _msg_file(type_name, ".json")
        data = json.loads(path.read_text(encoding="utf-8"))
    except (MessageDefinitionNotFoundError, OSError, ValueError):
        return ""
    package, name = _split_type(type_name)
    for entry in data.get("type_hashes", ()):
        if entry.get("type_name") == f"{package}/msg/{name}":
            return str(entry.get("hash_string", ""))
    return ""


@functools.cache
def load_message_definition(type_name: str) -> MessageDefinition:
    """The rosbag2-style ``ros2msg`` schema of ``type_name`` (e.g. ``sensor_msgs/msg/JointState``).

    Raises MessageDefinitionNotFoundError if the type or one of its dependencies has no .msg.
    """
    return MessageDefinition(
        type_name, ENCODING_ROS2MSG, _full_text(type_name), type_description_hash(type_name)
    )


def starts_with_header(type_name: str) -> bool:
    """True if the first field of the type is a ``std_msgs/Header`` (its stamp leads the CDR)."""
    try:
        text = _read_msg(type_name)
    except MessageDefinitionNotFoundError:
        return False
    package = _split_type(type_name)[0]
    for line in text.splitlines():
        tokens = line.split("#", 1)[0].split(None, 1)
        if len(tokens) < 2:
            continue
        field_type, rest = tokens
        name = _FIELD_NAME.match(rest)
        if name and rest[name.end():].lstrip().startswith("="):
            continue  # a constant ("uint8 X=1"), not a field
        qualified = field_type if "/" in field_type else f"{package}/{field_type}"
        return qualified in _HEADER_TYPES
    return False
