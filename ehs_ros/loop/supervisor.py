"""The plant's safety supervisor: what may reach the valve, and when it must go neutral.

One :class:`Supervisor` object sits between the command topic and the backend of the plant
node, in every mode and with every backend (the sim too, so its rules are exercised by every
test). It is plain Python: times are integer nanoseconds given by the caller (lockstep: the
sample time; realtime: the system clock, the time base of the stamps), and it never touches
the valve itself: it answers what the node must apply.

Rules (issue 6 item 4, issue 8 item 5; docs/loop_protocol.md "One controller per plant"):

- **Armed or not.** The plant starts disarmed: the valve stays neutral (0 V) and commands are
  not applied (counted) until :meth:`Supervisor.arm` succeeds. The plant node's ``auto_arm``
  parameter asks for it once at start (sim backend and ``ehs-ros run``).
- **One controller.** The plant pairs with one controller through :meth:`Supervisor.pair`
  (the plant's ``plant/pair`` service): it is granted only while exactly one publisher is on
  the command topic (the ROS graph; with ``controller`` set, a node of that name), and it
  hands that controller a per-run secret, the *pairing token* (a random integer in
  [1, 2**53), exact as a float64), which every command carries (``effort[1]``, named
  ``pairing_token``). A command without the token or with another one is refused, counted and
  reported (at most once a second per kind). While paired, a pairing request is refused with
  the name of the paired controller: a controller restarted under the same name does not take
  over. A switch of controller happens only through an explicit arm (``~/arm``, not
  ``auto_arm``) while the one publisher on the command topic is another endpoint than the
  paired one: the old token is revoked and the next pairing request is granted. A second
  publisher on the command topic (:meth:`Supervisor.check_publishers`, or more than one
  matched publisher at a command) is named and recorded, and while armed the valve goes
  neutral and the plant disarms: the token travels in clear, so once two publishers are
  there their commands cannot be told apart. Arming is refused while more than one publisher
  is on the command topic.
- **Valve limits.** A command outside [-valve_limit_V, +valve_limit_V] is saturated
  (counted); with ``slew_rate_V_per_s`` > 0 the change per command is limited to
  rate * (time since the previous applied command) (counted).
- **Stale commands (realtime).** A command older than ``stale_timeout_ns`` (its stamp's sample
  time against now) is dropped, never applied; a command not newer than the last applied one
  is dropped (keep-last-1: a backlog is never applied one after another). When the applied
  command gets older than the stale timeout without a fresh one, :meth:`watchdog` says go
  neutral (once, until a fresh command comes).
  The policy, explicit: the last command is **held** up to the stale timeout after its sample,
  then the valve **ramps** to neutral at ``stale_ramp_V_per_s`` (:meth:`stale_ramp`, each
  tick, by :meth:`Ramp.toward_neutral`; 0: a step, as before; faster than the ramp-in: its
  purpose is to end a dead controller's command soon, without a step; a fresh command during
  it ramps in from the valve's command then), so a dead controller leaves the valve neutral at most
  ``stale_timeout + |u| / stale_ramp_V_per_s`` after its last command's sample (plus the
  plant's own tick). The trade-off: the timeout protects against a dead controller, but one
  shorter than the machine's stalls turns every host stall into a cut (and a bump in the
  tracking); one longer lets a dead controller's last command act longer (the piston moves
  up to its speed at that command times timeout + ramp / 2). The ramp makes the cut a
  short, bounded fade instead of a step of the valve (and of the chamber pressures).
  A lapse the plant could not see in time because its own ticks stopped (``stalled_since_ns``:
  the host stalled the plant's process across the expiry) is the event ``host_stall``, told
  apart from ``no_fresh_command`` (a silent controller).
- **Non-finite values.** NaN/Inf in a command: neutral for that command, reported. NaN/Inf
  in a sensor value, or a state outside the physical bounds (stroke, [Pr, Ps]): a plant
  state fault, the run must stop (:meth:`check_measurement` returns the message).
- **Soft limits.** Position outside the soft stroke limits: valve neutral and disarmed at
  once (re-arming needs the value back in range).
- **Pressure limits** (default [Pr, Ps]: no chamber pressure can lie outside return and supply
  pressure in steady operation). A transducer at a rail reads around it by its accuracy, so a
  reading counts as beyond a limit only outside [min - tolerance, max + tolerance], the
  tolerance being the backend's declared sensor accuracy (``PlantBackend.pressure_tolerance_Pa``:
  0 for the simulation; for a Modbus bench the map's transducer ``accuracy`` plus one count).
  A trip needs ``pressure_debounce_samples`` consecutive readings beyond (default
  :data:`PRESSURE_DEBOUNCE_SAMPLES` = 3: an isolated glitch or two does not trip, a real
  overpressure trips within 3 samples): then valve neutral and disarmed; arming is refused
  while the latest reading is beyond.
- **E-stop.** :meth:`estop` latches neutral; :meth:`arm` is refused until :meth:`reset`.
- **Bench status** (:meth:`Supervisor.bench_conditions`, per sample, from the backend's
  ``take_conditions()``: the register map's status bits by meaning). ``fault`` or ``estop``
  (from the moment the bit is seen, armed or not): valve neutral, disarmed, latched
  (state ``fault``, or ``estop`` as after ``~/estop``), a ``bench_fault`` / ``bench_estop``
  event. Arming is refused while latched; :meth:`reset` is refused, with the reason, while
  the bit is still set, and once it has cleared releases the latch (disarmed: re-arming is
  an explicit :meth:`arm`). ``not_ready`` while armed (the bench's valve is not live: its
  ready bit clear, its own command watchdog tripped): the commands give 0 V (the valve
  neutral) and the controller holds its integrators (a ``bench_not_ready`` event); ready
  again within :data:`NOT_READY_DISARM_NS` (a host stall that tripped the bench's watchdog),
  the command ramps in (``bench_ready``); not ready for longer, the plant disarms (re-arming
  needs :meth:`arm`). It never latches (not ready is a normal state of a bench: the pump is
  off, the amplifier not yet enabled), so no reset. Right after an arm (which enables the
  amplifier) the bench has until it reports ready, or :data:`NOT_READY_GRACE_NS`, before
  this counts. ``ignore``: reported only.
- **Valve follows** (:attr:`Supervisor.valve_follows`, in ``plant_status`` and every safety
  event): armed, no bench condition, not neutral by the stale-command watchdog. While it is
  False the controller holds its integrators (anti-windup, docs/loop_protocol.md).
- **Ramp-in** (realtime; ``neutral_ramp_V_per_s`` > 0). Whenever a neutral phase ends (an
  arm, a fresh command after the stale-command watchdog's neutral, a re-arm after a fault,
  an e-stop or a disarm), the first applied command is 0 V and |u| may then grow by at most
  the ramp rate: |u| <= rate * (now - the first command after the phase), until that bound
  reaches ``valve_limit_V`` (the ramp is over). So the valve never jumps from neutral to what
  the controller asks, whatever its law (a bang-bang law's +-alpha grows linearly too).
  Default (:func:`default_neutral_ramp_V_per_s`): the valve's full scale in
  :data:`RAMP_HYDRAULIC_PERIODS` periods of the cylinder's hydraulic natural frequency (Table
  1: 73.6 Hz at y = 0, so 736 V/s, 0.14 s for 100 V): a ramp that slow excites the oil
  column's resonance with a few per cent of what a step does. Lockstep: off (its supervisor
  clock is not the sample time; the loop reproduces the offline simulator).

Ramp API (one implementation, for every rule that ramps the valve): :class:`Ramp` holds a
rate and a start; :meth:`Ramp.bound` is the largest |u| allowed at a time after a ramp-in
began (:meth:`Ramp.begin`), :meth:`Ramp.limit` clamps a command to it, and
:meth:`Ramp.toward_neutral` is the command a ramp *to* neutral holds at a time (from a held
value, at the same rate). The supervisor's ramp-in is ``Supervisor.ramp`` (rate
``neutral_ramp_V_per_s``).

Every event is a structured record (:class:`SafetyEvent`: what, time, value, action, detail)
kept in :attr:`Supervisor.events` for the node to publish (``safety_events``) and counted in
:attr:`Supervisor.counters` (``plant_status``).
"""

from __future__ import annotations

import math
import secrets
from collections import Counter
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple
from collections.abc import Callable, Iterable, Mapping, Sequence

from ..config import ConfigError

#: Refusals of one kind (a missing or a wrong token, a pairing request) are reported as an
#: event at most this often (all are counted).
REFUSAL_REPORT_INTERVAL_NS = 1_000_000_000

#: The plant's pairing service (std_srvs/srv/Trigger; relative, like the topics: one per
#: namespace). A granted answer's message is JSON: token, pairing, controller, plant, run.
PAIR_SERVICE = "plant/pair"
#: The name of a valve command's second JointState entry: effort[1] holds the pairing token.
PAIRING_TOKEN_NAME = "pairing_token"
#: Tokens are drawn from [1, TOKEN_LIMIT): every one is exact as a float64 (the wire's effort[]).
TOKEN_LIMIT = 2 ** 53
#: The name of a publisher the ROS graph shows before its node's name is known.
UNNAMED = "(a node not named yet)"

#: Consecutive pressure readings beyond a limit (and its tolerance) that trip it: at 500 Hz
#: 6 ms, less than a relief valve takes to open; one or two glitches (EMI, a bad ADC
#: conversion) do not trip.
PRESSURE_DEBOUNCE_SAMPLES = 3

#: The ramp-in's default: the valve's full scale in this many periods of the cylinder's
#: hydraulic natural frequency (:func:`default_neutral_ramp_V_per_s`).
RAMP_HYDRAULIC_PERIODS = 10
#: The largest default ramp-in rate [V/s]: full scale per millisecond.
RAMP_RATE_MAX_V_PER_S = 1e5
#: The valve's full-scale command [V] (the model's +-100 V, the register map's +-10 V input).
VALVE_FULL_SCALE_V = 100.0

STATE_DISARMED = "disarmed"
STATE_ARMED = "armed"
STATE_ESTOP = "estop"
STATE_FAULT = "fault"
#: Bench conditions that latch (a reset once they cleared), and the state each latches.
LATCHING_CONDITIONS = {"estop": STATE_ESTOP, "fault": STATE_FAULT}
#: A bench's not-ready condition counts this long after an arm even if the bench has not
#: reported ready since (the arm enables the amplifier; its enable write is confirmed within
#: the backend's connect time-out, 1 s by default).
NOT_READY_GRACE_NS = 2_000_000_000
#: Not ready while armed for this long disarms (shorter: neutral, then a ramp-in) [ns].
NOT_READY_DISARM_NS = 1_000_000_000


@dataclass(frozen=True)
class SupervisorConfig:
    """The supervisor's limits. SI units; ``None`` where a default follows from the plant.

    valve_limit_V: saturation bound of the valve command [V] (> 0).
    slew_rate_V_per_s: largest rate of change of the applied command [V/s]; 0 = no limit.
    neutral_ramp_V_per_s: ramp-in after every neutral phase: |u| grows at most this fast from
        0 V [V/s]; 0 = off (see the module docstring).
    stale_timeout_ns: realtime: commands older than this are dropped, and the valve goes
        neutral when the applied one gets older [ns]; 0 = no age check (lockstep).
    stale_ramp_V_per_s: realtime: after the stale timeout the held command ramps to neutral
        this fast [V/s]; 0 = a step to neutral.
    stroke_min_m / stroke_max_m: physical end stops (a state beyond them is a fault) [m].
    soft_stroke_min_m / soft_stroke_max_m: soft limits, inside the stroke (neutral, disarm) [m].
    pressure_min_Pa / pressure_max_Pa: pressure limits (neutral, disarm) [Pa].
    pressure_tolerance_Pa: the pressure sensors' accuracy: a reading trips a limit only
        beyond it by more than this [Pa] (>= 0).
    pressure_debounce_samples: consecutive readings beyond a pressure limit that trip it (>= 1).
    physical_pressure_min_Pa / physical_pressure_max_Pa: a pressure beyond is a fault [Pa].
    controller: the only controller node that may pair ('' = the one publisher of the command
        topic when the pairing request comes).
    net_force_optional: True if the backend has no F_net (NaN allowed in that sensor).
    state_faults_stop_run: True for a simulated plant (a non-finite or impossible state is a
        fault of the model: stop the run); False for a real bench, where it is a sensor fault
        (a lost connection, a broken transducer): valve neutral, disarmed, the sample withheld,
        re-arming refused until the sensors are valid again.
    """

    valve_limit_V: float = 100.0
    slew_rate_V_per_s: float = 0.0
    neutral_ramp_V_per_s: float = 0.0
    stale_timeout_ns: int = 0
    stale_ramp_V_per_s: float = 0.0
    stroke_min_m: float = -math.inf
    stroke_max_m: float = math.inf
    soft_stroke_min_m: float = -math.inf
    soft_stroke_max_m: float = math.inf
    pressure_min_Pa: float = -math.inf
    pressure_max_Pa: float = math.inf
    pressure_tolerance_Pa: float = 0.0
    pressure_debounce_samples: int = PRESSURE_DEBOUNCE_SAMPLES
    physical_pressure_min_Pa: float = -math.inf
    physical_pressure_max_Pa: float = math.inf
    controller: str = ""
    net_force_optional: bool = False
    state_faults_stop_run: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.valve_limit_V) and self.valve_limit_V > 0):
            raise ConfigError(f"valve_limit_V={self.valve_limit_V!r}: must be a finite number > 0 [V]")
        if not (math.isfinite(self.slew_rate_V_per_s) and self.slew_rate_V_per_s >= 0):
            raise ConfigError(f"slew_rate_V_per_s={self.slew_rate_V_per_s!r}: must be >= 0 [V/s] (0 = no limit)")
        if not (math.isfinite(self.neutral_ramp_V_per_s) and self.neutral_ramp_V_per_s >= 0):
            raise ConfigError(f"neutral_ramp_V_per_s={self.neutral_ramp_V_per_s!r}: must be a finite number >= 0 "
                              "[V/s] (0 = no ramp-in)")
        if not (math.isfinite(self.stale_ramp_V_per_s) and self.stale_ramp_V_per_s >= 0):
            raise ConfigError(f"stale_ramp_V_per_s={self.stale_ramp_V_per_s!r}: must be a finite number >= 0 [V/s] "
                              "(0 = a step to neutral)")
        if self.stale_timeout_ns < 0:
            raise ConfigError(f"stale_timeout_s={self.stale_timeout_ns * 1e-9!r}: must be >= 0 [s]")
        if not self.soft_stroke_min_m < self.soft_stroke_max_m:
            raise ConfigError(f"soft stroke limits [{self.soft_stroke_min_m!r}, {self.soft_stroke_max_m!r}] m: "
                              "the minimum must be below the maximum")
        if self.soft_stroke_min_m < self.stroke_min_m or self.soft_stroke_max_m > self.stroke_max_m:
            raise ConfigError(f"soft stroke limits [{self.soft_stroke_min_m!r}, {self.soft_stroke_max_m!r}] m: "
                              f"must lie inside the stroke [{self.stroke_min_m!r}, {self.stroke_max_m!r}] m")
        if not (math.isfinite(self.pressure_tolerance_Pa) and self.pressure_tolerance_Pa >= 0):
            raise ConfigError(f"pressure_tolerance_Pa={self.pressure_tolerance_Pa!r}: must be a finite number "
                              ">= 0 [Pa]")
        if isinstance(self.pressure_debounce_samples, bool) or not isinstance(self.pressure_debounce_samples, int) \
                or self.pressure_debounce_samples < 1:
            raise ConfigError(f"pressure_debounce_samples={self.pressure_debounce_samples!r}: must be a whole "
                              "number >= 1")
        if not self.pressure_min_Pa < self.pressure_max_Pa:
            raise ConfigError(f"pressure limits [{self.pressure_min_Pa!r}, {self.pressure_max_Pa!r}] Pa: "
                              "the minimum must be below the maximum")


class Ramp:
    """A linear ramp of the valve command's magnitude at ``rate_V_per_s`` [V/s] (see the
    module docstring's "Ramp API"). Plain arithmetic on the caller's times [ns]."""

    def __init__(self, rate_V_per_s: float):
        self.rate_V_per_s = float(rate_V_per_s)
        self.start_ns: int | None = None        # when the ramp-in began; None: no ramp-in running

    @property
    def active(self) -> bool:
        """A ramp-in is running."""
        return self.start_ns is not None

    def begin(self, t_ns: int) -> None:
        """Start a ramp-in at ``t_ns``: |u| <= 0 V then, growing at the rate."""
        self.start_ns = int(t_ns)

    def stop(self) -> None:
        self.start_ns = None

    def bound(self, t_ns: int) -> float:
        """The largest |u| [V] the running ramp-in allows at ``t_ns`` (inf without one)."""
        if self.start_ns is None:
            return math.inf
        return self.rate_V_per_s * max(t_ns - self.start_ns, 0) * 1e-9

    def limit(self, t_ns: int, u_V: float, full_scale_V: float) -> tuple[float, bool]:
        """(u clamped to the ramp-in's bound at ``t_ns``, whether it was clamped); the ramp-in
        ends once its bound reaches ``full_scale_V``."""
        bound = self.bound(t_ns)
        if bound >= full_scale_V:
            self.start_ns = None
            return u_V, False
        if -bound <= u_V <= bound:
            return u_V, False
        return math.copysign(bound, u_V), True

    def toward_neutral(self, u_from_V: float, from_ns: int, t_ns: int) -> float:
        """The command [V] at ``t_ns`` of a ramp to neutral that left ``u_from_V`` at
        ``from_ns``: its magnitude falls at the rate, to 0 V and no further."""
        left = abs(u_from_V) - self.rate_V_per_s * max(t_ns - from_ns, 0) * 1e-9
        return math.copysign(left, u_from_V) if left > 0 else 0.0


def hydraulic_natural_frequency_hz(plant: Any, y_m: float = 0.0) -> float:
    """The cylinder's hydraulic natural frequency [Hz] at position ``y_m``: the oil columns of
    both chambers as springs on the moving mass, f = sqrt(beta_e/m * (A1^2/V1 + A2^2/V2))/(2 pi),
    V1 = V01 + A1*y, V2 = V02 - A2*y (Table 1 at y = 0: 73.6 Hz)."""
    p = plant
    v1, v2 = p.V01_m3 + p.A1_m2 * y_m, p.V02_m3 - p.A2_m2 * y_m
    return math.sqrt(p.beta_e_Pa / p.m_kg * (p.A1_m2 ** 2 / v1 + p.A2_m2 ** 2 / v2)) / (2 * math.pi)


def default_neutral_ramp_V_per_s(plant: Any) -> float:
    """The ramp-in's default rate [V/s]: the valve's full scale (:data:`VALVE_FULL_SCALE_V`)
    in :data:`RAMP_HYDRAULIC_PERIODS` periods of the hydraulic natural frequency at y = 0. A
    ramp over N periods of a lightly damped resonance leaves it ~1/(pi N) of a step's
    excitation (3 % for N = 10); Table 1: 736 V/s. At most full scale per millisecond (a plant
    file with an absurd stiffness or mass still gets a finite ramp)."""
    try:
        rate = VALVE_FULL_SCALE_V * hydraulic_natural_frequency_hz(plant) / RAMP_HYDRAULIC_PERIODS
    except (ArithmeticError, ValueError):
        rate = math.inf
    return rate if math.isfinite(rate) and rate <= RAMP_RATE_MAX_V_PER_S else RAMP_RATE_MAX_V_PER_S


@dataclass(frozen=True)
class SafetyEvent:
    """One safety event: ``event`` (what), ``t_ns`` (when, the caller's time base), ``value``
    (the offending value, JSON-ready), ``action`` (what the supervisor did), ``detail``,
    ``valve_follows`` (:attr:`Supervisor.valve_follows` after it)."""

    event: str
    t_ns: int
    value: Any
    action: str
    detail: str = ""
    valve_follows: bool = False      # after the event: the valve follows the controller
    seq: int = 0                     # the supervisor's event count with this event (orders them)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        v = d["value"]
        if isinstance(v, float) and not math.isfinite(v):
            d["value"] = repr(v)                # JSON has no NaN/Inf
        return d


@dataclass(frozen=True)
class Verdict:
    """The answer to a request (arm, disarm, e-stop, reset): ``ok`` and the reason."""

    ok: bool
    reason: str


class Endpoint(NamedTuple):
    """A publisher on the command topic, as the ROS graph shows it: the fully qualified node
    name and the endpoint GID (hex; '' where unknown)."""

    node: str
    gid: str = ""


def _endpoints(publishers: Iterable[Endpoint | str]) -> list[Endpoint]:
    return [p if isinstance(p, Endpoint) else Endpoint(str(p)) for p in publishers]


def _names(endpoints: Sequence[Endpoint]) -> str:
    return ", ".join(sorted(e.node for e in endpoints))


@dataclass(frozen=True)
class Pairing:
    """The answer to a pairing request: ``ok``, the reason, and the token (None if refused)."""

    ok: bool
    reason: str
    token: int | None = None


def node_matches(node: str, wanted: str) -> bool:
    """``node`` (fully qualified) is the node ``wanted`` (fully qualified, or a bare name
    matching in any namespace)."""
    if wanted.startswith("/"):
        return node == wanted
    return node.rsplit("/", 1)[-1] == wanted


@dataclass
class _Refused:
    count: int = 0
    last_report_ns: int | None = None


class Supervisor:
    """The rules above; see the module docstring. Not thread-safe (the node serializes)."""

    def __init__(self, config: SupervisorConfig, token_source: Callable[[], int] | None = None):
        self.config = config
        self.state = STATE_DISARMED
        self.paired: str | None = None          # the paired controller's node (fully qualified)
        self.pairing_id: str | None = None      # a public name of the pairing (not the token)
        self.pairings = 0                       # pairings granted (a second one: a switch of controller)
        self.counters: Counter[str] = Counter()
        self._token_source = token_source or (lambda: 1 + secrets.randbelow(TOKEN_LIMIT - 1))
        self._token: float | None = None        # the paired controller's token, as the wire carries it
        self._paired_endpoint: Endpoint | None = None
        self._publisher_alarm: tuple[Any, ...] | None = None   # the second publishers last reported
        self.second_publishers: list[str] = []  # the command topic's publishers while more than one
        self.events: list[SafetyEvent] = []     # not yet published; the node drains them
        self.event_count = 0
        self.last_event: SafetyEvent | None = None
        self.applied_age_max_ns: int | None = None
        self._refused: dict[str, _Refused] = {}
        self._last_u: float = 0.0                # last applied command (0 = neutral)
        self._last_applied_ns: int | None = None
        self._last_stamp_ns: int | None = None   # stamp of the last applied command (keep-last-1)
        self._expires_ns: int | None = None      # the applied command's age limit (realtime)
        self._neutral_by_watchdog = False
        self.ramp = Ramp(config.neutral_ramp_V_per_s)   # the ramp-in after every neutral phase
        self._ramp_pending = False               # a neutral phase ended: the next applied command starts it
        self._stale_ramp: tuple[float, int] | None = None   # (held u, from when) of a ramp to neutral running
        self._stale_fade = Ramp(config.stale_ramp_V_per_s)    # its rate (the ramp mechanism of the ramp-in)
        self._limits_ok = True                   # the last measurement was inside the soft limits
        self._limit_reason = ""
        self.sample_ok = True                    # the last sample may be published (bench: sensors valid)
        self._sensor_reason = ""
        self._pressure_beyond = 0                # consecutive readings beyond a pressure limit
        self.bench: dict[str, str] = {}          # the bench's status conditions now (meaning -> detail)
        self._armed_ns: int | None = None        # when armed last
        self._ready_since_arm = False            # the bench reported no not_ready since the arm
        self._not_ready_since: int | None = None  # armed and not ready since (a bench_not_ready lapse)
        c = config
        tol = c.pressure_tolerance_Pa
        self._pressure_band = (c.pressure_min_Pa - tol, c.pressure_max_Pa + tol)
        # Inside all of these a sample passes every check (the per-sample fast path).
        self._fast = (max(c.soft_stroke_min_m, c.stroke_min_m), min(c.soft_stroke_max_m, c.stroke_max_m),
                      max(self._pressure_band[0], c.physical_pressure_min_Pa),
                      min(self._pressure_band[1], c.physical_pressure_max_Pa))

    # ------------------------------------------------------------------ state
    @property
    def armed(self) -> bool:
        return self.state == STATE_ARMED

    @property
    def valve_follows(self) -> bool:
        """The valve follows the controller's commands: armed, no bench condition, not neutral
        by the stale-command watchdog (what the controller's anti-windup reads)."""
        return self.state == STATE_ARMED and not self.bench and not self._neutral_by_watchdog

    def _event(self, event: str, t_ns: int, value: Any, action: str, detail: str = "") -> SafetyEvent:
        self.event_count += 1
        record = SafetyEvent(event, int(t_ns), value, action, detail, self.valve_follows, self.event_count)
        self.events.append(record)
        self.counters[f"event.{event}"] += 1
        self.last_event = record
        return record

    def drain_events(self) -> list[SafetyEvent]:
        events, self.events = self.events, []
        return events

    def status(self) -> dict[str, Any]:
        """JSON-ready summary for ``plant_status``."""
        return {
            "state": self.state, "valve_follows": self.valve_follows, "bench_conditions": dict(self.bench),
            "paired_controller": self.paired, "pairing": self.pairing_id,
            "second_publishers": list(self.second_publishers),
            "counters": dict(sorted(self.counters.items())), "events": self.event_count,
            "last_event": None if self.last_event is None else self.last_event.as_dict(),
            "applied_command_age_max_s": None if self.applied_age_max_ns is None else self.applied_age_max_ns * 1e-9,
            "refused_commands": {k: v.count for k, v in sorted(self._refused.items()) if not k.startswith("pair")},
            "valve_limit_V": self.config.valve_limit_V,
            "stale_timeout_s": self.config.stale_timeout_ns * 1e-9 if self.config.stale_timeout_ns else None,
            "stale_ramp_V_per_s": self.config.stale_ramp_V_per_s or None,
        }

    # ------------------------------------------------------------------ requests
    def arm(self, now_ns: int, command_publishers: Iterable[Endpoint | str] = (), switch: bool = False) -> Verdict:
        """Arm (the valve may move). ``command_publishers``: the publishers on the command topic
        now (the ROS graph; a bare string is a node name). ``switch``: an explicit arm (the
        ``~/arm`` service, an operator's action): if the one publisher is not the paired
        endpoint (a restarted or another controller), the pairing is revoked and the next
        pairing request is granted; without it (``auto_arm``) arming is refused then."""
        if self.state == STATE_ESTOP:
            return self._refuse_request(now_ns, "arm", "e-stop latched; reset first")
        if self.state == STATE_FAULT:
            return self._refuse_request(now_ns, "arm", "bench fault latched; reset (~/reset) once the bench's "
                                        "fault bit has cleared, then arm")
        if not self._limits_ok:
            return self._refuse_request(now_ns, "arm", f"{self._limit_reason}; bring it back in range first")
        if not self.sample_ok:
            return self._refuse_request(now_ns, "arm", f"sensor fault: {self._sensor_reason}")
        publishers = _endpoints(command_publishers)
        wanted = self.config.controller
        if len(publishers) > 1:
            return self._refuse_request(now_ns, "arm", f"{len(publishers)} publishers on the command topic "
                                        f"({_names(publishers)}): one controller per plant; stop the others (a "
                                        "killed process stays in the graph until its DDS lease runs out)")
        if wanted and publishers and not node_matches(publishers[0].node, wanted):
            return self._refuse_request(now_ns, "arm", f"{publishers[0].node} publishes on the command topic, "
                                        f"not the controller {wanted!r}")
        paired = self._paired_endpoint
        if paired is not None and publishers and not _same_endpoint(publishers[0], paired):
            if not switch:
                return self._refuse_request(now_ns, "arm", f"{publishers[0].node} on the command topic is not the "
                                            f"paired controller {paired.node} (another endpoint); an explicit arm "
                                            "(~/arm) switches to it")
            self._unpair(now_ns, f"explicit arm: {publishers[0].node} on the command topic replaces {paired.node}")
        if self.state == STATE_ARMED:
            return Verdict(True, "already armed")
        self.state = STATE_ARMED
        self._neutral_by_watchdog = False
        self._armed_ns = now_ns
        self._ready_since_arm = False            # until a sample after the arm shows the bench ready
        self._neutral_phase_ended()
        self._event("armed", now_ns, None, "valve follows the paired controller",
                    f"paired with {self.paired}" if self.paired else "no controller paired yet")
        return Verdict(True, "armed")

    def disarm(self, now_ns: int, reason: str = "disarm requested") -> Verdict:
        """Valve neutral, commands no longer applied (until armed again)."""
        if self.state in (STATE_ESTOP, STATE_FAULT):
            return Verdict(True, f"{self.state} latched (valve neutral)")
        was = self.state
        self.state = STATE_DISARMED
        self._neutral()
        if was == STATE_ARMED:
            self._event("disarmed", now_ns, None, "valve neutral", reason)
        return Verdict(True, "disarmed")

    def estop(self, now_ns: int, reason: str = "e-stop requested") -> Verdict:
        """Latch neutral until :meth:`reset`."""
        if self.state != STATE_ESTOP:
            self.state = STATE_ESTOP
            self._neutral()
            self._event("estop", now_ns, None, "valve neutral, latched until reset", reason)
        return Verdict(True, "e-stop latched: valve neutral until reset")

    def reset(self, now_ns: int) -> Verdict:
        """Release a latched e-stop or bench fault, once the bench no longer reports one; the
        plant stays disarmed until armed again."""
        if self.state not in (STATE_ESTOP, STATE_FAULT):
            return self._refuse_request(now_ns, "reset", f"nothing to reset (state {self.state})")
        held = [f"{meaning} ({self.bench[meaning]})" for meaning in LATCHING_CONDITIONS if meaning in self.bench]
        if held:
            return self._refuse_request(now_ns, "reset", f"the bench still reports {', '.join(held)}; reset once "
                                        "it has cleared")
        what = "e-stop" if self.state == STATE_ESTOP else "bench fault"
        self.state = STATE_DISARMED
        self._event("reset", now_ns, None, f"{what} released; disarmed until armed")
        return Verdict(True, f"{what} released; disarmed (arm to move the valve)")

    # ------------------------------------------------------------------ bench status
    def bench_conditions(self, now_ns: int, conditions: Mapping[str, str]) -> None:
        """The bench's status conditions at this sample (meaning -> the bits that say so; the
        backend's ``take_conditions()``): the "Bench status" rules of the module docstring."""
        previous = self.bench
        if not conditions and not previous:
            if not self._ready_since_arm:
                self._ready_since_arm = True
            return
        if conditions == previous:
            if "not_ready" in conditions and self.state == STATE_ARMED:
                self._not_ready(now_ns, conditions["not_ready"])
            return
        self.bench = current = dict(conditions)
        for meaning, state in LATCHING_CONDITIONS.items():
            if meaning in current and meaning not in previous:
                self.counters[f"bench_{meaning}"] += 1
                was = self.state
                if self.state != STATE_ESTOP:            # an e-stop outranks a fault
                    self.state = state
                self._neutral()
                self._event(f"bench_{meaning}", now_ns, None,
                            "valve neutral, disarmed, latched until a reset after it clears"
                            + ("" if was == STATE_ARMED else f" (was {was})"), current[meaning])
            elif meaning in previous and meaning not in current:
                latched = self.state in (STATE_ESTOP, STATE_FAULT)
                self._event(f"bench_{meaning}_cleared", now_ns, None,
                            "still latched: reset (~/reset), then arm" if latched else "nothing latched",
                            previous[meaning])
        if "not_ready" in current:
            if self.state == STATE_ARMED:
                self._not_ready(now_ns, current["not_ready"])
        elif self.state == STATE_ARMED:
            self._ready_since_arm = True
            self._neutral_phase_ended()           # the commands were 0 V while not ready: ramp in
            if self._not_ready_since is not None:
                self._not_ready_since = None
                self._event("bench_ready", now_ns, None, "valve follows the controller again (ramp-in)",
                            previous.get("not_ready", ""))
        if self.state != STATE_ARMED:
            self._not_ready_since = None

    def _not_ready(self, now_ns: int, detail: str) -> None:
        """Armed while the bench reports not ready (see the module docstring)."""
        self._neutral()
        if not self._ready_since_arm and self._armed_ns is not None and now_ns - self._armed_ns < NOT_READY_GRACE_NS:
            return                               # the arm's own enable not yet seen by the bench
        if self._not_ready_since is None:
            self._not_ready_since = now_ns
            self.counters["bench_not_ready"] += 1
            self._event("bench_not_ready", now_ns, None, "valve neutral, integrators held; disarmed if not ready "
                        f"for {NOT_READY_DISARM_NS * 1e-9:g} s", detail)
        elif now_ns - self._not_ready_since >= NOT_READY_DISARM_NS:
            self._not_ready_since = None
            self.disarm(now_ns, f"the bench not ready for {NOT_READY_DISARM_NS * 1e-9:g} s ({detail}); arm again "
                        "once it is ready")

    def _refuse_request(self, now_ns: int, what: str, reason: str) -> Verdict:
        self.counters[f"refused_{what}"] += 1
        self._event(f"{what}_refused", now_ns, None, "request refused", reason)
        return Verdict(False, reason)

    def _neutral(self) -> None:
        self._last_u = 0.0
        self._expires_ns = None
        self.ramp.stop()
        self._ramp_pending = False
        self._stale_ramp = None

    def _neutral_phase_ended(self) -> None:
        """The valve may follow the controller again: the next applied command starts the
        ramp-in (if there is one)."""
        self._ramp_pending = self.config.neutral_ramp_V_per_s > 0

    # ------------------------------------------------------------------ commands
    def pair(self, now_ns: int, command_publishers: Iterable[Endpoint | str] = ()) -> Pairing:
        """A pairing request (the plant's ``plant/pair`` service): granted while nothing is
        paired and exactly one publisher is on the command topic (with ``controller`` set: a
        node of that name); the answer carries the token for that controller alone."""
        publishers = _endpoints(command_publishers)
        wanted = self.config.controller
        if self._paired_endpoint is not None and publishers == [self._paired_endpoint]:
            # The paired endpoint alone asks again: its answer was lost (a controller gives up on
            # an unanswered request and asks anew). The same token, no new pairing; the plant
            # can tell no more about the asker than at the first grant.
            assert self._token is not None
            self.counters["pair_answers_repeated"] += 1
            return Pairing(True, f"paired with {self.paired} (answered again)", int(self._token))
        if self._paired_endpoint is not None:
            reason = (f"the plant is paired with {self.paired} (pairing {self.pairing_id}); one controller per "
                      f"plant. To switch: stop {self.paired}, then arm the plant explicitly (its ~/arm service); "
                      "the next pairing request is then granted")
        elif not publishers or (len(publishers) == 1 and publishers[0].node == UNNAMED):
            reason = "no (named) publisher on the command topic yet (the ROS graph); ask again once it is discovered"
        elif len(publishers) > 1:
            reason = (f"{len(publishers)} publishers on the command topic ({_names(publishers)}): one controller "
                      "per plant; stop the others")
        elif wanted and not node_matches(publishers[0].node, wanted):
            reason = f"{publishers[0].node} publishes on the command topic, not the controller {wanted!r}"
        else:
            token = int(self._token_source())
            if not 1 <= token < TOKEN_LIMIT:
                raise ValueError(f"pairing token {token!r} outside [1, 2**53)")
            self._token = float(token)
            self._paired_endpoint = publishers[0]
            self.paired = publishers[0].node
            self.pairing_id = secrets.token_hex(4)
            self.pairings += 1
            self._last_stamp_ns = None          # a new controller numbers its answers anew
            self._event("paired", now_ns, {"controller": self.paired, "pairing": self.pairing_id},
                        "commands carrying its pairing token drive the valve")
            return Pairing(True, f"paired with {self.paired}", token)
        if self._paired_endpoint is None and (not publishers or publishers[0].node == UNNAMED):
            self.counters["pair_requests_early"] += 1
            return Pairing(False, reason)          # a controller asking early: counted, not an event
        self.counters["refused_pair"] += 1
        entry = self._refused.setdefault("pair", _Refused())
        entry.count += 1
        if entry.last_report_ns is None or now_ns - entry.last_report_ns >= REFUSAL_REPORT_INTERVAL_NS:
            entry.last_report_ns = now_ns
            self._event("pair_refused", now_ns, None, "request refused", f"{reason}; {entry.count} refused so far")
        return Pairing(False, reason)

    def _unpair(self, now_ns: int, reason: str) -> None:
        old = self.paired
        self._token = None
        self._paired_endpoint = None
        self.paired = self.pairing_id = None
        self._event("unpaired", now_ns, old, "the token of the controller paired before is revoked; the next "
                    "pairing request is granted", reason)

    def check_publishers(self, now_ns: int, command_publishers: Iterable[Endpoint | str],
                         matched: int = 0) -> None:
        """The publishers on the command topic now (the ROS graph; ``matched``: the command
        reader's matched publisher count, which may know of one the graph does not show yet).
        More than one: named and recorded once per change (event ``second_publisher``); while
        armed the valve goes neutral and the plant disarms (re-arming needs ~/arm once one is
        left)."""
        publishers = _endpoints(command_publishers)
        count = max(len(publishers), matched)
        if count <= 1:
            self._publisher_alarm = None
            self.second_publishers = []
            return
        paired = self._paired_endpoint
        names = sorted(p.node + (" (paired)" if paired is not None and _same_endpoint(p, paired) else "")
                       for p in publishers)
        names += ["(not in the graph yet)"] * (count - len(publishers))
        self.second_publishers = names
        key = (count, tuple(sorted(publishers)))
        if key == self._publisher_alarm:
            return
        self._publisher_alarm = key
        self.counters["second_publisher"] += 1
        was_armed = self.state == STATE_ARMED
        if was_armed:
            self.state = STATE_DISARMED
            self._neutral()
        self._event("second_publisher", now_ns, names,
                    "valve neutral, disarmed" if was_armed else "recorded (the plant is not armed)",
                    f"{count} publishers on the command topic ({', '.join(names)}): one controller per plant, and "
                    "commands of two publishers cannot be told apart (the token travels in clear); stop the "
                    "other one, then re-arm (~/arm)")

    def token_accepted(self, now_ns: int, token: float | None, publishers: int = 1) -> bool:
        """True if a command carrying ``token`` (None or NaN: none) is the paired controller's;
        ``publishers``: the command reader's matched publisher count (more than one while armed:
        disarmed first, :meth:`check_publishers`; its commands then give neutral). Refusals are
        counted (commands before any pairing only as ``commands_unpaired``)."""
        if publishers > 1 and self.state == STATE_ARMED:
            self.check_publishers(now_ns, (), publishers)
        expected = self._token
        if expected is None:
            self.counters["commands_unpaired"] += 1
            return False
        if token == expected:
            return True
        kind, reason = (("missing_token", "no pairing token") if token is None or token != token
                        else ("wrong_token", "not the pairing token of the paired controller"))
        self.counters["refused_token"] += 1
        entry = self._refused.setdefault(kind, _Refused())
        entry.count += 1
        if entry.last_report_ns is None or now_ns - entry.last_report_ns >= REFUSAL_REPORT_INTERVAL_NS:
            entry.last_report_ns = now_ns
            self._event("command_refused", now_ns, kind, "command ignored",
                        f"{reason} (paired: {self.paired}); {entry.count} refused so far")
        return False

    def command(self, now_ns: int, token: float | None, u_V: float, stamp_ns: int | None = None,
                publishers: int = 1) -> float | None:
        """The voltage to apply for this command, or None to leave the valve as it is
        (a refused token, a stale or superseded command). The paired controller's command
        while disarmed or e-stopped gives 0.0 (neutral; a lockstep step still advances).

        ``token``: the command's pairing token (None: none); ``publishers``: the command
        reader's matched publisher count (:meth:`token_accepted`). ``stamp_ns``: realtime: the
        stamp of the sample the command answers (same time base as ``now_ns``), checked against
        the stale timeout and keep-last-1; lockstep: None (the protocol matches the stamp). A
        non-finite u gives 0.0 (neutral)."""
        if not self.token_accepted(now_ns, token, publishers):
            return None
        if self.state != STATE_ARMED:
            self.counters["commands_while_disarmed"] += 1
            return 0.0                           # the paired controller, disarmed: neutral
        timeout = self.config.stale_timeout_ns
        if stamp_ns is not None:
            if self._last_stamp_ns is not None and stamp_ns <= self._last_stamp_ns:
                self.counters["dropped_not_newer"] += 1
                return None
            age = now_ns - stamp_ns
            if timeout and age > timeout:
                self.counters["dropped_stale"] += 1
                if self.counters["dropped_stale"] == 1 or self.counters["dropped_stale"] % 100 == 0:
                    self._event("stale_command", now_ns, age * 1e-9, "dropped (never applied)",
                                f"command for stamp {stamp_ns} is {age * 1e-9:.6f} s old > stale timeout "
                                f"{timeout * 1e-9:g} s; {self.counters['dropped_stale']} dropped so far")
                return None
        if self.bench:                           # armed, the bench not ready: neutral
            self.counters["commands_while_not_ready"] += 1
            self._neutral()
            self._last_applied_ns = now_ns
            self._note_applied(now_ns, stamp_ns)
            return 0.0
        u = float(u_V)
        if not math.isfinite(u):
            self.counters["not_finite_command"] += 1
            self._event("command_not_finite", now_ns, u, "valve neutral for this command",
                        f"from {self.paired}")
            self._neutral()
            self._neutral_phase_ended()          # the next finite command ramps in
            self._last_applied_ns = now_ns
            self._note_applied(now_ns, stamp_ns)
            return 0.0
        limit = self.config.valve_limit_V
        if u > limit or u < -limit:
            self.counters["saturated"] += 1
            if self.counters["saturated"] == 1 or self.counters["saturated"] % 1000 == 0:
                self._event("command_saturated", now_ns, u, f"saturated to {math.copysign(limit, u):g} V",
                            f"{self.counters['saturated']} saturated so far")
            u = math.copysign(limit, u)
        fading = self._stale_level(now_ns)       # the valve's command in a ramp to neutral (0 V without one)
        if self._neutral_by_watchdog:            # this fresh command ends the watchdog's neutral
            self._neutral_phase_ended()
            self._last_u = fading                # the slew limit starts from where the valve is
        if self._ramp_pending:
            self._ramp_pending = False
            # After a ramp to neutral caught midway, the ramp-in starts from the valve's |u| then
            # (never a step down to 0 V and up again): its bound is |fading| now.
            self.ramp.begin(now_ns - int(abs(fading) / self.config.neutral_ramp_V_per_s * 1e9))
            self.counters["ramp_ins"] += 1
        if self.ramp.start_ns is not None:
            u, clamped = self.ramp.limit(now_ns, u, limit)
            if clamped:
                self.counters["ramp_limited"] += 1
        rate = self.config.slew_rate_V_per_s
        if rate and self._last_applied_ns is not None:
            step = rate * max(now_ns - self._last_applied_ns, 0) * 1e-9
            if abs(u - self._last_u) > step:
                self.counters["slew_limited"] += 1
                u = self._last_u + math.copysign(step, u - self._last_u)
        self._last_u = u
        self._last_applied_ns = now_ns
        self._note_applied(now_ns, stamp_ns)
        return u

    def _note_applied(self, now_ns: int, stamp_ns: int | None) -> None:
        self.counters["applied"] += 1
        if stamp_ns is None:
            return
        age = now_ns - stamp_ns
        if self.applied_age_max_ns is None or age > self.applied_age_max_ns:
            self.applied_age_max_ns = age
        self._last_stamp_ns = stamp_ns
        timeout = self.config.stale_timeout_ns
        self._expires_ns = stamp_ns + timeout if timeout else None
        self._stale_ramp = None
        if self._neutral_by_watchdog:
            self._neutral_by_watchdog = False
            self._event("commands_back", now_ns, age * 1e-9, "valve follows the controller again")

    def watchdog(self, now_ns: int, stalled_since_ns: int | None = None) -> int | None:
        """Realtime: if the applied command has outlived the stale timeout with no fresh one,
        the time [ns] from which the valve must be neutral, or start its ramp to neutral
        (:meth:`stale_ramp`), once per lapse; else None. ``stalled_since_ns``: the caller's
        previous tick when its ticks stopped before this one (it missed some): a lapse that
        began after it is a ``host_stall`` (the host stopped the plant, which could not look),
        else ``no_fresh_command`` (a silent controller)."""
        expires = self._expires_ns
        if expires is None or now_ns <= expires or self._neutral_by_watchdog:
            return None
        held = self._last_u
        self._neutral_by_watchdog = True
        self._neutral()
        self.counters["watchdog_neutral"] += 1
        rate = self.config.stale_ramp_V_per_s
        timeout_s = self.config.stale_timeout_ns * 1e-9
        if rate and held:
            self._stale_ramp = (held, expires)
            action = (f"valve neutral by a ramp from {held:.4g} V at {rate:g} V/s (within "
                      f"{abs(held) / rate:.3g} s) until a fresh command")
        else:
            action = "valve neutral until a fresh command"
        age_s = (now_ns - expires) * 1e-9 + timeout_s
        if stalled_since_ns is not None and stalled_since_ns <= expires:
            self.counters["host_stall_neutral"] += 1
            self._event("host_stall", now_ns, age_s, action,
                        f"the plant's own ticks stopped for {(now_ns - stalled_since_ns) * 1e-9:.4g} s across the "
                        f"stale timeout {timeout_s:g} s: the machine stalled the plant (not a silent controller)")
        else:
            self._event("no_fresh_command", now_ns, age_s, action,
                        f"no command within the stale timeout {timeout_s:g} s")
        return expires

    def stale_ramp(self, now_ns: int) -> float | None:
        """Realtime, each tick after :meth:`watchdog`: the voltage of the ramp to neutral at
        ``now_ns`` (its magnitude falling at ``stale_ramp_V_per_s`` from the held command since
        the expiry), 0.0 once when it has reached neutral, None when no ramp runs (a fresh
        command ends it)."""
        ramp = self._stale_ramp
        if ramp is None:
            return None
        held, since = ramp
        u = self._stale_fade.toward_neutral(held, since, now_ns)
        if u != 0.0:
            return u
        self._stale_ramp = None
        last = self._last_stamp_ns
        self._event("neutral_reached", now_ns, None if last is None else (now_ns - last) * 1e-9,
                    "the ramp ended: u = 0 V", f"from {held:.4g} V; value: seconds since the last applied "
                    "command's sample")
        return 0.0

    def _stale_level(self, now_ns: int) -> float:
        """The command [V] the running ramp to neutral holds at ``now_ns``; 0.0 without one."""
        ramp = self._stale_ramp
        return 0.0 if ramp is None else self._stale_fade.toward_neutral(ramp[0], ramp[1], now_ns)

    def stale_ramp_end_ns(self) -> int | None:
        """When the running ramp to neutral reaches 0 V [ns], None without one."""
        ramp = self._stale_ramp
        if ramp is None:
            return None
        held, since = ramp
        return since + int(math.ceil(abs(held) / self.config.stale_ramp_V_per_s * 1e9))

    # ------------------------------------------------------------------ measurements
    def check_measurement(self, now_ns: int, y_m: float, v_m_per_s: float, p1_Pa: float, p2_Pa: float,
                          f_net_N: float, sensor_faults: Sequence[str] = ()) -> str | None:
        """Check one sample. Returns a fault message (a non-finite or physically impossible
        state of a simulated plant: the run must stop, valve neutral) or None. On a bench
        (``state_faults_stop_run`` False) the same, or ``sensor_faults`` named by the backend
        (frozen, spiked, out of range), is a sensor fault: valve neutral, disarmed, and
        :attr:`sample_ok` False (the node withholds the sample). A soft-limit violation while
        armed disarms (valve neutral) and is reported; it is not a fault."""
        if sensor_faults:
            self._sensor_fault(now_ns, ", ".join(sensor_faults), None)
            return None
        y_lo, y_hi, p_lo, p_hi = self._fast
        isfinite = math.isfinite
        # NaN fails every comparison, so a NaN y, P1 or P2 takes the full path below.
        if (y_lo <= y_m <= y_hi and p_lo <= p1_Pa <= p_hi and p_lo <= p2_Pa <= p_hi and isfinite(v_m_per_s)
                and (isfinite(f_net_N) or (self.config.net_force_optional and f_net_N != f_net_N))):
            self._limits_ok = True
            self._pressure_beyond = 0
            if not self.sample_ok:
                self._sensors_back(now_ns)
            return None
        c = self.config
        y_m, v_m_per_s, p1_Pa, p2_Pa, f_net_N = (float(y_m), float(v_m_per_s), float(p1_Pa), float(p2_Pa),
                                                 float(f_net_N))
        values = (("y_m", y_m), ("y_dot_m_per_s", v_m_per_s), ("P1_Pa", p1_Pa), ("P2_Pa", p2_Pa))
        for name, value in values + ((("F_net_N", f_net_N),) if not c.net_force_optional or not math.isnan(f_net_N)
                                     else ()):
            if not math.isfinite(value):
                return self._fault(now_ns, name, value, "not finite")
        if not c.stroke_min_m <= y_m <= c.stroke_max_m:
            return self._fault(now_ns, "y_m", y_m, f"outside the stroke [{c.stroke_min_m:g}, {c.stroke_max_m:g}] m")
        for name, value in (("P1_Pa", p1_Pa), ("P2_Pa", p2_Pa)):
            if not c.physical_pressure_min_Pa <= value <= c.physical_pressure_max_Pa:
                return self._fault(now_ns, name, value, f"outside [{c.physical_pressure_min_Pa:g}, "
                                                        f"{c.physical_pressure_max_Pa:g}] Pa")
        reason = ""
        if not c.soft_stroke_min_m <= y_m <= c.soft_stroke_max_m:
            reason, event, value = (f"position y = {y_m:.6g} m outside the soft stroke limits "
                                    f"[{c.soft_stroke_min_m:g}, {c.soft_stroke_max_m:g}] m"), "stroke_limit", y_m
        trip = bool(reason)
        low, high = self._pressure_band
        beyond = [(name, p) for name, p in (("P1", p1_Pa), ("P2", p2_Pa)) if not low <= p <= high]
        if beyond:
            self._pressure_beyond += 1
            if not reason:
                name, p = beyond[0]
                reason, event, value = (f"pressure {name} = {p:.6g} Pa outside the limits [{c.pressure_min_Pa:g}, "
                                        f"{c.pressure_max_Pa:g}] Pa by more than the sensor tolerance "
                                        f"{c.pressure_tolerance_Pa:g} Pa for {self._pressure_beyond} "
                                        "consecutive sample(s)"), "pressure_limit", p
                trip = self._pressure_beyond >= c.pressure_debounce_samples
        else:
            self._pressure_beyond = 0
        if not self.sample_ok:
            self._sensors_back(now_ns)
        self._limits_ok = not reason
        self._limit_reason = reason
        if trip and self.state == STATE_ARMED:
            self.state = STATE_DISARMED
            self._neutral()
            self.counters["limit_trips"] += 1
            self._event(event, now_ns, value, "valve neutral, disarmed", reason)
        return None

    def _sensor_fault(self, now_ns: int, reason: str, value: float | None) -> None:
        self.counters["sensor_fault_samples"] += 1
        self._sensor_reason = reason
        if self.sample_ok:
            self.sample_ok = False
            self.counters["sensor_faults"] += 1
            was_armed = self.state == STATE_ARMED
            if was_armed:
                self.state = STATE_DISARMED
            self._neutral()
            self._event("sensor_fault", now_ns, value, "valve neutral, disarmed, samples withheld" if was_armed
                        else "samples withheld", reason)
        return None

    def _sensors_back(self, now_ns: int) -> None:
        self.sample_ok = True
        self._event("sensors_valid", now_ns, None, "samples published again; disarmed until armed",
                    f"after {self.counters['sensor_fault_samples']} faulty samples in all")
        self._sensor_reason = ""

    def _fault(self, now_ns: int, name: str, value: float, what: str) -> str | None:
        if not self.config.state_faults_stop_run:
            self._sensor_fault(now_ns, f"sensor {name} = {value!r} {what}", value)
            return None
        message = f"plant state {name} = {value!r} {what}"
        self.counters["state_faults"] += 1
        self.state = STATE_DISARMED if self.state != STATE_ESTOP else self.state
        self._neutral()
        self._event("state_fault", now_ns, value, "valve neutral, run stopped", message)
        return message


def _same_endpoint(a: Endpoint, b: Endpoint) -> bool:
    """The same publisher: the same GID where both are known, else the same node name."""
    return a.gid == b.gid if a.gid and b.gid else a.node == b.node


def config_for_plant(plant: Any, *, valve_limit_V: float = 100.0, slew_rate_V_per_s: float = 0.0,
                     neutral_ramp_V_per_s: float = 0.0, stale_timeout_ns: int = 0, stale_ramp_V_per_s: float = 0.0,
                     soft_stroke_margin_m: float | None = None,
                     soft_stroke_limits_m: Sequence[float | None] = (None, None),
                     pressure_limits_Pa: Sequence[float | None] = (None, None),
                     pressure_tolerance_Pa: float = 0.0,
                     pressure_debounce_samples: int = PRESSURE_DEBOUNCE_SAMPLES,
                     controller: str = "",
                     net_force_optional: bool = False, state_faults_stop_run: bool = True) -> SupervisorConfig:
    """A :class:`SupervisorConfig` whose physical bounds come from ``plant``
    (:class:`ehs_ros.model.PlantParameters`): the stroke [stroke_min_m, stroke_max_m] and the
    pressures [Pr_Pa, Ps_Pa]. Soft stroke limits default to the stroke shrunk by
    ``soft_stroke_margin_m`` (default 5 % of the stroke length) at each end; pressure limits
    default to [Pr_Pa, Ps_Pa] (a reading beyond supply or below return pressure), tripped
    beyond ``pressure_tolerance_Pa`` (the backend's sensor accuracy) for
    ``pressure_debounce_samples`` consecutive samples.

    Physical bounds: the stroke widened by 1 % of its length; for a simulated plant
    (``state_faults_stop_run``) the pressures [Pr, Ps] widened by 5 % of the span. On a bench
    no reading inside the transducer's range is impossible (a load can drive a chamber above
    supply; the backend reports a reading outside the transducer's range as invalid, NaN), so
    there the pressure limits alone act (neutral, disarm), without physical pressure bounds."""
    length = plant.stroke_max_m - plant.stroke_min_m
    margin = 0.05 * length if soft_stroke_margin_m is None else soft_stroke_margin_m
    low, high = soft_stroke_limits_m
    p_low, p_high = pressure_limits_Pa
    # A sensor reading may exceed the ideal bounds a little on a bench; the model clamps to
    # them exactly. Beyond these slack bounds a state is physically impossible.
    p_slack = 0.05 * (plant.Ps_Pa - plant.Pr_Pa)
    y_slack = 0.01 * length
    return SupervisorConfig(
        valve_limit_V=valve_limit_V, slew_rate_V_per_s=slew_rate_V_per_s,
        neutral_ramp_V_per_s=neutral_ramp_V_per_s, stale_timeout_ns=stale_timeout_ns,
        stale_ramp_V_per_s=stale_ramp_V_per_s,
        stroke_min_m=plant.stroke_min_m - y_slack, stroke_max_m=plant.stroke_max_m + y_slack,
        soft_stroke_min_m=plant.stroke_min_m + margin if low is None else low,
        soft_stroke_max_m=plant.stroke_max_m - margin if high is None else high,
        pressure_min_Pa=plant.Pr_Pa if p_low is None else p_low,
        pressure_max_Pa=plant.Ps_Pa if p_high is None else p_high,
        pressure_tolerance_Pa=pressure_tolerance_Pa, pressure_debounce_samples=pressure_debounce_samples,
        physical_pressure_min_Pa=plant.Pr_Pa - p_slack if state_faults_stop_run else -math.inf,
        physical_pressure_max_Pa=plant.Ps_Pa + p_slack if state_faults_stop_run else math.inf,
        controller=controller, net_force_optional=net_force_optional,
        state_faults_stop_run=state_faults_stop_run)
