"""Parameter and stamp helpers shared by the nodes (the process harness: ehs_ros.nodes._spin).

:class:`NodeParameters` declares a node's parameters from their specs
(:mod:`ehs_ros.nodes.parameters`, checked by :mod:`ehs_ros.validation`):

- statically typed, each with a concrete default (never "not set"), its description, its
  range (``FloatingPointRange`` / ``IntegerRange``), what is allowed in words
  (``additional_constraints``: the choices of an enumeration, a cross-parameter rule) and
  ``read_only`` where a change at run time makes no sense;
- the value a user gives (command line, params file) is checked before it is declared: a bad
  one ends the start with one line ``parameter <name>=<value>: must be ...`` (exit 2);
- an integer given for a floating-point parameter (``-p rate_hz:=1000``, ``ros2 param set
  /controller levant.alpha 50``) is taken as that float, at start and at run time (a
  pre-set callback); every other type mismatch is refused;
- at run time every value is checked again (rclpy refuses one outside the descriptor's range
  or of another type; the node's on-set callback refuses the rest with the same message as at
  start);
- a key given to the node that it does not declare (a typo, a retired parameter) is refused
  at start, naming the key and listing the known ones.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from ..config import ConfigError, config_path
from ..validation import BOOL, FLOAT, INT, STR, STR_LIST, ControlPeriod, Spec, by_name, check_period
from .parameters import (DEFAULT_REALTIME_PRIORITY, EXECUTORS, MODES, RCLPY_PARAMETERS,  # noqa: F401 - re-exported
                         TIMINGS)

NS_PER_S = 1_000_000_000
_UNSET: Any = object()


# ------------------------------------------------------------------ declaring
def descriptor(spec: Spec) -> Any:
    """The rcl_interfaces/ParameterDescriptor of ``spec``."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

    types = {BOOL: ParameterType.PARAMETER_BOOL, INT: ParameterType.PARAMETER_INTEGER,
             FLOAT: ParameterType.PARAMETER_DOUBLE, STR: ParameterType.PARAMETER_STRING,
             STR_LIST: ParameterType.PARAMETER_STRING_ARRAY}
    unit = f" [{spec.unit}]" if spec.unit else ""
    d = ParameterDescriptor(name=spec.name, type=types[spec.kind], description=spec.description + unit,
                            additional_constraints=spec.allowed(), read_only=spec.read_only)
    if spec.kind == FLOAT and (spec.minimum is not None or spec.maximum is not None):
        # Ranges are inclusive; a strict bound (> 0) is refused by the node's own check.
        d.floating_point_range = [FloatingPointRange(
            from_value=-math.inf if spec.minimum is None else float(spec.minimum),
            to_value=math.inf if spec.maximum is None else float(spec.maximum), step=0.0)]
    if spec.kind == INT and (spec.minimum is not None or spec.maximum is not None):
        d.integer_range = [IntegerRange(from_value=-2**63 if spec.minimum is None else int(spec.minimum),
                                        to_value=2**63 - 1 if spec.maximum is None else int(spec.maximum), step=1)]
    return d


def given_value(parameter: Any) -> Any:
    """The Python value of an rclpy Parameter override (an empty list given as ``[]`` is
    parsed by rcl as 'not set': it is the empty list)."""
    from rclpy.parameter import Parameter

    if parameter.type_ == Parameter.Type.NOT_SET:
        return None
    return parameter.value


@dataclass(frozen=True)
class NodeHost:
    """What the process a node runs in tells the node when it makes it (the ``process=``
    argument of the node classes).

    ``owned``: the process is the node's own (its entry point: ``ehs-plant``, ``python -m
    ehs_ros.nodes.controller``, ...): the node may set what is process-wide, such as SCHED_FIFO
    for every thread (:func:`ehs_ros.nodes._realtime.set_realtime_priority`). A node made by
    another program (the composed loop, a test, an application) does not own its process and
    leaves it as it is.

    ``companion_keys`` / ``companion_prefixes``: the parameter keys the other nodes of this
    process declare (ehs_ros.nodes.composed: a global ``-p`` reaches plant, controller and
    recorder alike). Not "unknown" to this node; a key no node of the process has still is.
    """

    owned: bool = False
    companion_keys: frozenset[str] = frozenset()
    companion_prefixes: tuple[str, ...] = ()


#: A node alone in its own process (the nodes' entry points).
OWN_PROCESS = NodeHost(owned=True)
#: A node made inside a process it does not own, without companions (the default).
EMBEDDED = NodeHost()


class NodeParameters:
    """The parameters of one rclpy node, declared from their specs (see the module docstring).

    ``declare(name, default)`` declares one (``default`` overrides the spec's default, for a
    derived default) and returns its checked value; call :meth:`finish` once all are
    declared (refuses unknown keys, installs the run-time checks)."""

    def __init__(self, node: Any, specs: Sequence[Spec], process: NodeHost = EMBEDDED) -> None:
        self.node = node
        self.specs = by_name(specs)
        self.process = process
        self.overrides: dict[str, Any] = dict(getattr(node, "_parameter_overrides", None) or {})
        self.values: dict[str, Any] = {}
        self._derived: dict[str, Any] = {}      # derived defaults declared: name -> value
        previous = getattr(node, "_ehs_node_parameters", None)
        if previous is not None:            # configured again: one set of callbacks only
            node.remove_pre_set_parameters_callback(previous._coerce)
            if previous._finished:
                node.remove_on_set_parameters_callback(previous._on_set)
        node._ehs_node_parameters = self
        self._finished = False
        node.add_pre_set_parameters_callback(self._coerce)

    def given(self, name: str) -> bool:
        """True if the user gave ``name`` (command line or params file)."""
        return name in self.overrides

    def given_raw(self, name: str) -> Any:
        """The value the user gave for ``name`` (unchecked), None if not given."""
        return given_value(self.overrides[name]) if name in self.overrides else None

    def add(self, specs: Sequence[Spec]) -> None:
        """More specs (e.g. a backend's options, known once the backend is)."""
        for spec in specs:              # (configured again: the same names, replaced)
            self.specs[spec.name] = spec

    def check(self, name: str, value: Any) -> Any:
        spec = self.specs[name]
        if value is None and spec.kind == STR_LIST:
            value = []
        return spec.check(value, f"parameter {name}")

    def declare(self, name: str, default: Any = _UNSET) -> Any:
        """Declare ``name`` with the value given by the user, else ``default`` (else the
        spec's), checked; returns it."""
        spec = self.specs[name]
        if self.node.has_parameter(name):   # declared before (a managed node: at construction)
            value = self.check(name, self.node.get_parameter(name).value)
            if (default is not _UNSET and not spec.read_only and name not in self.overrides
                    and self._derived.get(name, _UNSET) == value):
                # a derived default nobody set since: derived again from the values in use now
                # (the controller's u_max_V after a `ros2 param set law` before configure)
                fresh = self.check(name, default)
                if fresh != value:
                    from rclpy.parameter import Parameter

                    self.node.set_parameters([Parameter(name, value=fresh)])
                    value = self._derived[name] = fresh
            self.values[name] = value
            return value
        if name in self.overrides:
            value = self.check(name, given_value(self.overrides[name]))
        else:
            value = self.check(name, spec.default if default is _UNSET else default)
            if default is not _UNSET:
                self._derived[name] = value
        self._declare(spec, value)
        self.values[name] = value
        return value

    def declare_all(self, names: Sequence[str] | None = None) -> dict[str, Any]:
        """Declare these (default: every spec not declared yet) with their spec defaults."""
        for name in (names if names is not None else [n for n in self.specs if n not in self.values]):
            self.declare(name)
        return {n: self.values[n] for n in (names if names is not None else self.specs)}

    def _declare(self, spec: Spec, value: Any) -> None:
        from rclpy.parameter import Parameter

        d = descriptor(spec)
        if spec.kind == STR_LIST and not value:
            # rclpy infers 'byte array' from [], and has no typed empty default: declare the
            # type, then set the empty list (before read_only applies).
            read_only = d.read_only
            d.read_only = False
            self.node.declare_parameter(spec.name, Parameter.Type.STRING_ARRAY, d, ignore_override=True)
            self.node.set_parameters([Parameter(spec.name, Parameter.Type.STRING_ARRAY, [])])
            self.node.describe_parameter(spec.name).read_only = read_only
            return
        self.node.declare_parameter(spec.name, value, d, ignore_override=True)

    def unknown(self) -> list[str]:
        return sorted(name for name in self.overrides
                      if not self.node.has_parameter(name) and name not in RCLPY_PARAMETERS
                      and not name.startswith("qos_overrides.") and name not in self.process.companion_keys
                      and not name.startswith(self.process.companion_prefixes))

    def finish(self) -> None:
        """Refuse the keys the node does not know; check every run-time change."""
        unknown = self.unknown()
        if unknown:
            known = sorted(set(self.values) | set(RCLPY_PARAMETERS))
            raise ConfigError(
                f"parameter {unknown[0]}: node {fully_qualified_name(self.node)} has no such parameter"
                + (f" (nor {', '.join(unknown[1:])})" if unknown[1:] else "") + f"; known: {', '.join(known)}")
        # Added (again) last: rclpy calls the last added callback first, so every value is
        # checked here before a node's own callback (added at configure) sees it.
        if self._finished:
            self.node.remove_on_set_parameters_callback(self._on_set)
        self.node.add_on_set_parameters_callback(self._on_set)
        self._finished = True

    # -- run time ------------------------------------------------------------------------------
    def _coerce(self, parameters: list[Any]) -> list[Any]:
        """Pre-set: an integer for a floating-point parameter is that float."""
        from rclpy.parameter import Parameter

        out = []
        for p in parameters:
            spec = self.specs.get(p.name)
            if spec is not None and spec.kind == FLOAT and p.type_ == Parameter.Type.INTEGER:
                p = Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
            out.append(p)
        return out

    def _on_set(self, parameters: list[Any]) -> Any:
        from rcl_interfaces.msg import SetParametersResult

        for p in parameters:
            if p.name in self.specs:
                try:
                    self.check(p.name, given_value(p))
                except ConfigError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)


def declare_period(params: NodeParameters) -> ControlPeriod:
    """Declare ``tau_s`` and its alias ``rate_hz`` with the one period in use (given as
    either, or both if they agree; neither: the spec's default), checked once here."""
    tau, rate = params.given_raw("tau_s"), params.given_raw("rate_hz")
    if tau is None and rate is None:
        tau = params.specs["tau_s"].default
    period = check_period(tau, rate, tau_name="parameter tau_s", rate_name="parameter rate_hz")
    params.declare("tau_s", period.tau_s)
    params.declare("rate_hz", period.rate_hz)
    return period


def as_file(name: str, value: str) -> str:
    """A config file given as a path or as a name inside msgs_config/; returns the path."""
    if not value:
        raise ConfigError(f"parameter {name}={value!r}: must be a file path or a file name in msgs_config/")
    try:
        return str(config_path(value))
    except ConfigError as exc:
        raise ConfigError(f"parameter {name}: {exc}") from None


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
