"""The ``replay`` node: plays a rosbag2 bag into ROS 2 like ``ros2 bag play``.

Run::

    ros2 run ehs_ros replay --ros-args -p bag:=bags/run1 -p rate:=2.0 -p clock:=100.0
    ehs-replay --ros-args -p bag:=bags/run1 -p "topics:=['/plant/joint_state']" -r /plant/joint_state:=/js
    ehs-replay --ros-args -p bag:=bags/two_rigs -p namespace:=/rig1     # only rig 1's loop
    ehs-ros replay bags/run1 --rate 2 --clock 100         # the same from the CLI

Any rosbag2 bag (:mod:`ehs_ros.bag.reader`: versions 4-9, mcap or sqlite3, split, zstd).
Messages are published raw (the recorded CDR bytes, never deserialized) at their recorded
log times, scaled by ``rate``; each topic with the QoS adapted from the bag's offered QoS
(:mod:`ehs_ros.replay.qos`), or from ``qos_profile_overrides_path``. ``--ros-args -r
old:=new`` remaps topics as for any node. A topic whose type is not installed here is
skipped (one warning naming it), so is everything on a ``/clock`` topic when ``clock`` > 0.

Parameters (``ros2 bag play`` option in brackets; read once at start unless noted):

``bag`` (string, required)            bag directory or .mcap/.db3 file
``rate`` (1.0) [--rate]                factor; 0 = as fast as possible. Settable at run time
                                       (``ros2 param set /replay rate 2.0``: set_rate)
``loop`` (false) [--loop]
``start_offset_s`` (0) [--start-offset]  bag seconds skipped from the first message
``duration_s`` (0 = all) [--playback-duration]
``delay_s`` (0) [--delay]              wall seconds to wait before playing (subscribers match)
``topics`` ([] = all) [--topics], ``topics_regex`` [--regex], ``exclude_topics``
    [--exclude-topics], ``exclude_regex`` [--exclude-regex]
``namespace`` ("" = every topic)        only the ehs_ros loop of this namespace: the topics of
                                       msgs_config/topics.yaml resolved there (its ``clock``
                                       remapped into it included), under their recorded
                                       names; a namespace the bag holds no loop in is refused,
                                       naming the ones it holds
``qos_profile_overrides_path`` [--qos-profile-overrides-path]  rosbag2's YAML format
``clock`` (0 = off) [--clock]          publish /clock at this rate [Hz] with the bag time
``start_paused`` (false) [--start-paused]
``best_effort`` (false)                play the readable part of a damaged bag
``strict`` (false)                     also count the messages published while no subscriber
                                       was matched as not delivered (exit 1)
``quiet`` (false)                      no progress lines
``wait_for_all_acked_s`` (5.0) [--wait-for-all-acked, in ms there]  at the end, wait at most
                                       this long for every subscriber to acknowledge the
                                       reliable topics' messages (a reader that lost one asks
                                       for it again, which needs this node alive); 0 = no wait
``realtime_priority`` (50)             SCHED_FIFO priority of the player thread when rate > 0;
                                       0 = normal scheduling (refused without CAP_SYS_NICE: a warning)
``seek_s`` (settable at run time)      ``ros2 param set /replay seek_s 3.5`` jumps to 3.5 s
                                       after the bag's first message (seek); only a change
                                       seeks (``ros2 param load`` with the values in use does
                                       not; ``~/seek`` seeks to the current value again)

Services (``std_srvs/srv/Trigger``; rosbag2_interfaces is not available here): ``~/pause``,
``~/resume``, ``~/toggle_paused`` (message: the new state), ``~/is_paused`` (success = paused),
``~/play_next`` (while paused; success = a message was published), ``~/seek`` (to the
current ``seek_s``), ``~/stop``, ``~/subscribers`` (message: JSON, each played topic's
subscriptions matched by its publisher: a message published before a subscriber's match is
not delivered to it, so wait for this before resuming). Run with ``-r __node:=rosbag2_player`` to get rosbag2's
service names.

Delivery (:mod:`ehs_ros.replay.delivery`): on a reliable topic the node waits for the
matched subscribers' acknowledgements each time the publisher's history is full of
unacknowledged messages, so none is overwritten (``rate:=0`` included: it then goes as fast as
the slowest reliable subscriber takes them). The last line counts what was not delivered:
topics not played (type not installed, not CDR), messages not acknowledged within
``wait_for_all_acked_s``, messages published while no subscriber was matched, and the
best-effort messages nobody can confirm.

Exit codes: 0 when every message of the bag was played (or the replay was stopped), 2 for a
bad parameter or a bag that cannot be read (one line naming the file and what is wrong), 1
for a read error in the middle of playback (the messages before it were played) and whenever
a message is known not delivered: a topic not played, a message not acknowledged, a message
a best-effort read could not get from a damaged file (and, with ``strict``, a message
published while no subscriber was matched).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import threading
import time
from typing import Any
from collections.abc import Sequence

from .. import topics as contract
from ..bag.reader import BagReadError, open_bag
from ..config import ConfigError
from ..replay.delivery import DeliveryLedger, TopicDelivery, delivery_depth
from ..replay.player import NS_PER_S, Player, PlayOptions, PlayStatus, select_topics
from ..replay.qos import apply_override, load_qos_overrides, replay_qos
from ._params import NodeParameters
from ._spin import run_node
from .parameters import replay_specs

NODE_NAME = "replay"
CLOCK_TOPIC = "/clock"


def _rclpy_qos(profile: Any) -> Any:
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

    def policy(enum: Any, name: str) -> Any:
        return enum[name.upper()] if name.upper() in enum.__members__ else enum.SYSTEM_DEFAULT

    qos = QoSProfile(history=policy(HistoryPolicy, profile.history) if profile.history != "unknown"
                     else HistoryPolicy.KEEP_LAST,
                     depth=max(1, profile.depth),
                     reliability=policy(ReliabilityPolicy, profile.reliability),
                     durability=policy(DurabilityPolicy, profile.durability),
                     liveliness=policy(LivelinessPolicy, profile.liveliness))
    infinite = 2**63 - 1
    for field in ("deadline", "lifespan", "liveliness_lease_duration"):
        ns = getattr(profile, field).nanoseconds
        if 0 < ns < infinite:
            setattr(qos, field, Duration(nanoseconds=ns))
    qos.avoid_ros_namespace_conventions = profile.avoid_ros_namespace_conventions
    return qos


def _describe_qos(profile: Any) -> str:
    return f"{profile.reliability}/{profile.durability}/depth {profile.depth}"


class ReplayNode:
    """Owns the rclpy node, the bag, the publishers and the player thread."""

    executor_kind = "events"

    def __init__(self, context: Any = None, owns_process: bool = False) -> None:
        """``owns_process``: this node is its process's only one (its ``main``): :meth:`start`
        then prepares the process for the player thread (ehs_ros.nodes._realtime)."""
        import rclpy
        from rcl_interfaces.msg import SetParametersResult
        from rclpy.task import Future
        from std_srvs.srv import Trigger

        self.owns_process = owns_process
        self.node = n = rclpy.create_node(NODE_NAME, context=context)
        self.log = n.get_logger()
        self.stop = Future()
        self.exit_code = 0
        self._bag = None
        self.parameters = params = NodeParameters(n, replay_specs())
        values = params.declare_all()
        params.finish()
        bag_path, overrides_path = values["bag"], values["qos_profile_overrides_path"]
        best_effort = values["best_effort"]
        namespace = values["namespace"]
        self.quiet = values["quiet"]
        self.realtime_priority = values["realtime_priority"]
        self.ack_timeout_s = values["wait_for_all_acked_s"]
        self.strict = values["strict"]
        options: dict[str, Any] = dict(
            rate=values["rate"], loop=values["loop"], start_offset_s=values["start_offset_s"],
            duration_s=values["duration_s"], delay_s=values["delay_s"], topics=tuple(values["topics"]),
            topics_regex=values["topics_regex"], exclude_topics=tuple(values["exclude_topics"]),
            exclude_regex=values["exclude_regex"], clock_hz=values["clock"], start_paused=values["start_paused"])
        if not bag_path:
            raise ConfigError("parameter bag is required: a bag directory or a .mcap/.db3 file "
                              "(--ros-args -p bag:=bags/<run>)")
        self.options = PlayOptions(**options)
        overrides = load_qos_overrides(overrides_path) if overrides_path else {}

        self.ledger = DeliveryLedger()
        try:
            self._bag = bag = open_bag(bag_path, best_effort=best_effort)
            bag_topics = bag.topics
        except BagReadError as exc:
            raise ConfigError(f"cannot read bag: {exc}") from None
        for problem in bag.problems:
            self.log.warning(f"best effort: {problem}" if best_effort else problem)
        self.ledger.unreadable.update(bag.unreadable)
        chosen, missing = select_topics(bag_topics, self.options)
        if namespace:
            try:
                ns = bag.loop_namespace(namespace)
            except contract.NamespaceError as exc:
                raise ConfigError(f"parameter namespace: {exc}") from None
            loop = set(contract.load_config().resolved_names(ns)) | {contract.resolve_name("clock", ns)}
            chosen = [name for name in chosen if name in loop]
        for name in missing:
            self.log.warning(f"topic {name} is not in the bag; nothing to play for it")
        for name in sorted(set(overrides) - set(bag_topics)):
            self.log.warning(f"QoS override for {name}: the bag has no such topic")

        self._publish_raw: dict[str, Any] = {}
        self.publishers: dict[str, Any] = {}
        self._delivery: dict[str, TopicDelivery] = {}
        average_bytes = sum(p.stat().st_size for p in bag.files if p.exists()) / max(1, bag.message_count)
        playable = []
        for name in chosen:
            info = bag_topics[name]
            if self.options.clock_hz > 0 and name == CLOCK_TOPIC:
                self.log.warning(f"skipping the bag's {CLOCK_TOPIC}: clock:={self.options.clock_hz:g} "
                                 "publishes it from the bag time")
                self.ledger.replace(name, info.message_count)
                continue
            if info.serialization_format not in ("cdr", ""):
                self.log.warning(f"skipping {name}: serialization {info.serialization_format!r}; allowed: cdr")
                self.ledger.skip(name, info.message_count, f"serialization {info.serialization_format!r}")
                continue
            try:
                cls = contract.message_class(info.type)
            except contract.TopicsConfigError:
                self.log.warning(f"skipping {name}: message type {info.type} is not installed here "
                                 f"({info.message_count} messages not played)")
                self.ledger.skip(name, info.message_count, f"type {info.type} not installed")
                continue
            profile = replay_qos(info.offered_qos_profiles)
            if name in overrides:
                profile = apply_override(profile, overrides[name])
            history = ""
            kept = profile
            if profile.reliability == "reliable" and profile.history == "keep_last" and name not in overrides:
                kept = dataclasses.replace(profile, depth=delivery_depth(
                    profile.depth, profile.durability, average_bytes))
                if kept.depth != profile.depth:
                    history = f" (history of {kept.depth} kept until acknowledged)"
            publisher = n.create_publisher(cls, name, _rclpy_qos(kept))
            self.publishers[name] = publisher
            self._delivery[name] = self.ledger.add_topic(name, kept.reliability == "reliable",
                                                         kept.depth, kept.history == "keep_all")
            self._publish_raw[name] = publisher.publish   # publish(bytes): raw CDR (publish_raw)
            playable.append(name)
            self.log.info(f"{publisher.topic_name}: {info.type}, {info.message_count} messages, "
                          f"QoS {_describe_qos(profile)}{history}")
        if not playable:
            self.log.warning("no topic to play")
        self.clock_publisher = None
        if self.options.clock_hz > 0:
            from rosgraph_msgs.msg import Clock

            self.clock_publisher = n.create_publisher(Clock, CLOCK_TOPIC, contract.topic_qos("clock"))
            self._clock_msg = Clock()
        try:
            self.player = Player(bag, self._publish, self.options, topics=playable,
                                 publish_clock=self._publish_clock if self.clock_publisher else None,
                                 on_status=None if self.quiet else self._progress)
        except ConfigError:
            raise
        self._bag_start = bag.start_time_ns if bag.message_count else 0
        self._tty = sys.stderr.isatty()
        self._wall_start = 0.0

        def trigger(name: str, handler: Any) -> None:
            def callback(request: Any, response: Any) -> Any:
                response.success, response.message = handler()
                return response
            n.create_service(Trigger, f"~/{name}", callback)

        trigger("pause", lambda: (True, self._state("paused" if self.player.pause() else "already paused")))
        trigger("resume", lambda: (True, self._state("playing" if self.player.resume() else "already playing")))
        trigger("toggle_paused", lambda: (True, self._state("paused" if self.player.toggle_paused() else "playing")))
        trigger("is_paused", lambda: (self.player.paused, self._state("paused" if self.player.paused else "playing")))
        trigger("play_next", self._play_next)
        trigger("seek", lambda: self._seek(n.get_parameter("seek_s").value))
        trigger("stop", self._stop_service)
        trigger("subscribers", lambda: (True, json.dumps(
            {p.topic_name: p.get_subscription_count() for p in self.publishers.values()}, sort_keys=True)))

        def on_set(parameters: Sequence[Any]) -> Any:
            # Only a change acts: `ros2 param load` (or a set of every parameter) gives each its
            # value in use again, which must neither seek nor re-anchor the schedule (the
            # ~/seek service seeks to the current seek_s again).
            for p in parameters:
                try:
                    if p.name not in ("rate", "seek_s") or p.value == n.get_parameter(p.name).value:
                        continue
                    if p.name == "rate":
                        self.player.set_rate(p.value)          # checked by the parameter's spec
                    else:
                        ok, message = self._seek(p.value)
                        if not ok:
                            return SetParametersResult(successful=False, reason=message)
                except ConfigError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
            return SetParametersResult(successful=True)

        n.add_on_set_parameters_callback(on_set)
        self._thread = threading.Thread(target=self._play, name="ehs-replay", daemon=True)

    def start(self) -> None:
        """Start playing (the player thread), once the process harness spins the node. In a
        process of its own, first the loop process's set-up (the one home of it,
        :func:`ehs_ros.nodes._realtime.prepare_loop_process`: the start-up objects out of the
        garbage collector's sight, and the interpreter switch interval, so the player thread
        woken for a message does not wait milliseconds for the interpreter lock)."""
        if self.owns_process:
            from ._realtime import prepare_loop_process

            prepare_loop_process()
        self._thread.start()

    # -- publishing ----------------------------------------------------------------------------

    def _publish(self, message: Any) -> None:
        delivery = self._delivery[message.topic]
        if delivery.batch_starts:
            delivery.start_batch(self.publishers[message.topic].get_subscription_count())
        self._publish_raw[message.topic](message.data)
        if delivery.note_published():   # its history is full: acknowledgements first
            self._settle(message.topic, self.ack_timeout_s)

    def _settle(self, name: str, timeout_s: float) -> None:
        """The pending messages of ``name`` acknowledged (waiting at most ``timeout_s``) or
        counted as not (:mod:`ehs_ros.replay.delivery`)."""
        from rclpy.duration import Duration

        publisher = self.publishers[name]
        self._delivery[name].settle(
            publisher.get_subscription_count(),
            lambda t: bool(publisher.wait_for_all_acked(Duration(nanoseconds=max(0, round(t * NS_PER_S))))),
            timeout_s)

    def _publish_clock(self, bag_time_ns: int) -> None:
        msg = self._clock_msg
        msg.clock.sec, msg.clock.nanosec = divmod(bag_time_ns, NS_PER_S)
        if self.clock_publisher is not None:
            self.clock_publisher.publish(msg)

    # -- services ------------------------------------------------------------------------------

    def _state(self, text: str) -> str:
        return f"{text} at bag time {(self.player.bag_time_ns - self._bag_start) / NS_PER_S:.6f} s"

    def _play_next(self) -> tuple[bool, str]:
        if not self.player.paused:
            return False, "not paused: play_next only steps a paused playback (call ~/pause first)"
        ok = self.player.play_next()
        return ok, self._state("published one message" if ok else "no message left in the range")

    def _seek(self, seconds: Any) -> tuple[bool, str]:
        if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
            return False, f"seek_s={seconds!r}: must be a number of seconds after the bag's first message"
        target = self.player.seek(self._bag_start + round(seconds * NS_PER_S))
        return True, f"seeking to bag time {(target - self._bag_start) / NS_PER_S:.6f} s"

    def _stop_service(self) -> tuple[bool, str]:
        self.player.stop()
        return True, "stopping"

    # -- the player thread ---------------------------------------------------------------------

    def _progress(self, status: PlayStatus) -> None:
        state = "PAUSED " if status.paused else ("DONE   " if status.finished else "RUNNING")
        elapsed = max(time.monotonic() - self._wall_start, 1e-9)
        line = (f"[{state}] bag time {status.bag_time_ns / NS_PER_S:.3f}  "
                f"{status.elapsed_s:8.3f}/{status.length_s:.3f} s  {status.published} msgs  "
                f"{status.published / elapsed:,.0f} msg/s  rate {status.rate:g}"
                + (f"  loop {status.loops}" if status.loops else ""))
        if self._tty:
            print(f"\r{line}\033[K", end="" if not status.finished else "\n", file=sys.stderr, flush=True)
        else:
            print(line, file=sys.stderr, flush=True)

    def _play(self) -> None:
        if self.realtime_priority and self.options.rate > 0:   # at rate 0 it would only hog a core
            try:   # this thread only (pid 0): the schedule's accuracy on a busy machine
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime_priority))
            except (OSError, AttributeError) as exc:
                self.log.warning(f"SCHED_FIFO {self.realtime_priority} refused for the player thread "
                                 f"({getattr(exc, 'strerror', exc)}); timing may suffer on a busy machine "
                                 "(realtime_priority:=0 silences this)")
        self._wall_start = time.monotonic()
        try:
            self.player.run()
            if self._tty and not self.quiet:
                print(file=sys.stderr)
            self._wait_for_acks()
            line = self.ledger.final_line(len(self.player.topics), time.monotonic() - self._wall_start,
                                          self.player.stopped)
            lost = self.ledger.losses(self.strict)
            if lost:                           # known not delivered: never a silent exit 0
                self.log.error(f"{line} ({'strict: ' if self.strict else ''}{lost} messages not delivered: "
                               "exit 1)")
                self.exit_code = 1
            elif "NOT DELIVERED" in line:
                self.log.warning(line)
            else:
                self.log.info(line)
        except BagReadError as exc:
            self.log.error(f"cannot read bag: {exc}; played {self.player.published} messages before it "
                           "(best_effort:=true plays the readable part)")
            self.exit_code = 1
        except Exception as exc:  # noqa: BLE001 - one line, not a traceback
            self.log.error(f"replay failed: {type(exc).__name__}: {exc}")
            self.exit_code = 1
        finally:
            if not self.stop.done():
                self.stop.set_result(None)

    def _wait_for_acks(self) -> None:
        """Before the node ends: every matched subscriber has acknowledged the messages of the
        reliable topics (bounded by ``wait_for_all_acked_s`` in all), so none is lost at the
        end; the ones that are not are counted (the final line names them)."""
        deadline = time.monotonic() + self.ack_timeout_s
        for name in self.publishers:
            self._settle(name, max(0.0, deadline - time.monotonic()))

    def finish(self) -> None:
        """After the spin: the player stopped and its thread ended."""
        self.player.stop()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    def destroy(self) -> None:
        if self._bag is not None:
            self._bag.close()
        self.node.destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``ehs-replay``, ``python -m ehs_ros.nodes.replay --ros-args ...``)."""
    return run_node(NODE_NAME, lambda context: ReplayNode(context=context, owns_process=True), argv)


if __name__ == "__main__":
    sys.exit(main())
