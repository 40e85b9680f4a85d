"""One control step: reference, derivative source, law and output clamp.

:func:`control_step` is the single implementation of what the controller does at a sample;
the offline simulator's compiled loop and the ROS controller node (through
:class:`Controller`) both call it, so a lockstep ROS run reproduces the offline one.

Derivative sources for (e_dot, e_ddot), e = y - y_d:

- ``ideal``: the true state, disturbance included (what the paper's simulation feeds the
  laws): e_ddot = F_net/m - y_d_ddot with the plant's net force on the mass.
- ``model``: from y_dot, P1, P2 and the nominal model, disturbance unknown:
  e_ddot = (A1*P1 - A2*P2 - b*y_dot - F_l)/m - y_d_ddot.
- ``differentiator``: Levant's robust exact differentiator on the sampled e alone.

Sample times are computed from integer nanoseconds (:func:`sample_time`) so that a time
carried in a ROS header stamp gives the bit-identical float.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any
from collections.abc import Mapping

import numba as nb
import numpy as np

from .config import ConfigError
from .validation import NODE_CONTROL_PERIOD_S, ControlPeriod, check_choice, check_number, check_period
from .differentiator import DEFAULT_LAMBDAS, STATE_SIZE as RED_STATE_SIZE, red_step
from .laws import MEMORY_SIZE, get_law
from .law_loop import law_step
from .numerics import cold_path, sincos
from .model import M_FNET, M_P1, M_P2, M_V, M_Y, P_A1, P_A2, P_B, P_FL, P_INV_M, PlantParameters, plant_constants

SOURCE_IDEAL, SOURCE_MODEL, SOURCE_DIFFERENTIATOR = 0, 1, 2
DERIVATIVE_SOURCES = {"ideal": SOURCE_IDEAL, "model": SOURCE_MODEL, "differentiator": SOURCE_DIFFERENTIATOR}

# Controller configuration vector.
C_UMAX, C_TACT, C_SOURCE, C_RED_L, C_LAM0, C_LAM1, C_LAM2 = range(7)
N_CTRL = 7
# Reference vector: y_d = A*sin(w*t) + offset.
R_AMP, R_W, R_OFF = range(3)
# Diagnostics vector written by control_step.
D_E, D_EDOT, D_EDDOT, D_YD = range(4)
N_DIAG = 4


def sample_time(k: int, tau_ns: int) -> float:
    """Time of sample k [s] from the integer period [ns] (same float as the kernels)."""
    return float(k * tau_ns) * 1e-9


#: The controller's default control period (NODE_CONTROL_PERIOD_S, 1 ms).
DEFAULT_PERIOD = check_period(NODE_CONTROL_PERIOD_S)


@nb.njit(cache=True, _nrt=False, inline="always", error_model="numpy")
def errors_c(t: float, y: float, v: float, p1: float, p2: float, fnet: float, ref: tuple, c: tuple,
             ctrl: tuple, red_state: np.ndarray, tau: float) -> tuple[float, float, float, float]:
    """(e, e_dot, e_ddot, y_d) from the measurement's values, by the configured source
    (ref, c, ctrl: the packed reference, plant and controller vectors as tuples)."""
    a = ref[R_AMP]
    w = ref[R_W]
    sin_wt, cos_wt = sincos(w * t)     # one libm call, the bits of math.sin and math.cos
    yd0 = a * sin_wt + ref[R_OFF]
    e = y - yd0
    source = int(ctrl[C_SOURCE])
    if source == 2:
        e_dot, e_ddot = red_step(e, tau, ctrl[C_RED_L], ctrl[C_LAM0], ctrl[C_LAM1], ctrl[C_LAM2], red_state)
    else:
        e_dot = v - a * w * cos_wt
        if source == 0:
            accel = fnet * c[P_INV_M]
        else:
            force = c[P_A1] * p1 - c[P_A2] * p2
            accel = (force - c[P_B] * v - c[P_FL]) * c[P_INV_M]
        e_ddot = accel + a * w * w * sin_wt
    return e, e_dot, e_ddot, yd0


@nb.njit(cache=True, _nrt=False, inline="always", error_model="numpy")
def reference_constants(ref: np.ndarray) -> tuple:
    """The packed reference vector as a tuple (index with ``R_*``)."""
    return (ref[0], ref[1], ref[2])


@nb.njit(cache=True, _nrt=False, inline="always", error_model="numpy")
def ctrl_constants(ctrl: np.ndarray) -> tuple:
    """The packed controller vector as a tuple (index with ``C_*``)."""
    return (ctrl[0], ctrl[1], ctrl[2], ctrl[3], ctrl[4], ctrl[5], ctrl[6])


@nb.njit(cache=True, _nrt=False, inline="always", error_model="numpy")
def tracking_errors(t: float, meas: np.ndarray, ref: np.ndarray, plant_p: np.ndarray,
                    ctrl: np.ndarray, red_state: np.ndarray, tau: float, diag: np.ndarray) -> None:
    """(e, e_dot, e_ddot, y_d) into diag from the measurement, by the configured source."""
    diag[D_E], diag[D_EDOT], diag[D_EDDOT], diag[D_YD] = errors_c(
        t, meas[M_Y], meas[M_V], meas[M_P1], meas[M_P2], meas[M_FNET], reference_constants(ref),
        plant_constants(plant_p), ctrl_constants(ctrl), red_state, tau)


@nb.njit(_nrt=False, inline="always", error_model="numpy")
def control_c(law, law_params: np.ndarray, memory: np.ndarray, t: float, y: float, v: float, p1: float,
              p2: float, fnet: float, ref: tuple, c: tuple, ctrl: tuple, red_state: np.ndarray,
              tau: float) -> tuple[float, float, float, float, float]:
    """(u [V], e, e_dot, e_ddot, y_d): the scalar body of :func:`control_step` (the offline
    loop calls it directly with the state in registers; the same source, the same bits)."""
    e, e_dot, e_ddot, yd0 = errors_c(t, y, v, p1, p2, fnet, ref, c, ctrl, red_state, tau)
    if t < ctrl[C_TACT]:
        return 0.0, e, e_dot, e_ddot, yd0
    u = law(e, e_dot, e_ddot, law_params, memory, tau)
    u_max = ctrl[C_UMAX]
    if u != u:                # NaN guard: a law bug must never reach the valve
        return 0.0, e, e_dot, e_ddot, yd0
    # The clamp as a predicted branch: within the limit (a bang-bang law's +-alpha, always with
    # u_max = alpha) min/max return u itself, bit for bit, and u goes on to the plant without
    # two min/max on the loop's dependency chain (ehs_ros.numerics.cold_path).
    if not ((u >= -u_max) & (u <= u_max)):
        cold_path()
        u = min(max(u, -u_max), u_max)
    return u, e, e_dot, e_ddot, yd0


# Not cache=True: numba keys a Dispatcher-typed argument (``law``) by a per-process UUID, so
# the on-disk cache never hits, gains one entry per process, and saving its index can fail
# with "ReferenceError: underlying object has vanished" (numba issues #6264, #9348).
# Controller calls it through ehs_ros.law_loop.law_step, which inlines it into one wrapper per
# law that numba does cache on disk (the same code, the same bits).
# _nrt=False as for every kernel (see ehs_ros.model): no allocation, no refcount traffic.
@nb.njit(_nrt=False, error_model="numpy")
def control_step(law, law_params: np.ndarray, memory: np.ndarray, t: float, meas: np.ndarray,
                 ref: np.ndarray, plant_p: np.ndarray, ctrl: np.ndarray, red_state: np.ndarray,
                 tau: float, diag: np.ndarray) -> float:
    """The valve voltage [V] for the measurement at time t; diagnostics into diag."""
    u, diag[D_E], diag[D_EDOT], diag[D_EDDOT], diag[D_YD] = control_c(
        law, law_params, memory, t, meas[M_Y], meas[M_V], meas[M_P1], meas[M_P2], meas[M_FNET],
        reference_constants(ref), plant_constants(plant_p), ctrl_constants(ctrl), red_state, tau)
    return u


@dataclass(frozen=True)
class Reference:
    """y_d(t) = amplitude*sin(frequency*t) + offset [m, rad/s, m]."""

    amplitude_m: float = 0.05
    frequency_rad_per_s: float = 0.2 * math.pi
    offset_m: float = 0.0

    def packed(self) -> np.ndarray:
        for name, value in asdict(self).items():
            if not math.isfinite(value):
                raise ConfigError(f"reference {name}={value!r}: must be finite")
        return np.array([self.amplitude_m, self.frequency_rad_per_s, self.offset_m])


@dataclass(frozen=True)
class ControllerSettings:
    """Everything that defines the controller, in SI units. ``period``: the control period, a
    :class:`~ehs_ros.validation.ControlPeriod` checked where the user gave it
    (:func:`~ehs_ros.validation.check_period`); ``tau_s``/``tau_ns`` read it."""

    law: str = "optimal_reaching"
    gains: Mapping[str, float] = field(default_factory=dict)
    period: ControlPeriod = DEFAULT_PERIOD
    derivative_source: str = "ideal"
    reference: Reference = field(default_factory=Reference)
    activation_delay_s: float = 0.0
    u_max_V: float | None = None            # None: the law's own bound (alpha)
    differentiator_lipschitz_m_per_s3: float = 330000.0   # >= C + alpha*KM of the paper
    differentiator_lambdas: tuple[float, float, float] = DEFAULT_LAMBDAS

    def __post_init__(self) -> None:
        spec = get_law(self.law)
        object.__setattr__(self, "gains", spec.resolve(self.gains))
        if not isinstance(self.period, ControlPeriod):
            raise TypeError(f"period={self.period!r}: a ControlPeriod (ehs_ros.validation.check_period)")
        check_choice("derivative_source", self.derivative_source, DERIVATIVE_SOURCES)
        check_number("activation_delay_s", self.activation_delay_s, minimum=0.0, unit="s")
        if self.u_max_V is not None:          # None: the law's own bound
            check_number("u_max_V", self.u_max_V, minimum=0.0, min_open=True, unit="V")
        check_number("differentiator_lipschitz_m_per_s3", self.differentiator_lipschitz_m_per_s3, minimum=0.0,
                     min_open=True, unit="m/s^3")
        self.reference.packed()

    @property
    def tau_s(self) -> float:
        """The control period [s]."""
        return self.period.tau_s

    @property
    def tau_ns(self) -> int:
        """The control period [ns] (a whole number)."""
        return self.period.tau_ns

    def output_limit(self) -> float:
        bound = get_law(self.law).output_bound(dict(self.gains))
        return bound if self.u_max_V is None else min(bound, self.u_max_V)

    def packed_law(self) -> np.ndarray:
        return get_law(self.law).pack(self.gains)

    def packed_ctrl(self) -> np.ndarray:
        c = np.zeros(N_CTRL)
        c[C_UMAX] = self.output_limit()
        c[C_TACT] = self.activation_delay_s
        c[C_SOURCE] = DERIVATIVE_SOURCES[self.derivative_source]
        c[C_RED_L] = self.differentiator_lipschitz_m_per_s3
        c[C_LAM0], c[C_LAM1], c[C_LAM2] = self.differentiator_lambdas
        return c

    def with_changes(self, **changes: Any) -> ControllerSettings:
        values = {f: getattr(self, f) for f in self.__dataclass_fields__}
        values.update(changes)
        return ControllerSettings(**values)

    def as_dict(self) -> dict[str, Any]:
        # The settings' JSON names the period tau_s, as the user does (in the field's place).
        d = {("tau_s" if k == "period" else k): (self.period.tau_s if k == "period" else v)
             for k, v in asdict(self).items()}
        d["gains"] = dict(self.gains)
        d["differentiator_lambdas"] = list(self.differentiator_lambdas)
        return d

    def to_json(self) -> str:
        return json.dumps(self.as_dict(), sort_keys=True)


class Controller:
    """Stateful wrapper of :func:`control_step` (what the ROS controller node holds), called
    through its per-law specialization (ehs_ros.law_loop.law_step: loaded from numba's disk
    cache, not compiled in every process).

    ``switch_law`` changes law and gains between samples; the output stays within the
    output limit, the law memory restarts, the differentiator keeps its state.

    Anti-windup (:attr:`hold`): while the valve does not follow the controller (the plant
    disarmed, e-stopped, a bench fault or not ready, the stale-command neutral: the plant's
    ``valve_follows``), ``hold`` is True and each step leaves the law's memory as it found
    it, so no law's state winds up against a valve that is not moving: the PID's integral
    is held (the 3-SMC laws keep no state; each law's module says what it holds). The output
    is still computed from the current errors. The differentiator's state is *not* held:
    it estimates the derivatives of the measured error, which stay true whatever the valve
    does, so it stays converged for the moment the valve follows again.
    """

    def __init__(self, settings: ControllerSettings, plant: PlantParameters):
        self.plant = plant
        self._plant_p = plant.packed()
        self.red_state = np.zeros(RED_STATE_SIZE)
        self.diag = np.zeros(N_DIAG)
        #: True while the valve does not follow: the law memory is held (see the class docstring).
        self.hold = False
        self._apply(settings)

    def _apply(self, settings: ControllerSettings) -> None:
        self.settings = settings
        self._step_kernel = law_step(settings.law)      # control_step for this law (from the disk cache)
        self._law_p = settings.packed_law()
        self._ctrl = settings.packed_ctrl()
        self._ref = settings.reference.packed()
        self._tau = settings.period.sample_s
        self.memory = np.zeros(MEMORY_SIZE)

    def switch(self, settings: ControllerSettings) -> None:
        """Adopt new settings (already validated by their constructor)."""
        if settings.period != self.settings.period or settings.derivative_source != self.settings.derivative_source:
            self.red_state[:] = 0.0
        self._apply(settings)

    def step(self, t: float, meas: np.ndarray) -> float:
        """Valve voltage [V] for measurement ``meas`` ([y, y_dot, P1, P2, F_net]) at time t [s];
        with :attr:`hold` the law memory is left as it was."""
        if self.hold:
            held = self.memory.copy()
            u: float = self._step_kernel(self._law_p, self.memory, float(t), meas, self._ref, self._plant_p,
                                         self._ctrl, self.red_state, self._tau, self.diag)
            self.memory[:] = held
            return u
        return self._step_kernel(self._law_p, self.memory, float(t), meas, self._ref, self._plant_p,
                                 self._ctrl, self.red_state, self._tau, self.diag)

    def step_arguments(self) -> tuple[Any, ...]:
        """What :meth:`step` calls and its arguments, without ``t`` and ``meas``: ``(step
        kernel, law_params, memory, ref, plant_p, ctrl, red_state, tau, diag)``, the step kernel
        :func:`control_step` for the law (ehs_ros.law_loop.law_step: the same arguments without
        the law's kernel), valid until the next :meth:`switch` (which replaces ``memory``). For
        a caller that binds the step once (ehs_ros.loop.controller_step)."""
        return (self._step_kernel, self._law_p, self.memory, self._ref, self._plant_p, self._ctrl,
                self.red_state, self._tau, self.diag)
