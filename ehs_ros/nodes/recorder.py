"""The ``recorder`` node: writes the loop's topics to a rosbag2 bag (MCAP) for offline comparison.

Run::

    ehs-recorder --ros-args -p output_dir:=bags/run1 -p max_bag_size_bytes:=104857600
    python -m ehs_ros.nodes.recorder --ros-args -p "topics:=['plant/joint_state']"
    ehs-recorder --ros-args -r __ns:=/rig1      # records the loop of namespace /rig1

Parameters (all read once at start):

``output_dir`` (string, default ``bags/<YYYY_MM_DD-HH_MM_SS>``, in a namespace
    ``bags/<namespace>_<YYYY_MM_DD-HH_MM_SS>``)
    Bag directory to create; it must not exist yet.
``topics`` (string array, default every topic of msgs_config/topics.yaml)
    Topic names to record, relative ones resolved under the recorder's namespace (as
    ``ros2 bag record`` does): by default the loop of the recorder's namespace (and
    ``/clock``). The bag holds each topic under its resolved and remapped name, the name the
    graph shows (as rosbag2 records it). Topics of topics.yaml are subscribed at once with
    their contract QoS; any other name is subscribed when a publisher appears (type from the
    graph, QoS adapted to the publishers like rosbag2 does).
``max_bag_size_bytes`` (int, default 0 = no split), ``max_bag_duration_s`` (number, default
    0 = no split)
    Start ``<name>_<N+1>.mcap`` when the current file reaches this size / span of receive time.
``discovery_period_s`` (number, default 0.5)
    How often the graph is polled for publishers (offered QoS, topics not in topics.yaml).
``executor`` (``events`` (default) or ``single_threaded``)
    rclpy.experimental.EventsExecutor is about 5x faster at taking messages than the default
    executor; ``single_threaded`` is the fallback.
``queue_depth`` (int, default 0 = the depth of topics.yaml)
    Deepens the keep_last subscription queues (depth is not part of QoS matching), for runs
    whose publishers burst faster than the recorder takes messages.
``realtime_priority`` (int, default 0 = normal scheduling)
    SCHED_FIFO priority 1..99 for the recorder's threads (``ehs-ros run`` uses 40 in realtime
    mode, below the plant's and controller's 50): on a loaded machine a recorder at normal
    priority falls behind a realtime loop and its queues overflow.
``drain_timeout_s`` (number, default 5.0)
    On SIGINT/SIGTERM, the longest the recorder keeps taking messages before it closes the
    bag (it stops earlier once every status publisher sent its final status or left, and
    nothing arrived for ``DRAIN_QUIET_S``).

The loop protocol (docs/loop_protocol.md): the recorder publishes ``recorder_progress``
(latched JSON ``node, ready, missing, through_ns, written``) when ``ready``/``missing``
change, rate-limited when the watermark ``through_ns`` advances, and every TICK_PERIOD_S
while ``written`` changes; it never records that
topic itself. It reads the plant's settings (grid ``tau_s``, mode) and the plant's and the
controller's ``*_status`` counts (subscribed even when not recorded), and at close writes
``ehs_ros.completeness`` (JSON, :mod:`ehs_ros.loop.completeness`) and
``controller.settings_history`` (JSON list of every controller settings message, in order)
into custom_data; an incomplete bag is logged loudly on stderr.

Messages are taken raw (``raw=True``), never deserialized, with their DDS message info, and
stamped as rosbag2 (jazzy) records them: log_time is the DDS reception timestamp (the node
clock with ``use_sim_time``), publish_time the DDS source timestamp (when the publisher wrote
it); the header stamp (the sample time) stays in the message, where the readers take it. A
timestamp the rmw does not provide (0) is replaced by the receive time. Log-time order is
receive order, not sample order: readers order by the header stamp. The latched
``controller/settings`` and ``plant/settings`` JSON strings are also decoded and flattened
into the bag's custom_data (``controller.law``, ``controller.gains``,
``plant.parameters_file``, ...), next to ``ehs_ros.version``.

SIGINT and SIGTERM both end the recording cleanly: the recorder drains (above), the writer
is closed, the final metadata.yaml written, and the process exits 0 (a second signal skips
the drain). After SIGKILL, run
``python -m ehs_ros.bag.repair <output_dir>``.
"""

# ruff: noqa: E402 - the imports after the start-up signal handling below
from __future__ import annotations

import dataclasses
import errno
import json
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Callable, Mapping, Sequence

# A node process (python -m ehs_ros.nodes.recorder, lib/ehs_ros/recorder): a signal during the imports below
# (seconds) ends it with one line, not a traceback (ehs_ros.nodes._spin).
if __name__ == "__main__":
    from ehs_ros.nodes._spin import exit_on_signals_while_starting

    exit_on_signals_while_starting("recorder")

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.task import Future

from ehs_ros import topics as contract
from ehs_ros.bag import (
    BagConfigError,
    BagMetadata,
    BagWriter,
    BagWriterOptions,
    QosDuration,
    QosProfileRecord,
    SplitPolicy,
    TopicHandle,
    TopicMetadata,
    header_stamp_ns,
    load_message_definition,
    type_description_hash,
)
from ehs_ros.bag.cdr import header_stamps_ns
from ehs_ros.bag.errors import MessageDefinitionNotFoundError
from ehs_ros.bag.msgdef import MessageDefinition
from ehs_ros.errors import ConfigError, RunError, error_line
from ehs_ros.nodes._params import EMBEDDED, OWN_PROCESS, NodeHost, NodeParameters
from ehs_ros.nodes.parameters import default_bag_dir, recorder_default_topics, recorder_specs
from ehs_ros.loop.completeness import (
    CUSTOM_DATA_KEY,
    DIAGNOSTICS_KEY,
    PER_STEP_KEYS,
    CompletenessTracker,
    diagnostics_stamp_ns,
)
from ehs_ros.loop.step_diagnostics import LEGACY_TYPE_NAME as LEGACY_DIAGNOSTICS_TYPE

NODE_NAME = "recorder"
SETTINGS_KEY_SUFFIX = "_settings"  # topics.yaml keys whose JSON goes into custom_data
SETTINGS_TYPE = "std_msgs/msg/String"
TICK_PERIOD_S = 0.25  # drives the writer's 0.5 s chunk flush when no message arrives
ADAPTED_DEPTH = 1000  # queue depth for topics outside topics.yaml
PROGRESS_KEY = "recorder_progress"  # the recorder's own topic: published, never recorded
STATUS_KEYS = ("plant_status", "controller_status")
SETTINGS_KEYS = ("controller_settings", "plant_settings")
SETTINGS_HISTORY_KEY = "controller.settings_history"
READY_PERIOD_S = 0.05      # how often matching (ready/missing) is checked
PROGRESS_MIN_PERIOD_NS = 2_000_000   # at most one progress message per 2 ms ...
PROGRESS_FLUSH_PERIOD_S = 0.005      # ... and a pending advance is published within ~5-10 ms
DRAIN_QUIET_S = 0.3        # draining ends once nothing arrived for this long
#: In-process messages (make_sink, the composed loop) held before they are written; they are
#: also written at the end of each in-process dispatch slice and before anything else.
SINK_BATCH = 512


class RecorderConfigError(ConfigError):
    """A parameter of the recorder is invalid; the message names it and what is allowed."""


def ehs_ros_version() -> str:
    try:
        from ehs_ros import __version__

        return str(__version__)
    except ImportError:
        pass
    try:
        from importlib.metadata import version

        return version("ehs_ros")
    except Exception:  # noqa: BLE001 - not installed: the bag still records
        return "unknown"


def flatten_settings(prefix: str, text: str) -> dict[str, str]:
    """``{"law": "x", "gains": {...}}`` -> ``{prefix.law: "x", prefix.gains: '{"k":1}'}``.

    Top-level keys become ``<prefix>.<key>``; string values are kept, any other value is
    stored as compact JSON. Text that is not a JSON object is kept whole as
    ``<prefix>.settings``.
    """
    try:
        data = json.loads(text)
    except ValueError:
        data = None
    if not isinstance(data, dict):
        return {f"{prefix}.settings": text}
    return {
        f"{prefix}.{key}": value if isinstance(value, str)
        else json.dumps(value, sort_keys=True, separators=(",", ":"))
        for key, value in data.items()
    }


def qos_record(qos: QoSProfile) -> QosProfileRecord:
    """An rclpy QoSProfile as rosbag2 stores it in offered_qos_profiles."""
    return QosProfileRecord(
        history=qos.history.name.lower(),
        depth=int(qos.depth),
        reliability=qos.reliability.name.lower(),
        durability=qos.durability.name.lower(),
        deadline=QosDuration.from_nanoseconds(qos.deadline.nanoseconds),
        lifespan=QosDuration.from_nanoseconds(qos.lifespan.nanoseconds),
        liveliness=qos.liveliness.name.lower(),
        liveliness_lease_duration=QosDuration.from_nanoseconds(
            qos.liveliness_lease_duration.nanoseconds),
        avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions),
    )


def adapted_qos(offers: Sequence[QoSProfile]) -> QoSProfile:
    """A subscription QoS compatible with every offer (rosbag2's adapt_request_to_offers)."""
    reliable = bool(offers) and all(o.reliability == ReliabilityPolicy.RELIABLE for o in offers)
    latched = bool(offers) and all(
        o.durability == DurabilityPolicy.TRANSIENT_LOCAL for o in offers)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=ADAPTED_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


@dataclass(frozen=True, slots=True)
class RecorderSettings:
    """The recorder's parameters, validated."""

    output_dir: Path
    topics: tuple[str, ...]
    split: SplitPolicy
    discovery_period_s: float
    executor: str
    queue_depth: int = 0
    drain_timeout_s: float = 5.0
    realtime_priority: int = 0


class _RecordedTopic:
    """One recorded topic: its subscription and, once registered in the bag, its handle."""

    __slots__ = ("name", "type", "qos", "handle", "settings_prefix", "subscription", "key",
                 "requested")

    def __init__(self, name: str, type_: str, qos: QoSProfile, settings_prefix: str | None,
                 key: str | None = None, requested: str | None = None):
        self.name = name          # resolved and remapped: the graph's name, the bag's name
        self.requested = requested or name   # as the topics parameter gives it
        self.type = type_
        self.qos = qos
        self.handle: TopicHandle | None = None
        self.settings_prefix = settings_prefix
        self.subscription: Any = None
        self.key = key  # topics.yaml key, None outside topics.yaml


class Recorder(Node):
    """Subscribes raw to the requested topics and writes every message to a bag."""

    _ready_state: tuple[bool, tuple[str, ...]] | None

    def __init__(self, process: NodeHost = EMBEDDED, **node_kwargs: Any) -> None:
        """``process``: what the process tells the node (:class:`~ehs_ros.nodes._params.NodeHost`);
        ``node_kwargs``: rclpy's."""
        super().__init__(NODE_NAME, **node_kwargs)
        self.process = process
        if threading.current_thread() is threading.main_thread():
            # A file-size limit (ulimit -f) then fails the write with EFBIG, which the recorder
            # reports and stops on, instead of SIGXFSZ killing the process (and the bag with it).
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        self._config = contract.load_config()
        self.settings = self._read_parameters()
        self._lock = threading.Lock()  # write vs. close from a shutdown callback's thread
        self._closed = False
        #: The bag could not be written (a full disk, a file-size limit): the first OSError; the
        #: recorder writes nothing more, counts what it is handed as lost, and asks to stop.
        self.write_error: OSError | None = None
        self._lost_after_error = 0
        self.on_write_error: Callable[[], None] | None = None      # the process's stop request
        self._final: BagMetadata | None = None
        split = self.settings.split
        try:
            self._writer = BagWriter(self.settings.output_dir, BagWriterOptions(
                split=split, custom_data={"ehs_ros.version": ehs_ros_version()}))
        except BagConfigError as exc:
            raise RecorderConfigError(str(exc)) from None
        try:
            self._start()
        except BaseException:
            self._writer.close()  # leave a complete (empty) bag, not a half-written file
            raise

    def _start(self) -> None:
        split = self.settings.split
        self._now_ns = self._receive_clock()
        self._topics: dict[str, _RecordedTopic] = {}
        self._pending: list[tuple[str, str]] = []   # (resolved, requested) names
        self._settings_history: list[Any] = []
        self._last_message_mono = time.monotonic()
        # In-process messages not written yet (make_sink): (handle, data, log_time) in order,
        # and per sink topic its messages' data (for the stamp accounting).
        self._sink_batch: list[tuple[TopicHandle, bytes, int]] = []
        self._sinks: list[tuple[str, Callable[[bytes], int | None] | None, list[bytes]]] = []
        keys: dict[str, str | None] = {}
        specs: dict[str, tuple[str, contract.TopicSpec | None]] = {}
        for name in self.settings.topics:
            resolved = self.resolve_topic_name(name)   # expanded and remapped, as the graph shows it
            spec = self._spec_of(name)
            specs[resolved] = (name, spec)
            keys[resolved] = None if spec is None else spec.key
        if len(keys) != len(self.settings.topics):
            raise RecorderConfigError(
                f"parameter topics={list(self.settings.topics)} names one topic twice (after "
                "resolving and remapping)")
        self.tracker = CompletenessTracker(keys)
        for resolved, (requested, spec) in specs.items():
            if spec is None:
                self._pending.append((resolved, requested))
                continue
            prefix = None
            if spec.key.endswith(SETTINGS_KEY_SUFFIX) and spec.type == SETTINGS_TYPE:
                prefix = spec.key[: -len(SETTINGS_KEY_SUFFIX)]
            self._subscribe(_RecordedTopic(resolved, spec.type, self._subscription_qos(spec), prefix,
                                           spec.key, requested))
            try:  # cached: registering the topic at its first message costs no file reading
                load_message_definition(spec.type)
                type_description_hash(spec.type)
            except Exception:  # noqa: BLE001 - reported when the topic is registered
                pass
        self._status_subscriptions = [self._subscribe_status(key) for key in STATUS_KEYS
                                      if self._resolved(key) not in self._topics]
        self._clock_warned = False
        self._make_progress()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(TICK_PERIOD_S, self._tick, clock=steady)
        self.create_timer(self.settings.discovery_period_s, self._discover, clock=steady)
        self.create_timer(READY_PERIOD_S, self._check_ready, clock=steady)
        self.create_timer(PROGRESS_FLUSH_PERIOD_S, self._flush_progress, clock=steady)
        self.context.on_shutdown(self.close)  # type: ignore[arg-type]  # (its BagMetadata is dropped)
        self.get_logger().info(
            f"recording {len(self.settings.topics)} topics to {self.settings.output_dir} "
            f"(split: {split.max_bytes or 'off'} bytes, {split.max_duration_s or 'off'} s)")

    def _resolved(self, key: str) -> str:
        """The resolved (and remapped) name of topics.yaml's ``key`` for this node."""
        return self.resolve_topic_name(self._config.topic(key).name)

    def _spec_of(self, name: str) -> contract.TopicSpec | None:
        """The topics.yaml topic a ``topics`` entry names: as topics.yaml writes it, or its
        name resolved in the recorder's namespace; None for any other topic."""
        spec = self._config.by_name(name)
        if spec is None and name.startswith("/"):
            spec = self._config.by_resolved_name(name, self.get_namespace())
        return spec

    # -- parameters ----------------------------------------------------------------------------

    def _read_parameters(self) -> RecorderSettings:
        params = NodeParameters(self, recorder_specs(recorder_default_topics(self._config)), self.process)
        output_dir = params.declare("output_dir", default_bag_dir(self.get_namespace()))
        if not output_dir:
            raise RecorderConfigError("parameter output_dir='': must be a directory path")
        names = tuple(params.declare("topics"))
        if not names:
            raise RecorderConfigError("parameter topics=[]: must be a list of >= 1 topic name")
        own_name = self._config.topic(PROGRESS_KEY).name
        own = self.resolve_topic_name(own_name)
        def is_own(name: Any) -> bool:
            try:
                return isinstance(name, str) and self.resolve_topic_name(name) == own
            except Exception:  # noqa: BLE001 - an invalid name is reported below
                return False
        if any(is_own(n) for n in names):
            names = tuple(n for n in names if not is_own(n))
            self.get_logger().warning(f"not recording {own}: the recorder's own progress topic")
            if not names:
                raise RecorderConfigError(
                    f"parameter topics=[{own!r}] is invalid; the recorder never records its own "
                    "progress topic")
        for name in names:
            try:
                if not isinstance(name, str):
                    raise TypeError(name)
                self.resolve_topic_name(name)
            except Exception:  # noqa: BLE001 - rclpy raises its own name validation errors
                raise RecorderConfigError(
                    f"parameter topics: {name!r} is invalid; allowed: ROS topic names, absolute "
                    "('/rig1/plant/joint_state') or relative to the recorder's namespace "
                    "('plant/joint_state')") from None
        if len(set(names)) != len(names):
            raise RecorderConfigError(f"parameter topics={list(names)} lists a topic twice")
        values = params.declare_all()
        params.finish()
        try:
            split = SplitPolicy(max_bytes=values["max_bag_size_bytes"], max_duration_s=values["max_bag_duration_s"])
        except BagConfigError as exc:
            raise RecorderConfigError(f"parameter max_bag_size_bytes/max_bag_duration_s: {exc}") from None
        return RecorderSettings(
            output_dir=Path(output_dir),
            realtime_priority=values["realtime_priority"],
            queue_depth=values["queue_depth"],
            drain_timeout_s=values["drain_timeout_s"],
            topics=names,
            split=split,
            discovery_period_s=values["discovery_period_s"],
            executor=values["executor"],
        )

    def _subscription_qos(self, spec: contract.TopicSpec) -> QoSProfile:
        """The contract's QoS; ``queue_depth`` may only deepen a keep_last queue (depth does not
        take part in QoS matching, so the recorder stays compatible with every publisher)."""
        qos = contract.qos_profile(spec.qos, self._config)
        if self.settings.queue_depth and qos.history == HistoryPolicy.KEEP_LAST:
            qos.depth = max(qos.depth, self.settings.queue_depth)
        return qos

    def _receive_clock(self) -> Callable[[], int]:
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        if self._sim_time:
            clock = self.get_clock()
            return lambda: clock.now().nanoseconds
        return time.time_ns

    # -- subscriptions -------------------------------------------------------------------------

    def _subscribe(self, topic: _RecordedTopic) -> None:
        msg_class = contract.message_class(topic.type)
        topic.subscription = _with_message_info(self.create_subscription(
            msg_class, topic.requested, self._make_callback(topic), topic.qos,  # type: ignore[arg-type]
            raw=True))   # (rclpy's stub omits the (message, MessageInfo) callback form)
        self._topics[topic.name] = topic

    def _make_callback(self, topic: _RecordedTopic) -> Callable[[bytes, Mapping[str, int]], None]:
        write = self._writer.write
        now_ns = self._now_ns
        sim_time = self._sim_time
        lock = self._lock
        settings_prefix = topic.settings_prefix
        per_step = topic.key in PER_STEP_KEYS
        sample_stamp = self._stamp_reader(topic)
        account = self.tracker.add
        name = topic.name
        is_status = topic.key in STATUS_KEYS
        mono = time.monotonic

        def on_message(data: Any, info: Mapping[str, int] | None = None) -> None:
            if info is None:   # see _with_message_info: (data, info) as one argument, or no info
                data, info = data if type(data) is tuple else (data, _NO_INFO)
            # rosbag2 (jazzy): log_time = the DDS reception timestamp (the node clock with
            # use_sim_time), publish_time = the DDS source timestamp; the header stamp stays
            # in the message. 0 means the rmw did not provide it: the receive time instead.
            log_time = (now_ns() if sim_time else info.get("received_timestamp")) or now_ns()
            publish_time = info.get("source_timestamp") or log_time
            with lock:
                if self._closed:
                    return
                if self.write_error is not None:
                    self._lost_after_error += 1
                    return
                try:
                    if self._sink_batch:      # in-process messages first: the bag in arrival order
                        self._write_pending_locked()
                    handle = topic.handle or self._register(topic)
                    write(handle, data, log_time, publish_time)
                except OSError as exc:        # no exception into rclpy (it prints its stack frames)
                    self._write_failed(exc, 1)
                    return
                except RecorderWriteError:
                    self._lost_after_error += 1
                    return
                self._last_message_mono = mono()
                if per_step:
                    if account(name, sample_stamp(data)):
                        self._progress_due()
                    return
                account(name)
                if settings_prefix is not None:
                    self._store_settings(settings_prefix, data)
                elif is_status:
                    self._store_status(data)

        return on_message

    def _stamp_reader(self, topic: _RecordedTopic) -> Callable[[bytes], int | None]:
        """How the sample stamp of a per-step topic's message is read: /clock
        (rosgraph_msgs/Clock) starts with its builtin_interfaces/Time like a header; so do the
        DiagnosticArray diagnostics; the former Float64MultiArray ones carry t_s."""
        if topic.key == DIAGNOSTICS_KEY and topic.type == LEGACY_DIAGNOSTICS_TYPE:
            self.tracker.relative_diagnostics = True
            return diagnostics_stamp_ns
        return header_stamp_ns

    # -- in-process sinks (the composed loop) --------------------------------------------------

    def make_sink(self, topic: _RecordedTopic) -> Callable[[bytes], None]:
        """The in-process sink of ``topic`` (ehs_ros.nodes.composed: the publisher is in this
        process and hands it each serialized message). A message is taken with its receive
        time as log_time and publish_time (as a DDS message without source timestamp) and
        written, in the order of publication with every other sink's, by :meth:`write_pending`:
        when SINK_BATCH are held, at the end of each in-process dispatch slice, and before the
        recorder writes a DDS message, ticks, reports progress or closes. Accounting and bag
        are those of :meth:`_make_callback` message by message (tests/test_recorder.py)."""
        batch = self._sink_batch
        append = batch.append
        now_ns = self._now_ns
        datas: list[bytes] = []
        keep = datas.append
        limit = SINK_BATCH
        self._sinks.append((topic.name, self._stamp_reader(topic) if topic.key in PER_STEP_KEYS else None, datas))

        def sink(data: bytes) -> None:
            handle = topic.handle
            if handle is None:
                with self._lock:
                    if self._closed:
                        return
                    handle = topic.handle or self._register(topic)
            append((handle, data, now_ns()))
            keep(data)
            if len(batch) >= limit:
                self.write_pending()

        return sink

    def write_pending(self) -> None:
        """Write the in-process messages the sinks hold (see :meth:`make_sink`); the bag cannot
        be written (RecorderWriteError): the loop must stop (the composed plant goes neutral)."""
        if self._sink_batch:
            with self._lock:
                self._write_pending_locked()

    def _write_pending_locked(self) -> None:
        batch = self._sink_batch
        if not batch:
            return
        items = batch[:]
        batch.clear()
        sinks = self._sinks
        if self._closed or self.write_error is not None:   # as a DDS message after close: not written
            for _, _, datas in sinks:
                datas.clear()
            if self.write_error is not None:
                self._lost_after_error += len(items)
            return
        try:
            self._writer.write_batch(items)
        except OSError as exc:
            for _, _, datas in sinks:
                datas.clear()
            self._write_failed(exc, len(items))
            raise RecorderWriteError(f"the bag cannot be written ({os_error_text(exc)})") from None
        self._last_message_mono = time.monotonic()
        tracker = self.tracker
        advanced = False
        for name, stamp_of, datas in sinks:
            if datas:
                if stamp_of is header_stamp_ns:
                    stamps = header_stamps_ns(datas)
                else:
                    stamps = list(map(stamp_of, datas)) if stamp_of is not None else [None] * len(datas)
                datas.clear()
                if tracker.add_stamps(name, stamps):
                    advanced = True
        if advanced:
            self._progress_due()

    def _register(self, topic: _RecordedTopic) -> TopicHandle:
        """Add the topic to the bag with the QoS its publishers offer (as rosbag2 records it)."""
        offers = [info for info in self.get_publishers_info_by_topic(topic.name)
                  if info.topic_type == topic.type]
        profiles = tuple(qos_record(info.qos_profile) for info in offers) or (
            qos_record(topic.qos),)
        type_hash = next((str(info.topic_type_hash) for info in offers
                          if str(info.topic_type_hash).startswith("RIHS")), "") or \
            type_description_hash(topic.type)
        try:
            definition = load_message_definition(topic.type)
        except MessageDefinitionNotFoundError as exc:
            self.get_logger().warning(f"{exc}; recording {topic.name} without a schema text")
            definition = MessageDefinition.unavailable(topic.type)
        topic.handle = self._writer.add_topic(
            TopicMetadata(topic.name, topic.type, offered_qos_profiles=profiles,
                          type_description_hash=type_hash),
            definition)
        self.get_logger().info(f"registered {topic.name} ({len(offers)} publisher(s))")
        return topic.handle

    def _store_settings(self, prefix: str, data: bytes) -> None:
        from std_msgs.msg import String

        try:
            text = deserialize_message(data, String).data
        except Exception as exc:  # noqa: BLE001 - a bad settings message must not stop recording
            self.get_logger().warning(f"cannot decode {prefix} settings: {exc}")
            return
        self._writer.set_custom_data(flatten_settings(prefix, text), clear_prefix=f"{prefix}.")
        try:
            parsed: Any = json.loads(text)
        except ValueError:
            parsed = {"settings": text}
        if prefix == "plant" and isinstance(parsed, dict):
            had_grid = self.tracker.tau_ns is not None
            self.tracker.set_plant_settings(parsed)
            if not had_grid and self.tracker.tau_ns is not None:
                self._ready_state = None  # the mode decides whether /clock is needed
                self._progress_due()
        elif prefix == "controller" and (not self._settings_history or self._settings_history[-1] != parsed):
            self._settings_history.append(parsed)
            self._writer.set_custom_data({SETTINGS_HISTORY_KEY: json.dumps(
                self._settings_history, sort_keys=True, separators=(",", ":"))})

    def _store_status(self, data: bytes) -> None:
        from std_msgs.msg import String

        try:
            text = deserialize_message(data, String).data
        except Exception:  # noqa: BLE001
            return
        if not self.tracker.add_status_text(text):
            self.get_logger().warning(f"a status without published counts: {text[:200]!r}",
                                      throttle_duration_sec=5.0)

    def _subscribe_status(self, key: str) -> Any:
        """A status topic the recorder does not record: read for the counts only."""
        from std_msgs.msg import String

        spec = self._config.topic(key)
        name = self.resolve_topic_name(spec.name)

        def on_status(msg: Any) -> None:
            with self._lock:
                if not self._closed:
                    self._last_message_mono = time.monotonic()
                    if not self.tracker.add_status_text(msg.data):
                        self.get_logger().warning(
                            f"a status without published counts on {name}",
                            throttle_duration_sec=5.0)

        return self.create_subscription(String, spec.name, on_status,
                                        contract.qos_profile(spec.qos, self._config))

    # -- progress (docs/loop_protocol.md) -------------------------------------------------------

    def _make_progress(self) -> None:
        from std_msgs.msg import String

        spec = self._config.topic(PROGRESS_KEY)
        self._progress_pub = self.create_publisher(
            String, spec.name, contract.qos_profile(spec.qos, self._config))
        self._progress_msg = String()
        self._progress_pending = True
        self._progress_last_ns = 0
        self._progress_written = -1
        self._ready_state = None
        self._ready = False
        self._missing: tuple[str, ...] = tuple(self._required_topics())

    def _required_topics(self) -> list[str]:
        """The topics the loop needs recorded: per-step and settings topics, minus /clock in
        realtime (the realtime plant does not publish it)."""
        realtime = self.tracker.mode == "realtime"
        return [t.name for t in self._topics.values()
                if t.key in SETTINGS_KEYS or (t.key in PER_STEP_KEYS
                                              and not (realtime and t.key == "clock"))]

    def _progress_due(self) -> None:
        """Called under the lock: publish now unless one went out < 2 ms ago (then the
        flush timer sends it)."""
        self._progress_pending = True
        if time.monotonic_ns() - self._progress_last_ns >= PROGRESS_MIN_PERIOD_NS:
            self._publish_progress()

    def _publish_progress(self) -> None:
        self._progress_pending = False
        self._progress_last_ns = time.monotonic_ns()
        self._progress_written = self._writer.message_count
        self._progress_msg.data = json.dumps({
            "node": self.get_fully_qualified_name(), "ready": self._ready,
            "missing": list(self._missing), "through_ns": self.tracker.through_ns,
            "written": self.tracker.written}, separators=(",", ":"))
        self._progress_pub.publish(self._progress_msg)

    def _flush_progress(self) -> None:
        with self._lock:
            self._write_pending_locked()
            if self._progress_pending and not self._closed:
                self._publish_progress()

    def _check_ready(self) -> None:
        """ready = every required topic has a matched publisher and is registered in the bag."""
        with self._lock:
            if self._closed:
                return
            missing = []
            for name in self._required_topics():
                topic = self._topics[name]
                if not topic.subscription.get_publisher_count():
                    missing.append(name)
                elif topic.handle is None:
                    if self.count_publishers(topic.name):
                        self._register(topic)
                    else:
                        missing.append(name)
            state = (not missing, tuple(missing))
            if state != self._ready_state:
                if self._ready_state is not None and self._ready and missing:
                    self.get_logger().warning(f"not ready: no publisher on {', '.join(missing)}")
                self._ready_state = state
                self._ready, self._missing = state
                self._publish_progress()

    # -- draining ------------------------------------------------------------------------------

    def drained(self) -> bool:
        """True once the status publishers have all sent their final status (or none is left
        on the graph) and nothing arrived for DRAIN_QUIET_S."""
        with self._lock:
            self._write_pending_locked()
            quiet = time.monotonic() - self._last_message_mono >= DRAIN_QUIET_S
            if not quiet:
                return False
            if self.tracker.all_final:
                return True
        subscriptions = [t.subscription for t in self._topics.values() if t.key in STATUS_KEYS]
        subscriptions += self._status_subscriptions
        return all(sub.get_publisher_count() == 0 for sub in subscriptions)

    # -- timers --------------------------------------------------------------------------------

    def _tick(self) -> None:
        with self._lock:
            if self.write_error is not None:
                return
            try:
                self._write_pending_locked()
                if not self._closed:
                    self._writer.tick()
            except OSError as exc:
                self._write_failed(exc, 0)
                return
            except RecorderWriteError:
                return
            if not self._closed and self._writer.message_count != self._progress_written:
                self._publish_progress()  # `written` stays fresh even without an advance

    def _discover(self) -> None:
        """Register topics whose publishers matched; subscribe to names outside topics.yaml.

        A registered topic appears in metadata.yaml (with 0 messages) at the next periodic
        write, so a test or tool can tell that the recorder is connected to a publisher.
        """
        with self._lock:
            if self._closed or self.write_error is not None:
                return
            for topic in self._topics.values():
                # matched at the DDS level (not only seen in the graph) and the offer is known
                if topic.handle is None and topic.subscription.get_publisher_count() and \
                        self.count_publishers(topic.name):
                    try:
                        self._register(topic)
                    except OSError as exc:
                        self._write_failed(exc, 0)
                        return
                if topic.key in PER_STEP_KEYS and self.count_publishers(topic.name) > 1:
                    self._note_publishers(topic)
            clock = self._topics.get(self._resolved("clock"))
            if clock is not None and not self._clock_warned:
                self._warn_shared_clock(clock)
        for name, requested in list(self._pending):
            offers = self.get_publishers_info_by_topic(name)
            if not offers:
                continue
            self._pending.remove((name, requested))
            type_ = offers[0].topic_type
            try:
                self._subscribe(_RecordedTopic(name, type_, adapted_qos(
                    [info.qos_profile for info in offers if info.topic_type == type_]), None,
                    requested=requested))
            except contract.TopicsConfigError as exc:  # type not installed here
                self.get_logger().error(f"cannot record {name}: {exc}")
                continue
            self.get_logger().info(f"discovered {name} ({type_}); recording it")

    def _note_publishers(self, topic: _RecordedTopic) -> None:
        """More than one publisher on a per-step topic (two plants or two controllers on one
        loop's topics): the bag is not called complete (CompletenessTracker.note_publishers)."""
        nodes = [f"{i.node_namespace.rstrip('/')}/{i.node_name}" for i in self.get_publishers_info_by_topic(topic.name)]
        if self.tracker.note_publishers(topic.name, nodes):
            self.get_logger().warning(
                f"{topic.name} has {len(nodes)} publishers ({', '.join(sorted(nodes))}): their messages cannot be "
                "told apart; this bag will not be called complete")

    def _warn_shared_clock(self, clock: _RecordedTopic) -> None:
        """Two plants publishing one /clock (two lockstep loops on a domain, each in its own
        namespace, without ``-r /clock:=clock``): both clocks would end up in this bag."""
        nodes = sorted({f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                        for i in self.get_publishers_info_by_topic(clock.name)})
        if len(nodes) > 1:
            self._clock_warned = True
            self.get_logger().warning(
                f"{clock.name} has {len(nodes)} publishers ({', '.join(nodes)}): this bag records "
                "every one of them; give each loop its own clock with `-r /clock:=clock` on its "
                "nodes (ehs-ros run --namespace and the launch file's namespace do)")

    # -- shutdown ------------------------------------------------------------------------------

    @property
    def bag_dir(self) -> Path:
        return self._writer.bag_dir

    def close(self) -> BagMetadata:
        """Close the bag (idempotent, thread-safe): final chunk, summary, metadata.yaml."""
        with self._lock:
            if self._final is None:
                try:
                    self._write_pending_locked()
                except RecorderWriteError:
                    pass                  # said once by _write_failed
                except Exception as exc:  # noqa: BLE001 - the bag must still be closed
                    print(error_line(NODE_NAME, f"in-process messages not written: {exc!r}"), file=sys.stderr,
                          flush=True)
                self._closed = True
                report = None
                try:
                    report = self.tracker.report()
                    self._writer.set_custom_data({CUSTOM_DATA_KEY: json.dumps(
                        report, sort_keys=True, separators=(",", ":"))})
                except Exception as exc:  # noqa: BLE001 - the bag must still be closed
                    print(error_line(NODE_NAME, f"completeness record not written: {exc!r}"),
                          file=sys.stderr, flush=True)
                try:
                    self._final = self._writer.close()
                except OSError as exc:      # the writer is closed (as far as it could) all the same
                    if self.write_error is None:
                        self.write_error = exc
                    self._final = self._writer.metadata()
                if self.write_error is not None:
                    self._close_failed(report)
                    return self._final
                counts = ", ".join(f"{info.topic_metadata.name}: {info.message_count}"
                                   for info in self._final.topics_with_message_count)
                print(f"{NODE_NAME}: wrote {self._final.message_count} messages to "
                      f"{self._writer.bag_dir} ({counts or 'no topics'})", file=sys.stderr,
                      flush=True)
                if report is not None:
                    _log_completeness(report)
            return self._final


    def _write_failed(self, exc: OSError, lost: int) -> None:
        """The bag cannot be written (lock held): ``lost`` messages were not; from now on none
        is. Said once, in one line, and the process is asked to stop (the run then stops the
        plant: valve neutral)."""
        self._lost_after_error += lost
        if self.write_error is not None:
            return
        self.write_error = exc
        print(error_line(NODE_NAME, f"cannot write the bag ({os_error_text(exc)}) after "
                                    f"{self._writer.message_count} messages: recording stopped"),
              file=sys.stderr, flush=True)
        if self.on_write_error is not None:
            self.on_write_error()

    def _close_failed(self, report: dict[str, Any] | None) -> None:
        """The bag could not be written whole: count what is readable in its files (a scan, as
        ``ehs-ros repair --check`` does), say it in one line, and record the bag as incomplete
        in metadata.yaml (if that can still be written). Never "complete"."""
        from ehs_ros.bag import write_metadata
        from ehs_ros.bag.verify import scan_file

        assert self.write_error is not None and self._final is not None
        taken = self._writer.message_count + self._lost_after_error
        try:
            readable: int | None = sum(scan_file(path).health.messages for path in self._writer.file_paths)
        except Exception:  # noqa: BLE001 - the count is then unknown, said so
            readable = None
        held = "an unknown number" if readable is None else f"{readable} of {taken}"
        lost = "" if readable is None else f", {taken - readable} lost"
        why = os_error_text(self.write_error)
        print(error_line(NODE_NAME, f"the bag could not be closed ({why}): {held} messages taken are readable"
                                    f"{lost}; `ehs-ros repair {self._writer.bag_dir}` rebuilds it"),
              file=sys.stderr, flush=True)
        print(f"{NODE_NAME}: WARNING: BAG INCOMPLETE: the bag could not be written whole ({why})",
              file=sys.stderr, flush=True)
        record = dict(report or {})
        record["complete"] = False
        record["problems"] = [*record.get("problems", []), f"the bag could not be written whole ({why}): "
                              f"{held} messages taken are readable{lost}"]
        try:
            write_metadata(self._writer.bag_dir, dataclasses.replace(self._final, custom_data={
                **self._final.custom_data, CUSTOM_DATA_KEY: json.dumps(record, sort_keys=True,
                                                                      separators=(",", ":"))}))
        except OSError:
            pass                       # a full disk: metadata.yaml stays as last written


class RecorderWriteError(RunError):
    """The bag cannot be written (a full disk, a file-size limit): the loop must stop."""


def os_error_text(exc: OSError) -> str:
    """``File too large [EFBIG]``: the error's words and its errno name."""
    name = errno.errorcode.get(exc.errno or 0, "")
    return f"{exc.strerror or exc}{f' [{name}]' if name else ''}"


_NO_INFO: Mapping[str, int] = {}


def _with_message_info(subscription: Any) -> Any:
    """Make the executor hand the callback the DDS message info (source and received
    timestamps) as well. The callback takes ``(data, info=None)`` and accepts both calling
    conventions: rclpy's Python executors call ``callback(data, info)``, while the
    EventsExecutor of rclpy 7.1 calls ``callback((data, info))`` with the tuple as one argument
    (so a plain two-argument callback fails there with a SystemError). rclpy picks the
    convention from the callback's signature into ``_callback_type``; a callback with a
    default for ``info`` reads as message-only, hence it is set here. An rclpy without that
    attribute calls ``callback(data)``: the receive time then stands in for both timestamps."""
    from rclpy.subscription import Subscription

    kinds = getattr(Subscription, "CallbackType", None)
    if kinds is not None and hasattr(subscription, "_callback_type"):
        subscription._callback_type = kinds.WithMessageInfo
    return subscription


def _log_completeness(report: dict[str, Any]) -> None:
    """One line when complete; loud and line by line when not."""
    if report.get("complete"):
        print(f"{NODE_NAME}: bag complete: every published sample is in the bag", file=sys.stderr,
              flush=True)
    else:
        print(f"{NODE_NAME}: WARNING: BAG INCOMPLETE:", file=sys.stderr, flush=True)
        for problem in report.get("problems", []):
            print(f"{NODE_NAME}: WARNING:   {problem}", file=sys.stderr, flush=True)
    for warning in report.get("warnings", []):
        print(f"{NODE_NAME}: warning: {warning}", file=sys.stderr, flush=True)


def _drain(spin_once: Callable[[float], None], node: Recorder, signals: Any, context: Any) -> None:
    """Keep taking messages after the stop request until drained (see Recorder.drained),
    drain_timeout_s passes or a second signal arrives."""
    deadline = time.monotonic() + node.settings.drain_timeout_s
    while signals.count < 2 and context.ok() and time.monotonic() < deadline and not node.drained():
        spin_once(0.05)
    if not node.drained():
        print(f"{NODE_NAME}: stopped before draining (statuses from {node.tracker.status_sources}; "
              f"final from all: {node.tracker.all_final})", file=sys.stderr, flush=True)


class _RecorderProcess:
    """The recorder as the one process harness (:func:`ehs_ros.nodes._spin.run_node`) runs it:
    spun until SIGINT/SIGTERM, then drained, then the bag closed."""

    def __init__(self, context: Any) -> None:
        self.node = Recorder(OWN_PROCESS, context=context)
        self.stop = Future()
        self.node.on_write_error = lambda: None if self.stop.done() else self.stop.set_result(None)
        self.exit_code = 0
        self.executor_kind = self.node.settings.executor

    def start(self) -> None:
        if self.node.settings.realtime_priority:
            from ._realtime import set_realtime_priority

            ok, what = set_realtime_priority(self.node.settings.realtime_priority,
                                             owns_process=self.node.process.owned)
            (self.node.get_logger().info if ok else self.node.get_logger().warning)(f"realtime priority: {what}")

    def after_stop(self, spin_once: Callable[[float], None], signals: Any) -> None:
        if signals.signum is not None:
            _drain(spin_once, self.node, signals, self.node.context)

    def finish(self) -> None:
        self.node.close()
        if self.node.write_error is not None:
            self.exit_code = 1

    def destroy(self) -> None:
        self.node.destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    """Run the recorder until SIGINT or SIGTERM; returns the exit code (0 on a clean stop,
    2 for a bad parameter, 1 after an error while recording; the bag is closed in every case).

    ``argv`` is the full argument vector like ``sys.argv`` (ROS arguments after --ros-args).
    """
    from ._spin import run_node

    return run_node(NODE_NAME, _RecorderProcess, argv,
                    config_errors=(RecorderConfigError, contract.TopicsConfigError))


if __name__ == "__main__":
    sys.exit(main())
