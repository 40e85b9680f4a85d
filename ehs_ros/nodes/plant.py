"""The plant node (``plant``): samples a plant backend and applies the valve commands.

Topics (msgs_config/topics.yaml): publishes ``joint_state`` (y, y_dot, F_net), ``chamber_pressure_a``
(P1) and ``chamber_pressure_b`` (P2), all three with the same stamp per sample, the latched
``plant_settings`` JSON and, in lockstep, ``clock``; subscribes to ``valve_voltage``.

Modes:

- ``lockstep``: deterministic. The plant publishes sample k (stamp t_k = k*tau), waits for
  the command whose header.stamp equals t_k, holds it over [t_k, t_k+1] (the core's
  plant_advance, called exactly as the offline simulator does) and publishes sample k+1.
  With ``duration_s`` > 0 it publishes samples k = 0 .. N (N = round(duration_s/tau)), logs
  ``done`` and stops stepping. If no answer comes for ``lockstep_resend_s`` the current sample
  is published again (a command lost to DDS discovery at start-up would otherwise stall).
- ``realtime``: the backend is integrated in CLOCK_MONOTONIC time (actual elapsed time, the
  latest command held, substeps <= max_substep_s) and sampled every tau; stamps are the
  system (wall) time of each sample. A command is applied from the moment it arrives.
  Without a command for ``command_timeout_s`` the valve goes neutral until commands return.

Faults: an invalid parameter is reported at start (message naming the value and what is
allowed, exit code 2). A non-finite command is refused and the valve held neutral instead.
Any error in the loop sets the valve to neutral (u = 0 V), is logged, and ends the node with
exit code 1.

Parameters (all read-only; see msgs_config/plant.params.yaml): backend, parameters_file, mode,
rate_hz / tau_s, max_substep_s, duration_s, the optional plant overrides (initial state
y0_m, v0_m_per_s, P1_0_Pa, P2_0_Pa; disturbances d1_*, d2_*, load_force_N),
wait_for_subscribers, exit_when_done, command_timeout_s, lockstep_resend_s, timing
(thread|ros_timer), executor (events|single_threaded), realtime_priority.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from typing import Any, Sequence

from ..backends import BackendConfig, backend_class, backend_names, create_backend, measurement_buffer
from ..config import ConfigError
from ..model import M_FNET, M_P1, M_P2, M_V, M_Y, PlantParameters
from ._cdr import read_joint_state
from ._params import (DEFAULT_REALTIME_PRIORITY, EXECUTORS, MODES, TIMINGS, as_bool, as_choice, as_file, as_float,
                      as_int, control_period, declare, run_node, set_stamp)

NODE_NAME = "plant"
JOINT_NAME = "cylinder"
#: PlantParameters fields that may be overridden by a node parameter of the same name.
OVERRIDES = ("y0_m", "v0_m_per_s", "P1_0_Pa", "P2_0_Pa", "load_force_N", "d1_amplitude_m_per_s2",
             "d1_frequency_rad_per_s", "d2_amplitude_N_per_s", "d2_frequency_rad_per_s")
START_POLL_S = 0.01
START_SETTLE_S = 0.1


class PlantNode:
    """Owns the rclpy node, the backend and the loop of one run."""

    def __init__(self) -> None:
        from rclpy.node import Node

        self.node = Node(NODE_NAME)
        self.log = self.node.get_logger()
        self.exit_code = 0
        self._lock = threading.Lock()
        self._read_parameters()
        self._build_backend()
        self._make_ros_entities()

    # ================================================================== parameters
    def _read_parameters(self) -> None:
        n = self.node
        backend = declare(n, "backend", "sim", f"plant backend; allowed: {', '.join(backend_names())}", read_only=True)
        parameters_file = declare(n, "parameters_file", "plant_table1.yaml",
                                  "plant parameter YAML (a path, or a file name in msgs_config/)", read_only=True)
        mode = declare(n, "mode", "lockstep", f"loop mode; allowed: {', '.join(MODES)}", read_only=True)
        rate_hz = declare(n, "rate_hz", None, "sample rate [Hz] (default 1000; or give tau_s)", read_only=True)
        tau_s = declare(n, "tau_s", None, "sample/control period [s] (alternative to rate_hz)", read_only=True)
        max_substep = declare(n, "max_substep_s", 1e-5, "largest RK4 substep [s]", read_only=True)
        duration = declare(n, "duration_s", 0.0, "run length [s]; 0 = forever", read_only=True)
        overrides = {name: declare(n, name, None, f"override of the plant file's {name}", read_only=True)
                     for name in OVERRIDES}
        wait_subs = declare(n, "wait_for_subscribers", 1,
                            "joint_state subscribers to wait for before the first sample", read_only=True)
        exit_when_done = declare(n, "exit_when_done", False, "exit (code 0) once duration_s is reached",
                                 read_only=True)
        command_timeout = declare(n, "command_timeout_s", 0.02,
                                  "realtime: valve neutral after this long without a command [s]; 0 = off",
                                  read_only=True)
        resend = declare(n, "lockstep_resend_s", 0.5,
                         "lockstep: publish the current sample again after this long without its command [s]",
                         read_only=True)
        timing = declare(n, "timing", "thread", f"realtime clock; allowed: {', '.join(TIMINGS)}", read_only=True)
        executor = declare(n, "executor", "events", f"rclpy executor; allowed: {', '.join(EXECUTORS)}",
                           read_only=True)
        priority = declare(n, "realtime_priority", DEFAULT_REALTIME_PRIORITY,
                           "realtime mode: SCHED_FIFO priority 1..99 of the process; 0 = normal scheduling",
                           read_only=True)

        self.backend_name = as_choice("backend", backend, backend_names())
        self.parameters_file = as_file("parameters_file", parameters_file)
        self.mode = as_choice("mode", mode, MODES)
        self.tau_s, self.period_ns = control_period(rate_hz, tau_s)
        self.max_substep_s = as_float("max_substep_s", max_substep, minimum=0.0, strict=True, unit="s")
        self.duration_s = as_float("duration_s", duration, minimum=0.0, unit="s")
        self.wait_for_subscribers = as_int("wait_for_subscribers", wait_subs, minimum=0)
        self.exit_when_done = as_bool("exit_when_done", exit_when_done)
        self.command_timeout_s = as_float("command_timeout_s", command_timeout, minimum=0.0, unit="s")
        self.lockstep_resend_s = as_float("lockstep_resend_s", resend, minimum=0.0, strict=True, unit="s")
        self.timing = as_choice("timing", timing, TIMINGS)
        self.executor_kind = as_choice("executor", executor, EXECUTORS)
        self.realtime_priority = as_int("realtime_priority", priority, minimum=0)
        if self.realtime_priority > 99:
            raise ConfigError(f"parameter realtime_priority={priority!r}: allowed 0 (off) or 1..99")
        if self.mode == "lockstep" and not backend_class(self.backend_name).steppable:
            raise ConfigError(f"parameter mode='lockstep' needs a steppable backend; backend "
                              f"{self.backend_name!r} runs in real time only (use mode:=realtime)")
        try:
            plant = PlantParameters.from_yaml(self.parameters_file)
        except ConfigError as exc:
            raise ConfigError(f"parameter parameters_file={self.parameters_file!r}: {exc}") from None
        given = {k: (float(v) if isinstance(v, int) and not isinstance(v, bool) else v)
                 for k, v in overrides.items() if v is not None}
        self.plant = plant.replace(**given) if given else plant     # ConfigError names the override
        # Same horizon as the offline simulator's SimulationSettings.n_steps.
        self.n_steps = int(round(self.duration_s / self.tau_s)) if self.duration_s > 0 else 0

    def _build_backend(self) -> None:
        config = BackendConfig(plant=self.plant, period_s=self.tau_s, period_ns=self.period_ns,
                               max_substep_s=self.max_substep_s)
        try:
            self.backend = create_backend(self.backend_name, config)
            self.backend.prepare()
        except ValueError as exc:
            raise ConfigError(f"backend {self.backend_name!r}: {exc}") from None
        self.meas = measurement_buffer()

    # ================================================================== ROS entities
    def _make_ros_entities(self) -> None:
        from rclpy.task import Future
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import FluidPressure, JointState
        from std_msgs.msg import String

        from .. import topics

        n = self.node

        def pub(key: str, cls: type) -> Any:
            spec = topics.topic(key)
            return n.create_publisher(cls, spec.name, topics.topic_qos(key))

        self.pub_joint = pub("joint_state", JointState)
        self.pub_p1 = pub("chamber_pressure_a", FluidPressure)
        self.pub_p2 = pub("chamber_pressure_b", FluidPressure)
        self.pub_settings = pub("plant_settings", String)
        self.pub_clock = pub("clock", Clock) if self.mode == "lockstep" else None
        callback = self._on_command_lockstep if self.mode == "lockstep" else self._on_command_realtime
        # raw=True: the stamp and effort[0] are read from the CDR bytes (ehs_ros.nodes._cdr).
        self.sub_valve = n.create_subscription(JointState, topics.topic("valve_voltage").name, callback,
                                               topics.topic_qos("valve_voltage"), raw=True)
        self.msg_joint = JointState(name=[JOINT_NAME], position=[0.0], velocity=[0.0], effort=[0.0])
        self.msg_p1 = FluidPressure()
        self.msg_p2 = FluidPressure()
        self.msg_clock = Clock()
        self.stop = Future()
        self.started = False
        self.finished = False
        self.k = 0                       # lockstep: sample awaiting its command
        self.samples = 0
        self.ignored_commands = 0
        self.refused_commands = 0
        self.resends = 0
        self._t_ns = 0
        self._progress_k = -1
        self._thread = None
        self._rt_timer = None
        self._t0_mono = 0
        self._last_command_mono: int | None = None
        self._last_tick_mono = 0
        self.missed_deadlines = 0
        self._stale = False
        self._wall_start = 0.0
        self.pub_settings.publish(String(data=json.dumps(self.settings(), sort_keys=True)))
        self._ready_since: float | None = None
        self._start_timer = n.create_timer(START_POLL_S, self._try_start)
        self._resend_timer = None

    def settings(self) -> dict[str, Any]:
        return {
            "node": NODE_NAME, "backend": self.backend_name, "mode": self.mode,
            "parameters_file": self.parameters_file, "parameters": self.plant.as_dict(),
            "initial_state": [float(v) for v in self.plant.initial_state()],
            "tau_s": self.tau_s, "rate_hz": 1.0 / self.tau_s, "max_substep_s": self.max_substep_s,
            "duration_s": self.duration_s, "samples": (self.n_steps + 1) if self.n_steps else None,
            "timing": self.timing if self.mode == "realtime" else None,
            "command_timeout_s": self.command_timeout_s if self.mode == "realtime" else None,
            "backend_details": self.backend.describe(),
        }

    # ================================================================== start
    def _try_start(self) -> None:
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
        self._start_timer.cancel()
        self.node.destroy_timer(self._start_timer)
        self.started = True
        self.log.info(
            f"starting {self.mode} at {1.0 / self.tau_s:g} Hz (tau = {self.tau_s:g} s), backend "
            f"{self.backend_name}, {self.pub_joint.get_subscription_count()} joint_state subscriber(s), "
            + (f"{self.n_steps} steps" if self.n_steps else "no end"))
        try:
            if self.mode == "lockstep":
                self._wall_start = time.perf_counter()
                self._publish_lockstep_sample(0)
                self._resend_timer = self.node.create_timer(self.lockstep_resend_s, self._check_progress)
            else:
                self._start_realtime()
        except Exception as exc:  # noqa: BLE001
            self._fault(f"{type(exc).__name__}: {exc}")

    # ================================================================== publishing
    def _publish(self, stamp_ns: int) -> None:
        meas = self.meas
        joint = self.msg_joint
        set_stamp(joint.header.stamp, stamp_ns)
        joint.position[0] = meas[M_Y]
        joint.velocity[0] = meas[M_V]
        joint.effort[0] = meas[M_FNET]
        stamp = joint.header.stamp
        p1 = self.msg_p1
        p1.header.stamp = stamp
        p1.fluid_pressure = meas[M_P1]
        p2 = self.msg_p2
        p2.header.stamp = stamp
        p2.fluid_pressure = meas[M_P2]
        self.pub_joint.publish(joint)
        # A volatile topic with no matched reader drops the sample anyway; asking is cheaper
        # (0.6 us) than publishing (4 us) in the lockstep hot path.
        if self.pub_p1.get_subscription_count():
            self.pub_p1.publish(p1)
        if self.pub_p2.get_subscription_count():
            self.pub_p2.publish(p2)
        self.samples += 1

    # ================================================================== lockstep
    def _publish_lockstep_sample(self, k: int) -> None:
        t_ns = k * self.period_ns
        self.backend.sample(t_ns, self.meas)
        self.k = k
        self._t_ns = t_ns
        self._publish(t_ns)
        if self.pub_clock.get_subscription_count():
            clock = self.msg_clock
            clock.clock = self.msg_joint.header.stamp
            self.pub_clock.publish(clock)
        if self.n_steps and k >= self.n_steps:
            self._finish()

    def _on_command_lockstep(self, data: bytes) -> None:
        command = read_joint_state(data)
        if command is None or command[0] != self._t_ns or not self.started or self.finished:
            self.ignored_commands += 1
            return
        u = command[3]
        try:
            try:
                self.backend.apply(self._t_ns, u)
            except ValueError as exc:
                self.backend.neutral(self._t_ns)
                self.refused_commands += 1
                self.log.warning(f"refused command for t = {self._t_ns * 1e-9:.9f} s ({exc}); valve neutral "
                                 "(u = 0 V) for this step", throttle_duration_sec=1.0)
            self._publish_lockstep_sample(self.k + 1)
        except Exception as exc:  # noqa: BLE001
            self._fault(f"{type(exc).__name__}: {exc}")

    def _check_progress(self) -> None:
        if self.finished or not self.started:
            return
        if self.k == self._progress_k:
            self.resends += 1
            if self.resends == 1 or self.resends % 20 == 0:
                self.log.warning(f"no command for t = {self._t_ns * 1e-9:.9f} s after {self.lockstep_resend_s:g} s; "
                                 f"publishing the sample again (resend {self.resends})")
            self._publish(self._t_ns)
        self._progress_k = self.k

    # ================================================================== real time
    def _start_realtime(self) -> None:
        from ._realtime import PeriodicThread, set_realtime_priority

        if self.realtime_priority:
            ok, what = set_realtime_priority(self.realtime_priority)
            (self.log.info if ok else self.log.warning)(f"realtime priority: {what}")
        self._wall_start = time.perf_counter()
        with self._lock:
            self._t0_mono = time.monotonic_ns()
        if self.timing == "thread":
            self._thread = PeriodicThread(self.period_ns, self._tick_realtime, self._t0_mono,
                                          on_error=lambda exc: self._fault(f"{type(exc).__name__}: {exc}"),
                                          name="ehs-plant")
            self._thread.start()
        else:
            self._tick_realtime(self._t0_mono)
            self._rt_timer = self.node.create_timer(self.tau_s, self._tick_from_timer)

    def _tick_from_timer(self) -> None:
        try:
            self._tick_realtime(0)
        except Exception as exc:  # noqa: BLE001
            self._fault(f"{type(exc).__name__}: {exc}")

    def _tick_realtime(self, deadline_ns: int) -> None:
        if self.finished:
            return
        with self._lock:
            now = time.monotonic_ns()
            wall = time.time_ns()
            t_ns = now - self._t0_mono
            if self._last_tick_mono:
                gap = now - self._last_tick_mono
                if 2 * gap > 3 * self.period_ns:          # more than 1.5 periods: samples missed
                    self.missed_deadlines += (gap + self.period_ns // 2) // self.period_ns - 1
            self._last_tick_mono = now
            if self.n_steps and t_ns >= self.n_steps * self.period_ns + self.period_ns // 2:
                self._finish()
                return
            last = self._last_command_mono
            timeout_ns = int(self.command_timeout_s * 1e9)
            if timeout_ns and last is not None and not self._stale and now - last > timeout_ns:
                # Like a valve-side watchdog: the held command acts until command_timeout_s
                # after the last command, neutral from then on (also across a host stall).
                self.backend.neutral(max(last + timeout_ns - self._t0_mono, 0))
                self._stale = True
                self.log.warning(f"no valve command for {(now - last) * 1e-9:.3f} s (> command_timeout_s = "
                                 f"{self.command_timeout_s:g} s): valve neutral (u = 0 V)")
            self.backend.sample(t_ns, self.meas)
        self._publish(wall)

    def _on_command_realtime(self, data: bytes) -> None:
        command = read_joint_state(data)
        if command is None:
            self.ignored_commands += 1
            return
        u = command[3]
        try:
            with self._lock:
                if not self.started or self.finished or self._t0_mono == 0:
                    self.ignored_commands += 1
                    return
                now = time.monotonic_ns()
                t_ns = now - self._t0_mono
                try:
                    self.backend.apply(t_ns, u)
                except ValueError as exc:
                    self.backend.neutral(t_ns)
                    self.refused_commands += 1
                    self.log.warning(f"refused command ({exc}); valve neutral (u = 0 V)", throttle_duration_sec=1.0)
                    return
                self._last_command_mono = now
                if self._stale:
                    self._stale = False
                    self.log.info("valve commands are back; leaving neutral")
        except Exception as exc:  # noqa: BLE001
            self._fault(f"{type(exc).__name__}: {exc}")

    # ================================================================== end
    def _finish(self) -> None:
        if self.finished:
            return
        self.finished = True
        wall = time.perf_counter() - self._wall_start
        if self.mode == "lockstep":
            steps = self.k
            self.log.info(f"done: t = {self._t_ns * 1e-9:.9g} s after {steps} steps ({self.samples} samples "
                          f"published) in {wall:.3f} s wall ({steps / wall if wall > 0 else math.inf:.0f} steps/s); "
                          f"{self.resends} resends, {self.ignored_commands} commands ignored, "
                          f"{self.refused_commands} refused")
        else:
            self.log.info(f"done: {self.samples} samples in {wall:.3f} s wall, {self.missed_deadlines} deadlines "
                          f"missed, {self.refused_commands} commands refused")
            if self._thread is not None:
                self._thread.stop()
            if self._rt_timer is not None:
                self._rt_timer.cancel()
        if self.exit_when_done:
            self._set_stop()

    def _fault(self, reason: str) -> None:
        try:
            self.backend.neutral()
        finally:
            self.finished = True
            self.exit_code = 1
            self.log.error(f"fault: {reason}; valve neutral (u = 0 V), stopping")
            if self._thread is not None:
                self._thread.stop()
            self._set_stop()

    def _set_stop(self) -> None:
        if not self.stop.done():
            self.stop.set_result(None)

    def run(self) -> int:
        from ._realtime import make_executor, spin

        try:
            spin(make_executor(self.executor_kind), self.node, self.stop)
        finally:
            if self._thread is not None:
                self._thread.stop()
                self._thread.join(timeout=1.0)
            self.backend.close()
        return self.exit_code

    def destroy(self) -> None:
        self.node.destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``ehs-plant``, ``python -m ehs_ros.nodes.plant --ros-args ...``)."""
    return run_node(NODE_NAME, PlantNode, argv)


if __name__ == "__main__":
    sys.exit(main())
