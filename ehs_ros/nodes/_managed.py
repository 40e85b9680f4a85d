"""The managed (lifecycle) node idiom shared by the plant and the controller.

A :class:`ManagedLoopNode` owns an ``rclpy.lifecycle.LifecycleNode`` (``self.node``) and maps
its transitions onto the node's hooks (docs/loop_protocol.md, "Managed nodes"):

- ``configure`` (``_configure``): read and check the parameters, compile, connect the backend,
  create the topics; a bad parameter is refused: FAILURE and one log line naming the value;
- ``activate`` (``_activate``): arm where the node says so and start the loop; the managed
  publishers (the per-step topics) are enabled;
- ``deactivate`` (``_deactivate``): valve neutral, loop stopped, managed publishers disabled;
- ``cleanup`` (``_cleanup``): release the device/backend and every entity ``configure`` made;
- ``shutdown``: the above from whatever state, the final status, then the process ends;
- ``on_error`` (a transition that raised): valve neutral, released, back to unconfigured.

A transition the state machine does not offer in the current state (e.g. ``activate`` while
unconfigured) is refused with a log line naming the state and the transitions allowed there
(rclpy would otherwise raise inside its service and stop the executor). The last refusal or
failure is kept in ``transition_error`` (status JSON ``lifecycle.error``, /diagnostics).

``/diagnostics`` (diagnostic_msgs/DiagnosticArray, absolute): about once a second in every
lifecycle state and once more at stop, the node's :meth:`diagnostic` of its status JSON
(ehs_ros.loop.diagnostics); sent only while a subscriber is matched.

Lives for the whole process (created in the constructor, never released): the node's status
publisher (``*_status``, so a final status can always be sent) and its ``published`` counts
(they never go down across a cleanup and configure), the identity, the ``autostart`` and
``executor`` parameters, /diagnostics. ``autostart`` (default true) configures and activates at start, as
a plain ``ros2 run`` expects; ``ehs-ros run`` and the launch file start the nodes with
``autostart:=false`` and drive the transitions through ``<node>/change_state``.
"""

from __future__ import annotations

import json
import secrets
import threading
from collections import Counter
from typing import Any
from collections.abc import Callable, Sequence

from ..errors import ConfigError, EhsError
from ._params import EMBEDDED, NodeHost, NodeParameters, fully_qualified_name

FINAL_ACK_TIMEOUT_S = 2.0
DIAGNOSTICS_KEY = "ros_diagnostics"      # /diagnostics (msgs_config/topics.yaml)
DIAGNOSTICS_PERIOD_S = 1.0
#: rcl's transition ids (lifecycle_msgs/msg/Transition) -> labels, for refusals.
TRANSITION_LABELS = {1: "configure", 2: "cleanup", 3: "activate", 4: "deactivate", 5: "shutdown",
                     6: "shutdown", 7: "shutdown"}


class TransitionRefused(EhsError):
    """A hook cannot take its transition now; the message says why (FAILURE, one log line)."""


_lifecycle_class: Any = None


def _lifecycle_node_class() -> Any:
    """The LifecycleNode subclass forwarding the transitions to its owner (rclpy imported late)."""
    global _lifecycle_class
    if _lifecycle_class is not None:
        return _lifecycle_class
    from rclpy.lifecycle import LifecycleNode

    class _Node(LifecycleNode):
        def __init__(self, name: str, owner: ManagedLoopNode, **kwargs: Any) -> None:
            self._owner = owner
            super().__init__(name, **kwargs)
            service = self._service_change_state
            original = service.callback

            def change_state(request: Any, response: Any) -> Any:
                label = request.transition.label or TRANSITION_LABELS.get(request.transition.id, "")
                if not owner.transition_available(label, request.transition.id):
                    response.success = False
                    return response
                return original(request, response)

            service.callback = change_state

        def on_configure(self, state: Any) -> Any:
            return self._owner._on_transition("configure", self._owner._configure_saying_compiles, state,
                                              super().on_configure)

        def on_activate(self, state: Any) -> Any:
            return self._owner._on_transition("activate", self._owner._activate, state, super().on_activate)

        def on_deactivate(self, state: Any) -> Any:
            return self._owner._on_transition("deactivate", self._owner._deactivate, state,
                                              super().on_deactivate)

        def on_cleanup(self, state: Any) -> Any:
            return self._owner._on_transition("cleanup", self._owner._cleanup_all, state, super().on_cleanup)

        def on_shutdown(self, state: Any) -> Any:
            return self._owner._on_transition("shutdown", self._owner._shutdown, state, super().on_shutdown)

        def on_error(self, state: Any) -> Any:
            return self._owner._on_error(state)

    _lifecycle_class = _Node
    return _Node


#: The log line a node writes after a configure that compiled kernels, before the seconds
#: (``ehs-ros run`` finds it in the nodes' logs and says it beside its start-up time).
COMPILED_LOG = "compiled the kernels (first run only) in"


class ManagedLoopNode:
    """Base of the plant and controller node objects (see the module docstring).

    Subclasses set NODE_NAME and STATUS_KEY and implement ``_configure``, ``_activate``,
    ``_deactivate``, ``_cleanup`` (release what configure made besides the ROS entities,
    which are destroyed here), ``_stop_loop`` (idempotent), ``_neutral`` (never raises),
    ``status()`` and ``_final_publishers()``.
    """

    NODE_NAME = ""
    STATUS_KEY = ""

    def parameter_specs(self) -> list[Any]:
        """The node's parameters (ehs_ros.nodes.parameters Specs), declared by self.parameters."""
        raise NotImplementedError

    def __init__(self, process: NodeHost = EMBEDDED, **node_kwargs: Any) -> None:
        """``process``: what the process tells the node (:class:`~ehs_ros.nodes._params.NodeHost`:
        whether the node owns it, its companions' parameter keys); ``node_kwargs``: rclpy's."""
        from rclpy.clock import Clock, ClockType
        from rclpy.task import Future
        from std_msgs.msg import String

        from .. import topics

        self.node = _lifecycle_node_class()(self.NODE_NAME, self, **node_kwargs)
        self.steady_clock = Clock(clock_type=ClockType.STEADY_TIME)      # see create_wall_timer
        self.log = self.node.get_logger()
        self.exit_code = 0
        self._lock = threading.RLock()
        self.stop = Future()
        self.published: Counter[str] = Counter()
        self.transition_error: str | None = None
        self._refusal = ""
        self.configured = False
        self.active = False
        self._final_status_sent = False
        self._autostarting = False
        self._entities: tuple[set[Any], ...] = ()
        n = self.node
        self.identity = f"{fully_qualified_name(n)}#{secrets.token_hex(4)}"
        # Every parameter from the node's table (ehs_ros.nodes.parameters), declared now, so an
        # unconfigured node answers `ros2 param list/describe/dump` with all of them; configure
        # reads and checks them again (NodeParameters.declare: the value in use then).
        self.process = process
        self.parameters = NodeParameters(n, self.parameter_specs(), process)
        self.autostart = self.parameters.declare("autostart")
        self.executor_kind = self.parameters.declare("executor")
        self.pub_status = n.create_publisher(String, topics.topic(self.STATUS_KEY).name,
                                             topics.topic_qos(self.STATUS_KEY))
        self.published[self.pub_status.topic_name] += 0
        self._make_diagnostics()
        self._declare_at_construction()

    def _declare_parameters(self) -> None:
        """Declare and check every parameter (override): at construction, and again at each
        configure, which then takes the values in use (idempotent, no ROS entity made)."""
        raise NotImplementedError

    def _declare_at_construction(self) -> None:
        """:meth:`_declare_parameters` before configure, for the parameter services. A value
        that is refused leaves the rest undeclared: configure refuses it again, with the
        reason (one log line; with autostart, one line and exit 2)."""
        try:
            self._declare_parameters()
            self.parameters.finish()
        except Exception as exc:  # noqa: BLE001 - configure reports it
            self.log.debug(f"parameters not all declared before configure: {exc}")

    def create_wall_timer(self, period_s: float, callback: Callable[[], Any]) -> Any:
        """A timer of the node on the steady clock, whatever ``use_sim_time`` says: the loop's
        and the housekeeping's timers (start poll, lockstep poll, realtime tick, status,
        /diagnostics) run in wall time. With ``use_sim_time`` a timer on the node's ROS clock
        would not fire before the first /clock, and the lockstep plant, the source of /clock,
        would never start. Header stamps still come from the node's clock (sim time there)."""
        return self.node.create_timer(period_s, callback, clock=self.steady_clock)

    # ================================================================== /diagnostics
    def _make_diagnostics(self) -> None:
        """/diagnostics (diagnostic_msgs/DiagnosticArray) every DIAGNOSTICS_PERIOD_S, in every
        lifecycle state (a monitor sees an unconfigured or failed node too)."""
        import time

        from diagnostic_msgs.msg import DiagnosticArray

        from .. import topics

        self.pub_ros_diagnostics = self.node.create_publisher(
            DiagnosticArray, topics.topic(DIAGNOSTICS_KEY).name, topics.topic_qos(DIAGNOSTICS_KEY))
        self.published[self.pub_ros_diagnostics.topic_name] += 0
        self._diagnostics_previous: tuple[float, dict[str, Any]] | None = None
        self._monotonic = time.monotonic
        self._diagnostics_timer = self.create_wall_timer(DIAGNOSTICS_PERIOD_S, self.publish_diagnostics)

    def diagnostic(self, status: dict[str, Any], previous: dict[str, Any] | None, elapsed_s: float) -> Any:
        """The node's :class:`ehs_ros.loop.diagnostics.Diagnostic` from its status (override)."""
        raise NotImplementedError

    def publish_diagnostics(self) -> None:
        """One DiagnosticArray of the node's report (never after the final status)."""
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        with self._lock:
            # Nobody listening: nothing sent (a volatile topic drops it anyway, and the count
            # stays what a reader can receive; the report's deltas then span the silence).
            if self._final_status_sent or not self.pub_ros_diagnostics.get_subscription_count():
                return
            status = json.loads(json.dumps(self.status()))       # a snapshot of plain values
            now = self._monotonic()
            previous = self._diagnostics_previous
            elapsed = now - previous[0] if previous is not None else 0.0
            report = self.diagnostic(status, previous[1] if previous is not None else None, elapsed)
            self._diagnostics_previous = (now, status)
            msg = DiagnosticArray()
            msg.header.stamp = self.node.get_clock().now().to_msg()
            msg.status = [DiagnosticStatus(level=bytes([report.level]), name=report.name, message=report.message,
                                           hardware_id=report.hardware_id,
                                           values=[KeyValue(key=k, value=v) for k, v in report.values.items()])]
            self.pub_ros_diagnostics.publish(msg)
            self.published[self.pub_ros_diagnostics.topic_name] += 1

    # ================================================================== lifecycle
    @property
    def lifecycle_state(self) -> str:
        """unconfigured, inactive, active, finalized (or a transition state: configuring, ...)."""
        try:
            return str(self.node._state_machine.current_state[1])
        except Exception:  # noqa: BLE001 - node destroyed
            return "finalized"

    def transition_available(self, label: str, transition_id: int = 0) -> bool:
        """Whether the state machine offers this transition now; if not, log why (one line)."""
        try:
            available = list(self.node._state_machine.available_transitions)
        except Exception:  # noqa: BLE001 - node destroyed
            available = []
        if any((t[1] == label if label else t[0] == transition_id) for t in available):
            return True
        allowed = sorted({t[1] for t in available})
        what = label or f"transition id {transition_id}"
        reason = (f"{what} is not possible in state {self.lifecycle_state!r}; "
                  f"allowed there: {', '.join(allowed) or 'none'}")
        self._refused(what, reason)
        return False

    def transition(self, label: str) -> bool:
        """Take transition ``label`` (configure, activate, deactivate, cleanup, shutdown) in
        this process; False if refused or failed (the reason is logged and kept in
        ``transition_error``)."""
        if not self.transition_available(label):
            return False
        from rclpy.lifecycle import TransitionCallbackReturn

        node = self.node
        trigger: Callable[[], Any] = {"configure": node.trigger_configure, "activate": node.trigger_activate,
                                      "deactivate": node.trigger_deactivate, "cleanup": node.trigger_cleanup,
                                      "shutdown": node.trigger_shutdown}[label]
        return bool(trigger() == TransitionCallbackReturn.SUCCESS)

    def start(self) -> None:
        """After construction: with ``autostart`` configure and activate (a refusal raises
        ConfigError with its reason: the process exits 2 with that one line)."""
        if not self.autostart:
            self.log.info(f"{self.NODE_NAME}: unconfigured, waiting for the lifecycle transitions "
                          f"({self.node.get_fully_qualified_name()}/change_state)")
            return
        self._autostarting = True
        try:
            for label in ("configure", "activate"):
                if not self.transition(label):
                    raise ConfigError(self._refusal or f"{label} failed")
        finally:
            self._autostarting = False

    def _apply_realtime_priority(self, priority: int) -> None:
        """SCHED_FIFO at ``priority`` (0: nothing) for this node's process if the node owns it
        (:attr:`process`), else refused; one log line either way (ehs_ros.nodes._realtime). The
        CPU wake-up latency request is the node's own (``cpu_wakeup_latency_us``), not taken here.
        Called as the realtime loop starts: a node that owns its process first prepares it
        (:func:`~ehs_ros.nodes._realtime.prepare_loop_process`: the start-up objects frozen out
        of the garbage collector, whose full collection would stop the loop for tens of ms; a
        0.1 ms interpreter switch interval, so the loop thread never waits ms for the lock)."""
        from ._realtime import set_up_loop_scheduling

        granted = set_up_loop_scheduling(priority, owns_process=self.process.owned)
        if granted is not None:
            ok, what = granted
            (self.log.info if ok else self.log.warning)(f"realtime priority: {what}")

    def _refused(self, what: str, reason: str) -> None:
        self._refusal = reason
        self.transition_error = f"{what}: {reason}"
        if not self._autostarting:
            self.log.error(f"lifecycle: {what} refused: {reason}")

    def _configure_saying_compiles(self) -> None:
        """``_configure``, with a log line when it compiles numba kernels (a first run, or the
        first after a change of the core) and one with the time it took (COMPILED_LOG)."""
        from ..kernel_cache import watch_compiles

        with watch_compiles(announce=self.log.info) as compiles:
            self._configure()
        if compiles.compiles:
            self.log.info(f"{COMPILED_LOG} {compiles.seconds:.1f} s")

    def _on_transition(self, what: str, hook: Callable[[], None], state: Any, base: Callable[[Any], Any]) -> Any:
        from rclpy.lifecycle import TransitionCallbackReturn

        if what == "configure":
            self._snapshot_entities()
        try:
            hook()
        except (TransitionRefused, EhsError, ValueError) as exc:
            # A parameter or a device that cannot be taken: refused with the reason; what
            # this transition made is released again (a failed configure stays unconfigured).
            self._refused(what, str(exc))
            if what == "configure":
                self._release_after_failure()
            return TransitionCallbackReturn.FAILURE
        except Exception as exc:  # noqa: BLE001 - unexpected: the error transition (valve neutral)
            self._refused(what, f"{type(exc).__name__}: {exc}")
            return TransitionCallbackReturn.ERROR
        result = base(state)          # the managed publishers follow the node's state
        if what == "activate":
            self.active = True
        elif what in ("deactivate", "cleanup", "shutdown"):
            self.active = False
        if what == "configure":
            self.configured = True
        elif what in ("cleanup", "shutdown"):
            self.configured = False
        self.transition_error = None
        return result

    def _on_error(self, state: Any) -> Any:
        """A transition raised: valve neutral, loop stopped, everything released; the node
        is then unconfigured (and may be configured again)."""
        from rclpy.lifecycle import TransitionCallbackReturn

        self._neutral()
        self._release_after_failure()
        self.active = False
        self.configured = False
        self.log.error(f"lifecycle: error processing ({self.transition_error}); valve neutral, released")
        return TransitionCallbackReturn.SUCCESS

    def _release_after_failure(self) -> None:
        try:
            self._stop_loop()
        except Exception:  # noqa: BLE001 - releasing after a failure is best effort
            pass
        try:
            self._cleanup()
        except Exception:  # noqa: BLE001
            pass
        self._destroy_entities()

    def _cleanup_all(self) -> None:
        self._cleanup()
        self._destroy_entities()

    def _shutdown(self) -> None:
        """Shutdown from any primary state: neutral, loop stopped, final status, released;
        then the process ends (its stop future completes)."""
        if self.active:
            self._deactivate()
        self._stop_loop()
        self._neutral()
        self.final_publications()
        if self.configured:
            self._cleanup_all()
        if not self.stop.done():
            self.stop.set_result("shutdown")

    # ------------------------------------------------------------------ entities
    def _entity_sets(self) -> tuple[set[Any], ...]:
        n = self.node
        return (set(n.publishers), set(n.subscriptions), set(n.services), set(n.timers), set(n.clients))

    def _snapshot_entities(self) -> None:
        self._entities = self._entity_sets()

    def _destroy_entities(self) -> None:
        """Destroy every publisher, subscription, service, timer and client made since the
        last configure began."""
        if not self._entities:
            return
        from rclpy.lifecycle import LifecyclePublisher

        n = self.node
        before = self._entities
        now = self._entity_sets()
        for pub in now[0] - before[0]:
            if isinstance(pub, LifecyclePublisher):
                n.destroy_lifecycle_publisher(pub)
            else:
                n.destroy_publisher(pub)
        for sub in now[1] - before[1]:
            n.destroy_subscription(sub)
        for srv in now[2] - before[2]:
            n.destroy_service(srv)
        for timer in now[3] - before[3]:
            timer.cancel()
            n.destroy_timer(timer)
        for client in now[4] - before[4]:
            n.destroy_client(client)
        self._entities = ()

    # ================================================================== status
    def _publish_string(self, publisher: Any, text: str) -> None:
        from std_msgs.msg import String

        publisher.publish(String(data=text))
        self.published[publisher.topic_name] += 1

    def base_status(self) -> dict[str, Any]:
        """The fields every status has: node, identity, lifecycle, published counts."""
        return {"node": fully_qualified_name(self.node), "identity": self.identity,
                "lifecycle": {"state": self.lifecycle_state, "error": self.transition_error},
                "published": dict(sorted(self.published.items()))}

    def status(self) -> dict[str, Any]:
        return self.base_status()

    @staticmethod
    def matched_subscriptions(publishers: Sequence[Any]) -> dict[str, int]:
        """Subscriptions matched by each publisher (the writer's end of discovery), by topic
        name; a publisher destroyed by a cleanup is left out."""
        counts = {}
        for publisher in publishers:
            try:
                counts[publisher.topic_name] = publisher.get_subscription_count()
            except Exception:  # noqa: BLE001 - destroyed (InvalidHandle): not matched to anything
                continue
        return counts

    def publish_status(self, final: bool = False) -> None:
        """The ``*_status`` JSON (about once a second, and once with ``final: true`` at stop,
        after which nothing more is sent); the count of this message itself included."""
        with self._lock:
            if self._final_status_sent:
                return
            status = self.status()
            status["final"] = final
            name = self.pub_status.topic_name
            status["published"][name] = self.published[name] + 1
            self._publish_string(self.pub_status, json.dumps(status, sort_keys=True))
            if final:
                self._final_status_sent = True

    def _final_publishers(self) -> list[Any]:
        """Publishers whose messages must be acknowledged before the process exits."""
        return []

    def _before_final_status(self) -> None:
        """Called with the lock held before the final status (e.g. flush safety events)."""

    def final_publications(self) -> None:
        """The last status, acknowledged by its readers (bounded); once; never raises."""
        from rclpy.duration import Duration

        if self._final_status_sent:
            return
        try:
            with self._lock:
                self._before_final_status()
            self._diagnostics_timer.cancel()
            self.publish_diagnostics()                 # the last report: the node's final state
            self.publish_status(final=True)
            # What configure made is gone after a cleanup: only the status is waited for then.
            for publisher in [*(self._final_publishers() if self.configured else []), self.pub_ros_diagnostics,
                              self.pub_status]:
                if publisher is not None:
                    publisher.wait_for_all_acked(Duration(seconds=FINAL_ACK_TIMEOUT_S))
        except Exception as exc:  # noqa: BLE001 - best effort at shutdown
            try:
                self.log.warning(f"final status not published ({type(exc).__name__}: {exc})")
            except Exception:  # noqa: BLE001
                pass

    # ================================================================== process
    def finish(self) -> None:
        """At process exit (after the spin): loop stopped, valve neutral, the final status
        acknowledged, everything released. Never raises."""
        for step in (self._stop_loop, self._neutral, self.final_publications, self._cleanup):
            try:
                step()
            except Exception as exc:  # noqa: BLE001 - the next steps must still run
                try:
                    self.log.warning(f"at exit: {type(exc).__name__}: {exc}")
                except Exception:  # noqa: BLE001
                    pass

    def destroy(self) -> None:
        self.node.destroy_node()

    # ================================================================== hooks
    def _configure(self) -> None:
        raise NotImplementedError

    def _activate(self) -> None:
        raise NotImplementedError

    def _deactivate(self) -> None:
        raise NotImplementedError

    def _cleanup(self) -> None:
        """Release what configure made besides ROS entities (idempotent, may run unconfigured)."""

    def _stop_loop(self) -> None:
        """Stop the periodic work (idempotent, may run unconfigured)."""

    def _neutral(self) -> None:
        """Valve neutral (never raises; nothing for a node without a valve)."""
