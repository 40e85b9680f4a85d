"""The composed loop: plant, controller and recorder as three nodes in one process, on one executor.

Run::

    python -m ehs_ros.nodes.composed --ros-args --params-file loop.params.yaml
    ehs-ros run --composed ...          # writes that file (sections /**/plant, /**/controller,
                                        # /**/recorder) and runs this process

The nodes are the ordinary ones (:class:`~ehs_ros.nodes.plant.PlantNode`,
:class:`~ehs_ros.nodes.controller.ControllerNode`, :class:`~ehs_ros.nodes.recorder.Recorder`),
with their parameters, services, settings, status and safety topics on ROS as in separate
processes. What changes is the transport of the **per-step topics** (``joint_state``,
``chamber_pressure_a``/``_b``, ``clock``, ``valve_voltage``, ``diagnostics``), the idea of
rclcpp's intra-process communication:

- each per-step publisher of the plant and the controller is replaced by a
  :class:`ChannelPublisher`: a message is serialized once (``ehs_ros.nodes._cdr``'s writers)
  and handed, as those bytes, to the in-process :class:`~ehs_ros.loop.channel.Channel`. The
  recorder is a sink of the channel (:meth:`~ehs_ros.nodes.recorder.Recorder.make_sink`: each
  message is taken with its receive time when it is published and written in publication
  order at the end of each dispatch slice, with the bag and completeness accounting of a DDS
  message in a separate recorder); the controller's measurement inputs and the plant's command input
  are readers of the channel (their ordinary raw-CDR callbacks), called by the channel's
  dispatch, which runs as a task of the executor in slices of ``DISPATCH_BUDGET_S``;
- the per-step DDS subscriptions inside the process are removed, so the plant takes commands
  only from its in-process controller (a controller elsewhere on the domain cannot drive it):
  the publishers on its command topic are the channel's, and it pairs with that controller
  (its ``plant/pair`` service, as in separate processes);
- a per-step message is **also published on DDS when a subscriber outside the process is
  matched** (``ros2 topic echo``, rqt, Foxglove, a second recorder), the matched count being
  refreshed every ``DDS_REFRESH_S``; with nobody outside, nothing per-step goes to DDS. The
  loop then runs at the rate of that DDS publication (outside observers slow it down, as a
  separate recorder would), and an observer that joins mid-run gets the messages from when
  it was seen. Counts in ``*_status.published`` are the in-process publications (what the
  recorder was handed: the completeness accounting compares the bag with them); the DDS
  copies are counted in ``dds_published`` of the final log line.

Lockstep only: the loop is deterministic and runs as fast as it can; realtime stays with
separate processes (``ehs-ros run --mode realtime``), where each node has its own scheduling.

Stop: when the plant has published its last sample (``exit_when_done``) or on SIGINT/SIGTERM,
the plant finishes (final status, valve neutral), then the controller, then the recorder
drains the status topics and closes the bag; the exit code is the plant's or the
controller's (1 on a fault), 2 for a configuration error.
"""

# ruff: noqa: E402 - the imports after the start-up signal handling below
from __future__ import annotations

import sys
import time
from collections import Counter
from typing import Any
from collections.abc import Callable, Sequence

# The composed process (python -m ehs_ros.nodes.composed): a signal during the imports below
# (seconds) ends it with one line, not a traceback (ehs_ros.nodes._spin).
if __name__ == "__main__":
    from ehs_ros.nodes._spin import exit_on_signals_while_starting

    exit_on_signals_while_starting("composed")

from ..config import ConfigError
from ..errors import error_line
from ..loop.channel import Channel
from ..loop.completeness import PER_STEP_KEYS
from . import _cdr, _spin
from ._params import NodeHost

NODE_NAME = "composed"
DISPATCH_BUDGET_S = 0.005     # the channel runs this long per executor task, then yields
#: The recorder's progress (recorder_progress) in composed mode: nothing paces on it (the
#: recorder writes each sample as it is published), so it is informative only and published at
#: most this often (a change of ready/missing at once): a message costs a good part of a step.
PROGRESS_PERIOD_NS = 100_000_000
DDS_REFRESH_S = 0.02          # how often outside DDS subscribers of the per-step topics are counted
SPIN_POLL_S = 0.05
DRAIN_TIMEOUT_S = 10.0
#: The plant and the controller publish their per-step messages serialized already (CDR
#: bytes: ehs_ros.nodes._cdr's writers, ehs_ros.loop.step_diagnostics); a message object (a
#: node that publishes one) is serialized by the channel, so it always carries bytes.
SERIALIZERS: dict[str, Callable[[Any], bytes]] = {
    "joint_state": _cdr.serialize_joint_state,
    "chamber_pressure_a": _cdr.serialize_fluid_pressure,
    "chamber_pressure_b": _cdr.serialize_fluid_pressure,
    "clock": _cdr.serialize_clock,
    "valve_voltage": _cdr.serialize_joint_state,
}


class ChannelPublisher:
    """Stands in for an rclpy publisher of a per-step topic (see the module docstring):
    ``publish`` hands the serialized message to the channel and, while a subscriber outside
    the process is matched, publishes it on DDS too."""

    def __init__(self, channel: Channel, dds_publisher: Any, serialize: Callable[[Any], bytes] | None) -> None:
        self._dds = dds_publisher
        self.topic_name = dds_publisher.topic_name
        self._topic = channel.topic(self.topic_name)
        self._in_process = channel.add_publisher(self.topic_name, serialize)
        self.outside = 0
        self.dds_published = 0
        #: publish(msg): in-process only while nobody outside is matched (one call), else both
        self.publish: Callable[[Any], None] = self._in_process

    def _publish_both(self, msg: Any) -> None:
        self._in_process(msg)
        self._dds.publish(msg)
        self.dds_published += 1

    def refresh(self) -> None:
        """Count the DDS subscribers (all outside the process: the ones inside were removed)."""
        outside = self._dds.get_subscription_count()
        if outside != self.outside:
            self.outside = outside
            self.publish = self._publish_both if outside else self._in_process

    def get_subscription_count(self) -> int:
        return self._topic.subscription_count + self.outside

    def wait_for_all_acked(self, timeout: Any = None) -> bool:
        return self._dds.wait_for_all_acked(timeout) if timeout is not None else self._dds.wait_for_all_acked()

    @property
    def handle(self) -> Any:
        return self._dds.handle


class ChannelSubscription:
    """Stands in for an rclpy subscription of a per-step topic that reads from the channel."""

    def __init__(self, channel: Channel, topic_name: str) -> None:
        self._channel = channel
        self.topic_name = topic_name

    def get_publisher_count(self) -> int:
        return self._channel.publisher_count(self.topic_name)


def _per_step_key(topic_name: str) -> str | None:
    """The topics.yaml key of a (resolved, possibly remapped or namespaced) per-step topic name."""
    from .. import topics

    for key in PER_STEP_KEYS:
        name = topics.topic_name(key)
        if topic_name == name or topic_name.endswith(name if name.startswith("/") else "/" + name):
            return key
    return None


class ComposedLoop:
    """The three nodes of one run in this process, wired through one :class:`Channel`.

    The plant's and the controller's per-step publishers and inputs are wired once they
    exist: at construction, or, for a managed node, after each ``configure`` (its topics are
    made there; a second configure wires the new ones and drops the old links)."""

    def __init__(self, context: Any = None) -> None:
        from rclpy.task import Future

        from .controller import ControllerNode
        from .plant import PlantNode
        from .recorder import Recorder, RecorderConfigError

        self.stop = Future()
        self.channel = Channel()
        self.recorder: Any = None
        self.controller: Any = None
        self.plant: Any = None
        self.executor: Any = None
        self.publishers: list[ChannelPublisher] = []
        self._links: dict[str, list[tuple[str, Callable[[Any], None]]]] = {"plant": [], "controller": []}
        self._command_topic = ""
        self._cpu: list[float] | None = None     # process CPU time [s] at the first delivery, at the end
        self.context = context
        kwargs = {} if context is None else {"context": context}
        processes = companion_processes()
        try:
            self.recorder = Recorder(processes["recorder"], **kwargs)
        except RecorderConfigError as exc:
            raise ConfigError(f"recorder: {exc}") from None
        self._wire_recorder()
        self.controller = ControllerNode(process=processes["controller"], **kwargs)
        self._when_configured(self.controller, self._wire_controller)
        self.plant = PlantNode(process=processes["plant"], **kwargs)
        self._when_configured(self.plant, self._wire_plant)
        self.log = self.plant.log
        for node in (self.plant, self.controller):
            node.stop.add_done_callback(lambda _f: self._set_stop())
        # A plant that has stopped takes no more commands, as a plant process that exited:
        # the answer to its last sample is in the bag, not counted as an ignored command.
        self.plant.stop.add_done_callback(lambda _f: self._unlink("plant"))
        self.plant.stop.add_done_callback(lambda _f: self._loop_ended())

    def start(self) -> None:
        """Managed nodes: configure and activate (autostart), controller first (the plant
        starts once its readers are there). ConfigError with the reason if refused."""
        for node in (self.controller, self.plant):
            start = getattr(node, "start", None)
            if start is not None:
                start()

    # ------------------------------------------------------------------ wiring
    @staticmethod
    def _when_configured(node: Any, wire: Callable[[], None]) -> None:
        configure = getattr(node, "_configure", None)
        if configure is None or getattr(node, "pub_joint", None) is not None \
                or getattr(node, "pub_valve", None) is not None:
            wire()                                          # a plain node: its topics exist
            return

        def configure_and_wire() -> None:
            configure()
            wire()

        node._configure = configure_and_wire

    @staticmethod
    def _check_lockstep(node: Any) -> None:
        if node.mode != "lockstep":
            raise ConfigError("composed mode runs lockstep only (parameter mode:=lockstep of the plant and the "
                              "controller); realtime runs as separate processes")

    def _channel_publisher(self, publisher: Any) -> ChannelPublisher:
        key = _per_step_key(publisher.topic_name)
        if key is None:
            raise ConfigError(f"composed: {publisher.topic_name} is not a per-step topic of topics.yaml")
        replacement = ChannelPublisher(self.channel, publisher, SERIALIZERS.get(key))
        replacement.refresh()
        self.publishers = [p for p in self.publishers if p.topic_name != replacement.topic_name]
        self.publishers.append(replacement)
        return replacement

    def _link(self, owner: str, topic: str, reader: Callable[[Any], None],
              when: Callable[[], bool] | None = None) -> None:
        self.channel.subscribe(topic, reader, when=when)
        self._links[owner].append((topic, reader))

    def _unlink(self, owner: str) -> None:
        for topic, reader in self._links[owner]:
            self.channel.unsubscribe(topic, reader)
        self._links[owner] = []

    def _throttle_progress(self) -> None:
        """recorder_progress at most every PROGRESS_PERIOD_NS (see there); a change of its
        readiness at once. A recorder without these internals is left as it is."""
        recorder = self.recorder
        publish = getattr(recorder, "_publish_progress", None)
        if publish is None or not hasattr(recorder, "_progress_pending"):
            return
        last: list[Any] = [0, None]

        def throttled() -> None:
            now = time.monotonic_ns()
            state = (getattr(recorder, "_ready", None), getattr(recorder, "_missing", None))
            if state == last[1] and now - last[0] < PROGRESS_PERIOD_NS:
                recorder._progress_pending = True       # the recorder's flush timer comes back
                return
            last[0], last[1] = now, state
            publish()

        recorder._publish_progress = throttled

    def _wire_recorder(self) -> None:
        """The recorder: a sink of every per-step topic it records (written as published)."""
        self._throttle_progress()
        recorder = self.recorder
        for topic in list(recorder._topics.values()):
            if topic.key not in PER_STEP_KEYS:
                continue
            name = topic.subscription.topic_name            # resolved (remapped, namespaced)
            recorder.destroy_subscription(topic.subscription)
            topic.subscription = ChannelSubscription(self.channel, name)
            self.channel.subscribe(name, recorder.make_sink(topic), sink=True)

    def _wire_plant(self) -> None:
        """The plant's per-step publishers, and its command input from the channel."""
        plant = self.plant
        self._check_lockstep(plant)
        self._unlink("plant")
        plant.pub_joint = self._channel_publisher(plant.pub_joint)
        plant.pub_p1 = self._channel_publisher(plant.pub_p1)
        plant.pub_p2 = self._channel_publisher(plant.pub_p2)
        plant.pub_clock = self._channel_publisher(plant.pub_clock)
        # The recorder's sinks read every per-step topic for the whole run: the plant need not
        # ask before each publication (where one has no reader here, it still asks).
        plant._publish_all = all(p.get_subscription_count() for p in (plant.pub_p1, plant.pub_p2, plant.pub_clock))
        valve = self._command_topic = plant.sub_valve.topic_name
        plant.node.destroy_subscription(plant.sub_valve)
        plant.sub_valve = ChannelSubscription(self.channel, valve)
        self._link("plant", valve, plant._on_command_lockstep)
        # The plant's command input is the channel: its one publisher is the in-process
        # controller, whom it pairs with; a publisher elsewhere on the domain cannot reach it.
        plant._command_publishers = self._in_process_command_publishers
        plant.create_wall_timer(DDS_REFRESH_S, self._refresh_outside)

    def _in_process_command_publishers(self) -> list[Any]:
        from ..loop.supervisor import Endpoint

        controller = self.controller
        count = self.channel.publisher_count(self._command_topic)
        return [Endpoint(controller.node.get_fully_qualified_name(), "in-process")] * count

    def _wire_controller(self) -> None:
        """The controller's per-step publishers, and its measurement inputs from the channel
        (the pressures always: they reach it while its source is 'model')."""
        from .. import topics

        controller = self.controller
        self._check_lockstep(controller)
        self._unlink("controller")
        controller.pub_valve = self._channel_publisher(controller.pub_valve)
        controller.pub_diag = self._channel_publisher(controller.pub_diag)
        controller._publish_all = controller.pub_diag.get_subscription_count() > 0     # as the plant's
        joint = controller.sub_joint.topic_name
        controller.node.destroy_subscription(controller.sub_joint)
        controller.sub_joint = ChannelSubscription(self.channel, joint)
        self._link("controller", joint, controller._on_joint_state)
        for attribute, callback, key in (("_sub_p1", controller._on_p1, "chamber_pressure_a"),
                                         ("_sub_p2", controller._on_p2, "chamber_pressure_b")):
            existing = getattr(controller, attribute)
            if existing is not None:
                name = existing.topic_name
                controller.node.destroy_subscription(existing)
            else:
                name = controller.node.resolve_topic_name(topics.topic(key).name)
            setattr(controller, attribute, ChannelSubscription(self.channel, name))
            # handed (not even queued) only while the derivative source is ``model``: the
            # callback ignores them otherwise (the source can change at run time)
            self._link("controller", name, callback, when=lambda: controller.settings.derivative_source == "model")

    def _refresh_outside(self) -> None:
        for publisher in self.publishers:
            publisher.refresh()

    # ------------------------------------------------------------------ running
    def _set_stop(self) -> None:
        if not self.stop.done():
            self.stop.set_result(None)

    @staticmethod
    def _report(text: str) -> None:
        print(error_line(NODE_NAME, text), file=sys.stderr, flush=True)

    def _loop_ended(self) -> None:
        if self._cpu is not None and not self._cpu[1]:
            self._cpu[1] = time.process_time()

    def _dispatch(self) -> None:
        if self._cpu is None:
            self._cpu = [time.process_time(), 0.0]
        try:
            more = self.channel.dispatch(DISPATCH_BUDGET_S)
            self.recorder.write_pending()           # what the slice published, into the bag
        except Exception as exc:  # noqa: BLE001 - the nodes' callbacks catch their own faults
            self.log.error(f"composed loop: in-process delivery failed ({type(exc).__name__}: {exc}); stopping: "
                           "the plant finishes with the valve neutral")
            self.plant.exit_code = self.plant.exit_code or 1
            self._set_stop()
            return
        if more:
            self.executor.create_task(self._dispatch)

    def _wake(self) -> None:
        if self.executor is not None:
            self.executor.create_task(self._dispatch)

    def run(self) -> int:
        from rclpy.executors import ExternalShutdownException

        self.executor = _spin.make_executor(self.plant.executor_kind, self.context)
        self.channel.set_wake(self._wake)
        for node in (self.recorder, self.controller.node, self.plant.node):
            self.executor.add_node(node)
        self.log.info("composed: plant, controller and recorder in one process, per-step topics in-process")
        start = time.monotonic()
        try:
            while self.recorder.context.ok() and not self.stop.done():
                self.executor.spin_until_future_complete(self.stop, timeout_sec=SPIN_POLL_S)
        except (ExternalShutdownException, KeyboardInterrupt):
            pass
        finally:
            code = self._shutdown(time.monotonic() - start)
        return code

    def _shutdown(self, wall_s: float) -> int:
        """In the order of separate processes: the plant stops taking commands (no new
        sample), the controller answers what it has (the recorder writes it), the plant and
        then the controller finish (final status, valve neutral), the recorder drains the
        status topics and closes the bag. Every step runs even if one before failed."""
        from rclpy.task import Future

        failed = False
        self._unlink("plant")
        try:
            while self.channel.pending:                   # the controller's last answers
                self.channel.dispatch(DISPATCH_BUDGET_S)
        except Exception as exc:  # noqa: BLE001 - reported; the nodes still finish, the bag is closed
            failed = True
            self._report(f"in-process delivery failed at stop ({type(exc).__name__}: {exc})")
        self.channel.set_wake(None)
        for node in (self.plant, self.controller):
            try:
                if not node.stop.done():
                    node.stop.set_result(None)
                finish = getattr(node, "finish", None)
                if finish is not None:
                    finish()                              # final status acknowledged, valve neutral
                else:
                    try:
                        self.executor.remove_node(node.node)
                    except Exception:  # noqa: BLE001 - not in the executor any more
                        pass
                    node.run()                            # stop is done: only its shutdown path
            except Exception as exc:  # noqa: BLE001 - the next node and the bag still finish
                failed = True
                self._report(f"{getattr(node, 'NODE_NAME', 'node')} did not finish cleanly "
                             f"({type(exc).__name__}: {exc})")
        deadline = time.monotonic() + DRAIN_TIMEOUT_S
        try:
            while time.monotonic() < deadline and not self.recorder.drained():
                self.executor.spin_until_future_complete(Future(), timeout_sec=0.05)
        except Exception as exc:  # noqa: BLE001 - the bag is still closed below
            self._report(f"recorder drain interrupted ({type(exc).__name__}: {exc})")
        dds = Counter({p.topic_name: p.dds_published for p in self.publishers if p.dds_published})
        print(f"{NODE_NAME}: {self.channel.delivered} in-process deliveries, per-step messages also on DDS for "
              f"outside subscribers: {dict(dds) or 'none'}", file=sys.stderr, flush=True)
        protocol = getattr(self.plant, "protocol", None)
        if self._cpu is not None and self._cpu[1] and protocol is not None and protocol.k:
            cpu = self._cpu[1] - self._cpu[0]
            # The CPU the process spent on the loop (all its threads), from the first in-process
            # delivery to the last sample: what the loop costs whatever the machine's load.
            print(f"{NODE_NAME}: loop CPU time: {cpu:.3f} s for {protocol.k} steps ({cpu / protocol.k * 1e6:.1f} us "
                  "per step)", file=sys.stderr, flush=True)
        try:
            self.recorder.close()
        except Exception as exc:  # noqa: BLE001 - e.g. a full disk: one line, exit 1
            failed = True
            self._report(f"the bag could not be closed ({type(exc).__name__}: {exc})")
        if self.recorder.write_error is not None:      # said by the recorder, in its own line
            failed = True
        if failed:
            return self.plant.exit_code or self.controller.exit_code or 1
        return self.plant.exit_code or self.controller.exit_code

    def destroy(self) -> None:
        if self.executor is not None:
            self.executor.shutdown()
        for node in (self.plant, self.controller):
            if node is not None:
                node.destroy()
        if self.recorder is not None:
            self.recorder.destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``python -m ehs_ros.nodes.composed --ros-args ...``)."""
    import rclpy

    args = list(sys.argv if argv is None else argv)
    loop: ComposedLoop | None = None
    context = None
    signals = _spin.StopSignals()
    signals.install()
    try:
        context = _spin.init_context(args)
        try:
            loop = ComposedLoop(context)
            signals.attach(loop.stop)
            loop.start()
            # the process owner's choice (only main, not a ComposedLoop made in another
            # program), the one set-up of every loop process (ehs_ros.nodes._realtime): the
            # start-up objects out of the collector's sight, or each full collection walks
            # them all again (~10 % of the loop's CPU time), and the interpreter switch interval
            from ._realtime import prepare_loop_process

            prepare_loop_process()
            return loop.run()
        finally:
            if loop is not None:
                loop.destroy()
            rclpy.try_shutdown(context=context)
    except ConfigError as exc:
        print(error_line(NODE_NAME, exc), file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt:
        return 0
    finally:
        signals.ignore_from_now()


def companion_processes() -> dict[str, NodeHost]:
    """What this process tells each of its three nodes (:class:`~ehs_ros.nodes._params.NodeHost`):
    it does not own the process (no process-wide SCHED_FIFO), and a global ``-p`` reaches all
    three, so each tolerates the keys its two companions declare (the plant's ``backend.<key>``
    options included) and nothing more: a key none of them has is still refused, by each."""
    from . import parameters

    own = {"plant": {spec.name for spec in parameters.plant_specs()},
           "controller": {spec.name for spec in parameters.controller_specs()},
           "recorder": {spec.name for spec in parameters.recorder_specs()}}
    return {role: NodeHost(owned=False,
                              companion_keys=frozenset().union(*(keys for other, keys in own.items() if other != role)),
                              companion_prefixes=() if role == "plant" else ("backend.",))
            for role in own}


if __name__ == "__main__":
    sys.exit(main())

