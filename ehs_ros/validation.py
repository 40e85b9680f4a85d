"""The one place where a value from a user is checked, with one message shape.

Every refusal reads ``<name>=<value!r>: must be <what is allowed> [unit]`` and is a
:class:`~ehs_ros.errors.ConfigError` (exit 2 at the CLI and at a node's start). ``name`` is
what the user typed, with any context the caller puts in front (``parameter rate_hz``,
``--tau``, ``law 'levant': parameter alpha``).

:class:`Spec` describes one setting once: name, type, default, range or choices, unit and
description. The ROS nodes build their parameter descriptors (``FloatingPointRange``,
``IntegerRange``, ``additional_constraints``, ``read_only``) from the same Spec that checks the
value (:mod:`ehs_ros.nodes._params`), and the parameter files in msgs_config/ are generated
from the specs' defaults.

The control period tau is represented once, by a :class:`ControlPeriod` (``tau_s`` [s], and
``tau_ns``, the same period in whole nanoseconds). :func:`check_period` is the one check of a
period: it takes ``tau_s`` (the canonical, user-facing name), or ``rate_hz`` as an alias, at
the boundary (a CLI option, a node parameter, a spec or bag file), names the value as the user
typed it, and returns the ControlPeriod; code past the boundary takes that object and does not
check it again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any
from collections.abc import Iterable, Sequence

from .errors import ConfigError

__all__ = ["ConfigError", "ControlPeriod", "Spec", "check_bool", "check_choice", "check_int", "check_name",
           "check_number", "check_period", "check_string", "check_strings", "describe_range", "refusal"]

BOOL, INT, FLOAT, STR, STR_LIST = "bool", "int", "float", "str", "str_list"
KINDS = (BOOL, INT, FLOAT, STR, STR_LIST)


def refusal(name: str, value: Any, allowed: str, unit: str = "") -> ConfigError:
    """The ConfigError of the one message shape: ``name=value!r: must be allowed [unit]``."""
    suffix = f" [{unit}]" if unit else ""
    return ConfigError(f"{name}={value!r}: must be {allowed}{suffix}")


def _g(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def describe_range(minimum: float | None = None, maximum: float | None = None, *,
                   min_open: bool = False, max_open: bool = False) -> str:
    """'> 0', '>= 0', '<= 99', 'in [0, 1)', '' (no bound)."""
    if minimum is not None and maximum is not None:
        return f"in {'(' if min_open else '['}{_g(minimum)}, {_g(maximum)}{')' if max_open else ']'}"
    if minimum is not None:
        return f"{'>' if min_open else '>='} {_g(minimum)}"
    if maximum is not None:
        return f"{'<' if max_open else '<='} {_g(maximum)}"
    return ""


def _in_range(x: float, minimum: float | None, maximum: float | None, min_open: bool, max_open: bool) -> bool:
    if minimum is not None and (x <= minimum if min_open else x < minimum):
        return False
    return not (maximum is not None and (x >= maximum if max_open else x > maximum))


def check_number(name: str, value: Any, *, minimum: float | None = None, maximum: float | None = None,
                 min_open: bool = False, max_open: bool = False, unit: str = "", finite: bool = True) -> float:
    """``value`` as a float (an int is accepted: ``1000`` means ``1000.0``); finite unless
    ``finite=False`` (then +-inf pass the range check like any number, NaN never does)."""
    bounds = describe_range(minimum, maximum, min_open=min_open, max_open=max_open)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise refusal(name, value, f"a number {bounds}".rstrip(), unit)
    x = float(value)
    if math.isnan(x) or (finite and math.isinf(x)):
        raise refusal(name, x, f"a finite number {bounds}".rstrip(), unit)
    if not _in_range(x, minimum, maximum, min_open, max_open):
        raise refusal(name, value, bounds, unit)      # as given: -p rate_hz:=0 says rate_hz=0
    return x


def check_int(name: str, value: Any, *, minimum: int | None = None, maximum: int | None = None,
              unit: str = "", allowed: str = "") -> int:
    """``value`` as an int (a float that is a whole number is refused: say what you mean)."""
    bounds = allowed or describe_range(minimum, maximum)
    if isinstance(value, bool) or not isinstance(value, int):
        raise refusal(name, value, f"an integer {bounds}".rstrip(), unit)
    if not _in_range(value, minimum, maximum, False, False):
        raise refusal(name, value, bounds, unit)
    return value


def check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise refusal(name, value, "true or false")
    return value


def check_choice(name: str, value: Any, choices: Iterable[str]) -> str:
    choices = list(choices)
    if not isinstance(value, str) or value not in choices:
        raise refusal(name, value, f"one of {', '.join(choices)}")
    return value


def check_string(name: str, value: Any, *, allow_empty: bool = True) -> str:
    if not isinstance(value, str) or (not allow_empty and not value):
        raise refusal(name, value, "a string" if allow_empty else "a non-empty string")
    return value


def check_name(name: str, value: Any) -> str:
    """A user's name that becomes one path component (a campaign's name: out/campaign/<name>):
    a non-empty string with no path separator, no NUL and no other control character, and
    not ``.`` or ``..`` (so it names a directory inside its parent, never outside)."""
    allowed = "a plain name (no '/' or '\\', no NUL or control character, not '.' or '..')"
    if (not isinstance(value, str) or value in ("", ".", "..") or "/" in value or "\\" in value
            or any(ord(c) < 32 or ord(c) == 127 for c in value)):
        raise refusal(name, value, allowed)
    return value


def check_strings(name: str, value: Any) -> tuple[str, ...]:
    """A list of strings (``None`` or a rcl 'not set' empty list: none)."""
    if value is None:
        return ()
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise refusal(name, value, "a list of strings, e.g. \"['/a', '/b']\"")
    return tuple(value)


# ====================================================================== the period
NS_PER_S = 1_000_000_000

#: The default control period of the ROS loop (plant and controller nodes, ``ehs-ros run``,
#: :class:`~ehs_ros.control.ControllerSettings`): 1 ms, 1 kHz, a bench controller's rate.
NODE_CONTROL_PERIOD_S = 1e-3
#: The default sampling (= control) period of the offline studies (``reproduce``, ``tune``,
#: campaigns): the paper's 1e-5 s (see docs/results.md).
STUDY_SAMPLING_PERIOD_S = 1e-5
#: The valve's full-scale command [V]: the paper's Table 1 model counts the proportional valve's
#: input as u in +-100 V (the bench's register map scales its +-10 V amplifier input onto it,
#: msgs_config/bench_modbus.yaml). A valve limit is in (0, this]: more is no valve.
VALVE_FULL_SCALE_V = 100.0
#: The longest run [s] (a plant's duration_s, ``ehs-ros run --duration``): 1e6 s, 11.6 days,
#: longer than any bench session. Sample times k*tau_ns are exact in float64 nanoseconds up to
#: 2**53 ns (104 days); this keeps a tenfold margin (and a 1 kHz run would record 1e9 samples).
MAX_RUN_DURATION_S = 1e6
#: The longest span of bag time [s] a replay option may name (start offset, duration, delay):
#: 1e9 s, 31.7 years. Bag stamps are int64 nanoseconds (292 years); a value beyond them is no
#: place in any bag, and a wait beyond them overflows the clocks.
MAX_BAG_SPAN_S = 1e9


@dataclass(frozen=True)
class ControlPeriod:
    """The control period tau, checked: ``tau_s`` [s] and ``tau_ns`` [ns], the same period as
    a whole number of nanoseconds (so that stamps k*tau_ns are exact). Made by
    :func:`check_period` (the one check); an instance is a valid period, taken as it is."""

    tau_s: float
    tau_ns: int

    @property
    def rate_hz(self) -> float:
        """1/tau_s [Hz] (the alias ``rate_hz`` of the node parameters)."""
        return 1.0 / self.tau_s

    @property
    def sample_s(self) -> float:
        """The period as the compiled kernels use it: tau_ns*1e-9 [s] (bit-identical everywhere)."""
        return self.tau_ns * 1e-9


def _whole_ns(name: str, tau_s: float, unit: str = "s") -> int:
    if not tau_s * 1e9 < 2**63:          # beyond int64 nanoseconds (292 years), or inf
        raise refusal(name, tau_s, "a whole number of nanoseconds (>= 1 ns, < 2**63 ns)", unit)
    ns = int(round(tau_s * 1e9))
    if ns < 1 or abs(ns - tau_s * 1e9) > 1e-6 * max(1.0, ns):
        raise refusal(name, tau_s, "a whole number of nanoseconds (>= 1 ns)", unit)
    return ns


def check_period(tau_s: Any = None, rate_hz: Any = None, *, tau_name: str = "tau_s",
                 rate_name: str = "rate_hz") -> ControlPeriod:
    """The control period from ``tau_s`` [s] or its alias ``rate_hz`` [Hz] (1/tau); both:
    they must agree. Neither is an error (the caller has a default). The names are those the
    user typed (``--tau``, ``parameter tau_s``)."""
    tau = None if tau_s is None else check_number(tau_name, tau_s, minimum=0.0, min_open=True, unit="s")
    rate = None if rate_hz is None else check_number(rate_name, rate_hz, minimum=0.0, min_open=True, unit="Hz")
    if tau is None and rate is None:
        raise ConfigError(f"no control period: give {tau_name} [s] or {rate_name} [Hz]")
    if tau is not None and rate is not None and abs(rate * tau - 1.0) > 1e-9:
        raise ConfigError(f"{rate_name}={rate!r} and {tau_name}={tau!r}: must agree (rate_hz = 1/tau_s; "
                          f"here rate_hz*tau_s = {rate * tau!r}); give one of them, or both with rate_hz = 1/tau_s")
    if tau is None:
        assert rate is not None
        tau = 1.0 / rate
        try:
            ns = _whole_ns(rate_name, tau)
        except ConfigError:
            raise refusal(rate_name, rate, "a rate whose period 1/rate_hz is a whole number of nanoseconds",
                          "Hz") from None
    else:
        ns = _whole_ns(tau_name, tau)
    return ControlPeriod(tau, ns)


# ====================================================================== one setting
@dataclass(frozen=True)
class Spec:
    """One setting, defined once: what the descriptors, the checks and the generated
    parameter files are made of.

    kind: bool | int | float | str | str_list. ``minimum``/``maximum`` (with ``min_open`` /
    ``max_open`` for strict bounds) or ``choices``; ``finite=False`` lets a float be +-inf.
    ``read_only``: the value is read at start only (a run-time change is refused by rclpy).
    ``derived``: for a default that depends on other settings, how (e.g. "3 periods"); the
    node then declares the computed value, so the parameter always holds what is in use.
    """

    name: str
    kind: str
    default: Any
    description: str
    unit: str = ""
    minimum: float | None = None
    maximum: float | None = None
    min_open: bool = False
    max_open: bool = False
    choices: tuple[str, ...] | None = None
    finite: bool = True
    read_only: bool = True
    derived: str = ""
    constraints: str = ""          # extra rule in words (cross-parameter), for the descriptor
    aliases: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"Spec {self.name}: kind {self.kind!r} not in {KINDS}")

    def allowed(self) -> str:
        """What is allowed, in words (the descriptor's additional_constraints)."""
        if self.choices is not None:
            text = f"one of {', '.join(self.choices)}"
        elif self.kind in (INT, FLOAT):
            text = describe_range(self.minimum, self.maximum, min_open=self.min_open, max_open=self.max_open)
            text = ("an integer " if self.kind == INT else "a number ") + text if text else \
                ("an integer" if self.kind == INT else "a number")
        elif self.kind == BOOL:
            text = "true or false"
        elif self.kind == STR_LIST:
            text = "a list of strings"
        else:
            text = "a string"
        if self.unit:
            text += f" [{self.unit}]"
        if self.constraints:
            text += f"; {self.constraints}"
        return text

    def check(self, value: Any, name: str | None = None) -> Any:
        """``value`` checked (an int for a float setting becomes a float); ConfigError otherwise."""
        name = name or self.name
        if self.kind == FLOAT:
            return check_number(name, value, minimum=self.minimum, maximum=self.maximum, min_open=self.min_open,
                                max_open=self.max_open, unit=self.unit, finite=self.finite)
        if self.kind == INT:
            bounds = describe_range(self.minimum, self.maximum, min_open=self.min_open, max_open=self.max_open)
            out = check_int(name, value, unit=self.unit, allowed=bounds)
            if not _in_range(out, self.minimum, self.maximum, self.min_open, self.max_open):
                raise refusal(name, value, bounds, self.unit)
            return out
        if self.kind == BOOL:
            return check_bool(name, value)
        if self.kind == STR_LIST:
            return list(check_strings(name, value))
        if self.choices is not None:
            return check_choice(name, value, self.choices)
        return check_string(name, value)

    def with_default(self, default: Any, **changes: Any) -> Spec:
        return replace(self, default=default, **changes)


def by_name(specs: Sequence[Spec]) -> dict[str, Spec]:
    table: dict[str, Spec] = {}
    for spec in specs:
        if spec.name in table:
            raise ValueError(f"setting {spec.name!r} defined twice")
        table[spec.name] = spec
    return table
