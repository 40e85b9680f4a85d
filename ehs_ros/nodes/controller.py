"""The controller node (``controller``): one control step per plant sample, by the core.

Subscribes to the plant's ``joint_state`` (y, y_dot, F_net) and, while the derivative source
is ``model``, ``chamber_pressure_a``/``_b`` (P1, P2; a sample is used once all three parts of
its stamp have arrived). Publishes ``valve_voltage`` (stamp = the stamp of the measurement it
answers), ``diagnostics`` (one DiagnosticArray per step, stamped with the sample it answers,
one named value per field: t_s, e_m, e_dot_m_per_s, e_ddot_m_per_s2, u_V, y_d_m, compute_s,
period_s, latency_s; :mod:`ehs_ros.loop.step_diagnostics`) and the latched ``controller_settings`` JSON
(republished on every change). The step itself is :class:`ehs_ros.control.Controller`.

Modes:

- ``lockstep``: a step on each measurement arrival; t = the stamp, tau = the configured
  period (it must be the plant's). A stamp already answered is answered again with the same
  command (the plant re-sends a sample whose command was lost); the law is not re-run.
  Stamp 0 after later stamps is a new run of the plant: the controller starts over.
- ``realtime``: a step every tau on a timer, from the latest complete measurement (a tick
  without a new measurement is skipped and counted). t = stamp - stamp of the first
  measurement. With ``timing: thread`` the ticks are phase-locked to the plant's sample
  instants (both run on CLOCK_MONOTONIC, so the phase holds). With ``compute_on_arrival``
  (default) a fresh sample is stepped and answered as soon as it arrives, up to
  (phase_fraction + late_wait_fraction)*tau after it was taken (one that comes after
  phase_fraction*tau, its nominal step instant, is counted late); the tick only guards the
  deadline: it comes when that window closes, so it never waits for a sample nor meets one
  arriving (the two would contend for the interpreter lock on the latency path), and answers
  a fresh sample that came too late for the arrival path, or counts a period without one.
  Without it, the tick steps ``phase_fraction*tau`` after the sample instants and waits for
  a late sample up to ``late_wait_fraction*tau``.
  ``timing: ros_timer`` uses an rclpy timer at an arbitrary phase.

Anti-windup (realtime; lockstep reproduces the offline simulator, which has no neutral
phases): the node reads ``valve_follows`` from the plant's ``safety_events`` and
``plant_status`` (its supervisor's: armed, no bench fault or e-stop, not neutral by the
stale-command watchdog) and, while it is False, holds the law's memory (the PID's integral;
:attr:`ehs_ros.control.Controller.hold`); ``controller_status`` says ``integrators_held``.

Pairing and status: once active, the controller asks the plant to pair (its ``plant/pair``
service, std_srvs/srv/Trigger, again every ``PAIR_RETRY_S`` until granted, and again for a new
plant run: new ``plant/settings``); every ``valve_voltage`` carries the pairing token the
plant granted in ``effort[1]`` (name ``pairing_token``; NaN before a pairing is granted, which
the plant refuses), ``header.frame_id`` is empty. A refused pairing is logged once per reason
(e.g. the plant is paired with another controller: a switch needs the plant's explicit
``~/arm``). ``controller_status`` (JSON counters, ``published`` per topic) goes out about once a second
and once more at stop; the settings JSON carries ``identity``, ``revision`` and
``effective_after_stamp_ns`` (docs/loop_protocol.md). A repeated lockstep stamp republishes
the same command and the same diagnostics row. The protocol logic (stamps, sample assembly,
phase) is :mod:`ehs_ros.loop.controller_protocol`.

Diagnostics timing columns: compute_s = wall time of Controller.step; period_s = the timer
period, wall time between this tick and the previous one (realtime; CLOCK_MONOTONIC; with
compute_on_arrival the time between this arrival-driven step and the previous one) or
since the previous measurement arrival (lockstep), NaN for the first; latency_s = command
publish time minus the measurement stamp (system clock, realtime mode; NaN in lockstep,
where stamps are simulated time).

Parameters (msgs_config/controller.params.yaml, generated from ehs_ros/nodes/parameters.py;
each has a typed default, a range or its choices, and a description):

- ``law``: levant | optimal_reaching | pid | quasi_continuous (the law registry).
- Gains, one parameter per gain per law, ``<law>.<gain>``: ``levant.alpha``, ``levant.beta1``,
  ``levant.beta2``, ``levant.jerk_scale``, the same for ``quasi_continuous``;
  ``optimal_reaching.alpha``, ``.Km``, ``.KM``, ``.C``; ``pid.alpha``, ``.kp``, ``.ki``, ``.kd``.
  Defaults: msgs_config/controllers.yaml, else the law's own. Each law keeps its gains, so a
  law switch uses that law's tuned values.
- ``reference.amplitude_m``, ``reference.frequency_rad_per_s``, ``reference.offset_m``
  (y_d = A sin(w t) + offset), ``activation_delay_s``, ``derivative_source`` (ideal | model |
  differentiator), ``u_max_V`` (|u| <= min(u_max_V, the law's bound alpha); default: the bound
  of the law at start), ``differentiator_lipschitz_m_per_s3``.
- Read-only: ``mode``, ``tau_s`` and its alias ``rate_hz`` (default 1 kHz; both always hold the
  period in use), ``parameters_file`` (the plant
  file giving the nominal m, A1, A2, b, F_l), ``timing``, ``phase_fraction``,
  ``late_wait_fraction``, ``executor``,
  ``realtime_priority``.

Lifecycle (a managed node, ehs_ros.nodes._managed): configure checks the parameters,
compiles the law(s) and makes the topics; activate starts answering (realtime: the ticks);
deactivate stops; ``autostart`` (default true) takes configure and activate at start.
/diagnostics about once a second (ehs_ros.loop.diagnostics).

Invalid values: configure fails with one log line (with autostart: on stderr, exit code 2); at run time the
parameter service answers successful=False with the ConfigError text and nothing changes.
"""

# ruff: noqa: E402 - the imports after the start-up signal handling below
from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

# A node process (python -m ehs_ros.nodes.controller, lib/ehs_ros/controller): a signal during the imports below
# (seconds) ends it with one line, not a traceback (ehs_ros.nodes._spin).
if __name__ == "__main__":
    from ehs_ros.nodes._spin import exit_on_signals_while_starting

    exit_on_signals_while_starting("controller")

import numpy as np

from ..backends import check_derivative_source
from ..config import ConfigError, load_mapping
from ..control import Controller, ControllerSettings, Reference
from ..laws import get_law, law_names
from ..loop.controller_protocol import (ANSWER, IGNORE, MISSING, PART_JOINT, PART_P1, PART_P2, REPEAT, RESTART,
                                        ArrivalWindow, PhaseTracker, SampleAssembler, StampTracker)
from ..loop.controller_step import ValveFollows, bound_step
from ..loop.diagnostics import controller_diagnostic
from ..loop.supervisor import PAIR_SERVICE, PAIRING_TOKEN_NAME
from ..loop.step_diagnostics import DIAGNOSTIC_FIELDS, StepDiagnosticsEncoder, seconds_text  # noqa: F401 - DIAGNOSTIC_FIELDS re-exported (tests, bench)
from ..model import M_FNET, M_P1, M_P2, M_V, M_Y, N_MEASUREMENTS, PlantParameters
from ._cdr import joint_state_writer, read_fluid_pressure, read_joint_state
from ._managed import ManagedLoopNode
from ._params import NS_PER_S, OWN_PROCESS, as_file, declare_period
from ._realtime import CpuWakeupLatencyRequest, hold_wakeup_latency
from ._spin import run_node
from .parameters import controller_specs
from ..validation import ControlPeriod

NODE_NAME = "controller"
#: How often an unpaired active controller asks the plant to pair (plant/pair) [s].
PAIR_RETRY_S = 0.1
#: A pairing request without an answer this long is given up and asked again [s].
PAIR_ANSWER_TIMEOUT_S = 2.0
#: One complete measurement: (stamp [ns], y [m], y_dot [m/s], P1 [Pa], P2 [Pa], F_net [N]).
Sample = tuple[int, float, float, float, float, float]
JOINT_NAME = "servo_valve"
# The per-step diagnostics: a DiagnosticArray, one KeyValue per field (ehs_ros.loop.step_diagnostics)
# (the order _fill_diagnostics writes them in)
WRITTEN_FIELDS = ("t_s", "e_m", "e_dot_m_per_s", "e_ddot_m_per_s2", "u_V", "y_d_m", "compute_s", "period_s",
                  "latency_s")
REFERENCE_PARAMETERS = ("reference.amplitude_m", "reference.frequency_rad_per_s", "reference.offset_m")
MAX_PENDING_SAMPLES = 64
ALIGN_SAMPLES = 20            # realtime thread: samples that place the plant's sample grid at start
ALIGN_WINDOW = 500            # then re-checked over windows of this many samples
ALIGN_TOLERANCE_NS = 20_000   # and the ticks moved if the grid is off by more than this
STATUS_PERIOD_S = 1.0         # controller_status about once a second (and once more at stop)
_float_repr = float.__repr__


# ====================================================================== ROS-free helpers
def gain_parameter(law: str, gain: str) -> str:
    """The node parameter holding ``gain`` of ``law``, e.g. ``optimal_reaching.alpha``."""
    return f"{law}.{gain}"


def default_gains(path: str = "controllers.yaml") -> dict[str, dict[str, float]]:
    """Per-law gains: the law registry's defaults overlaid with the controllers file."""
    data = load_mapping(path)
    for law in data:
        get_law(law)                      # unknown law names in the file are refused
    gains: dict[str, dict[str, float]] = {}
    for law in law_names():
        entry = data.get(law) or {}
        if not isinstance(entry, Mapping):
            raise ConfigError(f"{path}: entry {law!r} must map gain names to numbers, got {entry!r}")
        gains[law] = get_law(law).resolve(entry)
    return gains


def law_gains(values: Mapping[str, Any], law: str) -> dict[str, Any]:
    """The gains of ``law`` from a flat parameter mapping."""
    return {p.name: values[gain_parameter(law, p.name)] for p in get_law(law).parameters}


def _specs() -> dict[str, Any]:
    """The controller's settable parameters by name (their checks; gains are checked by the law)."""
    global _SPEC_TABLE
    if _SPEC_TABLE is None:
        _SPEC_TABLE = {s.name: s for s in controller_specs()}
    return _SPEC_TABLE


_SPEC_TABLE: dict[str, Any] | None = None


def settings_from_parameters(values: Mapping[str, Any], period: ControlPeriod) -> ControllerSettings:
    """ControllerSettings from the node's flat parameter values (ConfigError if invalid) and
    the checked control ``period`` (:func:`~ehs_ros.nodes._params.declare_period`)."""
    specs = _specs()

    def value(name: str) -> Any:
        return specs[name].check(values[name], f"parameter {name}")

    law = values["law"]
    if not isinstance(law, str):
        raise ConfigError(f"parameter law={law!r}: must be a law name; known laws: {', '.join(law_names())}")
    get_law(law)
    reference = Reference(*(value(name) for name in REFERENCE_PARAMETERS))
    return ControllerSettings(
        law=law, gains=law_gains(values, law), period=period, derivative_source=value("derivative_source"),
        reference=reference, activation_delay_s=value("activation_delay_s"), u_max_V=value("u_max_V"),
        differentiator_lipschitz_m_per_s3=value("differentiator_lipschitz_m_per_s3"))


def check_parameters(values: Mapping[str, Any], period: ControlPeriod,
                     touched_laws: Sequence[str] = ()) -> ControllerSettings:
    """Validate the active settings and the gains of every law in ``touched_laws``."""
    for law in touched_laws:
        get_law(law).resolve(law_gains(values, law))
    return settings_from_parameters(values, period)


def warm_up(laws: Sequence[str], plant: PlantParameters) -> None:
    """Make control_step for these laws ready: one specialization per law, loaded from numba's
    disk cache when it holds it (ehs_ros.law_loop.law_step), else compiled (and saved)."""
    meas = np.zeros(N_MEASUREMENTS)
    for law in laws:
        Controller(ControllerSettings(law=law), plant).step(0.0, meas)


# ====================================================================== node
class ControllerNode(ManagedLoopNode):
    """Owns the managed rclpy node, the core Controller and the publishing of one run
    (lifecycle: ehs_ros.nodes._managed; ``ControllerNode(context=...)`` builds it in any
    process, ``node`` can be added to any executor)."""

    NODE_NAME = NODE_NAME
    STATUS_KEY = "controller_status"
    # Made at configure (absent before).
    stamps: StampTracker
    effective_after_stamp_ns: int | None
    _latest: Sample | None

    def parameter_specs(self) -> list[Any]:
        """The controller's parameters (ehs_ros.nodes.parameters)."""
        return controller_specs(default_gains())

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(**node_kwargs)
        self.controller: Controller | None = None
        self._thread: Any = None
        self._cpu_start = 0.0                   # process CPU time [s] at the first step
        self._timer_lateness: Any = None       # the last periodic thread's (realtime thread timing)
        self.wakeup_request = CpuWakeupLatencyRequest()
        self._rt_timer: Any = None
        self._pair_timer: Any = None
        self.steps = 0
        self.revision = 0

    # ------------------------------------------------------------------ lifecycle
    def _configure(self) -> None:
        """Parameters read and checked, the law(s) compiled, the topics made."""
        self._read_parameters()
        warm_up([self.settings.law] if self.mode == "lockstep" else law_names(), self.plant)
        self.controller = Controller(self.settings, self.plant)
        self._step = bound_step(self.controller)        # the law resolved once (ehs_ros.loop.controller_step)
        self._make_ros_entities()

    def _activate(self) -> None:
        """Answer samples from now on (realtime: the ticks start, phase-locked to the plant)."""
        hold_wakeup_latency(self.wakeup_request, self.cpu_wakeup_latency_us, self.log)
        if self.mode == "realtime":
            self._apply_realtime_priority(self.realtime_priority)
            if self.timing == "ros_timer":
                self._rt_timer = self.create_wall_timer(self.period.tau_s, self._tick_from_timer)
        if self._pair_timer is None:
            self._pair_timer = self.create_wall_timer(PAIR_RETRY_S, self._try_pair)
            self._try_pair()
        self.log.info(f"active: answering samples ({self.mode})")

    def _deactivate(self) -> None:
        """No more answers: the loop stopped, the managed publishers disabled (the plant's
        watchdog puts its valve neutral without fresh commands)."""
        self._stop_loop()
        with self._lock:
            self.phase = PhaseTracker(self.period.tau_ns, ALIGN_SAMPLES, ALIGN_WINDOW, ALIGN_TOLERANCE_NS)
            self._latest = None
            self._last_tick_mono = 0
            self._last_step_mono = 0
        self.log.info(f"deactivated after {self.steps} steps")

    def _stop_loop(self) -> None:
        for name in ("_rt_timer", "_pair_timer"):
            timer = getattr(self, name, None)
            setattr(self, name, None)
            if timer is not None:
                timer.cancel()
        thread, self._thread = self._thread, None
        self._guarding = False
        if thread is not None:
            thread.stop()
            if thread is not threading.current_thread():
                thread.join(timeout=1.0)
            self._timer_lateness = thread.lateness
        self.wakeup_request.release()

    def _cleanup(self) -> None:
        if getattr(self, "_parameter_callbacks", False):       # added by the next configure again
            self.node.remove_on_set_parameters_callback(self._on_set_parameters)
            self.node.remove_post_set_parameters_callback(self._post_set_parameters)
            self._parameter_callbacks = False
        self.controller = None

    # ------------------------------------------------------------------ parameters
    def _read_parameters(self) -> None:
        """Every parameter declared and checked (:meth:`_declare_parameters`), then the
        run-time callbacks (a law switch needs the configured controller)."""
        n = self.node
        self._declare_parameters()
        self._pending: tuple[dict[str, Any], ControllerSettings] | None = None
        n.add_on_set_parameters_callback(self._on_set_parameters)
        n.add_post_set_parameters_callback(self._post_set_parameters)
        self._parameter_callbacks = True
        self.parameters.finish()      # after: its check of each value runs first (rclpy calls the last added first)

    def _declare_parameters(self) -> None:
        params = self.parameters
        values = params.declare_all([s for s in params.specs if not params.specs[s].read_only and s != "u_max_V"])
        law = get_law(values["law"])
        values["u_max_V"] = params.declare("u_max_V", float(law.output_bound(law.resolve(law_gains(values, law.name)))))
        self.mode = params.declare("mode")
        self.period = declare_period(params)
        self.parameters_file = as_file("parameters_file", params.declare("parameters_file"))
        try:
            self.plant = PlantParameters.from_yaml(self.parameters_file)
        except ConfigError as exc:
            raise ConfigError(f"parameter parameters_file={self.parameters_file!r}: {exc}") from None
        self.timing = params.declare("timing")
        self.phase_fraction = params.declare("phase_fraction")
        self.late_wait_fraction = params.declare("late_wait_fraction")
        if self.phase_fraction + self.late_wait_fraction >= 1.0:
            raise ConfigError(f"parameters phase_fraction={self.phase_fraction!r} and late_wait_fraction="
                              f"{self.late_wait_fraction!r}: their sum must be < 1 (a step must end before the "
                              "next sample is due)")
        self.compute_on_arrival = params.declare("compute_on_arrival")
        self.realtime_priority = params.declare("realtime_priority")
        self.cpu_wakeup_latency_us = params.declare("cpu_wakeup_latency_us")
        self.settings = check_parameters(values, self.period, touched_laws=law_names())
        self._values = values

    def _on_set_parameters(self, parameters: list[Any]) -> Any:
        from rcl_interfaces.msg import SetParametersResult

        values = dict(self._values)
        touched = []
        for p in parameters:
            if p.name in values:
                values[p.name] = p.value
                head = p.name.split(".", 1)[0]
                if "." in p.name and head in law_names() and head not in touched:
                    touched.append(head)
        try:
            settings = check_parameters(values, self.period, touched)
            backend = getattr(self, "plant_backend", None)
            if backend is not None:
                check_derivative_source(settings.derivative_source, backend[1], backend[0])
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self._pending = (values, settings)
        return SetParametersResult(successful=True)

    def _post_set_parameters(self, parameters: list[Any]) -> None:
        pending, self._pending = self._pending, None
        if pending is None:
            return
        values, settings = pending
        with self._lock:
            old = self.settings
            self._values = values
            if settings != old:
                assert self.controller is not None           # configured: it has parameters
                self.controller.switch(settings)
                self.settings = settings
                self.revision += 1
                last = self.stamps.last
                self.effective_after_stamp_ns = last if last >= 0 else None
        if settings != old:
            if settings.derivative_source == "model":
                self._ensure_pressure_subscriptions()
            self._publish_settings()
            self.log.info(f"settings changed: law {settings.law}, gains {dict(settings.gains)}, "
                          f"source {settings.derivative_source}, output limit {settings.output_limit():g} V")

    # ------------------------------------------------------------------ ROS entities
    def _make_ros_entities(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String

        from .. import topics

        n = self.node

        def pub(key: str, cls: type, managed: bool = False) -> Any:
            create = n.create_lifecycle_publisher if managed else n.create_publisher
            return create(cls, topics.topic(key).name, topics.topic_qos(key))

        # The per-step topics are managed: they publish only while the node is active.
        self.pub_valve = pub("valve_voltage", JointState, managed=True)
        self.pub_diag = pub("diagnostics", DiagnosticArray, managed=True)
        self.pub_settings = pub("controller_settings", String)
        for publisher in (self.pub_valve, self.pub_diag, self.pub_settings, self.pub_status):
            self.published[publisher.topic_name] += 0          # in the counts from the start
        self._name_valve, self._name_diag = self.pub_valve.topic_name, self.pub_diag.topic_name
        # Every command carries the pairing token the plant granted (NaN: none yet): the plant
        # takes commands of the one controller it paired with. Commands are written as CDR bytes
        # from the stamp, u and the token (ehs_ros.nodes._cdr) and published so (rclpy publishes
        # bytes as they are; the composed loop hands them on).
        self._write_valve = joint_state_writer("", (JOINT_NAME, PAIRING_TOKEN_NAME), 0, 0, 2)
        from std_srvs.srv import Trigger

        self._pair_request = Trigger.Request()
        self._pair_client = n.create_client(Trigger, PAIR_SERVICE)
        self._pair_future: Any = None
        self._pair_asked_s = 0.0                     # time.monotonic() of the request on its way
        self._token = math.nan
        self.pairing: dict[str, Any] | None = None   # the granted pairing (token left out)
        self._pair_refusal = ""
        self._plant_run: str | None = None             # the run of the plant's latest settings
        self.msg_valve = b""                      # the last step's serialized command
        self._valve_u = 0.0                       # its u and token
        self._valve_token = math.nan
        self.revision = 0
        self.effective_after_stamp_ns = None
        self.diag_encoder = StepDiagnosticsEncoder(WRITTEN_FIELDS)     # = DIAGNOSTIC_FIELDS (a test holds it)
        self.msg_diag = b""                       # the last step's serialized diagnostics
        # diagnostics also to no matched reader (realtime; the composed loop sets it where they
        # have a reader in the process: asking would only cost time)
        self._publish_all = self.mode == "realtime"
        self.meas = np.zeros(N_MEASUREMENTS)
        self._meas_view: Any = self.meas.data      # a memoryview of its float64 items
        self.stale_ticks = 0
        self._stale_pending = 0
        self.missed_deadlines = 0
        self.stamps = StampTracker(lockstep=self.mode == "lockstep")
        self.assembler = SampleAssembler(MAX_PENDING_SAMPLES)
        self.phase = PhaseTracker(self.period.tau_ns, ALIGN_SAMPLES, ALIGN_WINDOW, ALIGN_TOLERANCE_NS)
        self._last_tick_mono = 0
        self._t0_ns = 0 if self.mode == "lockstep" else None
        self._latest = None
        self._thread = None
        self._new_sample = threading.Event()
        self.late_samples = 0
        self._late_wait_s = self.late_wait_fraction * self.period.tau_s if self.timing == "thread" else 0.0
        # compute_on_arrival: which arriving sample is stepped at once, when the guard tick comes
        self.window = ArrivalWindow(self.period.tau_ns, self.phase_fraction, self.late_wait_fraction,
                                    self.compute_on_arrival)
        self._guarding = False       # compute_on_arrival with the thread running: steps on arrival
        self._last_step_mono = 0
        self.arrival_steps = 0
        self._rt_timer = None
        self._step_failed = False
        self._sub_p1 = self._sub_p2 = None
        # raw=True: stamps and values are read from the CDR bytes (ehs_ros.nodes._cdr).
        self.sub_joint = n.create_subscription(JointState, topics.topic("joint_state").name, self._on_joint_state,
                                               topics.topic_qos("joint_state"), raw=True)
        if self.settings.derivative_source == "model":
            self._ensure_pressure_subscriptions()
        # The plant says whether it measures F_net (a bench does not): 'ideal' is refused then.
        self.plant_backend: tuple[str, bool] | None = None
        self.sub_plant_settings = n.create_subscription(String, topics.topic("plant_settings").name,
                                                        self._on_plant_settings, topics.topic_qos("plant_settings"))
        # Anti-windup (realtime): whether the plant's valve follows this controller (its supervisor's
        # valve_follows, in every safety event and in plant_status; the higher event count wins).
        # Not in lockstep: that loop reproduces the offline simulator bit for bit, and a hold
        # timed by the delivery of another topic would not.
        self.valve_follows = ValveFollows()
        self.sub_safety_events = self.sub_plant_status = None
        if self.mode == "realtime":
            self.sub_safety_events = n.create_subscription(
                String, topics.topic("safety_events").name, self._on_valve_follows, topics.topic_qos("safety_events"))
            self.sub_plant_status = n.create_subscription(
                String, topics.topic("plant_status").name, self._on_valve_follows, topics.topic_qos("plant_status"))
        self._publish_settings()
        self._status_timer = self.create_wall_timer(STATUS_PERIOD_S, self.publish_status)
        self.log.info(f"{self.mode} controller at {self.period.rate_hz:g} Hz: law {self.settings.law}, "
                      f"source {self.settings.derivative_source}, output limit {self.settings.output_limit():g} V")

    # ------------------------------------------------------------------ pairing
    def _try_pair(self) -> None:
        """Ask the plant to pair, unless paired or a request is on its way (a timer's callback)."""
        if self._token == self._token or not self.active:
            return
        if self._pair_future is not None:
            if time.monotonic() - self._pair_asked_s < PAIR_ANSWER_TIMEOUT_S:
                return
            # No answer: lost, or the plant restarted. Ask again (the plant answers its paired
            # endpoint's repeated request with the same token).
            self._pair_client.remove_pending_request(self._pair_future)
            self._pair_future = None
        if not self._pair_client.service_is_ready():
            return
        self._pair_asked_s = time.monotonic()
        self._pair_future = future = self._pair_client.call_async(self._pair_request)
        future.add_done_callback(self._on_pair_answer)

    def _on_pair_answer(self, future: Any) -> None:
        self._pair_future = None
        try:
            answer = future.result()
        except Exception as exc:  # noqa: BLE001 - asked again on the next tick
            self.log.warning(f"pairing request failed ({type(exc).__name__}: {exc}); asking again")
            return
        if answer is None:
            return
        if not answer.success:
            if answer.message != self._pair_refusal:
                self._pair_refusal = answer.message
                self.log.warning(f"pairing refused by the plant: {answer.message}")
            return
        try:
            granted = json.loads(answer.message)
            token = float(granted["token"])
        except (ValueError, TypeError, KeyError) as exc:
            self.log.error(f"pairing answer without a token ({exc}): {answer.message[:200]!r}")
            return
        with self._lock:
            self._token = token
            self.pairing = {k: v for k, v in granted.items() if k != "token"}
        self._pair_refusal = ""
        self.log.info(f"paired with the plant {granted.get('plant')} (pairing {granted.get('pairing')}): "
                      "its valve follows this controller's commands once armed")

    def _on_plant_settings(self, msg: Any) -> None:
        try:
            data = json.loads(msg.data)
            backend = (str(data.get("backend")), bool(data.get("provides_net_force", True)))
        except (ValueError, AttributeError):
            return
        run = data.get("run")
        if run != self._plant_run:
            self._plant_run = run
            with self._lock:
                if self.pairing is not None and self.pairing.get("run") != run:
                    # a new run of the plant (configured again, or another plant process): pair anew
                    self._token = math.nan
                    self.pairing = None
        self.plant_backend = backend
        try:
            check_derivative_source(self.settings.derivative_source, backend[1], backend[0])
        except ConfigError as exc:
            self.log.error(f"refusing to control this plant: {exc}")
            self.exit_code = 2
            if not self.stop.done():
                self.stop.set_result(None)

    def _on_valve_follows(self, msg: Any) -> None:
        """A safety event or plant status: hold the law's memory while the valve does not follow."""
        changed = self.valve_follows.on_message(msg.data)
        if changed is None:
            return
        with self._lock:
            if self.controller is not None:
                self.controller.hold = not changed
        if changed:           # (each logged at most once a second: a stalled loop may flap)
            self.log.info("the plant's valve follows again: integrators released", throttle_duration_sec=1.0)
        else:
            self.log.info("the plant's valve does not follow (neutral): integrators held (anti-windup)",
                          throttle_duration_sec=1.0)

    def _ensure_pressure_subscriptions(self) -> None:
        from sensor_msgs.msg import FluidPressure

        from .. import topics

        if self._sub_p1 is not None:
            return
        self._sub_p1 = self.node.create_subscription(
            FluidPressure, topics.topic("chamber_pressure_a").name, self._on_p1, topics.topic_qos("chamber_pressure_a"),
            raw=True)
        self._sub_p2 = self.node.create_subscription(
            FluidPressure, topics.topic("chamber_pressure_b").name, self._on_p2, topics.topic_qos("chamber_pressure_b"),
            raw=True)

    def settings_dict(self) -> dict[str, Any]:
        s = self.settings
        d = s.as_dict()
        d.update(node=NODE_NAME, mode=self.mode, rate_hz=self.period.rate_hz, parameters_file=self.parameters_file,
                 output_limit_V=s.output_limit(), timing=self.timing if self.mode == "realtime" else None,
                 phase_fraction=self.phase_fraction if self.mode == "realtime" and self.timing == "thread" else None,
                 late_wait_fraction=self.late_wait_fraction if self.mode == "realtime" and self.timing == "thread"
                 else None, compute_on_arrival=self.compute_on_arrival if self.mode == "realtime" and
                 self.timing == "thread" else None, identity=self.identity, revision=self.revision,
                 effective_after_stamp_ns=self.effective_after_stamp_ns)
        return d

    def _publish_settings(self) -> None:
        self._publish_string(self.pub_settings, json.dumps(self.settings_dict(), sort_keys=True))

    def status(self) -> dict[str, Any]:
        d = self.base_status()
        if not hasattr(self, "stamps"):          # never configured
            return d
        d.update({"mode": self.mode, "steps": self.steps,
             "integrators_held": bool(self.controller is not None and self.controller.hold),
             "repeated": self.stamps.repeated, "restarts": self.stamps.restarts,
             "last_stamp_ns": self.stamps.last if self.stamps.last >= 0 else None,
             "settings_revision": self.revision, "pairing": self.pairing,
             "subscribers": self.matched_subscriptions((self.pub_valve, self.pub_diag))})
        if self.mode == "realtime":
            lateness = self._lateness()
            d.update(late_samples=self.late_samples, stale_ticks=self.stale_ticks, arrival_steps=self.arrival_steps,
                     missed_deadlines=self.missed_deadlines, realignments=self.phase.realignments,
                     timer_lateness=lateness.summary() if lateness is not None else None)
        return d

    def _lateness(self) -> Any:
        """The realtime thread's TickLateness (the running thread's, else the last one's), or None."""
        thread = self._thread
        return thread.lateness if thread is not None else self._timer_lateness

    def diagnostic(self, status: dict[str, Any], previous: dict[str, Any] | None, elapsed_s: float) -> Any:
        """The /diagnostics report (ehs_ros.loop.diagnostics.controller_diagnostic)."""
        period = getattr(self, "period", None)
        plant = getattr(self, "plant_backend", None)
        settings = getattr(self, "settings", None)
        return controller_diagnostic(status, previous, elapsed_s, rate_hz=None if period is None else period.rate_hz,
                                     plant=plant[0] if plant else None, law=settings.law if settings else None)

    # ------------------------------------------------------------------ measurements
    def _on_joint_state(self, data: bytes) -> None:
        if not self.active:                     # inactive (lifecycle): no answers
            return
        sample = read_joint_state(data)
        if sample is None:
            self.log.warning("joint_state that does not parse: ignored", throttle_duration_sec=1.0)
            return
        s, y, v, f = sample
        if self._sub_p1 is not None and self.settings.derivative_source == "model":
            self._part(s, PART_JOINT, y, v, f)
            return
        if self.mode == "lockstep":
            self._control(s, y, v, math.nan, math.nan, f, self._lockstep_period())
        else:
            self._on_realtime_sample((s, y, v, math.nan, math.nan, f))

    def _on_p1(self, data: bytes) -> None:
        sample = read_fluid_pressure(data)
        if sample is not None and self.active and self.settings.derivative_source == "model":
            self._part(sample[0], PART_P1, sample[1])

    def _on_p2(self, data: bytes) -> None:
        sample = read_fluid_pressure(data)
        if sample is not None and self.active and self.settings.derivative_source == "model":
            self._part(sample[0], PART_P2, sample[1])

    def _part(self, s: int, part: int, *values: float) -> None:
        """Collect the parts of sample s (joint state, P1, P2); act once all are there."""
        if not self.stamps.wanted(s):
            return
        sample = self.assembler.add(s, part, *values)
        if sample is None:
            return
        if self.mode == "lockstep":
            self._control(*sample, self._lockstep_period())
        else:
            self._on_realtime_sample(sample)

    # ------------------------------------------------------------------ the step
    def _lockstep_period(self) -> int:
        """Wall time since the previous measurement arrival [ns] (0 for the first)."""
        now = time.monotonic_ns()
        period = now - self._last_tick_mono if self._last_tick_mono else 0
        self._last_tick_mono = now
        return period

    def _restart(self) -> None:
        """Start over as a fresh process would: new Controller state, no answered stamp."""
        hold = self.controller is not None and self.controller.hold
        self.controller = Controller(self.settings, self.plant)
        self.controller.hold = hold
        self._step = bound_step(self.controller)
        self.stamps.reset()
        self._last_tick_mono = 0
        self.assembler.clear()
        self.log.info("the plant started a new run (stamp 0): controller state reset")

    def _control(self, s: int, y: float, v: float, p1: float, p2: float, f: float, period_ns: int) -> None:
        """One step for the sample stamped s [ns]; period_ns: the timer period (real time) or
        the time since the previous arrival (lockstep), 0 if unknown."""
        with self._lock:
            decision = self.stamps.decide(s)
            if decision == IGNORE:
                return
            if decision == REPEAT:
                # Same stamp, same command and the same diagnostics row (the plant re-sent
                # the sample: a reader, e.g. the recorder, may have missed either).
                if self.msg_valve:
                    token = self._token
                    if token != self._valve_token and token == token:
                        # paired since: the same answer, now with the token (the plant refused it without)
                        self._valve_token = token
                        self.msg_valve = self._write_valve(*divmod(s, NS_PER_S), self._valve_u, token)
                    self.pub_valve.publish(self.msg_valve)
                    self.published[self._name_valve] += 1
                if self.msg_diag and (self._publish_all or self.pub_diag.get_subscription_count()):
                    self.pub_diag.publish(self.msg_diag)
                    self.published[self._name_diag] += 1
                return
            if decision == RESTART:
                self._restart()
            if self._t0_ns is None:
                self._t0_ns = s
            if not self.steps:
                self._cpu_start = time.process_time()
            view = self._meas_view                  # the buffer's memory: cheaper to fill than the array
            view[M_Y] = y
            view[M_V] = v
            view[M_P1] = p1
            view[M_P2] = p2
            view[M_FNET] = f
            meas = self.meas
            t = float(s - self._t0_ns) * 1e-9
            c0 = time.perf_counter_ns()
            try:
                u = self._step(t, meas)
            except Exception as exc:  # noqa: BLE001 - the valve must get a safe command
                u = 0.0
                if not self._step_failed:
                    self._step_failed = True
                    self.log.error(f"control step failed at t = {t:.6f} s ({type(exc).__name__}: {exc}); "
                                   "commanding u = 0 V (neutral)")
            c1 = time.perf_counter_ns()
            sec, nanosec = divmod(s, NS_PER_S)
            self._valve_u = u
            self._valve_token = token = self._token
            valve = self.msg_valve = self._write_valve(sec, nanosec, u, token)
            self.pub_valve.publish(valve)
            self.published[self._name_valve] += 1
            latency = (time.time_ns() - s) * 1e-9 if self.mode == "realtime" else math.nan
            self._fill_diagnostics(s, t, u, c1 - c0, period_ns, latency)
            # Lockstep, nobody listening: skipped (a volatile topic; a reader that matches late
            # sees the hole in the stamp grid). Realtime: always published and counted, so a
            # row lost before a reader matched is in the counts the bag is checked against.
            if self._publish_all or self.pub_diag.get_subscription_count():
                self.pub_diag.publish(self.msg_diag)
                self.published[self._name_diag] += 1
            self.stamps.answered(s)
            self.steps += 1

    def _fill_diagnostics(self, s: int, t: float, u: float, compute_ns: int, period_ns: int,
                          latency: float) -> None:
        assert self.controller is not None               # configured: it steps
        e, e_dot, e_ddot, y_d = self.controller.diag.tolist()[:4]     # plain floats
        # DIAGNOSTIC_FIELDS in order; the timing columns from their whole nanoseconds (exact
        # decimal seconds, cheaper than a float's repr), latency NaN in lockstep.
        texts = list(map(_float_repr, (t, e, e_dot, e_ddot, u, y_d)))
        texts += (seconds_text(compute_ns), seconds_text(period_ns) if period_ns else "nan",
                  _float_repr(latency) if latency == latency else "nan")
        self.msg_diag = self.diag_encoder.encode_texts(s, texts)     # stamped with the answered sample

    # ------------------------------------------------------------------ real time
    def _on_realtime_sample(self, sample: Sample) -> None:
        self._latest = sample
        if self.timing != "thread":
            self._new_sample.set()
            return
        wall = time.time_ns()
        mono = time.monotonic_ns()
        if self._guarding:
            step, late = self.window.on_arrival(wall - sample[0])
            if step:
                # Compute and publish now; the tick only guards the deadline (a sample that has
                # not come, or came too late for this path, is handled by the tick as before).
                # Time since the previous step, by either path (0 for the first: NaN in diagnostics).
                period = mono - self._last_step_mono if self._last_step_mono else 0
                self._last_step_mono = mono
                self._control(*sample, period)
                self.arrival_steps += 1
                if late:
                    self.late_samples += 1          # after its nominal step instant, still in time
        else:
            self._new_sample.set()                  # the tick may be waiting for it
        self._track_phase(sample[0] - (wall - mono))    # after the step: not on its latency

    def _track_phase(self, sample_mono_ns: int) -> None:
        """Phase-lock the ticks to the plant's sample grid (ehs_ros.loop.controller_protocol.
        PhaseTracker): start the ticks once the grid is placed, move them when it drifts."""
        action = self.phase.on_sample(sample_mono_ns)
        if action is None:
            return
        what, value = action
        if what == "start" and self._thread is None:
            self._start_thread()
        elif what == "shift" and self._thread is not None:
            self._thread.shift(value)

    def _start_thread(self) -> None:
        from ._realtime import PeriodicThread

        period = self.period.tau_ns
        grid = self.phase.grid_ns
        assert grid is not None                         # placed: the tracker said "start"
        # compute_on_arrival: the guard tick comes when the window for answering on arrival
        # closes, so it never waits for a sample nor meets one arriving (both would contend
        # for the interpreter lock on the latency path); else the tick steps, phase_fraction in.
        guarding = self.compute_on_arrival
        first = grid + self.window.tick_offset_ns
        now = time.monotonic_ns()
        if first <= now:
            first += ((now - first) // period + 1) * period
        self._thread = PeriodicThread(period, self._tick, first, on_error=self._tick_failed, name="ehs-controller")
        self._guarding = guarding
        self._thread.start()
        if guarding:
            self.log.info(f"phase-locked to the plant: stepping on arrival, the guard tick "
                          f"{self.window.tick_offset_ns / period:g} tau after its sample instants")
        else:
            self.log.info(f"phase-locked to the plant: ticks {self.phase_fraction:g} tau after its sample instants")

    def _tick(self, deadline_ns: int) -> None:
        woke = time.monotonic_ns()
        period = woke - self._last_tick_mono if self._last_tick_mono else 0
        self._last_tick_mono = woke
        if 2 * period > 3 * self.period.tau_ns:                 # more than 1.5 periods: ticks missed
            self.missed_deadlines += (period + self.period.tau_ns // 2) // self.period.tau_ns - 1
        self._new_sample.clear()
        sample = self._latest
        if sample is None:
            return
        if self.compute_on_arrival and deadline_ns:
            self._guard_tick(deadline_ns, sample, period)
            return
        if sample[0] <= self.stamps.last and self._late_wait_s > 0.0:
            # The sample of this period is late: wait a bounded time for it.
            self._new_sample.wait(self._late_wait_s)
            latest = self._latest
            if latest is None:                  # deactivated meanwhile
                return
            sample = latest
            self.late_samples += 1
        if sample[0] <= self.stamps.last:
            self._stale_pending += 1        # a miss only if the plant is still sampling
            return
        if self._stale_pending:
            self.stale_ticks += self._stale_pending
            self._stale_pending = 0
        self._control(*sample, period)

    def _guard_tick(self, deadline_ns: int, sample: Sample, period: int) -> None:
        """compute_on_arrival: the tick only guards the deadline, at the end of the window in
        which samples are answered on arrival ((phase_fraction + late_wait_fraction)*tau after
        the plant's sample instant). This period's sample (taken after the middle of the
        previous period, CLOCK_MONOTONIC from its stamp) answered: nothing to do. A fresh
        sample not answered (it came too late for the arrival path): answered here. Neither:
        a tick without a new sample (counted once the plant samples again)."""
        verdict = self.window.guard(sample[0], self.stamps.last, sample[0] - (time.time_ns() - time.monotonic_ns()),
                                    deadline_ns)
        if verdict == MISSING:
            self._stale_pending += 1        # a miss only if the plant is still sampling
            return
        if verdict == ANSWER:
            now = time.monotonic_ns()
            since = now - self._last_step_mono if self._last_step_mono else period
            self._last_step_mono = now
            self._control(*sample, since)
        if self._stale_pending:
            self.stale_ticks += self._stale_pending
            self._stale_pending = 0

    def _tick_from_timer(self) -> None:
        try:
            self._tick(0)
        except Exception as exc:  # noqa: BLE001
            self._tick_failed(exc)

    def _tick_failed(self, exc: BaseException) -> None:
        self.log.error(f"control loop failed ({type(exc).__name__}: {exc}); stopping")
        self.exit_code = 1
        if not self.stop.done():
            self.stop.set_result(None)

    # ------------------------------------------------------------------ end
    def _before_final_status(self) -> None:
        if not hasattr(self, "stamps"):
            return
        extra = ""
        if self.mode == "realtime":
            extra = (f", {self.late_samples} late samples waited for, {self.stale_ticks} ticks without a new "
                     f"sample, {self.missed_deadlines} deadlines missed, {self.phase.realignments} phase corrections")
            lateness = self._lateness()
            if lateness is not None:
                extra += f"; guard timer {lateness.text()}"
        cpu = ""
        if self.steps:
            per_step = (time.process_time() - self._cpu_start) / self.steps
            cpu = f"; process CPU {per_step * 1e6:.1f} us per step since the first"
        try:
            self.log.info(f"stopping after {self.steps} steps ({self.stamps.repeated} repeated stamps{extra}){cpu}")
        except Exception:  # noqa: BLE001 - logging may be gone at shutdown
            pass

    def _final_publishers(self) -> list[Any]:
        return [getattr(self, "pub_valve", None), getattr(self, "pub_diag", None)]


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``ehs-controller``, ``python -m ehs_ros.nodes.controller --ros-args ...``)."""
    return run_node(NODE_NAME, lambda context: ControllerNode(process=OWN_PROCESS, context=context), argv)


if __name__ == "__main__":
    sys.exit(main())
