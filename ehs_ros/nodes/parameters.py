"""The parameters of every node, defined once (ROS-free): name, type, default, range or
choices, unit, description, read-only or not.

The nodes declare exactly these (:class:`ehs_ros.nodes._params.NodeParameters`: typed
descriptors with ``FloatingPointRange``/``IntegerRange``, ``additional_constraints`` and
``read_only``), check every value with them at start and at run time, and refuse a key they do
not know. ``msgs_config/<node>.params.yaml`` is generated from these tables
(``.venv/bin/python -m ehs_ros.nodes.parameters --write``; a test holds the files equal to them).

Every parameter has a concrete typed default, so ``ros2 param dump`` and ``--params-file``
round-trip. A default that depends on other settings (``derived``) is computed at start and
declared as the value in use, e.g. the plant's ``stale_timeout_s`` (3 periods) or the initial
state (the plant file's). The control period is ``tau_s`` [s]; ``rate_hz`` [Hz] is its alias
(both are declared and always hold the same period: give either, or both if they agree).
``u_max_V`` is, unless given, the output bound of the law the controller starts with (alpha).
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any
from collections.abc import Iterable, Mapping, Sequence

from ..validation import (BOOL, FLOAT, INT, MAX_BAG_SPAN_S, MAX_RUN_DURATION_S, NODE_CONTROL_PERIOD_S, STR, STR_LIST,
                          VALVE_FULL_SCALE_V, Spec, by_name)

MODES = ("lockstep", "realtime")
TIMINGS = ("thread", "ros_timer")
EXECUTORS = ("events", "single_threaded")
#: SCHED_FIFO priority of a node's threads in realtime mode (as ros2_control's controller
#: manager uses); 0 turns it off. Lockstep never changes the scheduling.
DEFAULT_REALTIME_PRIORITY = 50
#: The CPU wake-up latency the plant and the controller request while active, in both modes:
#: idle CPUs then poll instead of halting, and a loop that hands every sample from one process
#: to another does not wait for a halted CPU to wake (tens of us to milliseconds on a VM).
#: It costs the idle CPUs' power while the loop runs, nothing once the node is inactive.
DEFAULT_CPU_WAKEUP_LATENCY_US = 0
MAX_CPU_WAKEUP_LATENCY_US = 2_000_000_000     # the kernel's PM QoS bound (s32)
DEFAULT_STALE_PERIODS = 3
#: The stale timeout's floor [s]: the default is the larger of DEFAULT_STALE_PERIODS periods and
#: this. A timeout below the machine's stalls turns each host stall into a cut: a shared VM
#: stops a process for several milliseconds now and then (ehs-ros check-realtime shows the
#: longest gap), so 3 periods at 1 kHz (3 ms) cut realtime runs every second or so; a dead
#: controller's last command then acts this long before the ramp to neutral
#: (ehs_ros.loop.supervisor, "Stale commands").
STALE_TIMEOUT_MIN_S = 0.02
#: The valve's bandwidth [Hz] the ramp to neutral after the stale timeout is set from: full
#: scale (valve_limit_V) to 0 V in one period of it (a proportional valve: 20-100 Hz). The
#: spool follows such a ramp, so the valve closes about as fast as it can without a step.
DEFAULT_VALVE_BANDWIDTH_HZ = 50.0
#: PlantParameters fields that a plant node parameter of the same name overrides.
PLANT_OVERRIDES = ("y0_m", "v0_m_per_s", "P1_0_Pa", "P2_0_Pa", "load_force_N", "d1_amplitude_m_per_s2",
                   "d1_frequency_rad_per_s", "d2_amplitude_N_per_s", "d2_frequency_rad_per_s")
_OVERRIDE_DOC = {"y0_m": ("initial position", "m"), "v0_m_per_s": ("initial velocity", "m/s"),
                 "P1_0_Pa": ("initial pressure of chamber A (both or neither)", "Pa"),
                 "P2_0_Pa": ("initial pressure of chamber B (both or neither)", "Pa"),
                 "load_force_N": ("external load F_l", "N"),
                 "d1_amplitude_m_per_s2": ("matched disturbance d1 = a sin(w t): amplitude", "m/s^2"),
                 "d1_frequency_rad_per_s": ("matched disturbance d1: angular frequency", "rad/s"),
                 "d2_amplitude_N_per_s": ("force-rate disturbance d2: amplitude", "N/s"),
                 "d2_frequency_rad_per_s": ("force-rate disturbance d2: angular frequency", "rad/s")}
#: rclpy's own parameters (declared by rclpy, never reported as unknown).
RCLPY_PARAMETERS = ("use_sim_time", "start_type_description_service")


def _f(name: str, default: float, description: str, unit: str = "", **kw: Any) -> Spec:
    return Spec(name, FLOAT, float(default), description, unit, **kw)


def _positive(name: str, default: float, description: str, unit: str = "", **kw: Any) -> Spec:
    return _f(name, default, description, unit, minimum=0.0, min_open=True, **kw)


def _non_negative(name: str, default: float, description: str, unit: str = "", **kw: Any) -> Spec:
    return _f(name, default, description, unit, minimum=0.0, **kw)


def period_specs(what: str) -> list[Spec]:
    return [
        _positive("tau_s", NODE_CONTROL_PERIOD_S, f"{what} period tau (a whole number of ns); rate_hz is its alias",
                  "s", constraints="rate_hz*tau_s = 1"),
        _positive("rate_hz", 1.0 / NODE_CONTROL_PERIOD_S, f"{what} rate 1/tau (alias of tau_s)", "Hz",
                  constraints="rate_hz*tau_s = 1"),
    ]


def loop_specs() -> list[Spec]:
    """Parameters the plant and the controller share."""
    return [
        Spec("mode", STR, "lockstep", "loop mode: lockstep (deterministic, a step per sample) or realtime",
             choices=MODES),
        Spec("parameters_file", STR, "plant_table1.yaml",
             "plant parameter YAML (a path, or a file name in msgs_config/)"),
        Spec("timing", STR, "thread", "realtime clock: thread (absolute deadlines, CLOCK_MONOTONIC) or ros_timer",
             choices=TIMINGS),
        Spec("executor", STR, "events", "rclpy executor: events (EventsExecutor) or single_threaded",
             choices=EXECUTORS),
        Spec("autostart", BOOL, True, "configure and activate at start; false: wait for the lifecycle services "
             "(<node>/change_state)"),
        Spec("realtime_priority", INT, DEFAULT_REALTIME_PRIORITY,
             "realtime mode: SCHED_FIFO priority 1..99 of the process; 0 = normal scheduling", minimum=0, maximum=99),
        Spec("cpu_wakeup_latency_us", INT, DEFAULT_CPU_WAKEUP_LATENCY_US,
             "while active (both modes), hold a PM QoS request that idle CPUs wake within this "
             "(/dev/cpu_dma_latency, as cyclictest; 0 = shallowest idle state, the CPUs poll when idle); "
             "-1 = no request", "us", minimum=-1, maximum=MAX_CPU_WAKEUP_LATENCY_US),
    ]


# ====================================================================== controller
def controller_specs(gains: Mapping[str, Mapping[str, float]] | None = None) -> list[Spec]:
    """The controller's parameters; ``gains``: per-law defaults (ehs_ros.nodes.controller.
    default_gains(): msgs_config/controllers.yaml over the law's own)."""
    from ..control import DERIVATIVE_SOURCES, ControllerSettings, Reference
    from ..laws import get_law, law_names

    specs = [Spec("law", STR, "optimal_reaching", "control law (the law registry, ehs_ros/laws/)",
                  choices=tuple(law_names()), read_only=False)]
    for law in law_names():
        for p in get_law(law).parameters:
            default = (gains or {}).get(law, {}).get(p.name, p.default)
            bounds: dict[str, Any] = {}
            if p.minimum > -math.inf:
                bounds = {"minimum": p.minimum, "min_open": not p.minimum_inclusive}
            specs.append(_f(f"{law}.{p.name}", default, f"{law}: {p.doc}", p.unit, read_only=False, **bounds))
    ref = Reference()
    specs += [
        _f("reference.amplitude_m", ref.amplitude_m, "y_d = amplitude sin(frequency t) + offset: amplitude", "m",
           read_only=False),
        _f("reference.frequency_rad_per_s", ref.frequency_rad_per_s, "y_d: angular frequency", "rad/s",
           read_only=False),
        _f("reference.offset_m", ref.offset_m, "y_d: offset", "m", read_only=False),
        _non_negative("activation_delay_s", 0.0, "u = 0 before this time", "s", read_only=False),
        Spec("derivative_source", STR, "ideal",
             "source of e_dot, e_ddot: ideal (F_net/m), model (P1, P2, nominal model) or differentiator",
             choices=tuple(DERIVATIVE_SOURCES), read_only=False),
        _positive("u_max_V", 100.0, "output clamp: |u| <= min(u_max_V, the law's own bound alpha) (default: the "
                  "bound of the law at start)", "V", read_only=False, derived="the start law's bound alpha"),
        _positive("differentiator_lipschitz_m_per_s3", ControllerSettings().differentiator_lipschitz_m_per_s3,
                  "Lipschitz bound L of the robust exact differentiator", "m/s^3", read_only=False),
    ]
    common = by_name(loop_specs())
    specs += [common["mode"], *period_specs("control"), common["parameters_file"]]
    specs += [
        common["timing"],
        _f("phase_fraction", 0.3, "realtime thread: step this fraction of tau after the plant's sample instant",
           minimum=0.0, maximum=1.0, max_open=True, constraints="phase_fraction + late_wait_fraction < 1"),
        _f("late_wait_fraction", 0.5, "realtime thread: wait up to this fraction of tau for a sample that is late",
           minimum=0.0, maximum=1.0, max_open=True, constraints="phase_fraction + late_wait_fraction < 1"),
        Spec("compute_on_arrival", BOOL, True, "realtime thread: step as soon as a fresh sample arrives (the tick "
             "guards the deadline); false: step on the tick only"),
        common["executor"], common["autostart"], common["realtime_priority"], common["cpu_wakeup_latency_us"],
    ]
    return specs


# ====================================================================== plant
def plant_specs(backend_names: Sequence[str] = ("sim", "modbus"), backend_options: Iterable[Spec] = ()) -> list[Spec]:
    """The plant's parameters (all read-only); ``backend_options``: the chosen backend's
    options as specs ``backend.<key>`` (:func:`ehs_ros.nodes._params.backend_option_specs`)."""
    plant_doc = {name: f"{doc} (default: the plant file's {name})" for name, (doc, _) in _OVERRIDE_DOC.items()}
    for name in ("P1_0_Pa", "P2_0_Pa"):
        plant_doc[name] = plant_doc[name][:-1] + ", else its x3(0) = 0 choice with P1 + P2 = Ps + Pr)"
    common = by_name(loop_specs())
    return [
        Spec("backend", STR, "sim", "plant backend (ehs_ros/backends/, or a plugin of the entry-point group "
             "ehs_ros.backends)", choices=tuple(backend_names)),
        Spec("backend_options_file", STR, "", "YAML of backend options (a path or a name in msgs_config/); '' = none; "
             "the backend.<key> parameters win over it"),
        *backend_options,
        common["parameters_file"], common["mode"], *period_specs("sample/control"),
        _positive("max_substep_s", 1e-5, "largest RK4 substep", "s"),
        _non_negative("duration_s", 0.0, "run length; 0 = forever (lockstep: samples k = 0..round(duration/tau)); "
                      "bounded (11.6 days): sample times stay exact in float64 ns", "s",
                      maximum=MAX_RUN_DURATION_S),
        *(_f(name, 0.0, plant_doc[name], _OVERRIDE_DOC[name][1], derived=f"the plant file's {name}")
          for name in PLANT_OVERRIDES),
        Spec("wait_for_subscribers", INT, 1, "joint_state subscribers to wait for before the first sample",
             minimum=0),
        Spec("exit_when_done", BOOL, False, "exit (code 0) once duration_s is reached"),
        _positive("lockstep_resend_s", 0.5, "lockstep: publish the current sample again after this long without its "
                  "command", "s"),
        _positive("controller_timeout_s", 10.0, "lockstep: give up (valve neutral, exit 1) after this long without "
                  "an answer of the paired controller", "s"),
        Spec("recorder_window", INT, 0, "lockstep: samples the plant may run ahead of the recorder's watermark; "
             "0 = no pacing", minimum=0, constraints="below the per-step topics' queue depth"),
        Spec("wait_for_recorder", BOOL, False, "realtime: take no sample before the recorder is ready and matched "
             "by every per-step publisher (a realtime sample cannot be re-sent); give up after recorder_timeout_s"),
        _positive("recorder_timeout_s", 30.0, "lockstep with recorder_window > 0: give up after the recorder held "
                  "the loop this long without progress; realtime with wait_for_recorder: after this long without "
                  "the recorder at start", "s"),
        Spec("auto_arm", BOOL, True, "arm once at start (default: true for the sim backend, false otherwise)",
             derived="backend == sim"),
        Spec("controller", STR, "", "the only controller node that may pair (fully qualified, or a bare name); "
             "'' = the one publisher of the command topic when it asks (plant/pair)"),
        _positive("valve_limit_V", VALVE_FULL_SCALE_V, "valve command saturation |u| <= this; at most the valve's "
                  "full scale (Table 1)", "V", maximum=VALVE_FULL_SCALE_V),
        _non_negative("slew_rate_V_per_s", 0.0, "largest rate of change of the valve command; 0 = off", "V/s"),
        _non_negative("neutral_ramp_V_per_s", 736.1, "realtime: after every neutral phase (arm, re-arm, a fresh "
                      "command after the stale-command neutral) the command ramps in from 0 V: |u| grows at most "
                      "this fast; 0 = off; not used in lockstep (default: 100 V in 10 periods of the hydraulic "
                      "natural frequency of the plant file, ehs_ros/loop/supervisor.py)", "V/s",
                      derived="100 V in 10 hydraulic periods"),
        _positive("stale_timeout_s", stale_timeout_default_s(NODE_CONTROL_PERIOD_S),
                  f"realtime: drop commands older than this; hold the last one this long after its sample, then "
                  f"ramp to neutral (default: {DEFAULT_STALE_PERIODS} periods, at least {STALE_TIMEOUT_MIN_S:g} s)",
                  "s", derived=f"{DEFAULT_STALE_PERIODS} periods, at least {STALE_TIMEOUT_MIN_S:g} s"),
        _non_negative("valve_bandwidth_hz", DEFAULT_VALVE_BANDWIDTH_HZ,
                      "realtime: after the stale timeout the valve ramps to neutral at valve_limit_V * this (full "
                      "scale in one period of the valve's bandwidth; under slew_rate_V_per_s if set); 0 = a step",
                      "Hz"),
        _f("soft_stroke_min_m", 0.0, "soft stroke limit: neutral and disarmed below (default: 5 % of the stroke "
           "inside stroke_min_m)", "m", derived="5 % of the stroke inside stroke_min_m"),
        _f("soft_stroke_max_m", 0.0, "soft stroke limit: neutral and disarmed above (default: 5 % of the stroke "
           "inside stroke_max_m)", "m", derived="5 % of the stroke inside stroke_max_m"),
        _f("pressure_min_Pa", 0.0, "chamber pressure limit: neutral and disarmed below (default: the plant file's "
           "Pr_Pa)", "Pa", derived="the plant file's Pr_Pa"),
        _f("pressure_max_Pa", 0.0, "chamber pressure limit: neutral and disarmed above (default: the plant file's "
           "Ps_Pa)", "Pa", derived="the plant file's Ps_Pa"),
        _positive("status_period_s", 1.0, "plant_status publication period", "s"),
        Spec("machine_check", STR, "", "realtime: the machine check this run is made on (JSON of ehs-ros "
             "check-realtime; ehs-ros run sets it), kept in plant_settings and so in the bag; '' = none"),
        common["timing"], common["executor"], common["autostart"], common["realtime_priority"],
        common["cpu_wakeup_latency_us"],
    ]


def stale_timeout_default_s(tau_s: float) -> float:
    """The plant's default stale timeout [s]: DEFAULT_STALE_PERIODS periods, at least
    STALE_TIMEOUT_MIN_S."""
    return max(DEFAULT_STALE_PERIODS * tau_s, STALE_TIMEOUT_MIN_S)


def stale_ramp_V_per_s(valve_limit_V: float, valve_bandwidth_hz: float, slew_rate_V_per_s: float) -> float:
    """The ramp to neutral after the stale timeout [V/s]: full scale in one period of the
    valve's bandwidth, no faster than the slew limit (0: none); 0 (a step) without a bandwidth."""
    rate = valve_limit_V * valve_bandwidth_hz
    return min(rate, slew_rate_V_per_s) if rate and slew_rate_V_per_s else rate


def plant_derived_defaults(plant: Any, backend: str, tau_s: float) -> dict[str, Any]:
    """The derived defaults of the plant's parameters for this plant file (PlantParameters),
    backend and period: what the node declares when they are not given."""
    from ..loop.supervisor import config_for_plant, default_neutral_ramp_V_per_s

    p1, p2 = plant.initial_pressures()
    values = {name: float(getattr(plant, name)) for name in PLANT_OVERRIDES if name not in ("P1_0_Pa", "P2_0_Pa")}
    values.update(P1_0_Pa=float(p1), P2_0_Pa=float(p2), auto_arm=backend == "sim",
                  stale_timeout_s=stale_timeout_default_s(tau_s),
                  neutral_ramp_V_per_s=round(default_neutral_ramp_V_per_s(plant), 1))
    limits = config_for_plant(plant)
    values.update(soft_stroke_min_m=limits.soft_stroke_min_m, soft_stroke_max_m=limits.soft_stroke_max_m,
                  pressure_min_Pa=limits.pressure_min_Pa, pressure_max_Pa=limits.pressure_max_Pa)
    return values


# ====================================================================== recorder
def recorder_specs(topic_names: Sequence[str] = ()) -> list[Spec]:
    return [
        Spec("output_dir", STR, "", "bag directory to create (default: bags/<YYYY_MM_DD-HH_MM_SS> at start; in a "
             "namespace bags/<namespace>_<YYYY_MM_DD-HH_MM_SS>, e.g. bags/rig1_..., so rigs side by side differ)",
             derived="bags/<start time>"),
        Spec("topics", STR_LIST, list(topic_names), "topics to record (default: every topic of topics.yaml but the "
             "recorder's own progress topic)", derived="every topic of topics.yaml"),
        Spec("max_bag_size_bytes", INT, 0, "split the bag at this size; 0 = no split by size", "B", minimum=0),
        _non_negative("max_bag_duration_s", 0.0, "split the bag after this long; 0 = no split by time", "s"),
        _positive("discovery_period_s", 0.5, "look for the publishers of topics not yet seen this often", "s"),
        Spec("executor", STR, "events", "rclpy executor: events (EventsExecutor) or single_threaded",
             choices=EXECUTORS),
        Spec("queue_depth", INT, 0, "subscription queue depth; 0 = the depth of topics.yaml (may only deepen it)",
             minimum=0),
        _non_negative("drain_timeout_s", 5.0, "at stop: wait this long for the messages still in flight", "s"),
        Spec("realtime_priority", INT, 0, "SCHED_FIFO priority 1..99 of the recorder; 0 = normal scheduling",
             minimum=0, maximum=99),
    ]


# ====================================================================== replay
def replay_specs() -> list[Spec]:
    return [
        Spec("bag", STR, "", "bag directory or .mcap/.db3 file (required)"),
        _non_negative("rate", 1.0, "playback rate factor; 0 = as fast as possible (settable: set_rate)",
                      read_only=False),
        Spec("loop", BOOL, False, "play again at the end"),
        _non_negative("start_offset_s", 0.0, "bag seconds skipped from the first message", "s", maximum=MAX_BAG_SPAN_S),
        _non_negative("duration_s", 0.0, "bag seconds played; 0 = to the end", "s", maximum=MAX_BAG_SPAN_S),
        _non_negative("delay_s", 0.0, "wall seconds to wait before playing", "s", maximum=MAX_BAG_SPAN_S),
        Spec("topics", STR_LIST, [], "topics to play; [] = all"),
        Spec("topics_regex", STR, "", "also play topics matching this regex; '' = none"),
        Spec("exclude_topics", STR_LIST, [], "topics not to play"),
        Spec("exclude_regex", STR, "", "do not play topics matching this regex; '' = none"),
        _non_negative("clock", 0.0, "publish /clock at this rate with the bag time; 0 = off", "Hz"),
        Spec("start_paused", BOOL, False, "start paused"),
        Spec("qos_profile_overrides_path", STR, "", "rosbag2 QoS overrides YAML; '' = none"),
        Spec("namespace", STR, "", "play only the ehs_ros loop of this namespace (e.g. /rig1); '' = every topic"),
        Spec("best_effort", BOOL, False, "play the readable part of a damaged bag"),
        Spec("strict", BOOL, False, "any message not delivered (not played, not acknowledged, published "
             "with no subscriber matched) is an error: exit 1"),
        Spec("quiet", BOOL, False, "no progress lines"),
        Spec("realtime_priority", INT, DEFAULT_REALTIME_PRIORITY,
             "SCHED_FIFO priority 1..99 of the player thread when rate > 0; 0 = normal scheduling",
             minimum=0, maximum=99),
        _non_negative("wait_for_all_acked_s", 5.0, "at the end, wait at most this long for every subscriber to "
                      "acknowledge the reliable messages; 0 = no wait", "s"),
        _non_negative("seek_s", 0.0, "set to seek: seconds after the bag's first message (settable)", "s",
                      maximum=MAX_BAG_SPAN_S, read_only=False),
    ]


# ====================================================================== defaults and files
def default_values(node: str) -> dict[str, Any]:
    """Every parameter of ``node`` with the value the node declares when started without
    parameters (derived defaults computed for the default plant file, backend and period)."""
    if node == "controller":
        from ..laws import get_law
        from .controller import default_gains

        gains = default_gains()
        values = {s.name: s.default for s in controller_specs(gains)}
        values["u_max_V"] = float(get_law(values["law"]).output_bound(dict(gains[values["law"]])))
        return values
    if node == "plant":
        from ..backends import backend_names
        from ..model import PlantParameters

        values = {s.name: s.default for s in plant_specs(backend_names())}
        values.update(plant_derived_defaults(PlantParameters.from_yaml(values["parameters_file"]), values["backend"],
                                             values["tau_s"]))
        return values
    if node == "recorder":
        from .. import topics

        values = {s.name: s.default for s in recorder_specs(recorder_default_topics(topics.load_config()))}
        del values["output_dir"]     # the time of the start
        del values["topics"]         # topics.yaml's (a file pinning them would pin the names)
        return values
    if node == "replay":
        return {s.name: s.default for s in replay_specs()}
    raise KeyError(node)


def default_bag_dir(namespace: str, when: time.struct_time | None = None) -> str:
    """The recorder's default ``output_dir``: ``bags/<YYYY_MM_DD-HH_MM_SS>`` (local time), and in a
    namespace ``bags/<namespace>_<...>`` (``/lab/rig1`` -> ``bags/lab_rig1_...``): two rigs
    started in the same second from one directory (two launches) get a bag each, not one
    refused for an existing directory."""
    stamp = time.strftime("%Y_%m_%d-%H_%M_%S", time.localtime() if when is None else when)
    prefix = "_".join(token for token in namespace.split("/") if token)
    return f"bags/{prefix}_{stamp}" if prefix else f"bags/{stamp}"


def recorder_default_topics(config: Any) -> list[str]:
    """Every topic of topics.yaml but the recorder's own progress topic."""
    own = config.topic("recorder_progress").name
    return [name for name in config.names() if name != own]


def specs_of(node: str) -> list[Spec]:
    if node == "controller":
        from .controller import default_gains

        return controller_specs(default_gains())
    if node == "plant":
        from ..backends import backend_names

        return plant_specs(backend_names())
    if node == "recorder":
        from .. import topics

        return recorder_specs(recorder_default_topics(topics.load_config()))
    if node == "replay":
        return replay_specs()
    raise KeyError(node)


NODES = ("plant", "controller", "recorder", "replay")
#: The commands the generated files' headers give, from the repository's root after
#: ``bash scripts/setup`` (or the first ``bash scripts/run`` / ``bash scripts/test``), which
#: creates ``.venv`` with the nodes' console scripts (pyproject.toml's [project.scripts]).
NODE_COMMAND = ".venv/bin/ehs-{node} --ros-args --params-file msgs_config/{node}.params.yaml"
REGENERATE_COMMAND = ".venv/bin/python -m ehs_ros.nodes.parameters --write"
HEADER = """\
# ROS 2 parameters of the {node} node (ehs_ros.nodes.{node}), usable (after bash scripts/setup) as
#   """ + NODE_COMMAND + """
# GENERATED from ehs_ros/nodes/parameters.py (""" + REGENERATE_COMMAND + """); do not edit.
# Every value is the node's default. "settable": may be changed while the node runs (ros2 param
# set); every other parameter is read-only. SI units; each comment says what is allowed.
"""


def _yaml_scalar(value: Any) -> str:
    import yaml

    if isinstance(value, float) and math.isinf(value):
        return ".inf" if value > 0 else "-.inf"
    if isinstance(value, float):
        text = repr(value)                   # shortest round-trip form, '.0' or '.N' always there:
        mantissa, e, exponent = text.partition("e")
        if "." not in mantissa:              # YAML 1.1 (PyYAML) reads 1e-05 as a string
            mantissa += ".0"
        return mantissa + e + exponent
    return yaml.safe_dump(value, default_flow_style=True, width=1 << 20).strip().removesuffix("\n...").strip()


def render_params_yaml(node: str) -> str:
    """The text of msgs_config/<node>.params.yaml."""
    specs = specs_of(node)
    values = default_values(node)
    lines = [HEADER.format(node=node).rstrip("\n"), f"{node}:", "  ros__parameters:"]
    opened: list[str] = []
    for spec in specs:
        head, _, leaf = spec.name.rpartition(".")
        groups = head.split(".") if head else []
        while opened and opened != groups[:len(opened)]:
            opened.pop()
        while len(opened) < len(groups):
            lines.append(f"{'  ' * (2 + len(opened))}{groups[len(opened)]}:")
            opened.append(groups[len(opened)])
        indent = "  " * (2 + len(groups))
        flag = "" if spec.read_only else ", settable"
        comment = f"{spec.description}; {spec.allowed()}{flag}".replace("\n", " ")
        if spec.name not in values:
            lines.append(f"{indent}# {leaf}: (not written: {spec.derived}) # {comment}")
            continue
        lines.append(f"{indent}{leaf}: {_yaml_scalar(values[spec.name])}  # {comment}")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """``--write``: regenerate msgs_config/*.params.yaml; ``--check``: exit 1 if one differs."""
    from ..config import config_dir

    args = list(sys.argv[1:] if argv is None else argv)
    stale = []
    for node in NODES:
        path = config_dir() / f"{node}.params.yaml"
        text = render_params_yaml(node)
        current = path.read_text(encoding="utf-8") if path.is_file() else ""
        if current != text:
            stale.append(path)
            if "--write" in args:
                path.write_text(text, encoding="utf-8")
    for path in stale:
        print(f"{'wrote' if '--write' in args else 'differs from the parameter tables'}: {path}")
    return 1 if stale and "--write" not in args else 0


if __name__ == "__main__":
    sys.exit(main())
