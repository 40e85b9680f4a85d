"""QoS of the replay publishers (no rclpy): from the bag's offered QoS, overridable per topic.

* :func:`replay_qos` adapts a topic's recorded offers the way ``ros2 bag play`` does: reliable
  only if every recorded publisher was reliable, transient_local only if every one was
  (a latched settings topic stays latched), else best_effort / volatile; keep_last with the
  deepest recorded depth (10 when the bag has no offers).
* :func:`load_qos_overrides` reads ``--qos-profile-overrides-path`` files in rosbag2's format::

      /plant/joint_state:
        reliability: best_effort
        depth: 100
      /controller/settings:
        durability: transient_local
        deadline: {sec: 0, nsec: 0}

  every policy optional (history, depth, reliability, durability, deadline, lifespan,
  liveliness, liveliness_lease_duration, avoid_ros_namespace_conventions); names as in
  metadata.yaml or rmw integers, durations as ``{sec, nsec}``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any
from collections.abc import Mapping, Sequence

import yaml

from ..bag.errors import BagConfigError, BagFormatError
from ..bag.qos import (
    DURABILITY_NAMES,
    HISTORY_NAMES,
    LIVELINESS_NAMES,
    RELIABILITY_NAMES,
    QosDuration,
    QosProfileRecord,
)
from ..config import ConfigError, yaml_error_text

DEFAULT_DEPTH = 10
INFINITE_NS = 2**63 - 1   # RMW_DURATION_INFINITE
_POLICIES = {"history": HISTORY_NAMES, "reliability": RELIABILITY_NAMES,
             "durability": DURABILITY_NAMES, "liveliness": LIVELINESS_NAMES}
_DURATIONS = ("deadline", "lifespan", "liveliness_lease_duration")
KEYS = ("history", "depth", "reliability", "durability", *_DURATIONS, "liveliness",
        "avoid_ros_namespace_conventions")


def replay_qos(offered: Sequence[QosProfileRecord]) -> QosProfileRecord:
    """One publisher profile that every recorded subscriber pattern would have matched."""
    if not offered:
        return QosProfileRecord(history="keep_last", depth=DEFAULT_DEPTH, reliability="reliable",
                                durability="volatile")
    reliable = all(p.reliability == "reliable" for p in offered)
    latched = all(p.durability == "transient_local" for p in offered)
    depth = max((p.depth for p in offered if p.history == "keep_last" and p.depth > 0),
                default=DEFAULT_DEPTH)
    return QosProfileRecord(history="keep_last", depth=depth,
                            reliability="reliable" if reliable else "best_effort",
                            durability="transient_local" if latched else "volatile")


#: Said of a recorded profile whose history is "unknown": what a recorder learns of a
#: publisher's QoS over DDS discovery carries no history or depth (rosbag2 records the same).
UNANNOUNCED = "history and depth not announced"


def describe_offered(profile: QosProfileRecord) -> str:
    """A recorded (offered) profile in words: reliability, durability, history and depth when
    known, and every policy that is not the default (deadline, lifespan, liveliness)."""
    parts = [profile.reliability, profile.durability]
    if profile.history == "keep_last":
        parts.append(f"keep_last {profile.depth}")
    elif profile.history == "keep_all":
        parts.append("keep_all")
    elif profile.history == "system_default":
        parts.append("history system_default")
    else:
        parts.append(UNANNOUNCED)
    for field in _DURATIONS:
        ns = getattr(profile, field).nanoseconds
        if 0 < ns < INFINITE_NS:
            parts.append(f"{field.replace('_', ' ')} {ns / 1e9:g} s")
    if profile.liveliness != "automatic":
        parts.append(f"liveliness {profile.liveliness}")
    return ", ".join(parts)


def describe_replayed(profile: QosProfileRecord) -> str:
    """The profile a replay publisher uses, short (``reliable/volatile/depth 10``)."""
    return f"{profile.reliability}/{profile.durability}/depth {profile.depth}"


def apply_override(profile: QosProfileRecord, override: Mapping[str, Any]) -> QosProfileRecord:
    return replace(profile, **override)


def _policy(topic: str, key: str, value: Any) -> Any:
    where = f"QoS override of {topic}: {key}={value!r}"
    if key in _POLICIES:
        names = _POLICIES[key]
        if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < len(names):
            return names[value]
        if isinstance(value, str) and value.lower() in names:
            return value.lower()
        raise ConfigError(f"{where} is invalid; allowed: {', '.join(names)}")
    if key == "depth":
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ConfigError(f"{where} is invalid; allowed: an integer >= 0")
        return value
    if key in _DURATIONS:
        if not isinstance(value, Mapping) or set(value) - {"sec", "nsec"}:
            raise ConfigError(f"{where} is invalid; allowed: {{sec: S, nsec: N}}")
        try:
            return QosDuration(int(value.get("sec", 0)), int(value.get("nsec", 0)))
        except (BagConfigError, TypeError, ValueError) as exc:
            raise ConfigError(f"{where} is invalid: {exc}") from None
    if key == "avoid_ros_namespace_conventions":
        if not isinstance(value, bool):
            raise ConfigError(f"{where} is invalid; allowed: true or false")
        return value
    raise ConfigError(f"QoS override of {topic}: unknown key {key!r}; allowed: {', '.join(KEYS)}")


def parse_qos_overrides(document: Any, source: str = "QoS overrides") -> dict[str, dict[str, Any]]:
    if document is None:
        return {}
    if not isinstance(document, Mapping):
        raise ConfigError(f"{source}: must map topic names to QoS policies, got {type(document).__name__}")
    out: dict[str, dict[str, Any]] = {}
    for topic, policies in document.items():
        if not isinstance(topic, str) or not topic.startswith("/"):
            raise ConfigError(f"{source}: topic {topic!r} is invalid; allowed: absolute names ('/...')")
        if not isinstance(policies, Mapping):
            raise ConfigError(f"{source}: {topic} must map policy names to values")
        out[topic] = {key: _policy(topic, key, value) for key, value in policies.items()}
    return out


def load_qos_overrides(path: str | Path) -> dict[str, dict[str, Any]]:
    """``{topic: {policy: value}}`` from a rosbag2 QoS overrides YAML file."""
    path = Path(path)
    try:
        document = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"parameter qos_profile_overrides_path={str(path)!r}: cannot read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"parameter qos_profile_overrides_path={str(path)!r}: not valid YAML "
                          f"{yaml_error_text(exc)}") from None
    try:
        return parse_qos_overrides(document, str(path))
    except BagFormatError as exc:  # pragma: no cover - defensive
        raise ConfigError(str(exc)) from None
