"""The /diagnostics reports of the plant and the controller, ROS-free.

The nodes publish ``diagnostic_msgs/msg/DiagnosticArray`` on ``/diagnostics`` about once a
second (docs/loop_protocol.md, "/diagnostics"), so standard monitors (rqt_robot_monitor,
diagnostic_aggregator) see the loop. Each report is a pure function of the node's status
JSON (the ``plant_status`` / ``controller_status`` it publishes) and of the status at the
previous report (counters that grew since then, and the rates):

- :func:`plant_diagnostic`, :func:`controller_diagnostic` -> :class:`Diagnostic` (level,
  message, key/value pairs, name, hardware_id); the node only copies it into the message.

Levels (``diagnostic_msgs/DiagnosticStatus``: OK 0, WARN 1, ERROR 2), the worst rule wins and
every rule that applies is named in the message:

- ERROR: a fault that stopped the loop; a latched e-stop; the bench connection lost; the
  sensors invalid; a configure that failed (the node stays unconfigured).
- WARN: the node is not active (unconfigured, inactive) or the plant is disarmed while active;
  since the previous report: deadlines missed, watchdog trips (valve neutral for want of a
  fresh command), stale or foreign commands refused, samples withheld, late samples, resent
  lockstep samples; a transition refused.
- OK otherwise (running, or done).

Values are text (``DiagnosticStatus.values``); a rate is there only once it has a value: the
measured ``sample_rate_hz`` / ``step_rate_hz`` from a node's second report on (the first has
no interval to measure over), the configured ``rate_hz`` once the period is known.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Mapping

OK = 0
WARN = 1
ERROR = 2
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR"}
#: Lifecycle states in which a node does its work.
RUNNING_STATES = ("active",)


@dataclass(frozen=True)
class Diagnostic:
    """One DiagnosticStatus: ``values`` are key -> text (DiagnosticStatus.values are strings)."""

    level: int
    message: str
    name: str
    hardware_id: str
    values: dict[str, str] = field(default_factory=dict)

    @property
    def level_name(self) -> str:
        return LEVEL_NAMES[self.level]


def _text(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else repr(value)
    return str(value)


def _get(status: Mapping[str, Any] | None, *path: str, default: Any = None) -> Any:
    value: Any = status
    for key in path:
        if not isinstance(value, Mapping) or key not in value:
            return default
        value = value[key]
    return value


def _grew(status: Mapping[str, Any], previous: Mapping[str, Any] | None, *path: str) -> int:
    """How much the counter at ``path`` grew since ``previous`` (all of it without one)."""
    now = _get(status, *path, default=0) or 0
    before = _get(previous, *path, default=0) or 0 if previous is not None else 0
    return max(int(now) - int(before), 0)


def _rate(status: Mapping[str, Any], previous: Mapping[str, Any] | None, elapsed_s: float, *path: str) -> float | None:
    if previous is None or not elapsed_s > 0:
        return None
    return _grew(status, previous, *path) / elapsed_s


class _Rules:
    """Collects (level, reason) pairs; the worst level wins, every reason is kept."""

    def __init__(self) -> None:
        self.level = OK
        self.reasons: list[str] = []

    def add(self, level: int, reason: str) -> None:
        self.level = max(self.level, level)
        self.reasons.append(reason)

    def message(self, ok_text: str) -> str:
        return "; ".join(self.reasons) if self.reasons else ok_text


def _lifecycle_rules(rules: _Rules, status: Mapping[str, Any], previous: Mapping[str, Any] | None) -> str:
    state = str(_get(status, "lifecycle", "state", default="unknown"))
    error = _get(status, "lifecycle", "error")
    if error and state == "unconfigured":
        rules.add(ERROR, f"unconfigured: {error}")
    elif error and error != _get(previous, "lifecycle", "error"):
        rules.add(WARN, f"transition refused: {error}")
    elif state not in RUNNING_STATES and state != "finalized":
        rules.add(WARN, f"not active (lifecycle state {state})")
    return state


def plant_diagnostic(status: Mapping[str, Any], previous: Mapping[str, Any] | None = None,
                     elapsed_s: float = 0.0, *, rate_hz: float | None = None,
                     rig: str | None = None) -> Diagnostic:
    """The plant's report from its ``plant_status`` (``previous``: the status at the previous
    report, ``elapsed_s`` [s] before this one; ``rate_hz``: the configured sample rate;
    ``rig``: the device's address, e.g. ``10.0.0.5:502``, in the hardware_id)."""
    rules = _Rules()
    lifecycle = _lifecycle_rules(rules, status, previous)
    loop = _get(status, "state")
    mode = _get(status, "mode")
    supervisor = _get(status, "supervisor", "state")
    backend = _get(status, "backend", default={}) or {}
    connected = backend.get("connected", True) if isinstance(backend, Mapping) else True
    last_event = _get(status, "supervisor", "last_event") or {}
    last_text = ""
    if isinstance(last_event, Mapping) and last_event.get("event"):
        last_text = str(last_event["event"]) + (f" ({last_event['detail']})" if last_event.get("detail") else "")
    realtime = mode == "realtime"
    misses = _get(status, "realtime", "missed_deadlines", default=0) if realtime else 0
    watchdog = _get(status, "supervisor", "counters", "watchdog_neutral", default=0)
    if loop == "fault":
        rules.add(ERROR, "fault: the loop stopped (valve neutral)")
    if supervisor == "estop":
        rules.add(ERROR, "e-stop latched (valve neutral until ~/reset)")
    if supervisor == "fault":
        rules.add(ERROR, "bench fault latched (valve neutral until the bit clears and ~/reset)")
    if not connected:
        rules.add(ERROR, f"bench connection lost ({backend.get('last_error') or 'no reply'})")
    if _get(status, "sensors_valid") is False:
        rules.add(ERROR, "sensor fault: samples withheld, disarmed")
    if lifecycle == "active" and supervisor == "disarmed" and loop in ("starting", "running"):
        rules.add(WARN, "disarmed (valve neutral; ~/arm arms)")
    grew = {
        "deadlines missed": _grew(status, previous, "realtime", "missed_deadlines") if realtime else 0,
        "watchdog trips (valve neutral without a fresh command)":
            _grew(status, previous, "supervisor", "counters", "watchdog_neutral"),
        "stale commands dropped": _grew(status, previous, "supervisor", "counters", "dropped_stale"),
        "commands without the pairing token refused": _grew(status, previous, "supervisor", "counters",
                                                            "refused_token"),
        "second publishers on the command topic": _grew(status, previous, "supervisor", "counters",
                                                        "second_publisher"),
        "samples withheld": _grew(status, previous, "withheld_samples"),
        "lockstep samples resent": _grew(status, previous, "lockstep", "resends"),
    }
    for what, count in grew.items():
        if count:
            rules.add(WARN, f"{count} {what} since the last report")
    connection = backend.get("connection") if isinstance(backend, Mapping) else None
    values = {
        "lifecycle_state": lifecycle, "loop_state": loop, "mode": mode,
        "armed": supervisor == "armed", "supervisor_state": supervisor,
        "paired_controller": _get(status, "supervisor", "paired_controller"),
        "samples": _get(status, "samples"), "rate_hz": rate_hz,
        "sample_rate_hz": _rate(status, previous, elapsed_s, "samples"),
        "deadline_misses": misses, "watchdog_trips": watchdog,
        "stale_commands_dropped": _get(status, "supervisor", "counters", "dropped_stale", default=0),
        "refused_commands": _get(status, "supervisor", "counters", "refused_token", default=0),
        "withheld_samples": _get(status, "withheld_samples", default=0),
        "connection": connection if connection is not None else ("connected" if connected else "lost"),
        "last_safety_event": last_text, "valve_command_V": _get(status, "valve_command_V"),
        "backend": backend.get("backend") if isinstance(backend, Mapping) else None,
        "backend_state": backend.get("state") if isinstance(backend, Mapping) else None,
    }
    if mode == "lockstep":
        values["resends"] = _get(status, "lockstep", "resends", default=0)
    _omit_unmeasured(values, "rate_hz", "sample_rate_hz")
    ok_text = {"done": "done", "stopped": "stopped", "starting": "starting (waiting for the subscribers)"}.get(
        str(loop), f"running ({'armed' if supervisor == 'armed' else supervisor})")
    return Diagnostic(rules.level, rules.message(ok_text), f"{_node(status, 'plant')}: loop",
                      hardware_id(status, rig), {k: _text(v) for k, v in values.items()})


def controller_diagnostic(status: Mapping[str, Any], previous: Mapping[str, Any] | None = None,
                          elapsed_s: float = 0.0, *, rate_hz: float | None = None,
                          plant: str | None = None, law: str | None = None) -> Diagnostic:
    """The controller's report from its ``controller_status`` (``plant``: the backend of the
    plant it controls, from the plant's settings, None before they came)."""
    rules = _Rules()
    lifecycle = _lifecycle_rules(rules, status, previous)
    mode = _get(status, "mode")
    realtime = mode == "realtime"
    grew = {
        "deadlines missed": _grew(status, previous, "missed_deadlines") if realtime else 0,
        "late samples waited for": _grew(status, previous, "late_samples") if realtime else 0,
        "ticks without a new sample": _grew(status, previous, "stale_ticks") if realtime else 0,
    }
    for what, count in grew.items():
        if count:
            rules.add(WARN, f"{count} {what} since the last report")
    steps_rate = _rate(status, previous, elapsed_s, "steps")
    values = {
        "lifecycle_state": lifecycle, "mode": mode, "law": law, "steps": _get(status, "steps"),
        "rate_hz": rate_hz, "step_rate_hz": steps_rate,
        "deadline_misses": _get(status, "missed_deadlines", default=0) if realtime else 0,
        "late_samples": _get(status, "late_samples", default=0) if realtime else 0,
        "stale_ticks": _get(status, "stale_ticks", default=0) if realtime else 0,
        "repeated_stamps": _get(status, "repeated"), "restarts": _get(status, "restarts"),
        "settings_revision": _get(status, "settings_revision"), "plant": plant,
        "connection": "plant seen" if plant else "no plant yet",
    }
    _omit_unmeasured(values, "rate_hz", "step_rate_hz")
    ok_text = f"running ({law})" if law else "running"
    return Diagnostic(rules.level, rules.message(ok_text), f"{_node(status, 'controller')}: loop",
                      f"plant:{plant}" if plant else "plant:none", {k: _text(v) for k, v in values.items()})


def _omit_unmeasured(values: dict[str, Any], *keys: str) -> None:
    """Drop the rates that have no value yet (the measured one in a node's first report: no
    interval to measure over; the configured one before the period is known): a monitor then
    sees no key rather than an empty, unplottable string."""
    for key in keys:
        if values.get(key) is None:
            values.pop(key, None)


def _node(status: Mapping[str, Any], default: str) -> str:
    return str(_get(status, "node", default=default)).lstrip("/") or default


def hardware_id(status: Mapping[str, Any], rig: str | None = None) -> str:
    """``<backend>`` and the rig's address where it has one (``modbus:10.0.0.5:502``)."""
    backend = _get(status, "backend", default={}) or {}
    name = str(backend.get("backend") or "unknown") if isinstance(backend, Mapping) else "unknown"
    return f"{name}:{rig}" if rig else name
