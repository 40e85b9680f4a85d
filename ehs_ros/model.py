"""Asymmetric single-rod cylinder driven by a proportional servo valve (seed paper eqs 1-7).

State ``x = [y, y_dot, P1, P2]`` in SI units: piston position [m], velocity [m/s],
rodless-chamber pressure [Pa], rod-chamber pressure [Pa]. Input: valve voltage ``u`` [V].

    m*y_ddot = A1*P1 - A2*P2 - b*y_dot - F_l + m*d1(t)                       (eq 1, 6-7)
    P1_dot = beta_e/(V01 + A1*y) * (Q1 - A1*y_dot - Ct*(P1 - P2)) + d2/(2*A1)  (eq 4)
    P2_dot = beta_e/(V02 - A2*y) * (-Q2 + A2*y_dot + Ct*(P1 - P2)) - d2/(2*A2)
    u > 0: Q1 = kt*u*sqrt(Ps - P1), Q2 = kt*u*sqrt(P2 - Pr)                   (eq 2)
    u < 0: Q1 = kt*u*sqrt(P1 - Pr), Q2 = kt*u*sqrt(Ps - P2)

d1(t) = a1*sin(w1*t) [m/s^2] is the paper's matched disturbance; d2(t) = a2*sin(w2*t)
[N/s] enters the force rate x3_dot = A1*P1_dot - A2*P2_dot (split between the chambers so
that it adds exactly d2 to x3_dot). Pressures are clamped to [Pr, Ps] inside the square roots
(never NaN) and after every integration substep; the piston stops inelastically at the stroke
ends.

The numerical kernels are numba functions on a packed float64 parameter vector (indices
``P_*`` below) so that the offline simulator and the ROS plant node run the same code.
They are compiled with ``_nrt=False`` (as are the laws, the differentiator and
control_step): they allocate nothing, and without numba's runtime the array arguments are
not reference-counted on every call -- that atomic inc/dec traffic (~40 per control step,
where a branch kept numba from pruning it) cost 3/4 of the offline loop's time.
The arithmetic is in scalar kernels (``*_c``: the state as four floats, the parameters as
the tuple of :func:`plant_constants`), compiled with ``error_model="numpy"`` (no
division-by-zero test and branch on every division; no division here can see a zero: the
volumes, m and the areas are validated > 0). The small kernels are plain cached njit
functions that LLVM inlines into their callers; only :func:`rk4_c` and :func:`advance_state`
are ``inline="always"`` (numba-IR inlining), so that the closed loop holds the whole period
in registers, and :func:`clamp_pressures_c`, the one pressure clamp of the derivative and of
the limits after each substep -- inlining every small kernel at numba's level as well multiplied the loop's
compile time by ~10-20. IEEE arithmetic without fast-math is the same wherever it is
inlined, and the fused multiply-adds are explicit (:func:`ehs_ros.numerics.fma`), so the
array API (plant_advance, plant_measure, rk4_step: what the nodes call) and the
offline loop (ehs_ros.simulator, state in registers) run this same code.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any
from collections.abc import Mapping

import numba as nb
import numpy as np

from .config import ConfigError, load_mapping
from .numerics import cold_path, fma, sqrt2, sqrt4
from .validation import check_number

# Indices into the packed parameter vector.
P_M, P_B, P_A1, P_A2, P_V01, P_V02, P_BETA, P_CT, P_KT, P_PS, P_PR = range(11)
P_YMIN, P_YMAX, P_FL, P_D1A, P_D1W, P_D2A, P_D2W = range(11, 18)
# Derived entries, precomputed once so the hot loop multiplies instead of dividing.
P_INV_M, P_INV_2A1, P_INV_2A2, P_SPAN = range(18, 22)
N_PLANT_PARAMS = 22

# Indices into the measurement vector the plant publishes and the controller consumes.
M_Y, M_V, M_P1, M_P2, M_FNET = range(5)
N_MEASUREMENTS = 5


# A plant file that names only some parameters says so with this key (see from_plant_file).
INHERIT_KEY = "inherit"
INHERIT_TABLE1 = "table1"


@dataclass(frozen=True)
class PlantParameters:
    """Physical parameters of the cylinder and valve, SI units (defaults: the paper's Table 1)."""

    m_kg: float = 320.0
    Ps_Pa: float = 14.0e6
    Pr_Pa: float = 0.0
    b_Ns_per_m: float = 2000.0
    A1_m2: float = 0.0314
    A2_m2: float = 0.016014
    V01_m3: float = 0.015
    V02_m3: float = 0.008
    beta_e_Pa: float = 7.0e8
    Ct_m3_per_s_Pa: float = 4.0e-13
    kt_m3_per_s_V_sqrtPa: float = 8.91e-8
    stroke_min_m: float = -0.25
    stroke_max_m: float = 0.25
    load_force_N: float = 0.0
    d1_amplitude_m_per_s2: float = 31.25
    d1_frequency_rad_per_s: float = 1.0
    d2_amplitude_N_per_s: float = 0.0
    d2_frequency_rad_per_s: float = 0.0
    y0_m: float = 0.0
    v0_m_per_s: float = 0.0
    P1_0_Pa: float | None = None
    P2_0_Pa: float | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name in ("P1_0_Pa", "P2_0_Pa"):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"plant parameter {f.name}={value!r}: must be a number")
            if not math.isfinite(value):
                raise ConfigError(f"plant parameter {f.name}={value!r}: must be finite")
            object.__setattr__(self, f.name, float(value))
        for name in ("m_kg", "A1_m2", "A2_m2", "V01_m3", "V02_m3", "beta_e_Pa", "Ps_Pa",
                     "kt_m3_per_s_V_sqrtPa"):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"plant parameter {name}={getattr(self, name)!r}: must be > 0")
        for name in ("b_Ns_per_m", "Ct_m3_per_s_Pa", "Pr_Pa", "d1_frequency_rad_per_s",
                     "d2_frequency_rad_per_s"):
            if getattr(self, name) < 0.0:
                raise ConfigError(f"plant parameter {name}={getattr(self, name)!r}: must be >= 0")
        if self.Pr_Pa >= self.Ps_Pa:
            raise ConfigError(
                f"plant parameter Pr_Pa={self.Pr_Pa!r}: must be below Ps_Pa={self.Ps_Pa!r}")
        if self.stroke_min_m >= self.stroke_max_m:
            raise ConfigError(
                f"plant parameter stroke_min_m={self.stroke_min_m!r}: must be below "
                f"stroke_max_m={self.stroke_max_m!r}")
        if self.V02_m3 - self.A2_m2 * self.stroke_max_m <= 0.0:
            raise ConfigError(
                f"plant parameter stroke_max_m={self.stroke_max_m!r}: the rod-chamber volume "
                f"V02 - A2*y must stay > 0, so stroke_max_m must be < V02_m3/A2_m2 = "
                f"{self.V02_m3 / self.A2_m2:.6g} m")
        if self.V01_m3 + self.A1_m2 * self.stroke_min_m <= 0.0:
            raise ConfigError(
                f"plant parameter stroke_min_m={self.stroke_min_m!r}: the rodless-chamber volume "
                f"V01 + A1*y must stay > 0, so stroke_min_m must be > -V01_m3/A1_m2 = "
                f"{-self.V01_m3 / self.A1_m2:.6g} m")
        if not self.stroke_min_m <= self.y0_m <= self.stroke_max_m:
            raise ConfigError(
                f"plant parameter y0_m={self.y0_m!r}: must lie in the stroke "
                f"[{self.stroke_min_m}, {self.stroke_max_m}] m")
        for name in ("P1_0_Pa", "P2_0_Pa"):
            value = getattr(self, name)
            if value is not None and not self.Pr_Pa <= value <= self.Ps_Pa:
                raise ConfigError(
                    f"plant parameter {name}={value!r}: must lie in [Pr_Pa, Ps_Pa] = "
                    f"[{self.Pr_Pa}, {self.Ps_Pa}] Pa")
        if (self.P1_0_Pa is None) != (self.P2_0_Pa is None):
            raise ConfigError("plant parameters P1_0_Pa and P2_0_Pa: give both or neither (null)")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "plant parameters") -> PlantParameters:
        """Build from a mapping; an unknown key is an error that lists the allowed keys."""
        allowed = [f.name for f in fields(cls)]
        for key in data:
            if key not in allowed:
                raise ConfigError(
                    f"{source}: unknown key {key!r}; allowed keys: {', '.join(allowed)}")
        return cls(**dict(data))

    @classmethod
    def from_yaml(cls, path: str | Path = "plant_table1.yaml") -> PlantParameters:
        """Load a plant file (a path, or a file name inside msgs_config/); see :meth:`from_plant_file`."""
        return cls.from_plant_file(load_mapping(path), source=str(path))

    @classmethod
    def from_plant_file(cls, data: Mapping[str, Any], source: str = "plant file") -> PlantParameters:
        """The rules of a plant file: it names every parameter, or says ``inherit: table1``.

        With ``inherit: table1`` the parameters it does not name take the paper's Table 1
        values (this class's defaults, as in msgs_config/plant_table1.yaml). Without it, a
        missing key is an error naming every missing key, so a typo or a truncated file never
        runs silently on Table 1's values; an empty file is refused the same way.
        """
        allowed = [f.name for f in fields(cls)]
        if not data:
            raise ConfigError(
                f"{source}: empty plant file; name every parameter ({', '.join(allowed)}) or "
                f"write '{INHERIT_KEY}: {INHERIT_TABLE1}' to take the paper's Table 1 values")
        values = dict(data)
        inherit = values.pop(INHERIT_KEY, None)
        if inherit is not None and inherit != INHERIT_TABLE1:
            raise ConfigError(
                f"{source}: {INHERIT_KEY}={inherit!r} unknown; allowed: {INHERIT_KEY}: "
                f"{INHERIT_TABLE1} (the parameters not named take the paper's Table 1 values)")
        for key in values:
            if key not in allowed:
                raise ConfigError(f"{source}: unknown key {key!r}; allowed keys: "
                                  f"{', '.join(allowed)}, {INHERIT_KEY}")
        missing = [name for name in allowed if name not in values]
        if inherit is None and missing:
            raise ConfigError(
                f"{source}: missing key{'s' if len(missing) > 1 else ''} {', '.join(missing)}; "
                f"a plant file names every parameter, or says '{INHERIT_KEY}: {INHERIT_TABLE1}' "
                "to take the others from the paper's Table 1")
        return cls.from_mapping(values, source=source)

    def replace(self, **changes: Any) -> PlantParameters:
        values = asdict(self)
        values.update(changes)
        return PlantParameters.from_mapping(values)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    # ------------------------------------------------------------------ derived values
    def initial_pressures(self) -> tuple[float, float]:
        """P1(0), P2(0) [Pa]: as given, else the x3(0) = 0 choice with P1 + P2 = Ps + Pr."""
        if self.P1_0_Pa is not None and self.P2_0_Pa is not None:
            return self.P1_0_Pa, self.P2_0_Pa
        span = self.Ps_Pa - self.Pr_Pa
        total = self.A1_m2 + self.A2_m2
        return (self.Pr_Pa + span * self.A2_m2 / total, self.Pr_Pa + span * self.A1_m2 / total)

    def initial_state(self) -> np.ndarray:
        p1, p2 = self.initial_pressures()
        return np.array([self.y0_m, self.v0_m_per_s, p1, p2], dtype=np.float64)

    def packed(self) -> np.ndarray:
        """The float64 parameter vector the numba kernels take (indices ``P_*``)."""
        v = np.empty(N_PLANT_PARAMS, dtype=np.float64)
        v[P_M] = self.m_kg
        v[P_B] = self.b_Ns_per_m
        v[P_A1] = self.A1_m2
        v[P_A2] = self.A2_m2
        v[P_V01] = self.V01_m3
        v[P_V02] = self.V02_m3
        v[P_BETA] = self.beta_e_Pa
        v[P_CT] = self.Ct_m3_per_s_Pa
        v[P_KT] = self.kt_m3_per_s_V_sqrtPa
        v[P_PS] = self.Ps_Pa
        v[P_PR] = self.Pr_Pa
        v[P_YMIN] = self.stroke_min_m
        v[P_YMAX] = self.stroke_max_m
        v[P_FL] = self.load_force_N
        v[P_D1A] = self.d1_amplitude_m_per_s2
        v[P_D1W] = self.d1_frequency_rad_per_s
        v[P_D2A] = self.d2_amplitude_N_per_s
        v[P_D2W] = self.d2_frequency_rad_per_s
        v[P_INV_M] = 1.0 / self.m_kg
        v[P_INV_2A1] = 0.5 / self.A1_m2
        v[P_INV_2A2] = 0.5 / self.A2_m2
        v[P_SPAN] = self.Ps_Pa - self.Pr_Pa
        return v


# ====================================================================== numba kernels
# The arithmetic lives in scalar functions (state as four floats, the parameters as a tuple
# of floats from plant_constants): compiled inline, they keep the state in registers, and the
# offline loop (ehs_ros.simulator) and the array API below (what the nodes call) run the SAME
# source, operation for operation, so both give the same bits. Do not reorder an expression
# here without checking the lockstep tests: IEEE arithmetic is not associative.
@nb.njit(cache=True, _nrt=False, error_model="numpy")
def plant_constants(p: np.ndarray) -> tuple:
    """The packed parameter vector as a tuple of floats (index it with ``P_*``)."""
    return (p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9], p[10], p[11], p[12],
            p[13], p[14], p[15], p[16], p[17], p[18], p[19], p[20], p[21])


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def d1_at(t: float, c: tuple) -> float:
    """Matched disturbance in the velocity equation [m/s^2] (c from plant_constants)."""
    return c[P_D1A] * math.sin(c[P_D1W] * t)


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def d2_at(t: float, c: tuple) -> float:
    """Disturbance of the force-rate equation [N/s] (0 unless its amplitude is set)."""
    if c[P_D2A] == 0.0:
        return 0.0
    return c[P_D2A] * math.sin(c[P_D2W] * t)


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def disturbance_d1(t: float, p: np.ndarray) -> float:
    """Matched disturbance in the velocity equation [m/s^2]."""
    return p[P_D1A] * math.sin(p[P_D1W] * t)


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def disturbance_d2(t: float, p: np.ndarray) -> float:
    """Disturbance of the force-rate equation [N/s] (0 unless its amplitude is set)."""
    if p[P_D2A] == 0.0:
        return 0.0
    return p[P_D2A] * math.sin(p[P_D2W] * t)


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def valve_roots_c(u: float, p1: float, p2: float, c: tuple) -> tuple[float, float]:
    """The square roots of eq 2 for the clamped pressures P = min(max(p, Pr), Ps) [sqrt(Pa)]:
    (sqrt(Ps - P1), sqrt(P2 - Pr)) for u > 0, (sqrt(P1 - Pr), sqrt(Ps - P2)) otherwise.

    The clamp is applied to the radicand (to [0, Ps - Pr]), not to p: the same values as
    clamping p first (rounding is monotonic), one operation shorter on the dependency chain
    pressure -> root -> pressure rate. The sign of u picks the radicand by a select of two
    differences (u flips sign from sample to sample under a sliding-mode law; no branch)."""
    ps = c[P_PS]
    pr = c[P_PR]
    span = c[P_SPAN]
    opening = u > 0.0
    rad1 = ps - p1 if opening else p1 - pr
    rad2 = p2 - pr if opening else ps - p2
    if not ((rad1 >= 0.0) & (rad1 <= span) & (rad2 >= 0.0) & (rad2 <= span)):
        cold_path()
        rad1 = min(max(rad1, 0.0), span)
        rad2 = min(max(rad2, 0.0), span)
    return sqrt2(rad1, rad2)


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def valve_flows_c(u: float, p1: float, p2: float, c: tuple) -> tuple[float, float]:
    """Branch flows (Q1 into the rodless chamber, Q2 out of the rod chamber) [m^3/s], eq 2,
    at the clamped pressures; 0 for u = 0."""
    kt_u = c[P_KT] * u
    r1, r2 = valve_roots_c(u, p1, p2, c)
    return kt_u * r1, kt_u * r2


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def valve_flows(u: float, p1: float, p2: float, p: np.ndarray) -> tuple[float, float]:
    """:func:`valve_flows_c` on the packed parameter vector."""
    return valve_flows_c(u, p1, p2, plant_constants(p))


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def hydraulic_force(x: np.ndarray, p: np.ndarray) -> float:
    """x3 = A1*P1 - A2*P2 [N]."""
    return p[P_A1] * x[2] - p[P_A2] * x[3]


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def valve_roots_both_c(p1: float, p2: float, c: tuple) -> tuple[float, float, float, float]:
    """The valve roots of :func:`valve_roots_c` for both signs of u, by one 4-lane square root
    (:func:`ehs_ros.numerics.sqrt4`): (root1, root2) for u > 0, then for u <= 0. Picking a
    pair by the sign of u gives valve_roots_c's values bit for bit (each lane clamped only
    when out of range, as there), and the roots need not wait for u: RK2's first stage takes
    them (RK4's and RK3's gain nothing from it, measured: their divider unit is busier)."""
    ps = c[P_PS]
    pr = c[P_PR]
    span = c[P_SPAN]
    rad1p = ps - p1
    rad2p = p2 - pr
    rad1m = p1 - pr
    rad2m = ps - p2
    if not ((rad1p >= 0.0) & (rad1p <= span) & (rad2p >= 0.0) & (rad2p <= span)
            & (rad1m >= 0.0) & (rad1m <= span) & (rad2m >= 0.0) & (rad2m <= span)):
        cold_path()
        rad1p = min(max(rad1p, 0.0), span)
        rad2p = min(max(rad2p, 0.0), span)
        rad1m = min(max(rad1m, 0.0), span)
        rad2m = min(max(rad2m, 0.0), span)
    return sqrt4(rad1p, rad2p, rad1m, rad2m)


@nb.njit(cache=True, _nrt=False, inline="always", error_model="numpy")
def clamp_pressures_c(p1: float, p2: float, c: tuple) -> tuple[float, float]:
    """The chamber pressures (P1, P2) [Pa] clamped to [Pr, Ps]: of the derivative's inputs
    (:func:`derivative_roots_c`) and of the state after each substep (:func:`limits_c`).

    The clamp is a predicted branch (:func:`ehs_ros.numerics.cold_path`): in range (nearly
    always) min/max would return the pressure itself, bit for bit, so the in-range pressures
    go on without waiting for two min/max on the dependency chain; out of range or NaN the
    same min/max as always. ``inline="always"`` (numba-IR inlining): the branch stays in its
    callers' code as it was written there before this helper served both."""
    pr = c[P_PR]
    ps = c[P_PS]
    if not ((p1 >= pr) & (p1 <= ps) & (p2 >= pr) & (p2 <= ps)):
        cold_path()
        p1 = min(max(p1, pr), ps)
        p2 = min(max(p2, pr), ps)
    return p1, p2


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def derivative_c(y: float, v: float, p1: float, p2: float, u: float, c: tuple, d1: float,
                 d2: float) -> tuple[float, float, float, float]:
    """(y_dot, v_dot, P1_dot, P2_dot) with the disturbances' current values d1 [m/s^2], d2 [N/s]:
    :func:`derivative_roots_c` at the valve roots of (u, p1, p2)."""
    r1, r2 = valve_roots_c(u, p1, p2, c)
    return derivative_roots_c(y, v, p1, p2, u, r1, r2, c, d1, d2)


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def derivative_roots_c(y: float, v: float, p1: float, p2: float, u: float, r1: float, r2: float, c: tuple,
                       d1: float, d2: float) -> tuple[float, float, float, float]:
    """(y_dot, v_dot, P1_dot, P2_dot) with the disturbances' current values d1 [m/s^2], d2 [N/s],
    given the valve roots r1, r2 of (u, p1, p2) (:func:`valve_roots_c`).

    Written for a short dependency chain (the RK4 step is four of these in sequence): fused
    multiply-adds (:func:`ehs_ros.numerics.fma`, one rounding, the same on every machine), one
    division for both chamber stiffnesses, the valve root from the unclamped pressure
    (:func:`valve_roots_c`) and Q = kt*u*root folded into the rate's last fused multiply-add."""
    p1, p2 = clamp_pressures_c(p1, p2, c)
    leak = c[P_CT] * (p1 - p2)
    a1 = c[P_A1]
    a2 = c[P_A2]
    force = fma(a1, p1, -(a2 * p2))
    v_dot = fma(force - fma(c[P_B], v, c[P_FL]), c[P_INV_M], d1)
    vol1 = fma(a1, y, c[P_V01])
    vol2 = fma(-a2, y, c[P_V02])
    stiffness = c[P_BETA] / (vol1 * vol2)          # beta/V1 = stiffness*V2, beta/V2 = stiffness*V1
    g1 = stiffness * vol2
    g2 = stiffness * vol1
    kt_u = c[P_KT] * u
    p1_dot = fma(g1 * kt_u, r1, -(g1 * fma(a1, v, leak)))          # beta/V1*(Q1 - A1*v - leak)
    p2_dot = fma(-(g2 * kt_u), r2, g2 * fma(a2, v, leak))          # beta/V2*(-Q2 + A2*v + leak)
    if d2 != 0.0:
        p1_dot = fma(d2, c[P_INV_2A1], p1_dot)
        p2_dot = fma(-d2, c[P_INV_2A2], p2_dot)
    return v, v_dot, p1_dot, p2_dot


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def plant_derivative(t: float, x: np.ndarray, u: float, p: np.ndarray, dx: np.ndarray) -> None:
    """Write dx/dt of the state x = [y, y_dot, P1, P2] under valve voltage u into dx."""
    c = plant_constants(p)
    dx[0], dx[1], dx[2], dx[3] = derivative_c(x[0], x[1], x[2], x[3], u, c, d1_at(t, c), d2_at(t, c))


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def limits_c(y: float, v: float, p1: float, p2: float, c: tuple) -> tuple[float, float, float, float]:
    """Clamp pressures to [Pr, Ps] (:func:`clamp_pressures_c`) and stop the piston at the
    stroke ends (inelastic)."""
    p1, p2 = clamp_pressures_c(p1, p2, c)
    if y <= c[P_YMIN]:
        y = c[P_YMIN]
        if v < 0.0:
            v = 0.0
    elif y >= c[P_YMAX]:
        y = c[P_YMAX]
        if v > 0.0:
            v = 0.0
    return y, v, p1, p2


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def enforce_limits(x: np.ndarray, p: np.ndarray) -> None:
    """:func:`limits_c` on the state array x, in place."""
    x[0], x[1], x[2], x[3] = limits_c(x[0], x[1], x[2], x[3], plant_constants(p))


@nb.njit(cache=True, _nrt=False, inline="always", error_model="numpy")
def rk4_c(h: float, y: float, v: float, p1: float, p2: float, u: float, c: tuple, d1_0: float,
          d1_m: float, d1_e: float, d2_0: float, d2_m: float,
          d2_e: float) -> tuple[float, float, float, float]:
    """One classical Runge-Kutta step of length h [s] given the disturbances at its start,
    middle and end (d1 [m/s^2], d2 [N/s]); returns the new (y, v, P1, P2)."""
    hh = 0.5 * h
    a0, a1, a2, a3 = derivative_c(y, v, p1, p2, u, c, d1_0, d2_0)
    b0, b1, b2, b3 = derivative_c(fma(hh, a0, y), fma(hh, a1, v), fma(hh, a2, p1), fma(hh, a3, p2),
                                  u, c, d1_m, d2_m)
    c0, c1, c2, c3 = derivative_c(fma(hh, b0, y), fma(hh, b1, v), fma(hh, b2, p1), fma(hh, b3, p2),
                                  u, c, d1_m, d2_m)
    e0, e1, e2, e3 = derivative_c(fma(h, c0, y), fma(h, c1, v), fma(h, c2, p1), fma(h, c3, p2),
                                  u, c, d1_e, d2_e)
    w = h / 6.0
    return (fma(w, a0 + 2.0 * (b0 + c0) + e0, y),
            fma(w, a1 + 2.0 * (b1 + c1) + e1, v),
            fma(w, a2 + 2.0 * (b2 + c2) + e2, p1),
            fma(w, a3 + 2.0 * (b3 + c3) + e3, p2))


@nb.njit(cache=True, _nrt=False, inline="always", error_model="numpy")
def rk3_c(h: float, y: float, v: float, p1: float, p2: float, u: float, c: tuple, d1_0: float,
          d1_m: float, d1_e: float, d2_0: float, d2_m: float,
          d2_e: float) -> tuple[float, float, float, float]:
    """One step of Kutta's third-order method (stages at 0, h/2, h; weights 1/6, 4/6, 1/6):
    three derivative evaluations instead of four. An option (``integrator="rk3"``), not the
    default: see docs/lab/2026-12-15-speed-tables.md, 'Cheaper integrators'."""
    hh = 0.5 * h
    a0, a1, a2, a3 = derivative_c(y, v, p1, p2, u, c, d1_0, d2_0)
    b0, b1, b2, b3 = derivative_c(fma(hh, a0, y), fma(hh, a1, v), fma(hh, a2, p1), fma(hh, a3, p2),
                                  u, c, d1_m, d2_m)
    e0, e1, e2, e3 = derivative_c(fma(h, fma(2.0, b0, -a0), y), fma(h, fma(2.0, b1, -a1), v),
                                  fma(h, fma(2.0, b2, -a2), p1), fma(h, fma(2.0, b3, -a3), p2),
                                  u, c, d1_e, d2_e)
    w = h / 6.0
    return (fma(w, fma(4.0, b0, a0 + e0), y),
            fma(w, fma(4.0, b1, a1 + e1), v),
            fma(w, fma(4.0, b2, a2 + e2), p1),
            fma(w, fma(4.0, b3, a3 + e3), p2))


@nb.njit(cache=True, _nrt=False, inline="always", error_model="numpy")
def rk2_c(h: float, y: float, v: float, p1: float, p2: float, u: float, c: tuple, d1_0: float,
          d1_e: float, d2_0: float, d2_e: float) -> tuple[float, float, float, float]:
    """One step of Heun's second-order method (explicit trapezoid: stages at 0 and h, weights
    1/2, 1/2): two derivative evaluations, and no disturbance at mid-step. An option
    (``integrator="rk2"``), not the default: see docs/lab/2026-12-15-speed-tables.md, 'Cheaper integrators'. The first
    stage's valve roots are taken for both signs of u before u is known (valve_roots_both_c)."""
    r1p, r2p, r1m, r2m = valve_roots_both_c(p1, p2, c)
    opening = u > 0.0
    a0, a1, a2, a3 = derivative_roots_c(y, v, p1, p2, u, r1p if opening else r1m, r2p if opening else r2m, c,
                                        d1_0, d2_0)
    b0, b1, b2, b3 = derivative_c(fma(h, a0, y), fma(h, a1, v), fma(h, a2, p1), fma(h, a3, p2),
                                  u, c, d1_e, d2_e)
    hh = 0.5 * h
    return fma(hh, a0 + b0, y), fma(hh, a1 + b1, v), fma(hh, a2 + b2, p1), fma(hh, a3 + b3, p2)


# The plant's integrators (SimulationSettings.integrator); RK4 is the default and the only one
# the ROS nodes use.
INTEGRATOR_RK4, INTEGRATOR_RK3, INTEGRATOR_RK2 = 0, 1, 2
INTEGRATORS = {"rk4": INTEGRATOR_RK4, "rk3": INTEGRATOR_RK3, "rk2": INTEGRATOR_RK2}


@nb.njit(cache=True, _nrt=False, inline="always", error_model="numpy")
def advance_state(t0: float, t1: float, y: float, v: float, p1: float, p2: float, u: float,
                  n_substeps: int, p: np.ndarray, d1_t0: float,
                  integrator: int) -> tuple[float, float, float, float, float]:
    """Advance the state from t0 to t1 [s] (one control period) with u held (zero-order hold),
    by n_substeps steps of the integrator (``INTEGRATOR_*``: RK4, the default everywhere, or
    the cheaper RK3 / RK2 options); the last one ends exactly at t1; limits enforced after each.
    d1_t0 = d1(t0); returns (y, v, P1, P2, d1(t1)). The integrator is a runtime value: one
    predicted branch a substep, RK4's operations as they were."""
    c = plant_constants(p)
    # One substep (tau = max substep, the offline benchmark's case): the division by 1 is the
    # difference itself, bit for bit; the branch is the same every period (predicted), and
    # keeps the division off the divider unit, which the square roots and stiffnesses share.
    h = t1 - t0
    if n_substeps != 1:
        cold_path()
        h = (t1 - t0) / n_substeps
    d1_s = d1_t0
    d2_s = d2_at(t0, c)
    for j in range(n_substeps):
        ts = t0 + j * h
        te = t1 if j == n_substeps - 1 else t0 + (j + 1) * h
        hs = te - ts
        d1_e = d1_at(te, c)
        d2_e = d2_at(te, c)
        if integrator == INTEGRATOR_RK4:
            tm = ts + 0.5 * hs
            y, v, p1, p2 = rk4_c(hs, y, v, p1, p2, u, c, d1_s, d1_at(tm, c), d1_e, d2_s, d2_at(tm, c), d2_e)
        elif integrator == INTEGRATOR_RK3:
            tm = ts + 0.5 * hs
            y, v, p1, p2 = rk3_c(hs, y, v, p1, p2, u, c, d1_s, d1_at(tm, c), d1_e, d2_s, d2_at(tm, c), d2_e)
        else:
            y, v, p1, p2 = rk2_c(hs, y, v, p1, p2, u, c, d1_s, d1_e, d2_s, d2_e)
        y, v, p1, p2 = limits_c(y, v, p1, p2, c)
        d1_s = d1_e
        d2_s = d2_e
    return y, v, p1, p2, d1_s


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def net_force_c(t_d1: float, v: float, p1: float, p2: float, c: tuple) -> float:
    """The net force on the mass m*y_ddot [N] given d1 at the sample time (t_d1 = d1(t))."""
    return c[P_A1] * p1 - c[P_A2] * p2 - c[P_B] * v - c[P_FL] + c[P_M] * t_d1


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def disturbance_d1_cached(t: float, p: np.ndarray, cache: np.ndarray) -> float:
    """d1(t) memoized on the exact time t (cache = [t, d1(t)]); bit-identical to d1(t)."""
    if cache[0] != t:
        cache[0] = t
        cache[1] = disturbance_d1(t, p)
    return cache[1]


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def rk4_step(t: float, t_end: float, x: np.ndarray, u: float, p: np.ndarray, cache: np.ndarray) -> None:
    """:func:`rk4_c` on the state array x, in place; d1 at t and t_end goes through ``cache``."""
    c = plant_constants(p)
    d1_t = disturbance_d1_cached(t, p, cache)
    d1_end = disturbance_d1_cached(t_end, p, cache)
    h = t_end - t
    tm = t + 0.5 * h
    x[0], x[1], x[2], x[3] = rk4_c(h, x[0], x[1], x[2], x[3], u, c, d1_t, d1_at(tm, c), d1_end, d2_at(t, c),
                                   d2_at(tm, c), d2_at(t_end, c))


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def plant_advance(t0: float, t1: float, x: np.ndarray, u: float, n_substeps: int,
                  p: np.ndarray, cache: np.ndarray, integrator: int = INTEGRATOR_RK4) -> None:
    """:func:`advance_state` on the state array x, in place (what the plant node calls); the
    disturbance memo ``cache`` ends holding d1(t1) for the next measurement."""
    d1_t0 = disturbance_d1_cached(t0, p, cache)
    x[0], x[1], x[2], x[3], d1_t1 = advance_state(t0, t1, x[0], x[1], x[2], x[3], u, n_substeps, p, d1_t0,
                                                  integrator)
    cache[0] = t1
    cache[1] = d1_t1


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def plant_measure(t: float, x: np.ndarray, p: np.ndarray, out: np.ndarray, cache: np.ndarray) -> None:
    """What the plant publishes: [y, y_dot, P1, P2, net force m*y_ddot] (indices ``M_*``)."""
    out[M_Y] = x[0]
    out[M_V] = x[1]
    out[M_P1] = x[2]
    out[M_P2] = x[3]
    out[M_FNET] = net_force_c(disturbance_d1_cached(t, p, cache), x[1], x[2], x[3], plant_constants(p))


def new_cache() -> np.ndarray:
    """Disturbance memo for plant_advance / plant_measure: [time, d1(time)]."""
    return np.array([np.nan, 0.0])


def substeps_for(tau_s: float, max_substep_s: float) -> int:
    """Number of RK4 substeps per control period so that each is at most max_substep_s.
    ``tau_s`` [s]: a checked period (:class:`~ehs_ros.validation.ControlPeriod`) or a span > 0."""
    check_number("max_substep_s", max_substep_s, minimum=0.0, min_open=True, unit="s")
    return max(1, int(math.ceil(tau_s / max_substep_s - 1e-9)))


def chain_coefficients(t: float, x: np.ndarray, u_sign: float, params: PlantParameters) -> tuple[float, float]:
    """The third derivative of y as h + g*u for the given valve-branch sign (eq 9-11, 45).

    Returns (h_part, g_part) with y_dddot = h_part + g_part*u, computed by finite-difference-free
    analytic differentiation of the model with d2 = 0 and d1 included. Used to check the
    paper's bounds (eq 46-47), not by the controllers.
    """
    p = params.packed()
    dx0 = np.zeros(4)
    dx1 = np.zeros(4)
    plant_derivative(t, x, 0.0, p, dx0)
    plant_derivative(t, x, u_sign, p, dx1)
    a1, a2, m, b = p[P_A1], p[P_A2], p[P_M], p[P_B]
    accel = dx0[1]
    w1 = p[P_D1W]
    d1_dot = p[P_D1A] * w1 * math.cos(w1 * t)
    x3_dot_0 = a1 * dx0[2] - a2 * dx0[3]
    x3_dot_1 = a1 * dx1[2] - a2 * dx1[3]
    h_part = x3_dot_0 / m - b / m * accel + d1_dot
    g_part = (x3_dot_1 - x3_dot_0) / m / u_sign
    return h_part, g_part
