"""QoS profiles as rosbag2 stores them (``offered_qos_profiles``), without rclpy.

rosbag2 (Jazzy, metadata version 9) writes each offered profile as a mapping with policy
*names* (``keep_last``, ``reliable``, ...) and ``{sec, nsec}`` durations:

* in ``metadata.yaml`` as a YAML sequence of those mappings (``[]`` when empty);
* in the MCAP channel's ``offered_qos_profiles`` metadata as the same sequence dumped to a
  YAML *string*.

Older bags (version <= 8) used the rmw enum integers; :meth:`QosProfileRecord.from_mapping`
reads both.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any
from collections.abc import Iterable, Mapping, Sequence

import yaml

from ..config import yaml_error_text
from .errors import BagConfigError, BagFormatError
from .yaml_style import dump

# Policy names in rmw enum order (index == rmw integer value); "unknown" is what rosbag2 writes
# for RMW_QOS_POLICY_*_UNKNOWN, e.g. the history of a profile discovered from the graph.
HISTORY_NAMES = ("system_default", "keep_last", "keep_all", "unknown")
RELIABILITY_NAMES = ("system_default", "reliable", "best_effort", "unknown", "best_available")
DURABILITY_NAMES = ("system_default", "transient_local", "volatile", "unknown", "best_available")
LIVELINESS_NAMES = (
    "system_default", "automatic", "manual_by_node", "manual_by_topic", "unknown",
    "best_available",
)

_NS_PER_S = 1_000_000_000
_INFINITE_NS = 2**63 - 1  # RMW_DURATION_INFINITE


@dataclass(frozen=True, slots=True)
class QosDuration:
    """An rmw_time_t: whole seconds and nanoseconds (both >= 0)."""

    sec: int
    nsec: int

    def __post_init__(self) -> None:
        for field, value in (("sec", self.sec), ("nsec", self.nsec)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise BagConfigError(f"QosDuration.{field}={value!r} is invalid; allowed: int >= 0")

    @classmethod
    def from_nanoseconds(cls, ns: int) -> QosDuration:
        """Split nanoseconds like rmw does; 2**63-1 (infinite) becomes {9223372036, 854775807}."""
        if ns < 0:
            raise BagConfigError(f"duration {ns} ns is invalid; allowed: >= 0")
        return cls(ns // _NS_PER_S, ns % _NS_PER_S)

    @property
    def nanoseconds(self) -> int:
        return self.sec * _NS_PER_S + self.nsec

    def to_mapping(self) -> dict[str, int]:
        return {"sec": self.sec, "nsec": self.nsec}


UNSPECIFIED = QosDuration(0, 0)
INFINITE = QosDuration.from_nanoseconds(_INFINITE_NS)


def _policy(value: Any, names: Sequence[str], field: str) -> str:
    """A policy given as its rosbag2 name or as the rmw integer (version <= 8 bags)."""
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < len(names):
        return names[value]
    if isinstance(value, str) and value.lower() in names:
        return value.lower()
    raise BagConfigError(f"QoS {field}={value!r} is invalid; allowed: {list(names)}")


@dataclass(frozen=True, slots=True)
class QosProfileRecord:
    """One offered QoS profile of a topic, as rosbag2 records it."""

    history: str = "unknown"
    depth: int = 0
    reliability: str = "reliable"
    durability: str = "volatile"
    deadline: QosDuration = INFINITE
    lifespan: QosDuration = INFINITE
    liveliness: str = "automatic"
    liveliness_lease_duration: QosDuration = INFINITE
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self) -> None:
        _policy(self.history, HISTORY_NAMES, "history")
        _policy(self.reliability, RELIABILITY_NAMES, "reliability")
        _policy(self.durability, DURABILITY_NAMES, "durability")
        _policy(self.liveliness, LIVELINESS_NAMES, "liveliness")
        if isinstance(self.depth, bool) or not isinstance(self.depth, int) or self.depth < 0:
            raise BagConfigError(f"QoS depth={self.depth!r} is invalid; allowed: int >= 0")

    def to_mapping(self) -> dict[str, Any]:
        """The mapping rosbag2 v9 writes, keys in rosbag2's order."""
        return {
            "history": self.history,
            "depth": self.depth,
            "reliability": self.reliability,
            "durability": self.durability,
            "deadline": self.deadline.to_mapping(),
            "lifespan": self.lifespan.to_mapping(),
            "liveliness": self.liveliness,
            "liveliness_lease_duration": self.liveliness_lease_duration.to_mapping(),
            "avoid_ros_namespace_conventions": self.avoid_ros_namespace_conventions,
        }

    @classmethod
    def from_mapping(cls, raw: Any) -> QosProfileRecord:
        if not isinstance(raw, Mapping):
            raise BagFormatError(f"QoS profile must be a mapping; got {raw!r}")
        try:
            return cls(
                history=_policy(raw["history"], HISTORY_NAMES, "history"),
                depth=int(raw["depth"]),
                reliability=_policy(raw["reliability"], RELIABILITY_NAMES, "reliability"),
                durability=_policy(raw["durability"], DURABILITY_NAMES, "durability"),
                deadline=_duration(raw["deadline"]),
                lifespan=_duration(raw["lifespan"]),
                liveliness=_policy(raw["liveliness"], LIVELINESS_NAMES, "liveliness"),
                liveliness_lease_duration=_duration(raw["liveliness_lease_duration"]),
                avoid_ros_namespace_conventions=bool(raw["avoid_ros_namespace_conventions"]),
            )
        except KeyError as exc:
            raise BagFormatError(f"QoS profile {dict(raw)!r} lacks key {exc.args[0]!r}") from None


def _duration(raw: Any) -> QosDuration:
    if not isinstance(raw, Mapping) or "sec" not in raw or "nsec" not in raw:
        raise BagFormatError(f"QoS duration must be a mapping with sec and nsec; got {raw!r}")
    return QosDuration(int(raw["sec"]), int(raw["nsec"]))


def qos_profiles_to_list(profiles: Iterable[QosProfileRecord]) -> list[dict[str, Any]]:
    """The value of ``offered_qos_profiles`` in metadata.yaml (version 9)."""
    return [profile.to_mapping() for profile in profiles]


def serialize_qos_profiles(profiles: Iterable[QosProfileRecord]) -> str:
    """The MCAP channel metadata string, as rosbag2's ``serialize_rclcpp_qos_vector`` dumps it."""
    return dump(qos_profiles_to_list(profiles))


def parse_qos_profiles(value: str | Sequence[Any] | None) -> tuple[QosProfileRecord, ...]:
    """Read ``offered_qos_profiles`` given as a YAML string (MCAP, v<=8) or as a sequence (v9)."""
    if value is None or value == "":
        return ()
    if isinstance(value, str):
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise BagFormatError(f"offered_qos_profiles is not valid YAML {yaml_error_text(exc)}") from None
        if value is None:
            return ()
    if not isinstance(value, Sequence) or isinstance(value, (str, bytes)):
        raise BagFormatError(f"offered_qos_profiles must be a sequence; got {value!r}")
    return tuple(QosProfileRecord.from_mapping(item) for item in value)
