"""Parameter and stamp helpers shared by the nodes (the process harness: ehs_ros.nodes._spin).

Every numeric parameter is declared with dynamic typing so that ``-p rate_hz:=1000`` (an
integer on the command line) and ``-p rate_hz:=1000.0`` mean the same; the value is checked
here instead, with an error that names the parameter, the value and what is allowed.
A parameter declared with default ``None`` is *not set* unless given (an optional override).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from ..config import ConfigError, config_path
from ..control import period_ns

NS_PER_S = 1_000_000_000
DEFAULT_RATE_HZ = 1000.0
MODES = ("lockstep", "realtime")
TIMINGS = ("thread", "ros_timer")
EXECUTORS = ("events", "single_threaded")
#: SCHED_FIFO priority of a node's threads in realtime mode (as ros2_control's controller
#: manager uses); 0 turns it off. Lockstep never changes the scheduling.
DEFAULT_REALTIME_PRIORITY = 50


# ------------------------------------------------------------------ declaring
def declare(node: Any, name: str, default: Any, description: str, *, read_only: bool = False) -> Any:
    """Declare a dynamically typed parameter and return its value (None if not set)."""
    from rcl_interfaces.msg import ParameterDescriptor

    if node.has_parameter(name):          # a managed node configured again (after cleanup)
        return node.get_parameter(name).value
    descriptor = ParameterDescriptor(description=description, dynamic_typing=True, read_only=read_only)
    return node.declare_parameter(name, default, descriptor).value


# ------------------------------------------------------------------ checking
def as_float(name: str, value: Any, *, minimum: float | None = None, strict: bool = False,
             unit: str = "") -> float:
    """``value`` as a finite float; ``minimum`` with ``strict`` means > minimum, else >=."""
    suffix = f" [{unit}]" if unit else ""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"parameter {name}={value!r}: must be a number{suffix}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"parameter {name}={value!r}: must be finite{suffix}")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise ConfigError(f"parameter {name}={value!r}: must be {'>' if strict else '>='} {minimum:g}{suffix}")
    return value


def optional_float(name: str, value: Any, *, minimum: float | None = None, strict: bool = False,
                   unit: str = "") -> float | None:
    """None (parameter not set) or :func:`as_float`."""
    return None if value is None else as_float(name, value, minimum=minimum, strict=strict, unit=unit)


def as_int(name: str, value: Any, *, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"parameter {name}={value!r}: must be an integer")
    if minimum is not None and value < minimum:
        raise ConfigError(f"parameter {name}={value!r}: must be >= {minimum}")
    return value


def as_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"parameter {name}={value!r}: must be true or false")
    return value


def as_choice(name: str, value: Any, allowed: Iterable[str]) -> str:
    allowed = list(allowed)
    if not isinstance(value, str) or value not in allowed:
        raise ConfigError(f"parameter {name}={value!r} unknown; allowed: {', '.join(allowed)}")
    return value


def as_file(name: str, value: Any) -> str:
    """A config file given as a path or as a name inside msgs_config/; returns the path."""
    if not isinstance(value, str) or not value:
        raise ConfigError(f"parameter {name}={value!r}: must be a file path or a file name in msgs_config/")
    try:
        return str(config_path(value))
    except ConfigError as exc:
        raise ConfigError(f"parameter {name}: {exc}") from None


def control_period(rate_hz: Any, tau_s: Any) -> tuple[float, int]:
    """(tau_s, tau_ns) from the ``rate_hz`` / ``tau_s`` parameters (either, or both if they
    agree; neither: 1 kHz). The period must be a whole number of nanoseconds."""
    rate = None if rate_hz is None else as_float("rate_hz", rate_hz, minimum=0.0, strict=True, unit="Hz")
    tau = None if tau_s is None else as_float("tau_s", tau_s, minimum=0.0, strict=True, unit="s")
    if tau is None:
        tau = 1.0 / (DEFAULT_RATE_HZ if rate is None else rate)
    elif rate is not None and abs(rate * tau - 1.0) > 1e-9:
        raise ConfigError(
            f"parameters rate_hz={rate!r} and tau_s={tau!r} disagree (rate_hz*tau_s = {rate * tau!r}); "
            "give one of them, or both with rate_hz = 1/tau_s")
    try:
        ns = period_ns(tau)
    except ConfigError as exc:
        source = "tau_s" if tau_s is not None else "rate_hz"
        raise ConfigError(f"parameter {source}: {exc} (1/rate_hz must be a whole number of ns)") from None
    return tau, ns


#: Parameters rclpy itself declares or reads (never reported as unknown).
RCLPY_PARAMETERS = ("use_sim_time", "start_type_description_service")


def unknown_parameters(node: Any) -> list[str]:
    """Names given to the node (command line, params file) that it never declared, e.g. a
    misspelt or retired parameter, which rclpy would otherwise ignore without a word."""
    overrides = getattr(node, "_parameter_overrides", None) or {}
    return sorted(name for name in overrides
                  if not node.has_parameter(name) and name not in RCLPY_PARAMETERS
                  and not name.startswith("qos_overrides."))


def warn_unknown_parameters(node: Any) -> None:
    """Log one warning naming the parameters the node does not know (not an error: a params
    file shared by several nodes may carry another node's parameters)."""
    unknown = unknown_parameters(node)
    if unknown:
        node.get_logger().warning(f"ignoring parameter(s) this node does not have: {', '.join(unknown)}")


def fully_qualified_name(node: Any) -> str:
    """``/namespace/name`` of an rclpy node."""
    return f"{node.get_namespace().rstrip('/')}/{node.get_name()}"


# ------------------------------------------------------------------ stamps
def stamp_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return stamp.sec * NS_PER_S + stamp.nanosec


def set_stamp(stamp: Any, t_ns: int) -> None:
    """Write integer nanoseconds into a builtin_interfaces/Time in place."""
    sec, nanosec = divmod(t_ns, NS_PER_S)
    stamp.sec = sec
    stamp.nanosec = nanosec
