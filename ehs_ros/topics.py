"""The topic contract of the ehs_ros loop: names, message types and QoS from topics.yaml.

Every node reads ``msgs_config/topics.yaml`` through this module, so a name or a QoS choice
changes in one place. The yaml is found in the source tree (``<repo>/msgs_config``) or, when the
package is installed, in ``<sys.prefix>/share/ehs_ros/msgs_config`` (same search as
:func:`ehs_ros.config.config_dir`).

Typical use::

    from ehs_ros import topics

    spec = topics.topic("joint_state")          # TopicSpec(key, name, type, qos, doc)
    spec.name                                   # "plant/joint_state" (relative, as in the yaml)
    topics.topic_name("joint_state", "/rig1")   # "/rig1/plant/joint_state" (resolved)
    qos = topics.qos_profile(spec.qos)          # rclpy.qos.QoSProfile
    msg_cls = topics.message_class(spec.type)   # sensor_msgs.msg.JointState

Names: the loop's topics are relative (``plant/joint_state``), so a node resolves them under
its namespace and ``-r __ns:=/rig1`` on every node of a loop gives a complete, separate loop;
only ``/clock`` (and ``/diagnostics``) are absolute. :func:`resolve_name` does what rcl does
for these names, :func:`check_namespace` validates a namespace the way rcl does, and
:func:`loop_namespaces` / :func:`select_namespace` find the loops a bag holds (a bag of the
former absolute ``/ehs/...`` names is a loop in namespace ``/ehs``).

rclpy is imported only by the functions that return rclpy objects, so tools that only need
names and types (e.g. the bag writer) can use this module without ROS.
"""

from __future__ import annotations

import functools
import importlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from collections.abc import Iterable, Mapping

import yaml

from ehs_ros.config import ConfigError, yaml_error_text
from ehs_ros.config import config_dir as _project_config_dir

if TYPE_CHECKING:  # pragma: no cover - typing only
    from rclpy.qos import QoSProfile

TOPICS_FILE_NAME = "topics.yaml"

RELIABILITY_VALUES = ("reliable", "best_effort", "system_default")
DURABILITY_VALUES = ("volatile", "transient_local", "system_default")
HISTORY_VALUES = ("keep_last", "keep_all", "system_default")
ROOT_NAMESPACE = "/"
#: One token of a ROS name: letters, digits, underscores, not starting with a digit
#: (rcl/rmw validation, without substitutions such as {node}).
_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_RELATIVE_NAME = re.compile(rf"{_TOKEN}(?:/{_TOKEN})*")
NAMESPACE_MAX_LENGTH = 254   # rmw: RMW_NAMESPACE_MAX_LENGTH (255) without the terminator
#: The topics whose presence marks a loop in a bag (keys of topics.yaml).
LOOP_ANCHOR_KEYS = ("diagnostics", "joint_state", "valve_voltage")


class TopicsConfigError(ConfigError):
    """topics.yaml is missing, malformed, or asked for something it does not define."""


class NamespaceError(ConfigError):
    """A namespace is not a legal ROS namespace, or names no loop of a bag."""


def check_namespace(namespace: str, what: str = "namespace") -> str:
    """``namespace`` as an absolute ROS namespace (``rig1`` and ``/rig1`` give ``/rig1``;
    ``""`` and ``/`` the root ``/``). NamespaceError (one line naming the value and the rule)
    for anything rcl would refuse: empty tokens (``//``, a trailing ``/``), a token starting
    with a digit, characters other than letters, digits, ``_`` and ``/``, more than 254
    characters."""
    if not isinstance(namespace, str):
        raise NamespaceError(f"{what}={namespace!r} is invalid; allowed: a ROS namespace such as /rig1")
    if namespace in ("", ROOT_NAMESPACE):
        return ROOT_NAMESPACE
    body = namespace[1:] if namespace.startswith("/") else namespace
    if not _RELATIVE_NAME.fullmatch(body) or len(body) + 1 > NAMESPACE_MAX_LENGTH:
        raise NamespaceError(
            f"{what}={namespace!r} is invalid; allowed: a ROS namespace such as /rig1 (tokens of "
            "letters, digits and _ separated by single '/', no token starting with a digit, no "
            f"trailing '/', at most {NAMESPACE_MAX_LENGTH} characters)")
    return "/" + body


def resolve_name(name: str, namespace: str = ROOT_NAMESPACE) -> str:
    """The fully qualified name of topic ``name`` for a node in ``namespace`` (rcl's
    expansion for plain names): absolute names stay, relative ones go under the namespace."""
    if name.startswith("/"):
        return name
    ns = check_namespace(namespace)
    return f"{ns.rstrip('/')}/{name}"


def namespace_of(resolved: str, name: str) -> str | None:
    """The namespace under which relative ``name`` resolved to ``resolved`` (None if it
    did not): ``namespace_of("/rig1/plant/joint_state", "plant/joint_state") == "/rig1"``."""
    if name.startswith("/"):
        return ROOT_NAMESPACE if resolved == name else None
    if resolved == "/" + name:
        return ROOT_NAMESPACE
    if resolved.endswith("/" + name) and resolved.startswith("/"):
        ns = resolved[: -len(name) - 1]
        try:
            return check_namespace(ns)
        except NamespaceError:
            return None
    return None


@dataclass(frozen=True, slots=True)
class QosSpec:
    """One named QoS profile of topics.yaml (the ``qos_profiles`` section)."""

    name: str
    reliability: str
    durability: str
    history: str
    depth: int

    @classmethod
    def from_mapping(cls, name: str, raw: Any) -> QosSpec:
        if not isinstance(raw, Mapping):
            raise TopicsConfigError(
                f"qos profile {name!r} must be a mapping with reliability, durability, history, "
                f"depth; got {raw!r}"
            )
        reliability = _choice(raw, "reliability", RELIABILITY_VALUES, f"qos profile {name!r}")
        durability = _choice(raw, "durability", DURABILITY_VALUES, f"qos profile {name!r}")
        history = _choice(raw, "history", HISTORY_VALUES, f"qos profile {name!r}")
        depth = raw.get("depth", 0 if history == "keep_all" else None)
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 0:
            raise TopicsConfigError(
                f"qos profile {name!r}: depth={depth!r} is invalid; allowed: an integer >= 0 "
                "(required for keep_last)"
            )
        if history == "keep_last" and depth == 0:
            raise TopicsConfigError(
                f"qos profile {name!r}: depth=0 with history keep_last; allowed: depth >= 1"
            )
        return cls(name, reliability, durability, history, depth)


@dataclass(frozen=True, slots=True)
class TopicSpec:
    """One topic of topics.yaml (the ``topics`` section)."""

    key: str
    name: str
    type: str
    qos: str
    doc: str = ""


@dataclass(frozen=True, slots=True)
class TopicsConfig:
    """The parsed contract: QoS profiles by name and topics by key, in file order."""

    path: Path
    profiles: Mapping[str, QosSpec]
    topics: Mapping[str, TopicSpec]

    def topic(self, key: str) -> TopicSpec:
        try:
            return self.topics[key]
        except KeyError:
            raise TopicsConfigError(
                f"unknown topic key {key!r} in {self.path}; allowed: {sorted(self.topics)}"
            ) from None

    def by_name(self, name: str) -> TopicSpec | None:
        """The topic with this name as topics.yaml writes it (e.g. ``plant/joint_state``), or None."""
        for spec in self.topics.values():
            if spec.name == name:
                return spec
        return None

    def by_resolved_name(self, resolved: str, namespace: str = ROOT_NAMESPACE) -> TopicSpec | None:
        """The topic that resolves to ``resolved`` in ``namespace`` (e.g.
        ``/rig1/plant/joint_state`` in ``/rig1``), or None."""
        for spec in self.topics.values():
            if resolve_name(spec.name, namespace) == resolved:
                return spec
        return None

    def profile(self, name: str) -> QosSpec:
        try:
            return self.profiles[name]
        except KeyError:
            raise TopicsConfigError(
                f"unknown qos profile {name!r} in {self.path}; allowed: {sorted(self.profiles)}"
            ) from None

    def names(self) -> list[str]:
        """All topic names as topics.yaml writes them (relative, and /clock), in file order."""
        return [spec.name for spec in self.topics.values()]

    def resolved_names(self, namespace: str = ROOT_NAMESPACE) -> list[str]:
        """All topic names resolved in ``namespace``, in file order."""
        return [resolve_name(spec.name, namespace) for spec in self.topics.values()]


def _choice(raw: Mapping[str, Any], field: str, allowed: tuple[str, ...], where: str) -> str:
    value = raw.get(field)
    if value not in allowed:
        raise TopicsConfigError(f"{where}: {field}={value!r} is invalid; allowed: {list(allowed)}")
    return value


def config_dir() -> Path:
    """Directory holding topics.yaml (``msgs_config/``: the source tree's, else the installed one).

    The search order is :func:`ehs_ros.config.config_dir`'s, so every config file of the
    project comes from the same place.
    """
    directory = _project_config_dir()
    if not (directory / TOPICS_FILE_NAME).is_file():
        raise TopicsConfigError(f"{TOPICS_FILE_NAME} not found in {directory}")
    return directory


def parse_config(text: str, path: Path) -> TopicsConfig:
    """Parse topics.yaml text; ``path`` is only used in error messages."""
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise TopicsConfigError(f"{path}: not valid YAML {yaml_error_text(exc)}") from None
    if not isinstance(raw, Mapping):
        raise TopicsConfigError(f"{path}: top level must be a mapping with qos_profiles, topics")
    raw_profiles = raw.get("qos_profiles")
    raw_topics = raw.get("topics")
    if not isinstance(raw_profiles, Mapping) or not isinstance(raw_topics, Mapping):
        raise TopicsConfigError(f"{path}: needs mappings 'qos_profiles' and 'topics'")
    profiles = {name: QosSpec.from_mapping(name, value) for name, value in raw_profiles.items()}
    topics: dict[str, TopicSpec] = {}
    for key, value in raw_topics.items():
        if not isinstance(value, Mapping):
            raise TopicsConfigError(f"{path}: topic {key!r} must be a mapping; got {value!r}")
        name, type_, qos = value.get("name"), value.get("type"), value.get("qos")
        if not isinstance(name, str) or not _RELATIVE_NAME.fullmatch(name.removeprefix("/")):
            raise TopicsConfigError(
                f"{path}: topic {key!r}: name={name!r} is invalid; allowed: a ROS topic name, "
                "relative (resolved under the node's namespace, e.g. 'plant/joint_state') or "
                "absolute ('/clock')"
            )
        if not isinstance(type_, str) or type_.count("/") != 2:
            raise TopicsConfigError(
                f"{path}: topic {key!r}: type={type_!r} is invalid; allowed: 'pkg/msg/Name'"
            )
        if qos not in profiles:
            raise TopicsConfigError(
                f"{path}: topic {key!r}: qos={qos!r} is not a profile; allowed: {sorted(profiles)}"
            )
        topics[str(key)] = TopicSpec(str(key), name, type_, str(qos), str(value.get("doc") or ""))
    return TopicsConfig(path, profiles, topics)


@functools.cache
def _load_cached(path: Path) -> TopicsConfig:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise TopicsConfigError(f"cannot read {path}: {exc.strerror}") from None
    return parse_config(text, path)


def load_config(path: str | Path | None = None) -> TopicsConfig:
    """Load (and cache) topics.yaml; ``path`` defaults to :func:`config_dir`/topics.yaml."""
    resolved = Path(path) if path is not None else config_dir() / TOPICS_FILE_NAME
    return _load_cached(resolved.resolve())


def topic(key: str, config: TopicsConfig | None = None) -> TopicSpec:
    """The topic with this key of topics.yaml (e.g. ``"joint_state"``)."""
    return (config or load_config()).topic(key)


def topic_name(key: str, namespace: str = ROOT_NAMESPACE, config: TopicsConfig | None = None) -> str:
    """The fully qualified name of topic ``key`` for nodes in ``namespace`` (default the root
    namespace: ``/plant/joint_state``; ``/clock`` in any namespace)."""
    return resolve_name(topic(key, config).name, namespace)


def loop_ros_arguments(namespace: str) -> list[str]:
    """The ROS arguments that put a node into the loop of ``namespace``: ``__ns`` and the
    loop's own ``clock`` (``/clock`` remapped into the namespace), so that two lockstep loops on
    one domain do not share one simulated time, and likewise its own ``diagnostics`` (one
    monitor per rig; ``/diagnostics`` in the root namespace). NamespaceError for an illegal
    namespace."""
    ns = check_namespace(namespace)
    return ["-r", f"__ns:={ns}", "-r", f"{topic('clock').name}:=clock",
            "-r", f"{topic('ros_diagnostics').name}:=diagnostics"]


def loop_namespaces(names: Iterable[str], config: TopicsConfig | None = None) -> list[str]:
    """The namespaces under which ``names`` (e.g. a bag's topics) hold a loop: those where a
    topic of LOOP_ANCHOR_KEYS appears, sorted. A bag of the former absolute names
    (``/ehs/plant/joint_state``) holds a loop in ``/ehs``."""
    config = config or load_config()
    anchors = [config.topic(key).name for key in LOOP_ANCHOR_KEYS]
    found = set()
    for resolved in names:
        for anchor in anchors:
            ns = namespace_of(resolved, anchor)
            if ns is not None:
                found.add(ns)
    return sorted(found)


def select_namespace(names: Iterable[str], namespace: str | None, where: str,
                     config: TopicsConfig | None = None) -> str:
    """The namespace of the loop to read among ``names``: ``namespace`` (checked: the names
    must hold a loop there), or with None the only loop they hold. NamespaceError naming
    ``where`` and the namespaces found otherwise; with no loop at all, the root namespace."""
    names = list(names)
    found = loop_namespaces(names, config)
    if namespace is not None:
        ns = check_namespace(namespace)
        if ns not in found:
            raise NamespaceError(
                f"{where}: no loop in namespace {ns!r}; loops found in: "
                f"{', '.join(found) or 'none'} (topics: {', '.join(sorted(names)) or 'none'})")
        return ns
    if len(found) > 1:
        raise NamespaceError(f"{where}: holds loops in several namespaces ({', '.join(found)}); "
                             "give one (namespace=... / --namespace)")
    return found[0] if found else ROOT_NAMESPACE


def topic_type(key: str, config: TopicsConfig | None = None) -> str:
    return topic(key, config).type


def qos_profile(profile_name: str, config: TopicsConfig | None = None) -> QoSProfile:
    """An ``rclpy.qos.QoSProfile`` for the named profile of topics.yaml (e.g. ``"control"``)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    spec = (config or load_config()).profile(profile_name)
    return QoSProfile(
        history=HistoryPolicy[spec.history.upper()],
        depth=spec.depth,
        reliability=ReliabilityPolicy[spec.reliability.upper()],
        durability=DurabilityPolicy[spec.durability.upper()],
    )


def topic_qos(key: str, config: TopicsConfig | None = None) -> QoSProfile:
    """The QoSProfile of the topic with this key."""
    config = config or load_config()
    return qos_profile(config.topic(key).qos, config)


def message_class(type_name: str) -> type:
    """Import the rosidl Python class for ``pkg/msg/Name`` (e.g. sensor_msgs.msg.JointState)."""
    parts = type_name.split("/")
    if len(parts) != 3 or parts[1] != "msg" or not all(parts):
        raise TopicsConfigError(f"message type {type_name!r} is invalid; allowed: 'pkg/msg/Name'")
    package, _, name = parts
    try:
        module = importlib.import_module(f"{package}.msg")
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise TopicsConfigError(
            f"message type {type_name!r} is not importable (is package {package!r} installed?)"
        ) from None
