"""The ``recorder`` node: writes the loop's topics to a rosbag2 bag (MCAP) for offline comparison.

Run::

    ehs-recorder --ros-args -p output_dir:=bags/run1 -p max_bag_size_bytes:=104857600
    python -m ehs_ros.nodes.recorder --ros-args -p "topics:=['/ehs/plant/joint_state']"

Parameters (all read once at start):

``output_dir`` (string, default ``bags/<YYYY_MM_DD-HH_MM_SS>``)
    Bag directory to create; it must not exist yet.
``topics`` (string array, default every topic of msgs_config/topics.yaml)
    Topic names to record. Topics of topics.yaml are subscribed at once with their contract
    QoS; any other name is subscribed when a publisher appears (type from the graph, QoS
    adapted to the publishers like rosbag2 does).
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

Messages are taken raw (``raw=True``), never deserialized: log_time is the receive time
(``time.time_ns()``, or the node clock with ``use_sim_time``), publish_time is the header
stamp for types that start with ``std_msgs/Header`` (read from the CDR bytes), else the
receive time. The latched ``/ehs/controller/settings`` and ``/ehs/plant/settings`` JSON
strings are also decoded and flattened into the bag's custom_data (``controller.law``,
``controller.gains``, ``plant.parameters_file``, ...), next to ``ehs_ros.version``.

SIGINT and SIGTERM both end the recording cleanly: the writer is closed, the final
metadata.yaml written, and the process exits 0. After SIGKILL, run
``python -m ehs_ros.bag.repair <output_dir>``.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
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
    starts_with_header,
    type_description_hash,
)
from ehs_ros.bag.errors import MessageDefinitionNotFoundError
from ehs_ros.bag.msgdef import MessageDefinition

NODE_NAME = "recorder"
SETTINGS_KEY_SUFFIX = "_settings"  # topics.yaml keys whose JSON goes into custom_data
SETTINGS_TYPE = "std_msgs/msg/String"
TICK_PERIOD_S = 0.25  # drives the writer's 0.5 s chunk flush when no message arrives
EXECUTORS = ("events", "single_threaded")
ADAPTED_DEPTH = 1000  # queue depth for topics outside topics.yaml


class RecorderConfigError(ValueError):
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


def _number(name: str, value: Any, *, minimum: float, inclusive: bool) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (
        value >= minimum if inclusive else value > minimum)
    if not ok:
        bound = f">= {minimum}" if inclusive else f"> {minimum}"
        raise RecorderConfigError(f"parameter {name}={value!r} is invalid; allowed: a number {bound}")
    return float(value)


class _RecordedTopic:
    """One recorded topic: its subscription and, once registered in the bag, its handle."""

    __slots__ = ("name", "type", "qos", "handle", "settings_prefix", "subscription")

    def __init__(self, name: str, type_: str, qos: QoSProfile, settings_prefix: str | None):
        self.name = name
        self.type = type_
        self.qos = qos
        self.handle: TopicHandle | None = None
        self.settings_prefix = settings_prefix
        self.subscription: Any = None


class Recorder(Node):
    """Subscribes raw to the requested topics and writes every message to a bag."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self._config = contract.load_config()
        self.settings = self._read_parameters()
        self._lock = threading.Lock()  # write vs. close from a shutdown callback's thread
        self._closed = False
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
        self._pending: list[str] = []
        for name in self.settings.topics:
            spec = self._config.by_name(name)
            if spec is None:
                self._pending.append(name)
                continue
            prefix = None
            if spec.key.endswith(SETTINGS_KEY_SUFFIX) and spec.type == SETTINGS_TYPE:
                prefix = spec.key[: -len(SETTINGS_KEY_SUFFIX)]
            self._subscribe(_RecordedTopic(name, spec.type, self._subscription_qos(spec), prefix))
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(TICK_PERIOD_S, self._tick, clock=steady)
        self.create_timer(self.settings.discovery_period_s, self._discover, clock=steady)
        self.context.on_shutdown(self.close)
        self.get_logger().info(
            f"recording {len(self.settings.topics)} topics to {self.settings.output_dir} "
            f"(split: {split.max_bytes or 'off'} bytes, {split.max_duration_s or 'off'} s)")

    # -- parameters ----------------------------------------------------------------------------

    def _read_parameters(self) -> RecorderSettings:
        dynamic = ParameterDescriptor(dynamic_typing=True)
        default_dir = f"bags/{time.strftime('%Y_%m_%d-%H_%M_%S')}"
        self.declare_parameter("output_dir", default_dir)
        self.declare_parameter("topics", self._config.names())
        self.declare_parameter("max_bag_size_bytes", 0)
        self.declare_parameter("max_bag_duration_s", 0.0, dynamic)
        self.declare_parameter("discovery_period_s", 0.5, dynamic)
        self.declare_parameter("executor", EXECUTORS[0])
        self.declare_parameter("queue_depth", 0)
        def get(name: str) -> Any:
            try:
                return self.get_parameter(name).value
            except ParameterUninitializedException:  # e.g. topics:=[] (an untyped empty list)
                return None

        output_dir = get("output_dir") or default_dir
        names = tuple(get("topics") or ())
        if not names:
            raise RecorderConfigError("parameter topics=[] is invalid; allowed: >= 1 topic name")
        for name in names:
            if not isinstance(name, str) or not name.startswith("/"):
                raise RecorderConfigError(
                    f"parameter topics: {name!r} is invalid; allowed: absolute names ('/...')")
        if len(set(names)) != len(names):
            raise RecorderConfigError(f"parameter topics={list(names)} lists a topic twice")
        size = get("max_bag_size_bytes")
        duration = _number("max_bag_duration_s", get("max_bag_duration_s"), minimum=0,
                           inclusive=True)
        try:
            split = SplitPolicy(max_bytes=size, max_duration_s=duration)
        except BagConfigError as exc:
            raise RecorderConfigError(f"parameter max_bag_size_bytes/max_bag_duration_s: {exc}")
        executor = get("executor")
        if executor not in EXECUTORS:
            raise RecorderConfigError(
                f"parameter executor={executor!r} is invalid; allowed: {list(EXECUTORS)}")
        depth = get("queue_depth")
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 0:
            raise RecorderConfigError(
                f"parameter queue_depth={depth!r} is invalid; allowed: 0 (the depth of "
                "topics.yaml) or an integer > 0")
        return RecorderSettings(
            output_dir=Path(output_dir),
            queue_depth=depth,
            topics=names,
            split=split,
            discovery_period_s=_number("discovery_period_s", get("discovery_period_s"),
                                       minimum=0, inclusive=False),
            executor=executor,
        )

    def _subscription_qos(self, spec: contract.TopicSpec) -> QoSProfile:
        """The contract's QoS; ``queue_depth`` may only deepen a keep_last queue (depth does not
        take part in QoS matching, so the recorder stays compatible with every publisher)."""
        qos = contract.qos_profile(spec.qos, self._config)
        if self.settings.queue_depth and qos.history == HistoryPolicy.KEEP_LAST:
            qos.depth = max(qos.depth, self.settings.queue_depth)
        return qos

    def _receive_clock(self) -> Callable[[], int]:
        if self.get_parameter("use_sim_time").value:
            clock = self.get_clock()
            return lambda: clock.now().nanoseconds
        return time.time_ns

    # -- subscriptions -------------------------------------------------------------------------

    def _subscribe(self, topic: _RecordedTopic) -> None:
        msg_class = contract.message_class(topic.type)
        topic.subscription = self.create_subscription(
            msg_class, topic.name, self._make_callback(topic), topic.qos, raw=True)
        self._topics[topic.name] = topic

    def _make_callback(self, topic: _RecordedTopic) -> Callable[[bytes], None]:
        write = self._writer.write
        now_ns = self._now_ns
        lock = self._lock
        stamp_of = header_stamp_ns if starts_with_header(topic.type) else None
        settings_prefix = topic.settings_prefix

        def on_message(data: bytes) -> None:
            log_time = now_ns()
            with lock:
                if self._closed:
                    return
                handle = topic.handle or self._register(topic)
                if stamp_of is None:
                    write(handle, data, log_time)
                else:
                    stamp = stamp_of(data)
                    write(handle, data, log_time, log_time if stamp is None else stamp)
                if settings_prefix is not None:
                    self._store_settings(settings_prefix, data)

        return on_message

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
        return topic.handle

    def _store_settings(self, prefix: str, data: bytes) -> None:
        from std_msgs.msg import String

        try:
            text = deserialize_message(data, String).data
        except Exception as exc:  # noqa: BLE001 - a bad settings message must not stop recording
            self.get_logger().warning(f"cannot decode {prefix} settings: {exc}")
            return
        self._writer.set_custom_data(flatten_settings(prefix, text), clear_prefix=f"{prefix}.")

    # -- timers --------------------------------------------------------------------------------

    def _tick(self) -> None:
        with self._lock:
            if not self._closed:
                self._writer.tick()

    def _discover(self) -> None:
        """Register topics whose publishers matched; subscribe to names outside topics.yaml.

        A registered topic appears in metadata.yaml (with 0 messages) at the next periodic
        write, so a test or tool can tell that the recorder is connected to a publisher.
        """
        with self._lock:
            if self._closed:
                return
            for topic in self._topics.values():
                # matched at the DDS level (not only seen in the graph) and the offer is known
                if topic.handle is None and topic.subscription.get_publisher_count() and \
                        self.count_publishers(topic.name):
                    self._register(topic)
        for name in list(self._pending):
            offers = self.get_publishers_info_by_topic(name)
            if not offers:
                continue
            self._pending.remove(name)
            type_ = offers[0].topic_type
            try:
                self._subscribe(_RecordedTopic(name, type_, adapted_qos(
                    [info.qos_profile for info in offers if info.topic_type == type_]), None))
            except contract.TopicsConfigError as exc:  # type not installed here
                self.get_logger().error(f"cannot record {name}: {exc}")
                continue
            self.get_logger().info(f"discovered {name} ({type_}); recording it")

    # -- shutdown ------------------------------------------------------------------------------

    @property
    def bag_dir(self) -> Path:
        return self._writer.bag_dir

    def close(self) -> BagMetadata:
        """Close the bag (idempotent, thread-safe): final chunk, summary, metadata.yaml."""
        with self._lock:
            if self._final is None:
                self._closed = True
                self._final = self._writer.close()
                counts = ", ".join(f"{info.topic_metadata.name}: {info.message_count}"
                                   for info in self._final.topics_with_message_count)
                print(f"[recorder] wrote {self._final.message_count} messages to "
                      f"{self._writer.bag_dir} ({counts or 'no topics'})", file=sys.stderr,
                      flush=True)
            return self._final


class _StopRequest:
    """SIGINT/SIGTERM before the executor spins (or with the single-threaded executor)."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def __call__(self, signum: int, _frame: object) -> None:
        if self.signum is None:
            self.signum = signum


def _make_executor(kind: str, context: Any) -> Any:
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    return SingleThreadedExecutor(context=context)


def _spin(executor: Any, kind: str, stop: _StopRequest, context: Any) -> None:
    """Spin in slices of TICK_PERIOD_S until a signal arrives or the context shuts down.

    Slices, because neither stop path can interrupt an endless spin: the Python signal
    handler only runs between callbacks, and the EventsExecutor of this rclpy (7.1.x) does
    not even dispatch callbacks in ``spin()`` without a timeout. With a timeout it runs every
    ready callback for the whole slice, so slicing costs nothing in throughput. Where the
    EventsExecutor's own SIGINT/SIGTERM handling wins over ours, it ends the slice and shuts
    the context down; either way the loop ends within one slice.
    """
    while stop.signum is None and context.ok():
        if kind == "events":
            executor.spin_until_future_complete(Future(), timeout_sec=TICK_PERIOD_S)
        else:
            executor.spin_once(timeout_sec=TICK_PERIOD_S)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the recorder until SIGINT or SIGTERM; returns the exit code (0 on a clean stop).

    ``argv`` is the full argument vector like ``sys.argv`` (ROS arguments after --ros-args).
    """
    stop = _StopRequest()
    previous = {}
    if threading.current_thread() is threading.main_thread():  # signals need the main thread
        previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    context = rclpy.Context()
    try:
        rclpy.init(args=list(sys.argv if argv is None else argv), context=context,
                   signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - e.g. malformed --ros-args
        print(f"[recorder] error: cannot initialize ROS: {exc}", file=sys.stderr, flush=True)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        return 2
    node: Recorder | None = None
    executor: Any = None
    status = 0
    try:
        try:
            node = Recorder(context=context)
        except (RecorderConfigError, contract.TopicsConfigError) as exc:
            print(f"[recorder] error: {exc}", file=sys.stderr, flush=True)
            return 2
        executor = _make_executor(node.settings.executor, context)
        executor.add_node(node)
        _spin(executor, node.settings.executor, stop, context)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:  # noqa: BLE001 - report, but still finalize the bag below
        print(f"[recorder] error while recording: {exc!r}", file=sys.stderr, flush=True)
        status = 1
    finally:
        if node is not None:
            node.close()
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return status


if __name__ == "__main__":
    sys.exit(main())
