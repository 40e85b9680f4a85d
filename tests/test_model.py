"""The cylinder/valve model (seed eqs 1-7) through its numba kernels.

Every check is against physics or the paper's equations written out independently here
(eq 6-7's g1, g2, g3; the blocked-valve compressibility law), never against the kernel itself.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ehs_ros.model import (INTEGRATORS, M_FNET, M_P1, M_P2, M_V, M_Y, N_MEASUREMENTS, PlantParameters,
                           chain_coefficients, new_cache, plant_advance, plant_derivative,
                           plant_measure, rk4_step, substeps_for)

TAU_S = 1e-3          # control period used to drive the plant in these tests
SUBSTEPS = 100        # RK4 substeps per period: 10 us, the simulator's default max substep


def _params(table1: PlantParameters, **changes) -> tuple[PlantParameters, np.ndarray]:
    plant = table1.replace(**changes) if changes else table1
    return plant, plant.packed()


def _state(plant: PlantParameters, y: float, v: float, p1: float, p2: float) -> np.ndarray:
    return np.array([y, v, p1, p2], dtype=np.float64)


def _run(p: np.ndarray, x: np.ndarray, inputs_V, tau_s: float = TAU_S, n_sub: int = SUBSTEPS,
         t0: float = 0.0) -> np.ndarray:
    """Advance x through the piecewise-constant inputs; returns the state after each period."""
    cache = new_cache()
    out = np.empty((len(inputs_V), 4))
    for k, u in enumerate(inputs_V):
        plant_advance(t0 + k * tau_s, t0 + (k + 1) * tau_s, x, float(u), n_sub, p, cache)
        out[k] = x
    return out


# ----------------------------------------------------------------------------- rest
def test_resting_piston_with_closed_valve_and_no_leak_stays_at_rest(table1):
    """u = 0, Ct = 0, d1 = 0, x3(0) = 0: nothing drives the piston. The only possible driver is
    the round-off of x3 = A1*P1 - A2*P2 at the initial pressures, |F0| <= a few ulp of A1*P1
    (~1e-10 N), which over 1 s moves the 320 kg mass by < F0*t^2/(2m) ~ 1e-13 m."""
    plant, p = _params(table1, Ct_m3_per_s_Pa=0.0, d1_amplitude_m_per_s2=0.0)
    x0 = plant.initial_state()
    p1, p2 = x0[2], x0[3]
    assert abs(plant.A1_m2 * p1 - plant.A2_m2 * p2) <= 8 * math.ulp(plant.A1_m2 * p1)
    x = x0.copy()
    trajectory = _run(p, x, np.zeros(int(round(1.0 / TAU_S))))
    assert np.all(np.abs(trajectory[:, 0]) <= 1e-12)
    assert np.all(np.abs(trajectory[:, 1]) <= 1e-12)
    assert np.all(np.abs(trajectory[:, 2] - p1) <= 1e-6)      # Pa; P1 ~ 4.7e6 Pa
    assert np.all(np.abs(trajectory[:, 3] - p2) <= 1e-6)


def test_default_initial_pressures_give_zero_force_and_sum_to_supply(table1):
    """The documented choice: P1 = Ps*A2/(A1+A2), P2 = Ps*A1/(A1+A2) (Pr = 0)."""
    p1, p2 = table1.initial_pressures()
    total = table1.A1_m2 + table1.A2_m2
    assert p1 == pytest.approx(table1.Ps_Pa * table1.A2_m2 / total, rel=1e-15)
    assert p2 == pytest.approx(table1.Ps_Pa * table1.A1_m2 / total, rel=1e-15)
    assert p1 + p2 == pytest.approx(table1.Ps_Pa + table1.Pr_Pa, rel=1e-15)
    assert abs(table1.A1_m2 * p1 - table1.A2_m2 * p2) < 1e-9 * table1.A1_m2 * p1


# ----------------------------------------------------------------------------- bounds
_u = st.floats(-100.0, 100.0, allow_nan=False)


@st.composite
def _plant_states(draw, plant: PlantParameters | None = None):
    plant = plant or PlantParameters()
    y = draw(st.floats(plant.stroke_min_m, plant.stroke_max_m))
    v = draw(st.floats(-0.5, 0.5))
    p1 = draw(st.floats(plant.Pr_Pa, plant.Ps_Pa))
    p2 = draw(st.floats(plant.Pr_Pa, plant.Ps_Pa))
    return y, v, p1, p2


@settings(max_examples=60)
@given(state=_plant_states(), inputs=st.lists(_u, min_size=1, max_size=25),
       pr=st.sampled_from([0.0, 5.0e5]))
def test_pressures_stay_within_return_and_supply_for_any_valve_input(state, inputs, pr):
    """Assumption 2 of the paper: Pr <= P1, P2 <= Ps, whatever the valve does, from any state;
    the state stays finite and the piston inside the stroke."""
    plant = PlantParameters(Pr_Pa=pr)
    p = plant.packed()
    y, v, p1, p2 = state
    x = _state(plant, y, v, max(p1, pr), max(p2, pr))
    trajectory = _run(p, x, inputs)
    assert np.all(np.isfinite(trajectory))
    assert np.all(trajectory[:, 2] >= plant.Pr_Pa) and np.all(trajectory[:, 2] <= plant.Ps_Pa)
    assert np.all(trajectory[:, 3] >= plant.Pr_Pa) and np.all(trajectory[:, 3] <= plant.Ps_Pa)
    assert np.all(trajectory[:, 0] >= plant.stroke_min_m) and np.all(trajectory[:, 0] <= plant.stroke_max_m)
    meas = np.empty(N_MEASUREMENTS)
    plant_measure(len(inputs) * TAU_S, x, p, meas, new_cache())
    assert np.all(np.isfinite(meas))


def test_never_nan_at_and_just_outside_the_pressure_bounds():
    """The square roots of eq 2 see Ps - P1, P1 - Pr, ... exactly 0 (or slightly negative
    after a step); for every sign of u, derivative and step must stay finite."""
    for pr in (0.0, 1.0e5):
        plant = PlantParameters(Pr_Pa=pr)
        p = plant.packed()
        ps = plant.Ps_Pa
        pressures = (pr, ps, math.nextafter(pr, -math.inf), math.nextafter(ps, math.inf), pr - 1.0, ps + 1.0)
        dx = np.empty(4)
        for p1 in pressures:
            for p2 in pressures:
                for u in (-100.0, -1e-300, 0.0, 1e-300, 100.0):
                    for y in (plant.stroke_min_m, 0.0, plant.stroke_max_m):
                        for v in (-1.0, 0.0, 1.0):
                            x = np.array([y, v, p1, p2])
                            plant_derivative(0.3, x, u, p, dx)
                            assert np.all(np.isfinite(dx)), (x, u, dx)
                            plant_advance(0.3, 0.3 + TAU_S, x, u, 10, p, new_cache())
                            assert np.all(np.isfinite(x)), (p1, p2, u, y, v, x)
                            assert pr <= x[2] <= ps and pr <= x[3] <= ps


# ----------------------------------------------------------------------------- eq 4
@settings(max_examples=200)
@given(state=_plant_states(), speed=st.floats(1e-3, 1.0), sign=st.sampled_from([-1.0, 1.0]),
       t=st.floats(0.0, 20.0))
def test_blocked_valve_pressure_follows_compressibility_law(state, speed, sign, t):
    """u = 0, Ct = 0: the chambers are sealed, so dP1/dy = -beta_e*A1/(V01 + A1*y) and
    dP2/dy = +beta_e*A2/(V02 - A2*y) (eq 4 with Q = 0), whatever the pressures and d1."""
    plant = PlantParameters(Ct_m3_per_s_Pa=0.0)
    p = plant.packed()
    y, _, p1, p2 = state
    v = sign * speed
    dx = np.empty(4)
    plant_derivative(t, np.array([y, v, p1, p2]), 0.0, p, dx)
    assert dx[0] == v
    dp1_dy = -plant.beta_e_Pa * plant.A1_m2 / (plant.V01_m3 + plant.A1_m2 * y)
    dp2_dy = plant.beta_e_Pa * plant.A2_m2 / (plant.V02_m3 - plant.A2_m2 * y)
    assert dx[2] / dx[0] == pytest.approx(dp1_dy, rel=1e-12)
    assert dx[3] / dx[0] == pytest.approx(dp2_dy, rel=1e-12)


# ----------------------------------------------------------------------------- eq 6-7
@settings(max_examples=300)
@given(state=_plant_states(), u=_u.filter(lambda u: u != 0.0), t=st.floats(0.0, 20.0))
def test_force_rate_matches_eq6_with_eq7_coefficients(state, u, t):
    """x3 = A1*P1 - A2*P2 obeys eq 6: x3_dot = g1*u - g2*x2 - g3*(P1 - P2) (d2 = 0), with eq 7's
    R1 = sqrt(Ps/2 + sgn(u)(Ps/2 - P1)), R2 = sqrt(Ps/2 + sgn(u)(P2 - Ps/2)) (Pr = 0 as in the
    paper); and the velocity row x2_dot = x3/m - b/m*x2 + d1 (F_l = 0)."""
    plant = PlantParameters()           # Table 1, leakage on, d2 = 0
    p = plant.packed()
    y, v, p1, p2 = state
    dx = np.empty(4)
    plant_derivative(t, np.array([y, v, p1, p2]), u, p, dx)
    a1, a2, beta = plant.A1_m2, plant.A2_m2, plant.beta_e_Pa
    ps = plant.Ps_Pa
    v1 = plant.V01_m3 + a1 * y
    v2 = plant.V02_m3 - a2 * y
    sg = math.copysign(1.0, u)
    r1 = math.sqrt(ps / 2 + sg * (ps / 2 - p1))
    r2 = math.sqrt(ps / 2 + sg * (p2 - ps / 2))
    g1 = (a1 * r1 / v1 + a2 * r2 / v2) * plant.kt_m3_per_s_V_sqrtPa * beta
    g2 = (a1 * a1 / v1 + a2 * a2 / v2) * beta
    g3 = (a1 / v1 + a2 / v2) * beta * plant.Ct_m3_per_s_Pa
    terms = (g1 * u, g2 * v, g3 * (p1 - p2))
    x3_dot = a1 * dx[2] - a2 * dx[3]
    # The three terms can cancel: compare at the scale of the largest one. Eq 7's R form
    # Ps/2 + sgn(u)(Ps/2 - P1) cancels catastrophically near the bounds: R^2 is only known to
    # ~4 ulp(Ps), so R to sqrt(4 ulp(Ps)) (~1e-4 sqrt(Pa)); allow that through g1.
    scale = max(abs(term) for term in terms) + 1.0
    r_slack = math.sqrt(4.0 * math.ulp(ps)) * (a1 / v1 + a2 / v2) * plant.kt_m3_per_s_V_sqrtPa * beta * abs(u)
    assert abs(x3_dot - (terms[0] - terms[1] - terms[2])) <= 1e-10 * scale + r_slack
    x3 = a1 * p1 - a2 * p2
    d1 = plant.d1_amplitude_m_per_s2 * math.sin(plant.d1_frequency_rad_per_s * t)
    accel = x3 / plant.m_kg - plant.b_Ns_per_m / plant.m_kg * v + d1
    assert dx[1] == pytest.approx(accel, rel=1e-12, abs=1e-9)


def test_d2_adds_exactly_to_the_force_rate():
    """d2 [N/s] of eq 6 enters x3_dot additively (split between the two chambers)."""
    plain = PlantParameters()
    with_d2 = plain.replace(d2_amplitude_N_per_s=5.0e5, d2_frequency_rad_per_s=3.0)
    x = np.array([0.05, 0.1, 6.0e6, 8.0e6])
    dx0, dx1 = np.empty(4), np.empty(4)
    t = 0.4
    plant_derivative(t, x, 12.0, plain.packed(), dx0)
    plant_derivative(t, x, 12.0, with_d2.packed(), dx1)
    def x3_rate(dx):
        return plain.A1_m2 * dx[2] - plain.A2_m2 * dx[3]
    assert x3_rate(dx1) - x3_rate(dx0) == pytest.approx(5.0e5 * math.sin(3.0 * t), rel=1e-9)


def test_chain_coefficients_lie_within_the_papers_bounds_on_the_initial_state():
    """eq 46-49: the input gain g of e''' = h + g*u stays in [Km, KM] = [1000, 3000]; at the
    default initial state both branches give g1/m (eq 7's g1 with R1 = R2 = sqrt(Ps*A1/(A1+A2)))."""
    plant = PlantParameters()
    x = plant.initial_state()
    for sign in (1.0, -1.0):
        h, g = chain_coefficients(0.0, x, sign, plant)
        assert 1000.0 <= g <= 3000.0
        assert abs(h) <= 30000.0
    r = math.sqrt(plant.Ps_Pa * plant.A1_m2 / (plant.A1_m2 + plant.A2_m2))
    g1 = (plant.A1_m2 / plant.V01_m3 + plant.A2_m2 / plant.V02_m3) * r * plant.kt_m3_per_s_V_sqrtPa * plant.beta_e_Pa
    assert chain_coefficients(0.0, x, 1.0, plant)[1] == pytest.approx(g1 / plant.m_kg, rel=1e-9)


# ----------------------------------------------------------------------------- end stops
@pytest.mark.parametrize("u, end", [(100.0, "stroke_max_m"), (-100.0, "stroke_min_m")])
def test_end_stops_hold_the_piston_inside_the_stroke(table1, u, end):
    """Full valve opening for 2 s drives the piston into an end stop (the stroke is 0.25 m;
    full-flow speed is ~0.5 m/s); it must stop there, at rest, and never pass it."""
    p = table1.packed()
    x = table1.initial_state()
    trajectory = _run(p, x, np.full(2000, u), n_sub=10)
    assert np.all(trajectory[:, 0] <= table1.stroke_max_m)
    assert np.all(trajectory[:, 0] >= table1.stroke_min_m)
    assert x[0] == getattr(table1, end)
    assert x[1] == 0.0
    assert np.all(np.isfinite(trajectory))


def test_valve_polarity_positive_voltage_extends(table1):
    """u > 0 feeds the rodless chamber (eq 2): the piston accelerates towards +y."""
    p = table1.packed()
    x = table1.initial_state()
    _run(p, x, [10.0] * 20)
    assert x[1] > 0.0 and x[0] > 0.0


# ----------------------------------------------------------------------------- integrator
def test_rk4_step_is_fourth_order():
    """Halving the step divides the one-period global error by ~2^4 on a smooth trajectory
    (valve open at constant u, pressures away from the bounds, piston mid-stroke)."""
    plant = PlantParameters()
    p = plant.packed()
    x0 = np.array([0.0, 0.05, 5.5e6, 8.5e6])

    def advance(n: int) -> np.ndarray:
        x = x0.copy()
        cache = new_cache()
        h = 4e-3 / n
        for j in range(n):
            rk4_step(j * h, (j + 1) * h, x, 20.0, p, cache)
        return x

    reference = advance(4096)
    errors = [abs(advance(n)[0] - reference[0]) for n in (16, 32, 64)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(12.0 < r < 20.0 for r in ratios), (errors, ratios)


def test_the_valve_roots_for_both_signs_are_valve_roots_c_bit_for_bit():
    """valve_roots_both_c (RK2's first stage: both signs' roots before u is known) picked by
    the sign of u equals valve_roots_c, bit for bit, inside and outside [Pr, Ps] and for NaN."""
    from ehs_ros.model import plant_constants, valve_roots_both_c, valve_roots_c

    plant = PlantParameters(Pr_Pa=2.0e5)
    c = plant_constants(plant.packed())
    rng = np.random.default_rng(7)
    pressures = np.concatenate([rng.uniform(2.0e5, 14.0e6, (500, 2)), rng.uniform(-1e6, 16e6, (500, 2)),
                                [[2.0e5, 14.0e6], [14.0e6, 2.0e5], [np.nan, 5e6], [5e6, np.inf]]])
    for p1, p2 in pressures:
        both = valve_roots_both_c(p1, p2, c)
        for u in (30.0, -30.0, 0.0):
            pick = both[:2] if u > 0.0 else both[2:]
            assert np.array_equal(np.array(pick), np.array(valve_roots_c(u, p1, p2, c)), equal_nan=True), (p1, p2, u)


def test_one_pressure_clamp_serves_the_derivative_and_the_limits():
    """clamp_pressures_c is min(max(p, Pr), Ps) on each chamber pressure (in range: the very
    same bits); the derivative sees the clamped pressures and the limits after a substep
    return them, both through that one helper."""
    from ehs_ros.model import clamp_pressures_c, derivative_roots_c, limits_c, plant_constants

    plant = PlantParameters(Pr_Pa=2.0e5)
    pr, ps = plant.Pr_Pa, plant.Ps_Pa
    c = plant_constants(plant.packed())
    rng = np.random.default_rng(11)
    pressures = np.concatenate([rng.uniform(pr, ps, (200, 2)), rng.uniform(-1e6, 16e6, (200, 2)),
                                [[pr, ps], [ps, pr], [math.nextafter(pr, 0.0), math.nextafter(ps, math.inf)],
                                 [-math.inf, math.inf]]])
    for p1, p2 in pressures:
        expected = (min(max(p1, pr), ps), min(max(p2, pr), ps))
        clamped = clamp_pressures_c(p1, p2, c)
        assert np.array_equal(np.array(clamped), np.array(expected)), (p1, p2, clamped)
        assert limits_c(0.01, 0.2, p1, p2, c) == (0.01, 0.2) + clamped
        assert (derivative_roots_c(0.01, 0.2, p1, p2, 30.0, 1500.0, 1200.0, c, 3.0, 2.0e5)
                == derivative_roots_c(0.01, 0.2, *clamped, 30.0, 1500.0, 1200.0, c, 3.0, 2.0e5)), (p1, p2)


@pytest.mark.parametrize("integrator, order", [(INTEGRATORS["rk4"], 4), (INTEGRATORS["rk3"], 3),
                                               (INTEGRATORS["rk2"], 2)])
def test_each_integrator_has_its_order(integrator, order):
    """plant_advance over one 4 ms period in n substeps of each integrator: halving the
    substep divides the global error by ~2^order (smooth trajectory as above; the reference
    is RK4 in 4096 substeps). The default integrator is RK4, bit for bit."""
    plant = PlantParameters()
    p = plant.packed()
    x0 = np.array([0.0, 0.05, 5.5e6, 8.5e6])

    def advance(n: int, method: int) -> np.ndarray:
        x = x0.copy()
        plant_advance(0.0, 4e-3, x, 20.0, n, p, new_cache(), method)
        return x

    reference = advance(4096, INTEGRATORS["rk4"])
    errors = [abs(advance(n, integrator)[0] - reference[0]) for n in (16, 32, 64)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(0.75 * 2 ** order < r < 1.25 * 2 ** order for r in ratios), (errors, ratios)
    default = x0.copy()
    plant_advance(0.0, 4e-3, default, 20.0, 16, p, new_cache())
    assert np.array_equal(default, advance(16, INTEGRATORS["rk4"]))


def test_plant_advance_ends_exactly_on_the_period_boundary_and_reuses_d1():
    """n substeps of plant_advance equal the same RK4 steps taken one by one, bit for bit, and
    the measurement's F_net = m*y_ddot with d1 at exactly the sample time."""
    plant = PlantParameters()
    p = plant.packed()
    x_a = plant.initial_state()
    x_b = x_a.copy()
    plant_advance(0.0, 1e-3, x_a, 30.0, 7, p, new_cache())
    cache = new_cache()
    h = 1e-3 / 7
    for j in range(7):
        rk4_step(j * h, 1e-3 if j == 6 else (j + 1) * h, x_b, 30.0, p, cache)
    assert np.array_equal(x_a, x_b)
    meas = np.empty(N_MEASUREMENTS)
    plant_measure(1e-3, x_a, p, meas, new_cache())
    assert (meas[M_Y], meas[M_V], meas[M_P1], meas[M_P2]) == tuple(x_a)
    dx = np.empty(4)
    plant_derivative(1e-3, x_a, 0.0, p, dx)
    assert meas[M_FNET] == pytest.approx(plant.m_kg * dx[1], rel=1e-12)


def test_substeps_for_covers_the_period():
    assert substeps_for(1e-3, 1e-5) == 100
    assert substeps_for(1e-5, 1e-5) == 1
    assert substeps_for(1.5e-5, 1e-5) == 2
    assert substeps_for(1e-6, 1e-5) == 1
