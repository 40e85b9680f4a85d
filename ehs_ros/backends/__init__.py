"""Plant backends: what the plant node samples and commands.

A backend turns "sample the sensors at time t" and "command the valve voltage u from time t"
into either the simulated cylinder (:mod:`ehs_ros.backends.sim`, the core model) or a real
bench over a fieldbus (:mod:`ehs_ros.backends.modbus`: position and pressure sensors in,
valve voltage out). The plant node only talks to :class:`PlantBackend`.

Finding a backend: ``backend:=NAME`` is looked up among the built-in backends (:data:`BACKENDS`)
and then among the entry points of group ``ehs_ros.backends`` (:data:`ENTRY_POINT_GROUP`), so a
lab can ship its own driver as a separate package::

    [project.entry-points."ehs_ros.backends"]
    mybench = "mylab_bench.driver:MyBenchBackend"     # a PlantBackend subclass

Life cycle (modelled on ros2_control's hardware-interface life cycle, not on its C++ API)::

    unconfigured --configure()--> inactive --activate()--> active
         ^                          |  ^                     |
         +-------cleanup()----------+  +----deactivate()-----+
    any state --close()--> finalized        (neutral first; never raises)

- ``configure``: open and check the device, load kernels, start a polling thread; sensors may
  be read from here on (``sample``), the valve stays neutral. ``prepare()`` is kept as an alias.
- ``activate``: enable the valve (amplifier enable word); commands reach the valve from here.
- ``deactivate``: valve neutral, amplifier disabled; sensors still read.
- ``cleanup``: release the device (back to unconfigured).
- error: a transition whose hook raises calls ``on_error`` (valve neutral, release what was
  opened) and leaves the backend ``unconfigured``; the failure is raised as
  :class:`BackendError` with the transition named. A transition asked in the wrong state is
  refused with a :class:`BackendError` naming the state and what is allowed.

The per-sample calls (ros2_control's read and write) are ``sample`` and ``apply``; ``neutral``
is the safe state. For compatibility the sim backend also serves them unconfigured (the
lockstep bit-identity tests and the current plant node rely on that); a hardware backend
refuses ``apply`` unless active.

Bench status: ``take_conditions()`` names the device's status conditions (fault, e-stop,
not ready) each sample; the plant's supervisor treats them as safety inputs (fault and e-stop
latch the valve neutral and disarmed until a reset after they cleared).

Net force: a bench measures y, (maybe) y_dot, P1 and P2 but has no sensor for the net force on
the moving mass; a backend with ``provides_net_force = False`` writes NaN in ``F_net``. The
controller's derivative source must then be ``model`` or ``differentiator``; ``ideal`` is
refused (:func:`check_derivative_source`, with the reason).

Threads: ``sample`` must never block the node's periodic thread on a fieldbus read. A
backend with ``polls_in_thread = True`` reads its device in its own thread; ``sample`` then
copies the latest reading (NaN where the reading is missing, stale or out of range), and
``latest()`` hands over that reading with its CLOCK_MONOTONIC timestamp and sequence number.
A loop on a fixed tick grid calls ``sync(first_tick_ns, period_ns)`` before its first tick;
the backend then reads its device at a fixed phase before each tick (``sample`` waits at most
a short, bounded time for the reading of its tick and counts a tick served an older reading
as a late sample).

Options: a backend declares its options (:attr:`PlantBackend.OPTIONS`, :class:`Option`); the
node reads them from the parameters ``backend.<key>`` and/or a ``backend_options_file`` YAML
(a path or a name in msgs_config/), and :func:`load_backend_options` merges (parameters win)
and validates them, with errors naming the key.

Times are integer nanoseconds since the start of the run (t = 0 at the first sample), so a
time carried in a ROS header stamp maps to the same float everywhere
(:func:`ehs_ros.control.sample_time`).
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, ClassVar
from collections.abc import Callable, Mapping

import numpy as np

from ..config import ConfigError, load_mapping
from ..errors import RunError
from ..validation import BOOL, FLOAT, INT, STR, ControlPeriod, Spec, check_choice, check_string
from ..model import N_MEASUREMENTS, PlantParameters

#: Entry-point group where separately installed packages register their backends.
ENTRY_POINT_GROUP = "ehs_ros.backends"

# Built-in backends, name -> "module:Class"; imported on demand so a hardware backend's driver
# is only needed when it is selected. They are also declared as entry points in pyproject.toml;
# listing them here keeps them available in installs without entry-point metadata (colcon).
BACKENDS: dict[str, str] = {
    "sim": "ehs_ros.backends.sim:SimBackend",
    "modbus": "ehs_ros.backends.modbus:ModbusBackend",
}

#: Life-cycle states (ros2_control's hardware-interface states).
UNCONFIGURED, INACTIVE, ACTIVE, FINALIZED = "unconfigured", "inactive", "active", "finalized"

#: The derivative sources (ehs_ros.control.DERIVATIVE_SOURCES) that do not need F_net.
SOURCES_WITHOUT_NET_FORCE = ("model", "differentiator")


class BackendError(RunError, ValueError):
    """A backend's connection or I/O failed (cannot connect, timeout, device exception), or a
    life-cycle transition was asked in the wrong state. The message names the device and what
    happened, in one line. A run-time failure of the project (:class:`ehs_ros.errors.RunError`:
    the CLI reports it as one line, exit 1); also a ValueError, as the plant node treats the
    failures of a backend call it wraps (a refused command: valve neutral; a failed configure:
    one line, exit 2), never a traceback."""


@dataclass(frozen=True)
class BackendConfig:
    """What every backend is built from.

    plant: the plant parameters (the model of the sim backend; for a real bench the nominal
    values, e.g. the stroke limits a safety check may use). period: the control period
    (lockstep step, or real-time sample period), checked. max_substep_s: largest
    integration step of a simulating backend [s]. options: backend-specific settings (e.g. a
    fieldbus device and channel map), validated by the backend (:meth:`PlantBackend.validate_options`).
    """

    plant: PlantParameters
    period: ControlPeriod
    max_substep_s: float = 1e-5
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Sample:
    """One reading of the device: ``values`` = [y m, y_dot m/s, P1 Pa, P2 Pa, F_net N] (NaN
    where not measured or invalid), taken at ``t_mono_ns`` (CLOCK_MONOTONIC, time.monotonic_ns,
    the midpoint of the request and its reply), ``seq`` counting the readings from 1; ``faults``
    names the invalid signals (e.g. 'pressure_a out of range')."""

    t_mono_ns: int
    values: np.ndarray
    seq: int
    faults: tuple[str, ...] = ()


# ====================================================================== options
@dataclass(frozen=True)
class Option:
    """One backend option: its default, its kind and its checks (what :func:`check_options` uses).

    kind: ``float``, ``int``, ``str`` or ``bool``. minimum / strict: lower bound (strict: >).
    maximum: upper bound (inclusive). choices: allowed values. default None = not set (the
    backend decides, e.g. from its map file). unit: shown in messages.
    """

    kind: type
    default: Any = None
    help: str = ""
    minimum: float | None = None
    maximum: float | None = None
    strict: bool = False
    choices: tuple[Any, ...] | None = None
    unit: str = ""

    def spec(self, name: str, default: Any = None) -> Spec:
        """This option as a :class:`ehs_ros.validation.Spec` named ``name`` (its checks, and
        the plant node's ``backend.<key>`` parameter)."""
        kinds = {bool: BOOL, int: INT, float: FLOAT, str: STR}
        return Spec(name, kinds[self.kind], self.default if default is None else default, self.help,
                    self.unit, minimum=self.minimum, maximum=self.maximum, min_open=self.strict,
                    choices=None if self.choices is None else tuple(map(str, self.choices)))

    def check(self, backend: str, key: str, value: Any) -> Any:
        if value is None:
            return None
        where = f"backend {backend!r} option {key}"
        if self.kind is bool and isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        if self.kind is int and isinstance(value, float) and value.is_integer():
            value = int(value)
        if self.kind is str:
            return check_string(f"{where}", value, allow_empty=False) if self.choices is None else \
                check_choice(where, value, self.choices)
        return self.spec(key).check(value, where)


def check_options(backend: str, spec: Mapping[str, Option], options: Mapping[str, Any]) -> dict[str, Any]:
    """Validate ``options`` against ``spec``: unknown keys are refused with the allowed ones,
    each value is checked (:meth:`Option.check`); missing keys get their default."""
    if not isinstance(options, Mapping):
        raise ConfigError(f"backend {backend!r} options: must be a mapping of key: value, not {options!r}")
    for key in options:
        if key not in spec:
            allowed = ", ".join(sorted(spec)) if spec else "none (this backend takes no options)"
            raise ConfigError(f"backend {backend!r}: unknown option {key!r}; allowed: {allowed}")
    return {key: opt.check(backend, key, options.get(key, opt.default)) for key, opt in spec.items()}


def load_backend_options(name: str, parameters: Mapping[str, Any] | None = None,
                         options_file: str | None = None) -> dict[str, Any]:
    """The validated options of backend ``name`` (what the plant node passes as
    BackendConfig.options).

    options_file: a YAML mapping (a path, or a file name in msgs_config/), or None/'' for none.
    parameters: the node parameters ``backend.<key>``, given either with the prefix
    (``{'backend.host': ...}``) or without; a parameter that is None (declared, not set) is
    ignored. Parameters override the file. Errors name the file or the key.
    """
    cls = backend_class(name)
    merged: dict[str, Any] = {}
    if options_file:
        try:
            data = load_mapping(options_file)
        except ConfigError as exc:
            raise ConfigError(f"parameter backend_options_file={options_file!r}: {exc}") from None
        try:
            merged.update(cls.validate_options(data))
        except ConfigError as exc:
            raise ConfigError(f"backend_options_file {options_file!r}: {exc}") from None
        merged = {k: v for k, v in merged.items() if k in data}
    for key, value in (parameters or {}).items():
        short = key[len("backend."):] if key.startswith("backend.") else key
        if value is not None:
            merged[short] = value
    return cls.validate_options(merged)


def check_derivative_source(derivative_source: str, provides_net_force: bool, backend: str = "the plant") -> None:
    """Refuse a derivative source the backend cannot serve: ``ideal`` needs F_net."""
    if not provides_net_force and derivative_source not in SOURCES_WITHOUT_NET_FORCE:
        raise ConfigError(
            f"derivative_source={derivative_source!r} needs the net force F_net on the moving mass, which "
            f"backend {backend!r} does not measure (F_net is NaN); allowed with this backend: "
            f"{', '.join(SOURCES_WITHOUT_NET_FORCE)}")


# ====================================================================== the interface
class PlantBackend(ABC):
    """The cylinder as the plant node sees it.

    Contract: ``sample`` and ``apply`` are called with non-decreasing times; a command holds
    until the next ``apply`` (zero-order hold); ``neutral`` puts the valve in its safe state
    (u = 0 V) and must not raise. ``sample`` never blocks on I/O (a polling backend copies its
    latest reading). The node serializes its calls; a polling backend is thread-safe against
    its own thread. I/O failures are :class:`BackendError`; a refused command is ValueError.
    """

    name: ClassVar[str]
    #: True if time advances only when the node asks (simulation), so lockstep is possible;
    #: a real bench is False (time passes by itself; real-time mode only).
    steppable: ClassVar[bool]
    #: False if F_net is not measured (NaN): then the controller's derivative source must be
    #: ``model`` or ``differentiator`` (check_derivative_source).
    provides_net_force: ClassVar[bool] = True
    #: True if the backend reads its device in its own thread (then ``latest()`` is served).
    polls_in_thread: ClassVar[bool] = False
    #: The options this backend takes (empty: none).
    OPTIONS: ClassVar[Mapping[str, Option]] = {}

    _lifecycle: str = UNCONFIGURED

    def __init__(self, config: BackendConfig) -> None:
        """A backend is made unconfigured from its :class:`BackendConfig` (:func:`create_backend`)."""

    # ------------------------------------------------------------------ per sample
    @abstractmethod
    def sample(self, t_ns: int, out: np.ndarray) -> None:
        """Measure at time t_ns: write [y m, y_dot m/s, P1 Pa, P2 Pa, F_net N] into ``out``
        (indices ``ehs_ros.model.M_*``); NaN where not measured (F_net on a bench) or invalid."""

    @abstractmethod
    def apply(self, t_ns: int, u_V: float) -> None:
        """Command valve voltage u [V] from time t_ns on. A non-finite u is refused
        (ValueError) and leaves the previous command in place."""

    @abstractmethod
    def neutral(self, t_ns: int | None = None) -> None:
        """Valve to neutral (u = 0 V) from t_ns (None: now). Never raises."""

    @property
    def connected(self) -> bool:
        """False while the device is unreachable (the backend reconnects by itself; sample()
        serves NaN meanwhile). A simulation is always connected."""
        return True

    @property
    def fresh(self) -> bool:
        """Whether the last ``sample`` served a current reading (False: the device was
        unreachable or its latest reading older than the backend's staleness limit, and the
        sample is NaN). A simulation is always fresh."""
        return True

    def latest(self) -> Sample | None:
        """The latest device reading with its timestamp (polling backends); None if there is
        none yet or the backend does not poll (then use ``sample``)."""
        return None

    def take_faults(self) -> tuple[str, ...]:
        """The sensor faults named in the device readings since the previous call (polling
        backends; each once, in order), so a fault in a reading no sample served is not lost.
        By default those of the latest reading."""
        latest = self.latest()
        return latest.faults if latest is not None else ()

    def take_conditions(self) -> Mapping[str, str]:
        """The device's status conditions now, by meaning (``fault``, ``estop``, ``not_ready``;
        :data:`ehs_ros.backends.register_map.STATUS_MEANINGS`) -> one line naming what says so
        (e.g. "status bit 1 'fault' set"); a latching one (fault, estop) seen since the
        previous call is included even if it has gone. The plant's supervisor takes them per
        sample as safety inputs. None (an empty mapping) by default: a simulation has no
        bench status."""
        return {}

    def sync(self, first_tick_ns: int, period_ns: int) -> None:
        """The loop will call ``sample`` at the CLOCK_MONOTONIC ticks ``first_tick_ns +
        k*period_ns``: a polling backend phase-locks its device reads to them (one reading
        completed just before each tick). Nothing for a backend that does not poll."""

    # ------------------------------------------------------------------ life cycle hooks
    # Override these; the public transitions below check the state and handle errors.
    def on_configure(self) -> None:
        """unconfigured -> inactive: open and check the device, slow one-time work."""

    def on_activate(self) -> None:
        """inactive -> active: enable the valve."""

    def on_deactivate(self) -> None:
        """active -> inactive (after neutral): disable the valve."""

    def on_cleanup(self) -> None:
        """inactive -> unconfigured: release the device."""

    def on_error(self, exc: BaseException) -> None:
        """A transition failed with ``exc``: put the hardware in its safe state and release what
        was opened (the backend is then unconfigured). Must not raise."""

    # ------------------------------------------------------------------ life cycle
    @property
    def lifecycle_state(self) -> str:
        """unconfigured, inactive, active or finalized."""
        return self._lifecycle

    def _transition(self, what: str, allowed_from: tuple[str, ...], target: str,
                    hook: Callable[[], None]) -> None:
        state = self._lifecycle
        if state not in allowed_from:
            raise BackendError(f"backend {self.name!r}: cannot {what} in state {state!r}; "
                               f"{what} is allowed from {' or '.join(allowed_from)}")
        try:
            hook()
        except Exception as exc:  # noqa: BLE001 - every failure goes through on_error
            self.neutral()
            try:
                self.on_error(exc)
            except Exception:  # noqa: BLE001 - on_error must not raise; stay safe regardless
                pass
            self._lifecycle = UNCONFIGURED
            if isinstance(exc, BackendError):
                raise
            if isinstance(exc, ValueError):      # ConfigError and friends: already one line
                raise BackendError(f"backend {self.name!r}: {what} failed: {exc}") from None
            raise BackendError(f"backend {self.name!r}: {what} failed: {type(exc).__name__}: {exc}") from exc
        self._lifecycle = target

    def configure(self) -> None:
        """unconfigured -> inactive (on_configure)."""
        self._transition("configure", (UNCONFIGURED,), INACTIVE, self.on_configure)

    def activate(self) -> None:
        """inactive -> active (on_activate)."""
        self._transition("activate", (INACTIVE,), ACTIVE, self.on_activate)

    def deactivate(self) -> None:
        """active -> inactive: valve neutral, then on_deactivate."""
        def hook() -> None:
            self.neutral()
            self.on_deactivate()
        self._transition("deactivate", (ACTIVE,), INACTIVE, hook)

    def cleanup(self) -> None:
        """inactive -> unconfigured (on_cleanup)."""
        self._transition("cleanup", (INACTIVE,), UNCONFIGURED, self.on_cleanup)

    def prepare(self) -> None:
        """Alias of :meth:`configure` kept for the plant node; nothing if already configured."""
        if self._lifecycle == UNCONFIGURED:
            self.configure()

    def close(self) -> None:
        """Valve neutral, then deactivate and clean up from whatever state; finalized. Never
        raises (a failing hook is swallowed: the device is being abandoned)."""
        self.neutral()
        for step, state in ((self.deactivate, ACTIVE), (self.cleanup, INACTIVE)):
            if self._lifecycle == state:
                try:
                    step()
                except Exception:  # noqa: BLE001
                    pass
        self._lifecycle = FINALIZED

    # ------------------------------------------------------------------ reporting
    @classmethod
    def pressure_tolerance_Pa(cls, options: Mapping[str, Any]) -> float:
        """How far a chamber pressure reading of this backend (with these options) may lie
        from the true pressure [Pa]: the sensors' declared accuracy and resolution. The safety
        supervisor's pressure limits allow for it. 0 for a simulation (exact values)."""
        return 0.0

    @classmethod
    def validate_options(cls, options: Mapping[str, Any]) -> dict[str, Any]:
        """The checked options (defaults filled in); ConfigError naming the key otherwise."""
        return check_options(cls.name, cls.OPTIONS, options)

    @classmethod
    def effective_options(cls, options: Mapping[str, Any], period_s: float) -> dict[str, Any]:
        """The value each option will have with these (validated) options and this control
        period: a backend whose options default to another source (a device map, the period)
        fills them in here. What the plant node declares as its ``backend.<key>`` parameters
        (an option left None is not declared)."""
        return dict(options)

    def describe(self) -> dict[str, Any]:
        """JSON-ready description for the plant settings topic."""
        return {"backend": self.name}

    def status(self) -> dict[str, Any]:
        """JSON-ready health: life-cycle state, and for a device its connection state and
        counters (what diagnostics and the supervisor look at)."""
        return {"backend": self.name, "state": self._lifecycle}


# ====================================================================== registry
def _entry_points() -> dict[str, metadata.EntryPoint]:
    try:
        found = metadata.entry_points(group=ENTRY_POINT_GROUP)
    except Exception:  # noqa: BLE001 - broken metadata of some other package: built-ins remain
        return {}
    return {ep.name: ep for ep in found}


def backend_names() -> list[str]:
    """Built-in backends and those installed through the ``ehs_ros.backends`` entry points."""
    return sorted(set(BACKENDS) | set(_entry_points()))


def backend_class(name: str) -> type[PlantBackend]:
    """The class registered under ``name``; unknown names are refused with the known ones. A
    built-in name cannot be taken over by an entry point of another package."""
    if not isinstance(name, str):
        raise ConfigError(f"unknown plant backend {name!r}; allowed: {', '.join(backend_names())}")
    if name in BACKENDS:
        module_name, _, class_name = BACKENDS[name].partition(":")
        try:
            cls = getattr(importlib.import_module(module_name), class_name)
        except ImportError as exc:
            raise ConfigError(f"plant backend {name!r} needs a module that is not installed: {exc}") from None
        where = BACKENDS[name]
    else:
        entry = _entry_points().get(name)
        if entry is None:
            raise ConfigError(f"unknown plant backend {name!r}; allowed: {', '.join(backend_names())}")
        where = f"entry point {ENTRY_POINT_GROUP}:{name} = {entry.value}"
        try:
            cls = entry.load()
        except Exception as exc:  # noqa: BLE001 - a broken plugin is a clean one-line error
            raise ConfigError(f"plant backend {name!r} ({where}) cannot be loaded: "
                              f"{type(exc).__name__}: {exc}") from None
    if not (isinstance(cls, type) and issubclass(cls, PlantBackend)):
        raise ConfigError(f"plant backend {name!r} ({where}) is not a PlantBackend subclass: {cls!r}")
    return cls


def create_backend(name: str, config: BackendConfig) -> PlantBackend:
    """Instantiate the backend ``name`` from ``config`` (unconfigured)."""
    return backend_class(name)(config)


def measurement_buffer() -> np.ndarray:
    """A preallocated measurement vector [y, y_dot, P1, P2, F_net]."""
    return np.zeros(N_MEASUREMENTS)
