"""The plant node (``plant``): samples a plant backend and applies the valve commands.

Topics (msgs_config/topics.yaml): publishes ``joint_state`` (y, y_dot, F_net), ``chamber_pressure_a``
(P1) and ``chamber_pressure_b`` (P2), all three with the same stamp per sample, the latched
``plant_settings`` JSON, ``plant_status`` (JSON counters, about once a second and once more at
stop), ``safety_events`` (one JSON object per supervisor event) and, in lockstep, ``clock``;
subscribes to ``valve_voltage`` and, with ``recorder_window`` > 0 (lockstep) or
``wait_for_recorder`` (realtime, until the first sample), ``recorder_progress``.
Services (std_srvs/srv/Trigger): ``plant/pair`` (a controller asks for the pairing token;
granted to the one publisher of the command topic, refused while another controller is
paired) and, private to the node, ``~/arm`` (explicit: also the one way to switch to another
controller), ``~/disarm``, ``~/estop``, ``~/reset``; a refused request answers success=False
with the reason. The publishers on the command topic are checked every ``GRAPH_POLL_S`` and
at every command (a second one: valve neutral, disarmed, named).

The node is an adapter: the loop logic is ROS-free in :mod:`ehs_ros.loop` —
:class:`~ehs_ros.loop.supervisor.Supervisor` (every command and every sample pass through it,
in both modes and with every backend), :class:`~ehs_ros.loop.plant_lockstep.LockstepProtocol`
and :class:`~ehs_ros.loop.plant_realtime.RealtimeCommands`. docs/loop_protocol.md is the contract.

Modes:

- ``lockstep``: deterministic. The plant publishes sample k (stamp t_k = k*tau), waits for
  the command of its paired controller whose header.stamp equals t_k, holds it over
  [t_k, t_k+1] (the core's plant_advance, called exactly as the offline simulator does) and
  publishes sample k+1. With ``duration_s`` > 0 it publishes samples k = 0 .. N
  (N = round(duration_s/tau)), logs ``done`` and stops stepping. Unanswered for
  ``lockstep_resend_s`` the current sample is published again; unanswered for
  ``controller_timeout_s`` the plant gives up (valve neutral, exit 1). With
  ``recorder_window`` W > 0 it paces on the recorder's watermark (at most W samples ahead of
  what the recorder holds; sample 0 only once the recorder is ready, and sample 1 only once it
  holds sample 0 on every per-step topic, sample 0 re-sent meanwhile).
- ``realtime``: sampling starts once the subscribers are there, armed or not (disarmed, the
  valve stays neutral and commands are not applied, but the sensors are published and
  recorded). With ``wait_for_recorder`` (``ehs-ros run`` and the launch file set it) no sample
  is taken before the recorder is ready and every per-step publisher has matched it
  (:mod:`ehs_ros.loop.recorder_gate`; a realtime sample cannot be re-sent); a recorder not
  there within ``recorder_timeout_s`` is a fault (valve neutral, exit 1). The backend is
  integrated in CLOCK_MONOTONIC time and sampled every tau; stamps are the system (wall) time
  of each sample. A command is applied when it arrives if it is
  newer than the last applied one and not older than ``stale_timeout_s``; without a fresh
  command the last one is held up to the stale timeout after its sample, then the valve ramps
  to neutral (ehs_ros.loop.supervisor, "Stale commands"). The command subscription keeps
  only the latest command (keep-last-1). Every tick the plant should have taken and did not
  (overrun, late wake-up, host stall) is counted with the longest gap (ehs_ros.loop.missed_ticks;
  its status's ``realtime.missed_ticks``).

Lifecycle (a managed node, ehs_ros.nodes._managed): configure reads and checks the
parameters, configures the backend and makes the topics; activate starts the loop (auto_arm,
then the subscribers); deactivate disarms, puts the valve neutral and stops the loop; cleanup
releases the backend. ``autostart`` (default true) takes configure and activate at start.
Diagnostics: /diagnostics about once a second (ehs_ros.loop.diagnostics).

Faults: an invalid parameter fails configure (with autostart: the message naming the value
and what is allowed on stderr, exit code 2). A plant state that is not finite or outside the physical bounds stops
the run with a message naming the state. Any fault sets the valve to neutral (u = 0 V), is
logged, and ends the node with exit code 1. A bench's status conditions (the backend's
``take_conditions()``: fault, e-stop, not ready) go to the supervisor with every sample; its
"Bench status" rules (ehs_ros.loop.supervisor) put the valve neutral and latch or disarm, and
the run goes on.

Parameters: see msgs_config/plant.params.yaml (all read-only).
"""

# ruff: noqa: E402 - the imports after the start-up signal handling below
from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

# A node process (python -m ehs_ros.nodes.plant, lib/ehs_ros/plant): a signal during the imports below
# (seconds) ends it with one line, not a traceback (ehs_ros.nodes._spin).
if __name__ == "__main__":
    from ehs_ros.nodes._spin import exit_on_signals_while_starting

    exit_on_signals_while_starting("plant")

from ..backends import (BackendConfig, PlantBackend, backend_class, backend_names, create_backend,
                        load_backend_options, measurement_buffer)
from ..config import ConfigError
from ..loop.plant_lockstep import (ACCEPT, ADVANCE, DONE, GIVE_UP, HOLD, PUBLISH, RESEND, LockstepProtocol,
                                   parse_progress, window_note)
from ..loop.diagnostics import plant_diagnostic
from ..loop.missed_ticks import LOUD_SHARE, MissedTicks, missed_ticks_line
from ..loop.plant_realtime import RealtimeCommands
from ..loop.recorder_gate import GIVE_UP as GATE_GIVE_UP, OPEN as GATE_OPEN, RecorderGate, TopicMatch
from ..loop.supervisor import PAIR_SERVICE, UNNAMED, Endpoint, Supervisor, config_for_plant
from ..model import M_FNET, M_P1, M_P2, M_V, M_Y, PlantParameters
from ._cdr import fluid_pressure_writer, joint_state_writer, read_valve_command, write_clock
from ._managed import ManagedLoopNode, TransitionRefused
from ._params import NS_PER_S, OWN_PROCESS, NodeParameters, as_file, declare_period
from ._realtime import CpuWakeupLatencyRequest, hold_wakeup_latency
from ._spin import run_node
from .parameters import PLANT_OVERRIDES, plant_derived_defaults, plant_specs, stale_ramp_V_per_s

NODE_NAME = "plant"
JOINT_NAME = "cylinder"
START_POLL_S = 0.01
START_SETTLE_S = 0.1
#: The per-step topics of the recorder's watermark (docs/loop_protocol.md).
PER_STEP_TOPICS = ("joint_state", "chamber_pressure_a", "chamber_pressure_b", "valve_voltage", "diagnostics", "clock")
ARM_RETRY_S = 0.2              # realtime auto_arm: retry a refused arming this often
GRAPH_POLL_S = 0.1             # the publishers on the command topic are checked this often
#: Events that can come every period under a stall or a rogue: logged at most once per
#: LOG_THROTTLE_S each (every one is still published on safety_events and counted).
THROTTLED_EVENTS = frozenset({"no_fresh_command", "commands_back", "command_refused", "stale_command",
                              "command_saturated", "command_not_finite", "sensor_fault", "sensors_valid",
                              "watchdog", "host_stall", "neutral_reached"})
LOG_THROTTLE_S = 1.0


def _machine_check(text: str) -> dict[str, Any] | None:
    """The parameter ``machine_check`` (JSON of ehs-ros check-realtime, '' = none) as a dict."""
    if not text:
        return None
    try:
        value = json.loads(text)
    except ValueError:
        value = None
    if not isinstance(value, dict):
        raise ConfigError(f"parameter machine_check={text[:80]!r}: must be the JSON object of ehs-ros "
                          "check-realtime, or '' (none)")
    return value


def read_backend_options(params: NodeParameters, backend_name: str, period_s: float) -> dict[str, Any]:
    """The backend's options from the parameters ``backend_options_file`` (YAML, a path or a
    name in msgs_config/) and ``backend.<key>`` (one per option the backend declares; they win
    over the file), checked by the backend (ehs_ros.backends.load_backend_options), and
    declared as ``backend.<key>`` with the value each will have. A ``backend.<key>`` the
    backend does not know is refused, naming the allowed keys."""
    cls = backend_class(backend_name)
    options = cls.OPTIONS
    options_file = params.declare("backend_options_file")
    for name in params.overrides:
        if name.startswith("backend.") and name[len("backend."):] not in options:
            allowed = ", ".join(f"backend.{k}" for k in options) or "none"
            raise ConfigError(f"parameter {name}: backend {backend_name!r} has no option "
                              f"{name[len('backend.'):]!r}; allowed: {allowed}")
    given = {key: params.given_raw(f"backend.{key}") for key in options}
    checked = load_backend_options(backend_name, given, options_file or None)
    try:
        effective = cls.effective_options(checked, period_s)
    except ValueError as exc:
        raise ConfigError(f"backend {backend_name!r}: {exc}") from None
    params.add([opt.spec(f"backend.{key}", effective.get(key)) for key, opt in options.items()
                if effective.get(key) is not None])
    for key in options:
        if f"backend.{key}" in params.specs:
            params.declare(f"backend.{key}", effective[key])
    return checked


class PlantNode(ManagedLoopNode):
    """Owns the managed rclpy node, the backend, the supervisor and the protocol of one run
    (lifecycle: ehs_ros.nodes._managed; ``PlantNode(context=...)`` builds it in any process,
    ``node`` can be added to any executor)."""

    NODE_NAME = NODE_NAME
    STATUS_KEY = "plant_status"
    # Made at configure (absent before: status() and the final status check for them).
    supervisor: Supervisor
    state: str
    samples: int

    def parameter_specs(self) -> list[Any]:
        """The plant's parameters (ehs_ros.nodes.parameters; backend.<key> added at configure)."""
        return plant_specs(backend_names())

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(**node_kwargs)
        self.backend: Any = None
        self._thread: Any = None
        self._loop_ran = False
        self.wakeup_request = CpuWakeupLatencyRequest()

    # ================================================================== lifecycle
    def _configure(self) -> None:
        """Parameters read and checked, the backend configured (connected), topics made."""
        self._declare_parameters()
        self._build_backend()
        self._make_ros_entities()
        self._loop_ran = False                   # a new run: activate may start it
        self.log.info(f"configured: {self.mode} at {self.period.rate_hz:g} Hz, backend {self.backend_name}")

    def _activate(self) -> None:
        """Start the loop: once the subscribers are there, arm (auto_arm) and sample."""
        if self._loop_ran:
            raise TransitionRefused(f"the loop has run already ({self.state}); cleanup, then configure, "
                                    "for a new run")
        hold_wakeup_latency(self.wakeup_request, self.cpu_wakeup_latency_us, self.log)
        with self._lock:
            self._auto_armed = False
            self._arm_refusal = ""
            self.finished = False
            self._start_timer = self.create_wall_timer(START_POLL_S, self._try_start)

    def _deactivate(self) -> None:
        """Valve neutral, disarmed, loop stopped (a run that started does not resume)."""
        with self._lock:
            if self.started and not self.finished:
                self.finished = True
                self.state = "stopped"
            self.supervisor.disarm(self._now(), "deactivated (lifecycle)")
        self._stop_loop()
        self._neutral()
        with self._lock:
            if getattr(self.backend, "lifecycle_state", "") == "active":
                try:
                    self.backend.deactivate()
                except Exception as exc:  # noqa: BLE001 - BackendError: logged; the valve is neutral
                    self.log.warning(f"backend deactivation: {exc}")
            self._flush_events()
        self.log.info(f"deactivated: valve neutral (u = 0 V), loop stopped after {self.samples} samples")

    def _stop_loop(self) -> None:
        # Each timer is forgotten once cancelled: a cleanup destroys it (ManagedLoopNode), and a
        # later _stop_loop (the process's finish after a lifecycle shutdown) must not touch it
        # again (rclpy: InvalidHandle, "destruction was requested").
        for name in ("_start_timer", "_poll_timer", "_rt_timer", "_arm_timer", "_graph_timer"):
            timer = getattr(self, name, None)
            if timer is not None:
                setattr(self, name, None)
                timer.cancel()
        thread = self._thread
        if thread is not None:
            thread.stop()
            if thread is not threading.current_thread():
                thread.join(timeout=1.0)
        self.wakeup_request.release()

    def _neutral(self) -> None:
        if self.backend is not None:
            self.backend.neutral()

    def _cleanup(self) -> None:
        """Release the backend (the device connection); a new configure makes a new one."""
        if self.backend is not None:
            self.backend.close()

    # ================================================================== parameters
    def _declare_parameters(self) -> None:
        """Every parameter declared and checked (at construction, and again at configure:
        ManagedLoopNode), the run's settings derived from them."""
        params = self.parameters
        self.backend_name = params.declare("backend")
        self.parameters_file = as_file("parameters_file", params.declare("parameters_file"))
        self.mode = params.declare("mode")
        self.period = declare_period(params)
        self.backend_options = read_backend_options(params, self.backend_name, self.period.tau_s)
        self.max_substep_s = params.declare("max_substep_s")
        self.duration_s = params.declare("duration_s")
        if self.mode == "lockstep" and not backend_class(self.backend_name).steppable:
            raise ConfigError(f"parameter mode='lockstep' needs a steppable backend; backend "
                              f"{self.backend_name!r} runs in real time only (use mode:=realtime)")
        try:
            plant = PlantParameters.from_yaml(self.parameters_file)
        except ConfigError as exc:
            raise ConfigError(f"parameter parameters_file={self.parameters_file!r}: {exc}") from None
        derived = plant_derived_defaults(plant, self.backend_name, self.period.tau_s)
        overrides = {name: params.declare(name, derived[name]) for name in PLANT_OVERRIDES}
        given = {name: value for name, value in overrides.items() if params.given(name)}
        if params.given("P1_0_Pa") != params.given("P2_0_Pa"):
            raise ConfigError("parameters P1_0_Pa and P2_0_Pa: give both or neither (default: the plant file's "
                              f"initial pressures, here {overrides['P1_0_Pa']!r} and {overrides['P2_0_Pa']!r} Pa)")
        # Only what was given replaces the file's values (the file's null P1_0/P2_0 stays null).
        self.plant = plant.replace(**given) if given else plant     # ConfigError names the override
        self.wait_for_subscribers = params.declare("wait_for_subscribers")
        self.exit_when_done = params.declare("exit_when_done")
        self.lockstep_resend_s = params.declare("lockstep_resend_s")
        self.controller_timeout_s = params.declare("controller_timeout_s")
        self.recorder_window = params.declare("recorder_window")
        self.recorder_timeout_s = params.declare("recorder_timeout_s")
        self.wait_for_recorder = params.declare("wait_for_recorder")
        self.auto_arm = params.declare("auto_arm", derived["auto_arm"])
        self.controller_name = controller = params.declare("controller")
        valve_limit = params.declare("valve_limit_V")
        slew = params.declare("slew_rate_V_per_s")
        ramp = params.declare("neutral_ramp_V_per_s", derived["neutral_ramp_V_per_s"])
        self.stale_timeout_s = params.declare("stale_timeout_s", derived["stale_timeout_s"])
        self.valve_bandwidth_hz = params.declare("valve_bandwidth_hz")
        soft = (params.declare("soft_stroke_min_m", derived["soft_stroke_min_m"]),
                params.declare("soft_stroke_max_m", derived["soft_stroke_max_m"]))
        pressures = (params.declare("pressure_min_Pa", derived["pressure_min_Pa"]),
                     params.declare("pressure_max_Pa", derived["pressure_max_Pa"]))
        self.status_period_s = params.declare("status_period_s")
        self.machine_check = _machine_check(params.declare("machine_check"))
        self.timing = params.declare("timing")
        self.realtime_priority = params.declare("realtime_priority")
        self.cpu_wakeup_latency_us = params.declare("cpu_wakeup_latency_us")
        params.finish()
        from .. import topics
        # Every per-step topic the recorder waits for (clock has the shallowest queue).
        depth = min(topics.topic_qos(key).depth for key in PER_STEP_TOPICS)
        note = window_note(self.recorder_window, depth)
        if note:
            raise ConfigError(f"parameter {note}")
        # Same horizon as the offline simulator's SimulationSettings.n_steps.
        self.n_steps = int(round(self.duration_s / self.period.tau_s)) if self.duration_s > 0 else 0
        realtime = self.mode == "realtime"
        self.supervisor_config = config_for_plant(
            self.plant,
            valve_limit_V=valve_limit,
            slew_rate_V_per_s=slew,
            neutral_ramp_V_per_s=ramp if realtime else 0.0,
            stale_timeout_ns=int(round(self.stale_timeout_s * 1e9)) if realtime else 0,
            stale_ramp_V_per_s=stale_ramp_V_per_s(valve_limit, self.valve_bandwidth_hz, slew) if realtime else 0.0,
            soft_stroke_limits_m=soft,
            pressure_limits_Pa=pressures,
            pressure_tolerance_Pa=backend_class(self.backend_name).pressure_tolerance_Pa(self.backend_options),
            controller=controller,
            net_force_optional=not backend_class(self.backend_name).provides_net_force,
            # A simulated state that breaks is a fault of the run; a bench's bad reading is a
            # sensor fault (neutral, disarmed, sample withheld) while the backend reconnects.
            state_faults_stop_run=backend_class(self.backend_name).steppable)

    def _build_backend(self) -> None:
        config = BackendConfig(plant=self.plant, period=self.period,
                               max_substep_s=self.max_substep_s, options=self.backend_options)
        try:
            self.backend = create_backend(self.backend_name, config)
            self.backend.prepare()
        except ValueError as exc:
            raise ConfigError(f"backend {self.backend_name!r}: {exc}") from None
        self.meas = measurement_buffer()
        self._device_was_connected = True
        # A backend with the interface's own answers (always connected and fresh: a
        # simulation) needs no reachability check per sample.
        cls = type(self.backend)
        self._may_be_unreachable = not (getattr(cls, "fresh", None) is PlantBackend.fresh
                                        and getattr(cls, "connected", None) is PlantBackend.connected)
        self.stale_device_samples = 0

    # ================================================================== ROS entities
    def _make_ros_entities(self) -> None:
        from rclpy.qos import QoSProfile
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import FluidPressure, JointState
        from std_msgs.msg import String
        from std_srvs.srv import Trigger

        from .. import topics

        n = self.node

        def pub(key: str, cls: type, managed: bool = False) -> Any:
            spec = topics.topic(key)
            create = n.create_lifecycle_publisher if managed else n.create_publisher
            return create(cls, spec.name, topics.topic_qos(key))

        # The per-step topics are managed: they publish only while the node is active.
        self.pub_joint = pub("joint_state", JointState, managed=True)
        self.pub_p1 = pub("chamber_pressure_a", FluidPressure, managed=True)
        self.pub_p2 = pub("chamber_pressure_b", FluidPressure, managed=True)
        self.pub_settings = pub("plant_settings", String)
        self.pub_events = pub("safety_events", String)
        self.pub_clock = pub("clock", Clock, managed=True) if self.mode == "lockstep" else None
        # Every topic this node publishes is in the counts from the start (0 = none yet);
        # the counts go on across a cleanup and configure.
        for publisher in (self.pub_joint, self.pub_p1, self.pub_p2, self.pub_settings, self.pub_status,
                          self.pub_events) + ((self.pub_clock,) if self.pub_clock is not None else ()):
            self.published[publisher.topic_name] += 0
        self._name_joint, self._name_p1, self._name_p2 = (self.pub_joint.topic_name, self.pub_p1.topic_name,
                                                          self.pub_p2.topic_name)
        self._name_clock = self.pub_clock.topic_name if self.pub_clock is not None else ""
        self.supervisor = Supervisor(self.supervisor_config)
        self.protocol: LockstepProtocol | None = None
        self.commands: RealtimeCommands | None = None
        if self.mode == "lockstep":
            self.protocol = LockstepProtocol(
                self.period.tau_ns, self.n_steps, recorder_window=self.recorder_window,
                resend_ns=int(round(self.lockstep_resend_s * 1e9)),
                controller_timeout_ns=int(round(self.controller_timeout_s * 1e9)),
                recorder_timeout_ns=int(round(self.recorder_timeout_s * 1e9)))
            callback, qos = self._on_command_lockstep, topics.topic_qos("valve_voltage")
        else:
            self.commands = RealtimeCommands(self.supervisor)
            # Keep-last-1: a backlog of commands after a stall is overwritten in the reader,
            # never applied one after another (the supervisor also drops stale ones).
            base = topics.topic_qos("valve_voltage")
            qos = QoSProfile(history=base.history, depth=1, reliability=base.reliability, durability=base.durability)
            callback = self._on_command_realtime
        # raw=True: the stamp, effort[0] (u) and effort[1] (the pairing token) are read from the
        # CDR bytes (ehs_ros.nodes._cdr).
        self.sub_valve = n.create_subscription(JointState, topics.topic("valve_voltage").name, callback, qos, raw=True)
        self.sub_progress = None
        # realtime with wait_for_recorder: no sample before the recorder can take every one
        # (ehs_ros.loop.recorder_gate); the subscription goes once the gate has opened
        self.recorder_gate = (RecorderGate(int(round(self.recorder_timeout_s * 1e9)))
                              if self.mode == "realtime" and self.wait_for_recorder else None)
        if (self.mode == "lockstep" and self.recorder_window) or self.recorder_gate is not None:
            self.sub_progress = n.create_subscription(String, topics.topic("recorder_progress").name,
                                                      self._on_progress, topics.topic_qos("recorder_progress"))
        for name, handler in (("arm", self._srv_arm), ("disarm", self._srv_disarm), ("estop", self._srv_estop),
                              ("reset", self._srv_reset)):
            n.create_service(Trigger, f"~/{name}", handler)
        n.create_service(Trigger, PAIR_SERVICE, self._srv_pair)
        self._graph_timer = self.create_wall_timer(GRAPH_POLL_S, self._poll_command_publishers)
        # The per-step messages are written as CDR bytes from plain floats (ehs_ros.nodes._cdr)
        # and published so (rclpy publishes bytes as they are; the composed loop hands them on).
        self._write_joint = joint_state_writer("", (JOINT_NAME,), 1, 1, 1)
        self._write_pressure = fluid_pressure_writer("")
        self._stamp = (0, 0)                     # (sec, nanosec) of the last published sample
        # _publish: also to no matched reader (realtime; the composed loop sets it where every
        # per-step topic has a reader in the process: asking would only cost time)
        self._publish_all = self.mode == "realtime"
        self._values = (0.0, 0.0, 0.0, 0.0, 0.0)  # (y, y_dot, P1, P2, F_net) of the last sample taken
        self.started = False
        self.finished = False
        self.state = "starting"
        self.samples = 0
        self.ignored_commands = 0
        self.withheld_samples = 0
        self._polls = bool(getattr(self.backend, "polls_in_thread", False))
        self._held_u: float | None = None
        self._t_ns = 0
        self._thread = None
        self._rt_timer = None
        self._t0_mono = 0
        self._wall_offset_ns = 0
        self.missed_ticks = MissedTicks(self.period.tau_ns)
        self._wall_start = 0.0
        self._cpu_start = 0.0
        self._arm_refusal = ""
        self._auto_armed = False
        self._arm_timer = None
        self._log_last: dict[str, float] = {}
        self._log_skipped: dict[str, int] = {}
        import secrets

        self.run_id = secrets.token_hex(4)          # this configuration's run: a controller pairs anew
        self._publish_string(self.pub_settings, json.dumps(self.settings(), sort_keys=True))
        self._ready_since: float | None = None
        #: the start's reader conditions held once (recorder gate, subscribers settled): before,
        #: a pairing is refused, its safety event would reach no recorder (the controller asks again)
        self._readers_ready = False
        self._start_timer = None
        self._poll_timer = None
        self._status_timer = self.create_wall_timer(self.status_period_s, self.publish_status)

    def settings(self) -> dict[str, Any]:
        c = self.supervisor_config
        return {
            "node": NODE_NAME, "run": self.run_id, "backend": self.backend_name, "mode": self.mode,
            "provides_net_force": self.backend.provides_net_force,
            "parameters_file": self.parameters_file, "parameters": self.plant.as_dict(),
            "initial_state": [float(v) for v in self.plant.initial_state()],
            "tau_s": self.period.tau_s, "rate_hz": self.period.rate_hz, "max_substep_s": self.max_substep_s,
            "duration_s": self.duration_s, "samples": (self.n_steps + 1) if self.n_steps else None,
            "timing": self.timing if self.mode == "realtime" else None,
            "stale_timeout_s": self.stale_timeout_s if self.mode == "realtime" else None,
            "recorder_window": self.recorder_window if self.mode == "lockstep" else None,
            "wait_for_recorder": self.wait_for_recorder if self.mode == "realtime" else None,
            "controller_timeout_s": self.controller_timeout_s if self.mode == "lockstep" else None,
            "supervisor": {"auto_arm": self.auto_arm, "controller": c.controller or None,
                           "valve_limit_V": c.valve_limit_V, "slew_rate_V_per_s": c.slew_rate_V_per_s or None,
                           "neutral_ramp_V_per_s": c.neutral_ramp_V_per_s or None,
                           "stale_ramp_V_per_s": c.stale_ramp_V_per_s or None,
                           "soft_stroke_limits_m": [c.soft_stroke_min_m, c.soft_stroke_max_m],
                           "pressure_limits_Pa": [c.pressure_min_Pa, c.pressure_max_Pa],
                           "pressure_tolerance_Pa": c.pressure_tolerance_Pa,
                           "pressure_debounce_samples": c.pressure_debounce_samples},
            "backend_details": self.backend.describe(),
            "machine_check": self.machine_check,
        }

    # ================================================================== helpers
    def _command_publishers(self) -> list[Endpoint]:
        """The publishers on the command topic (the graph): node name and endpoint GID."""
        infos = self.node.get_publishers_info_by_topic(self.sub_valve.topic_name)
        # An endpoint may be discovered a moment before its node's name ("_NODE_NAME_UNKNOWN_").
        return sorted(Endpoint(f"{i.node_namespace.rstrip('/')}/{i.node_name}" if "_UNKNOWN_" not in i.node_name
                               else UNNAMED, bytes(i.endpoint_gid).hex()) for i in infos)

    def _check_command_publishers(self, matched: int) -> None:
        """Called with the lock held: the supervisor checks the publishers on the command topic;
        a second one while armed disarms (the valve neutral now)."""
        supervisor = self.supervisor
        armed = supervisor.armed
        supervisor.check_publishers(self._now(), self._command_publishers(), matched)
        if armed and not supervisor.armed:
            self._neutral_now()
        self._flush_events()

    def _poll_command_publishers(self) -> None:
        try:
            with self._lock:
                if not self.finished:
                    self._check_command_publishers(self.sub_valve.get_publisher_count())
        except Exception as exc:  # noqa: BLE001
            self._fault(f"{type(exc).__name__}: {exc}")

    def _flush_events(self) -> None:
        """Publish and log the supervisor's new events."""
        if not self.supervisor.events:                   # the usual case, once per step
            return
        for event in self.supervisor.drain_events():
            record = event.as_dict()
            record["node"] = NODE_NAME
            record["stamp_ns"] = self._t_ns
            self._publish_string(self.pub_events, json.dumps(record, sort_keys=True))
            if not self._log_allowed(event.event):
                continue
            text = f"safety: {event.event}: {event.action}" + (f" ({event.detail})" if event.detail else "")
            skipped = self._log_skipped.pop(event.event, 0)
            if skipped:
                text += f" [{skipped} more {event.event} event(s) in the last {LOG_THROTTLE_S:g} s not logged]"
            if event.event in ("armed", "paired", "unpaired", "reset", "commands_back", "sensors_valid",
                               "bench_fault_cleared", "bench_estop_cleared", "bench_ready"):
                self.log.info(text)
            else:
                self.log.warning(text)

    def _log_allowed(self, what: str) -> bool:
        """Repetitive events (THROTTLED_EVENTS) are logged at most once per LOG_THROTTLE_S
        each (all are published and counted); the others always."""
        if what not in THROTTLED_EVENTS:
            return True
        now = time.monotonic()
        last = self._log_last.get(what)
        if last is not None and now - last < LOG_THROTTLE_S:
            self._log_skipped[what] = self._log_skipped.get(what, 0) + 1
            return False
        self._log_last[what] = now
        return True

    def status(self) -> dict[str, Any]:
        d = self.base_status()
        if getattr(self, "supervisor", None) is None:          # never configured
            return d
        d.update({"mode": self.mode, "state": self.state, "samples": self.samples, "t_ns": self._t_ns,
                  "valve_command_V": getattr(self.backend, "command_V", None),
                  "sensors_valid": self.supervisor.sample_ok, "ignored_commands": self.ignored_commands,
                  "withheld_samples": self.withheld_samples, "supervisor": self.supervisor.status(),
                  "backend": self.backend.status() if hasattr(self.backend, "status")
                  else {"backend": self.backend_name}})
        if self.protocol is not None:
            d["lockstep"] = self.protocol.describe()
        if self.commands is not None:
            d["realtime"] = {**self.commands.describe(), "missed_deadlines": self.missed_ticks.missed,
                             "missed_ticks": self.missed_ticks.summary(),
                             "timer_lateness": self._thread.lateness.summary() if self._thread is not None else None}
        return d

    def diagnostic(self, status: dict[str, Any], previous: dict[str, Any] | None, elapsed_s: float) -> Any:
        """The /diagnostics report (ehs_ros.loop.diagnostics.plant_diagnostic)."""
        rig = None
        if self.backend is not None:
            details = self.backend.describe()
            if details.get("host"):
                rig = f"{details['host']}:{details.get('port')}"
        period = getattr(self, "period", None)
        return plant_diagnostic(status, previous, elapsed_s, rate_hz=None if period is None else period.rate_hz,
                                rig=rig)

    # ================================================================== services
    def _answer(self, response: Any, verdict: Any) -> Any:
        response.success = verdict.ok
        response.message = verdict.reason
        return response

    def _arm(self, switch: bool = False) -> Any:
        """Ask the supervisor to arm (``switch``: the explicit ~/arm, which may switch to another
        controller); activate the backend (enable the valve) if it is not yet."""
        from ..loop.supervisor import Verdict

        verdict = self.supervisor.arm(self._now(), self._command_publishers(), switch=switch)
        if verdict.ok and getattr(self.backend, "lifecycle_state", "active") == "inactive":
            try:
                self.backend.activate()
            except Exception as exc:  # noqa: BLE001 - BackendError: one line, stay disarmed
                self.supervisor.disarm(self._now(), f"backend activation failed: {exc}")
                verdict = Verdict(False, f"backend activation failed: {exc}")
        self._flush_events()
        return verdict

    def _srv_arm(self, request: Any, response: Any) -> Any:
        with self._lock:
            verdict = self._arm(switch=True) if not self.finished and self.active else self._refused_after_end()
            if verdict.ok:
                self._auto_armed = True            # armed once: auto_arm has nothing left to do
        return self._answer(response, verdict)

    def _refused_after_end(self) -> Any:
        from ..loop.supervisor import Verdict

        if not self.active:
            return Verdict(False, f"the node is not active (lifecycle state {self.lifecycle_state})")
        return Verdict(False, f"the run has ended ({self.state})")

    def _srv_pair(self, request: Any, response: Any) -> Any:
        """plant/pair: the pairing token for the one controller on the command topic."""
        with self._lock:
            if self.finished:
                response.success, response.message = False, f"the run has ended ({self.state})"
                return response
            if not self._readers_ready:
                response.success = False
                response.message = "the plant is waiting for its subscribers (the recorder must hear the pairing)"
                return response
            pairing = self.supervisor.pair(self._now(), self._command_publishers())
            response.success = pairing.ok
            if pairing.ok:
                if self.supervisor.pairings > 1 and self.protocol is not None and self.started:
                    self.protocol.hold_for_recorder()      # a new controller answers the current sample
                response.message = json.dumps({"token": pairing.token, "pairing": self.supervisor.pairing_id,
                                               "controller": self.supervisor.paired, "plant": self.identity,
                                               "run": self.run_id})
            else:
                response.message = pairing.reason
            self._flush_events()
        return response

    def _srv_disarm(self, request: Any, response: Any) -> Any:
        with self._lock:
            verdict = self.supervisor.disarm(self._now(), "disarm service")
            self._neutral_now()
            self._flush_events()
        return self._answer(response, verdict)

    def _srv_estop(self, request: Any, response: Any) -> Any:
        with self._lock:
            verdict = self.supervisor.estop(self._now(), "estop service")
            self._neutral_now()
            self._flush_events()
        return self._answer(response, verdict)

    def _srv_reset(self, request: Any, response: Any) -> Any:
        with self._lock:
            verdict = self.supervisor.reset(self._now())
            self._flush_events()
        return self._answer(response, verdict)

    def _now(self) -> int:
        """The supervisor's clock: the system clock in realtime (the stamps' time base),
        CLOCK_MONOTONIC in lockstep."""
        return time.time_ns() if self.mode == "realtime" else time.monotonic_ns()

    def _neutral_now(self) -> None:
        if self.mode == "realtime" and self._t0_mono:
            self.backend.neutral(max(time.monotonic_ns() - self._t0_mono, self._t_backend_ns()))
        else:
            self.backend.neutral()
            self._held_u = None if self._held_u is None else 0.0

    def _t_backend_ns(self) -> int:
        return getattr(self.backend, "time_ns", 0)

    # ================================================================== start
    def _try_start(self) -> None:
        if self.finished:
            return
        # the recorder first (its time-out counts from activate), then the subscribers
        if self.recorder_gate is not None and not self._recorder_gate_open():
            return
        if (self.pub_joint.get_subscription_count() < self.wait_for_subscribers
                or (self.mode == "lockstep" and self.sub_valve.get_publisher_count() < 1)):
            self._ready_since = None
            return
        # The subscribers' other readers (pressures, clock) are discovered in the same burst
        # as their joint_state reader; give them START_SETTLE_S to match as well.
        now = time.monotonic()
        if self._ready_since is None:
            self._ready_since = now
        if self.wait_for_subscribers and now - self._ready_since < START_SETTLE_S:
            return
        self._readers_ready = True
        with self._lock:
            # Lockstep starts armed (nothing happens before sample 0 anyway); realtime starts
            # sampling at once, the valve neutral until armed (a bench shows its sensors, and
            # the recorder records, before the valve may move).
            if not self._try_auto_arm() and self.mode == "lockstep":
                return
            if self.mode == "lockstep" and self.supervisor.paired is None:
                if self._arm_refusal != "unpaired":
                    self._arm_refusal = "unpaired"
                    self.log.info(f"waiting for a controller to pair ({PAIR_SERVICE})")
                return
            self._start_timer.cancel()
            self.node.destroy_timer(self._start_timer)
            self._start_timer = None
            self.started = True
            self._loop_ran = True
            self.state = "running"
        self.log.info(
            f"starting {self.mode} at {self.period.rate_hz:g} Hz (tau = {self.period.tau_s:g} s), backend "
            f"{self.backend_name}, {self.pub_joint.get_subscription_count()} joint_state subscriber(s), "
            + (f"{self.n_steps} steps" if self.n_steps else "no end")
            + (f", recorder window {self.recorder_window}" if self.mode == "lockstep" and self.recorder_window else ""))
        try:
            if self.mode == "lockstep":
                self._wall_start = time.perf_counter()
                self._cpu_start = time.process_time()
                protocol = self.protocol
                assert protocol is not None                      # lockstep: made at configure
                with self._lock:
                    protocol.start(time.monotonic_ns())
                    self._pump()
                self._poll_timer = self.create_wall_timer(protocol.poll_interval_s(), self._poll)
            else:
                self._start_realtime()
                if self.auto_arm and not self._auto_armed:
                    self._arm_timer = self.create_wall_timer(ARM_RETRY_S, self._retry_auto_arm)
        except Exception as exc:  # noqa: BLE001
            self._fault(f"{type(exc).__name__}: {exc}")

    def _recorder_gate_open(self) -> bool:
        """Realtime with wait_for_recorder: the recorder ready and matched by every per-step
        publisher (ehs_ros.loop.recorder_gate); a recorder not there in time faults the run."""
        gate = self.recorder_gate
        assert gate is not None
        if gate.opened:
            return True
        recorder = gate.recorder
        matches = {}
        for pub in (self.pub_joint, self.pub_p1, self.pub_p2):
            readers = self.node.get_subscriptions_info_by_topic(pub.topic_name)
            names = {f"{info.node_namespace.rstrip('/')}/{info.node_name}" for info in readers}
            matches[pub.topic_name] = TopicMatch(bool(recorder) and recorder in names, len(readers),
                                                 pub.get_subscription_count())
        verdict = gate.check(time.monotonic_ns(), matches)
        if verdict == GATE_GIVE_UP:
            self._fault(gate.failure)
            return False
        if verdict != GATE_OPEN:
            return False
        self.log.info(f"recorder {recorder} ready and matched on every per-step topic")
        if self.sub_progress is not None:
            # the recorder's progress is for the lockstep pacing; a realtime plant needs it no more
            self.node.destroy_subscription(self.sub_progress)
            self.sub_progress = None
        return True

    def _try_auto_arm(self) -> bool:
        """Armed already, or armed now by ``auto_arm`` (once per run); logs why not."""
        if self.supervisor.armed:
            return True
        if not self.auto_arm or self._auto_armed:
            if self._arm_refusal != "manual":
                self._arm_refusal = "manual"
                self.log.info("disarmed: waiting for an arm request (service ~/arm)")
            return False
        verdict = self._arm()
        if verdict.ok:
            self._auto_armed = True
            return True
        if self._arm_refusal != verdict.reason:
            self._arm_refusal = verdict.reason
            what = "not starting" if self.mode == "lockstep" else "valve neutral"
            self.log.warning(f"{what}: arming refused ({verdict.reason})")
        return False

    def _retry_auto_arm(self) -> None:
        """Realtime: auto_arm until it succeeds once (e.g. after a second publisher left)."""
        with self._lock:
            done = self.finished or self._auto_armed or not self.auto_arm or self._try_auto_arm()
        if done and self._arm_timer is not None:
            self._arm_timer.cancel()

    # ================================================================== publishing
    def _sample(self, t_ns: int, stamp_ns: int) -> bool:
        """Sample the backend at t_ns and check the state; False if the sample must not be
        published (after a state fault, which stops the run, a bench's sensor fault, or while
        the backend's device is unreachable)."""
        self.backend.sample(t_ns, self.meas)
        if self._may_be_unreachable and not self._device_reachable():
            return False
        m = self.meas.tolist()                       # plain floats: cheaper to compare and to write
        y, v, p1, p2, f = self._values = m[M_Y], m[M_V], m[M_P1], m[M_P2], m[M_FNET]
        faults: tuple[str, ...] = ()
        if self._polls:
            faults = self.backend.take_faults()     # of every reading since the last sample: none lost
        now = self._now()
        fault = self.supervisor.check_measurement(now, y, v, p1, p2, f, faults)
        self.supervisor.bench_conditions(now, self.backend.take_conditions())   # fault, e-stop, not ready
        if not self.supervisor.armed or self.supervisor.bench:
            self.backend.neutral(t_ns)
        self._t_ns = stamp_ns
        if self.supervisor.events:
            self._flush_events()
        if fault is not None:
            self._fault(f"{fault} at t = {t_ns * 1e-9:.9f} s")
            return False
        if not self.supervisor.sample_ok:
            self.withheld_samples += 1
            return False
        return True

    def _device_reachable(self) -> bool:
        """A bench whose connection is down (the backend reconnects by itself): valve neutral,
        disarmed (reported once), no sample published; once it is back the plant stays disarmed
        until re-armed (~/arm). A reading that is only late (connected, older than the backend's
        staleness limit) is not published either (counted); without samples the controller sends
        nothing, and the stale-command watchdog puts the valve neutral."""
        if self.backend.fresh:
            connected = True
        else:
            connected = self.backend.connected
            if connected:
                self.stale_device_samples += 1
                self.log.warning(f"backend {self.backend_name}: no current reading ({self.stale_device_samples} "
                                 "samples skipped so far)", throttle_duration_sec=1.0)
        if connected != self._device_was_connected:
            self._device_was_connected = connected
            status = self.backend.status()
            if not connected:
                self.backend.neutral()
                self.supervisor.disarm(self._now(), f"backend {self.backend_name} connection lost "
                                                    f"({status.get('last_error')}); re-arm once it is back")
                self.log.error(f"backend {self.backend_name}: connection lost ({status.get('last_error')}); "
                               "valve neutral, disarmed; reconnecting")
                self._flush_events()
            else:
                self.log.warning(f"backend {self.backend_name}: connection back; disarmed until re-armed (~/arm)")
        return connected and self.backend.fresh     # fresh: of the sample just taken

    def _publish(self, stamp_ns: int) -> None:
        y, v, p1, p2, f = self._values               # of the last sample taken (_sample)
        sec, nanosec = self._stamp = divmod(stamp_ns, NS_PER_S)
        published = self.published
        self.pub_joint.publish(self._write_joint(sec, nanosec, y, v, f))
        published[self._name_joint] += 1
        # Lockstep: a volatile topic with no matched reader drops the sample anyway; asking is
        # cheaper than publishing in the hot path, and a reader that matches
        # late misses no sample unseen (the stamps are on a grid: the recorder sees the hole).
        # Realtime: always published and counted, so a sample lost before a reader matched
        # (the recorder's pressure readers at start) is in the counts the bag is checked
        # against (its completeness record), never lost silently.
        if self._publish_all or self.pub_p1.get_subscription_count():
            self.pub_p1.publish(self._write_pressure(sec, nanosec, p1))
            published[self._name_p1] += 1
        if self._publish_all or self.pub_p2.get_subscription_count():
            self.pub_p2.publish(self._write_pressure(sec, nanosec, p2))
            published[self._name_p2] += 1

    # ================================================================== lockstep
    def _publish_lockstep_sample(self, k: int, resend: bool) -> bool:
        t_ns = k * self.period.tau_ns
        if not resend:
            if not self._sample(t_ns, t_ns):
                return False
            self.samples += 1
        self._publish(t_ns)
        pub_clock = self.pub_clock
        assert pub_clock is not None                             # lockstep: made at configure
        if self._publish_all or pub_clock.get_subscription_count():
            pub_clock.publish(write_clock(*self._stamp))
            self.published[self._name_clock] += 1
        return True

    def _pump(self) -> None:
        """Do what the protocol asks until it waits (called with the lock held)."""
        protocol = self.protocol
        assert protocol is not None                              # lockstep: made at configure
        while not self.finished:
            action = protocol.next_action(time.monotonic_ns())
            if action is None:
                return
            if action == PUBLISH:
                if not self._publish_lockstep_sample(protocol.k, resend=False):
                    return
                if protocol.k == 0 and self.recorder_window:
                    self.log.info("recorder ready: publishing sample 0")
            elif action == RESEND:
                if protocol.resends == 1 or protocol.resends % 20 == 0:
                    self.log.warning(f"no command for t = {protocol.stamp_ns * 1e-9:.9f} s after "
                                     f"{self.lockstep_resend_s:g} s; publishing the sample again "
                                     f"(resend {protocol.resends})")
                self._publish_lockstep_sample(protocol.k, resend=True)
            elif action == ADVANCE:
                u = 0.0 if self._held_u is None else self._held_u
                self._held_u = None
                self.backend.apply((protocol.k - 1) * self.period.tau_ns, u)
                self.log.info(f"the recorder holds t = {(protocol.k - 1) * self.period.tau_ns * 1e-9:.9f} s: going on")
            elif action == DONE:
                if self._publish_lockstep_sample(protocol.k, resend=False):
                    self._finish()
                return
            elif action == GIVE_UP:
                self._fault(protocol.failure)
                return

    def _poll(self) -> None:
        try:
            with self._lock:
                if self.started and not self.finished:
                    self._pump()
        except Exception as exc:  # noqa: BLE001
            self._fault(f"{type(exc).__name__}: {exc}")

    def _on_progress(self, msg: Any) -> None:
        progress = parse_progress(msg.data)
        if progress is None:
            self.log.warning(f"recorder_progress that does not parse: {msg.data[:200]!r}", throttle_duration_sec=5.0)
            return
        try:
            with self._lock:
                if self.recorder_gate is not None:               # realtime: the start gate only
                    self.recorder_gate.on_progress(progress)
                    return
                protocol = self.protocol
                assert protocol is not None                      # lockstep: made at configure
                protocol.on_progress(time.monotonic_ns(), progress)
                if self.started and not self.finished:
                    self._pump()
        except Exception as exc:  # noqa: BLE001
            self._fault(f"{type(exc).__name__}: {exc}")

    def _on_command_lockstep(self, data: bytes) -> None:
        command = read_valve_command(data)
        try:
            with self._lock:
                protocol = self.protocol
                assert protocol is not None                      # lockstep: made at configure
                if command is None or not self.started or self.finished:
                    self.ignored_commands += 1
                    return
                now = time.monotonic_ns()
                supervisor = self.supervisor
                publishers = self.sub_valve.get_publisher_count()
                if publishers > 1:
                    self._check_command_publishers(publishers)
                token = command[2]
                if not supervisor.token_accepted(now, token, publishers):
                    self._flush_events()
                    return
                stamp = command[0]
                if stamp != protocol.stamp_ns or not (protocol.awaiting_answer or self._held_u is not None):
                    protocol.ignored += 1
                    self._flush_events()
                    return
                u = supervisor.command(now, token, command[1])
                if u is None:                        # cannot happen for an accepted token; be safe
                    u = 0.0
                verdict = protocol.on_answer(now, stamp)
                if verdict == ACCEPT:
                    self.backend.apply(stamp, u)
                    self._pump()
                elif verdict == HOLD:
                    if self._held_u is None:
                        self.log.info(f"{'controller' if stamp == 0 else 'new controller'} answered t = "
                                      f"{stamp * 1e-9:.9f} s; holding until the recorder has this sample")
                    self._held_u = u
                self._flush_events()
        except Exception as exc:  # noqa: BLE001
            self._fault(f"{type(exc).__name__}: {exc}")

    # ================================================================== real time
    def _start_realtime(self) -> None:
        from ._realtime import PeriodicThread

        self._apply_realtime_priority(self.realtime_priority)
        self._wall_start = time.perf_counter()
        with self._lock:
            self._t0_mono = time.monotonic_ns()
        if self.timing == "thread":
            self.backend.sync(self._t0_mono, self.period.tau_ns)     # a polling backend reads just before each tick
            self._thread = PeriodicThread(self.period.tau_ns, self._tick_realtime, self._t0_mono,
                                          on_error=lambda exc: self._fault(f"{type(exc).__name__}: {exc}"),
                                          name="ehs-plant")
            self._thread.start()
        else:
            self._tick_realtime(self._t0_mono)
            self._rt_timer = self.create_wall_timer(self.period.tau_s, self._tick_from_timer)

    def _tick_from_timer(self) -> None:
        try:
            self._tick_realtime(0)
        except Exception as exc:  # noqa: BLE001
            self._fault(f"{type(exc).__name__}: {exc}")

    def _backend_time(self, wall_ns: int, now_mono: int, now_wall: int) -> int:
        """Backend time [ns since start] of the system-clock instant wall_ns."""
        return max(now_mono - self._t0_mono - (now_wall - wall_ns), 0)

    def _tick_realtime(self, deadline_ns: int) -> None:
        if self.finished:
            return
        with self._lock:
            now = time.monotonic_ns()
            wall = time.time_ns()
            t_ns = now - self._t0_mono
            previous = self.missed_ticks.last_ns
            # Ticks not taken before this one (overrun, stall): the plant itself was stopped.
            stalled_since = (wall - (now - previous) if self.missed_ticks.tick(now) and previous is not None
                             else None)
            if self.n_steps and t_ns >= self.n_steps * self.period.tau_ns + self.period.tau_ns // 2:
                self._finish()
                return
            supervisor = self.supervisor
            expired = supervisor.watchdog(wall, stalled_since)
            ramp_end = supervisor.stale_ramp_end_ns()
            if expired is not None:
                if ramp_end is None:
                    # Like a valve-side watchdog: the held command acts until the stale timeout
                    # after its sample, neutral from then on (also across a host stall).
                    self.backend.neutral(min(self._backend_time(expired, now, wall), t_ns))
                if self._log_allowed("watchdog"):
                    what = ("valve neutral (u = 0 V)" if ramp_end is None else
                            f"valve neutral by a ramp (u = 0 V within {(ramp_end - expired) * 1e-9:.3g} s)")
                    last = supervisor.last_event
                    cause = (" (a host stall: the plant's own ticks stopped)"
                             if last is not None and last.event == "host_stall" else "")
                    self.log.warning(f"no fresh valve command within stale_timeout_s = {self.stale_timeout_s:g} s"
                                     f"{cause}: {what}")
            u_ramp = supervisor.stale_ramp(wall) if ramp_end is not None else None
            if u_ramp is not None:
                if u_ramp == 0.0 and ramp_end is not None:
                    self.backend.neutral(min(self._backend_time(ramp_end, now, wall), t_ns))
                else:
                    self.backend.apply(t_ns, u_ramp)
            if not self._sample(t_ns, wall):
                return
            self.samples += 1
            commands = self.commands
            assert commands is not None                          # realtime: made at configure
            commands.published(wall)
            self._publish(wall)

    def _on_command_realtime(self, data: bytes) -> None:
        command = read_valve_command(data)
        try:
            with self._lock:
                if command is None or not self.started or self.finished or self._t0_mono == 0:
                    self.ignored_commands += 1
                    return
                publishers = self.sub_valve.get_publisher_count()
                if publishers > 1:
                    self._check_command_publishers(publishers)
                wall = time.time_ns()
                commands = self.commands
                assert commands is not None                      # realtime: made at configure
                u = commands.on_command(wall, command[2], command[0], command[1], publishers)
                if u is not None:
                    now = time.monotonic_ns()
                    self.backend.apply(max(now - self._t0_mono, self._t_backend_ns()), u)
                if self.supervisor.events:
                    self._flush_events()
        except Exception as exc:  # noqa: BLE001
            self._fault(f"{type(exc).__name__}: {exc}")

    # ================================================================== end
    def _counts_text(self) -> str:
        c = self.supervisor.counters
        return (f"{c['refused_token']} refused (no or another pairing token), {c['second_publisher']} second "
                f"publisher(s) on the command topic, {c['saturated']} saturated, "
                f"{c['not_finite_command']} not finite")

    def _finish(self) -> None:
        if self.finished:
            return
        self.finished = True
        self.state = "done"
        wall = time.perf_counter() - self._wall_start
        if self.mode == "lockstep":
            p = self.protocol
            assert p is not None                                 # lockstep: made at configure
            steps = p.k
            self.log.info(f"done: t = {self._t_ns * 1e-9:.9g} s after {steps} steps ({self.samples} samples "
                          f"published) in {wall:.3f} s wall ({steps / wall if wall > 0 else math.inf:.0f} steps/s); "
                          f"{p.resends} resends, {p.ignored + self.ignored_commands} commands ignored, "
                          f"{self._counts_text()}; process CPU {self._cpu_per_step_us(steps)}")
        else:
            c = self.supervisor.counters
            timer = f"; sampling timer {self._thread.lateness.text()}" if self._thread is not None else ""
            missed = self.missed_ticks
            self.log.info(f"done: {self.samples} samples in {wall:.3f} s wall, {missed.missed} deadlines "
                          f"missed (longest gap {missed.longest_gap_ns * 1e-6:.3g} ms), {c['dropped_stale']} stale "
                          f"commands dropped, {self._counts_text()}{timer}")
            line = missed_ticks_line(missed.summary())
            if line is not None:
                (self.log.warning if missed.share > LOUD_SHARE else self.log.info)(line)
            if self._thread is not None:
                self._thread.stop()
            if self._rt_timer is not None:
                self._rt_timer.cancel()
        self.backend.neutral()
        if self.exit_when_done:
            self._set_stop()

    def _cpu_per_step_us(self, steps: int) -> str:
        """This process's CPU time (every thread: DDS's too) since sample 0, per step."""
        cpu = time.process_time() - self._cpu_start
        return f"{cpu / steps * 1e6:.1f} us per step" if steps else f"{cpu:.3f} s"

    def _fault(self, reason: str) -> None:
        try:
            self.backend.neutral()
        finally:
            with self._lock:
                self.finished = True
                self.state = "fault"
            self.exit_code = 1
            self.log.error(f"fault: {reason}; valve neutral (u = 0 V), stopping")
            if self._thread is not None:
                self._thread.stop()
            self._set_stop()

    def _set_stop(self) -> None:
        if not self.stop.done():
            self.stop.set_result(None)

    def _before_final_status(self) -> None:
        if getattr(self, "supervisor", None) is None:
            return
        if self.state == "running" or self.state == "starting":
            self.state = "stopped"
        self._flush_events()

    def _final_publishers(self) -> list[Any]:
        return [getattr(self, "pub_joint", None), getattr(self, "pub_events", None)]


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``ehs-plant``, ``python -m ehs_ros.nodes.plant --ros-args ...``)."""
    return run_node(NODE_NAME, lambda context: PlantNode(process=OWN_PROCESS, context=context), argv)


if __name__ == "__main__":
    sys.exit(main())
