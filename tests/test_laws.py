"""Control laws: hand-computed oracles from docs/laws.md, the optimal-reaching
law's minimum-time facts on the nominal triple integrator, sampled accuracy, finite-time
convergence on the uncertain chain, and robustness of every kernel to any finite input.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ehs_ros import metrics
from ehs_ros.config import ConfigError
from ehs_ros.laws import MEMORY_SIZE, get_law, law_names
from ehs_ros.laws.optimal_reaching import alpha_r as alpha_r_of, optimal_reaching_surface
from ehs_ros.simulator import simulate_chain

SMC_LAWS = ("levant", "quasi_continuous", "optimal_reaching")
ALPHA_R = 70000.0        # m/s^3, the paper's alpha*Km - C = 100*1000 - 30000


def _kernel(name: str, gains: dict | None = None):
    spec = get_law(name)
    params = spec.pack(gains)
    memory = np.zeros(MEMORY_SIZE)

    def call(e: float, e_dot: float, e_ddot: float) -> float:
        memory[:] = 0.0
        return spec.kernel(e, e_dot, e_ddot, params, memory, 1e-5)

    return call


# ============================================================================ registry
def test_registry_holds_the_papers_laws_and_the_baseline():
    assert {"levant", "quasi_continuous", "optimal_reaching", "pid"} <= set(law_names())


def test_controllers_yaml_gains_are_accepted_and_give_alpha_r_70000():
    from ehs_ros.config import load_mapping
    gains = load_mapping("controllers.yaml")
    for name in SMC_LAWS:
        get_law(name).resolve(gains[name])
    assert alpha_r_of(get_law("optimal_reaching").resolve(gains["optimal_reaching"])) == ALPHA_R


# ============================================================================ Levant 2001
def test_levant_sign_at_hand_computed_points():
    """u = -alpha*sgn(e'' + beta2*(|e'|^3 + e^2)^(1/6)*sgn(e' + beta1*|e|^(2/3)*sgn e)),
    beta1 = 3, beta2 = 20, J = 1, alpha = 100 (laws.md)."""
    u = _kernel("levant")
    # e = 1: inner = 0 + 3 > 0, scale = 1, argument = 20 > 0.
    assert u(1.0, 0.0, 0.0) == -100.0
    # e = 1, e' = -4: inner = -4 + 3 = -1 < 0, scale = 65^(1/6) = 2.00392..., so the argument
    # e'' - 40.078 changes sign between e'' = 40.0 and 40.2.
    assert u(1.0, -4.0, 40.0) == 100.0
    assert u(1.0, -4.0, 40.2) == -100.0
    assert u(1.0, -4.0, 0.0) == 100.0
    # Inner term exactly zero (e' = -3|e|^(2/3) at e = 1): the outer sign is that of e''.
    assert u(1.0, -3.0, 5.0) == -100.0
    assert u(1.0, -3.0, -5.0) == 100.0
    # Origin: sgn(0) = 0.
    assert u(0.0, 0.0, 0.0) == 0.0
    assert u(0.0, 0.0, -1e-3) == 100.0


def test_levant_jerk_scale_enters_as_in_laws_md():
    """With J = 8 m/s^3: inner = e' + beta1*2*|e|^(2/3)sgn e, scale = (512|e'|^3 + 4096 e^2)^(1/6).
    At e = 1, e' = -6.5: inner = -0.5, scale = 144704^(1/6) = 7.2446..., threshold e'' = 144.89."""
    u = _kernel("levant", {"jerk_scale": 8.0})
    threshold = 20.0 * (512.0 * 6.5 ** 3 + 4096.0) ** (1.0 / 6.0)
    assert 144.8 < threshold < 145.0
    assert u(1.0, -6.5, threshold - 0.05) == 100.0
    assert u(1.0, -6.5, threshold + 0.05) == -100.0
    # J = 1 would make the inner term -6.5 + 3 < 0 too but the threshold 20*(274.6+1)^(1/6) = 51.
    assert _kernel("levant")(1.0, -6.5, 100.0) == -100.0


# ============================================================================ QC 2005
def _qc_formula(e, e_dot, e_ddot, alpha=100.0, beta1=3.0, beta2=20.0, jerk=1.0):
    """laws.md, written out independently: b1 = beta1*J^(1/3), b2 = beta2*J^(1/2)."""
    b1 = beta1 * jerk ** (1.0 / 3.0)
    b2 = beta2 * math.sqrt(jerk)
    n1 = abs(e_dot) + b1 * abs(e) ** (2.0 / 3.0)
    phi1 = e_dot + b1 * abs(e) ** (2.0 / 3.0) * np.sign(e)
    phi2 = e_ddot + (b2 * phi1 / math.sqrt(n1) if n1 > 0 else 0.0)
    n2 = abs(e_ddot) + b2 * math.sqrt(n1)
    return 0.0 if n2 == 0 else -alpha * phi2 / n2


_moderate = st.floats(-1e3, 1e3, allow_nan=False).filter(lambda v: v == 0.0 or abs(v) > 1e-200)


@settings(max_examples=400)
@given(e=_moderate, e_dot=_moderate, e_ddot=_moderate, jerk=st.sampled_from([1.0, 8.0, 1e-3]))
def test_quasi_continuous_equals_the_formula(e, e_dot, e_ddot, jerk):
    u = _kernel("quasi_continuous", {"jerk_scale": jerk})(e, e_dot, e_ddot)
    assert u == pytest.approx(_qc_formula(e, e_dot, e_ddot, jerk=jerk), rel=1e-11, abs=1e-11)


def test_quasi_continuous_is_defined_where_n1_or_n2_vanish():
    """N1 = 0 (e = e' = 0): phi2 = e'', N2 = |e''|, so u = -alpha*sgn(e''); N2 = 0: origin, u = 0."""
    u = _kernel("quasi_continuous")
    assert u(0.0, 0.0, 0.0) == 0.0
    assert u(0.0, 0.0, 3.0) == -100.0
    assert u(0.0, 0.0, -1e-300) == 100.0
    assert u(0.0, 0.0, 5e-324) == -100.0
    # On phi1 = 0 with e'' = 0: phi2 = 0 -> u = 0 (the second-order surface).
    assert u(1.0, -3.0, 0.0) == 0.0
    # Continuity away from the origin: tiny steps give tiny changes.
    assert abs(u(1e-3, 2e-2, 0.1) - u(1e-3 + 1e-12, 2e-2, 0.1)) < 1e-6


# ============================================================================ OR 2009
def _or_gains_with_alpha_r(alpha_r: float) -> dict[str, float]:
    return {"alpha": 100.0, "Km": 1000.0, "KM": 3000.0, "C": 100.0 * 1000.0 - alpha_r}


def test_alpha_r_must_be_positive_and_is_named():
    spec = get_law("optimal_reaching")
    with pytest.raises(ConfigError, match="alpha_r") as info:
        spec.resolve({"alpha": 20.0, "Km": 1000.0, "C": 30000.0})
    assert "-10000" in str(info.value)
    with pytest.raises(ConfigError, match="alpha_r"):
        spec.resolve({"alpha": 30.0})            # 30*1000 - 30000 = 0: not > 0
    assert alpha_r_of(spec.resolve({"alpha": 31.0})) == 1000.0


def test_optimal_reaching_is_zero_only_at_the_origin():
    u = _kernel("optimal_reaching")
    assert u(0.0, 0.0, 0.0) == 0.0
    for point in [(1e-9, 0.0, 0.0), (0.0, -1e-9, 0.0), (0.0, 0.0, 1e-9)]:
        assert abs(u(*point)) == 100.0


@pytest.mark.parametrize("k", [-12, -6, -1, 0, 3, 8])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_optimal_reaching_on_m1_applies_minus_alpha_sgn_e_ddot(k, sign):
    """M1 = {e = e''^3/(6 alpha_r^2), e' = -e''|e''|/(2 alpha_r)}: the last arc into the origin.
    With alpha_r = 2^16 and e'' = 3*2^k every coordinate is exact in binary, so the point is
    exactly on M1 and the law must give U = -alpha*sgn(e'')."""
    alpha_r = 65536.0
    a = sign * 3.0 * 2.0 ** k
    e_dot = -a * abs(a) / (2.0 * alpha_r)
    e = a ** 3 / (6.0 * alpha_r ** 2)
    _, u1, u2, r1, r2 = optimal_reaching_surface(e, e_dot, a, alpha_r)
    assert (r1, r2, u1, u2) == (0.0, 0.0, sign, 0.0)
    assert _kernel("optimal_reaching", _or_gains_with_alpha_r(alpha_r))(e, e_dot, a) == -100.0 * sign


def _sgn(x: float) -> float:
    return (1.0 if x > 0.0 else 0.0) - (1.0 if x < 0.0 else 0.0)


def _surface_as_written(e: float, ed: float, edd: float, alpha_r: float) -> tuple[float, ...]:
    """(s, u1, u2, M1 residuals) by the law's formula (module docstring, laws.md) in plain
    Python floats, operation for operation as printed, u2 multiplying."""
    inv_ar, inv_2ar = 1.0 / alpha_r, 0.5 / alpha_r
    u1 = _sgn(edd)
    a2 = edd * abs(edd) * inv_2ar
    u2 = _sgn(ed + a2)
    radicand = max(u2 * ed + edd * edd * inv_2ar, 0.0)
    cube = edd * edd * edd * (inv_ar * inv_ar)
    s = e + cube / 3.0 + u2 * (radicand * math.sqrt(radicand * inv_ar) + ed * edd * inv_ar)
    return s, u1, u2, e - cube / 6.0, ed + a2


def _optimal_reaching_as_written(e: float, ed: float, edd: float, alpha: float, alpha_r: float) -> float:
    """The law on _surface_as_written, the choice by sgn(s) as printed: the reference the
    compiled kernel (which computes s for both signs of u2 before u2 is known and picks u among
    its values) must equal bit for bit."""
    s, u1, u2, r1, r2 = _surface_as_written(e, ed, edd, alpha_r)
    direction = _sgn(s)
    if s == 0.0:
        direction = u2
    if r1 == 0.0 and r2 == 0.0:
        direction = u1
    if e == 0.0 and ed == 0.0 and edd == 0.0:
        return 0.0
    return -alpha * direction


def test_optimal_reaching_kernel_is_the_formula_as_written_bit_for_bit():
    """Random points over fourteen decades and every sign, with zeros mixed in, plus the special
    sets (origin, u2 = 0 exactly, M1 exactly): the kernel's value and its switching surface
    have the formula's bits (the sign of a zero included)."""
    alpha_r = 65536.0
    gains = _or_gains_with_alpha_r(alpha_r)
    alpha = get_law("optimal_reaching").resolve(gains)["alpha"]
    u = _kernel("optimal_reaching", gains)
    rng = np.random.default_rng(11)
    n = 6000
    points = rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-12.0, 2.0, size=(n, 3))
    points[rng.random((n, 3)) < 0.1] = 0.0
    special = [(0.0, 0.0, 0.0), (-0.0, 0.0, -0.0), (1e-9, 0.0, 0.0), (0.0, -1e-9, 0.0), (0.0, 0.0, 1e-9)]
    for k in (-12, -6, -1, 0, 3):
        for sign in (1.0, -1.0):
            a = sign * 3.0 * 2.0 ** k
            e_dot = -a * abs(a) / (2.0 * alpha_r)          # u2 = 0 exactly
            special += [(a ** 3 / (6.0 * alpha_r ** 2), e_dot, a), (1e-3, e_dot, a), (-1e-3, e_dot, a)]
    for e, ed, edd in [*map(tuple, points), *special]:
        got = u(float(e), float(ed), float(edd))
        want = _optimal_reaching_as_written(float(e), float(ed), float(edd), alpha, alpha_r)
        assert np.float64(got).view(np.int64) == np.float64(want).view(np.int64), (e, ed, edd, got, want)
        got_surface = optimal_reaching_surface(float(e), float(ed), float(edd), alpha_r)
        want_surface = _surface_as_written(float(e), float(ed), float(edd), alpha_r)
        assert (np.array(got_surface).view(np.int64) == np.array(want_surface).view(np.int64)).all(), (
            e, ed, edd, got_surface, want_surface)


def _rest_to_rest(d: float, alpha_r: float, t: float) -> tuple[float, float, float, float]:
    """The time-optimal rest-to-rest trajectory from e = d (laws.md): jerk -sgn(d)*alpha_r*(+1,
    -1, +1) on arcs of T/4, T/2, T/4, T = (32|d|/alpha_r)^(1/3). Returns (e, e', e'', jerk)."""
    T = (32.0 * abs(d) / alpha_r) ** (1.0 / 3.0)
    s = -math.copysign(alpha_r, d)
    breaks = (0.0, T / 4.0, 3.0 * T / 4.0, T)
    jerks = (s, -s, s)
    e, ed, edd = d, 0.0, 0.0
    for i, j in enumerate(jerks):
        t0, t1 = breaks[i], breaks[i + 1]
        if t <= t1 or i == 2:
            dt = min(t, T) - t0
            return (e + ed * dt + edd * dt ** 2 / 2 + j * dt ** 3 / 6, ed + edd * dt + j * dt ** 2 / 2,
                    edd + j * dt, j)
        dt = t1 - t0
        e, ed, edd = e + ed * dt + edd * dt ** 2 / 2 + j * dt ** 3 / 6, ed + edd * dt + j * dt ** 2 / 2, edd + j * dt
    raise AssertionError("unreachable")


@pytest.mark.parametrize("d", [0.02, -0.003, 1e-5])
def test_optimal_reaching_switching_structure_along_the_minimum_time_trajectory(d):
    """On the analytic time-optimal path: the first arc has sgn(s) = sgn(d); the middle arc lies
    on M2 (s = 0 up to round-off) with U = -alpha*u2 equal to the applied jerk's sign; the last
    arc lies on M1 with U = -alpha*u1. This pins the corrected s and M1 of laws.md (each seed
    typo breaks it)."""
    T = (32.0 * abs(d) / ALPHA_R) ** (1.0 / 3.0)
    u = _kernel("optimal_reaching")
    scale_e, scale_v, scale_a = abs(d), ALPHA_R * T ** 2 / 16, ALPHA_R * T / 4
    for frac in np.linspace(0.02, 0.98, 49):
        t = frac * T
        if min(abs(t - T / 4), abs(t - 3 * T / 4)) < 0.01 * T:
            continue
        e, ed, edd, jerk = _rest_to_rest(d, ALPHA_R, t)
        s, u1, u2, r1, r2 = optimal_reaching_surface(e, ed, edd, ALPHA_R)
        expected_u = 100.0 * math.copysign(1.0, jerk)
        if t < T / 4:
            assert math.copysign(1.0, s) == math.copysign(1.0, d)
            assert abs(s) > 1e-3 * scale_e
            assert u(e, ed, edd) == expected_u
        elif t < 3 * T / 4:
            assert abs(s) <= 1e-12 * scale_e, (frac, s)
            assert abs(r2) > 1e-3 * scale_v       # not on M1 yet
            assert -100.0 * u2 == expected_u
        else:
            # M1 is a curve inside M2: s = 0 here too, so off the exact curve (round-off) the
            # kernel's sgn(s) is noise; only the exactly-representable M1 test pins U there.
            assert abs(r1) <= 1e-12 * scale_e and abs(r2) <= 1e-12 * scale_v, (frac, r1, r2)
            assert abs(s) <= 1e-12 * scale_e
            assert -100.0 * u1 == expected_u
    assert all(abs(v) <= 1e-12 * sc for v, sc in zip(_rest_to_rest(d, ALPHA_R, T)[:3], (scale_e, scale_v, scale_a)))


def test_minimum_time_example_of_laws_md():
    """alpha_r = 70000 m/s^3, d = 0.02 m: T* = 20.91 ms; peaks alpha_r*T/4, alpha_r*T^2/16."""
    T = (32.0 * 0.02 / ALPHA_R) ** (1.0 / 3.0)
    assert round(T * 1e3, 2) == 20.91
    path = np.array([_rest_to_rest(0.02, ALPHA_R, t) for t in np.linspace(0.0, T, 2001)])
    assert np.abs(path[:, 2]).max() == pytest.approx(ALPHA_R * T / 4, rel=1e-12)
    assert np.abs(path[:, 1]).max() == pytest.approx(ALPHA_R * T ** 2 / 16, rel=1e-5)


ARRIVAL_BOX = 0.1    # arrival: every coordinate below 10 % of its peak (|e| < 0.1|d|, ...)


def _persistent_switches(u: np.ndarray, min_samples: int) -> tuple[np.ndarray, int]:
    """Indices where the sign of u changes for good, and how many short runs (blips) were
    ignored before the second switch. Runs of one sign shorter than ``min_samples`` are not
    switches: on the middle arc the sampled state can sit on M2 to machine precision (when
    T*/4 is a whole number of samples); then s rounds to +-1e-17 and u blips for one to a few
    dozen samples (sampled chattering across M2)."""
    signs = np.sign(u)
    starts = np.flatnonzero(np.r_[True, signs[1:] != signs[:-1]])
    lengths = np.diff(np.r_[starts, len(u)])
    kept, blips = [], 0
    for i, n in zip(starts, lengths):
        if n >= min_samples:
            if not kept or signs[i] != kept[-1][1]:
                kept.append((i, signs[i]))
        elif len(kept) < 3:
            blips += 1
    return np.array([i for i, _ in kept[1:]], dtype=int), blips


def _switches_and_arrival(d: float, tau: float):
    """Simulate OR on the nominal chain e''' = alpha_r*U/alpha from rest at e = d; return
    (T*, first two switch times of u, blips before the second, arrival time, peak |e''|,
    peak |e'|)."""
    T = (32.0 * abs(d) / ALPHA_R) ** (1.0 / 3.0)
    out = simulate_chain("optimal_reaching", None, (d, 0.0, 0.0), tau, 1.3 * T)
    t, e, ed, edd, u = out.T
    changes, blips = _persistent_switches(u, min_samples=max(2, int(0.01 * T / tau)))
    # The first arc is exact (constant u, exact ZOH), so the first sign change of u is the
    # first switch even when the middle arc later chatters across M2 by round-off.
    first = np.flatnonzero(np.sign(u[1:]) != np.sign(u[:-1]))[0] + 1
    changes = np.r_[first, changes[1:]]
    peak_a, peak_v = ALPHA_R * T / 4, ALPHA_R * T ** 2 / 16
    inside = ((np.abs(e) <= ARRIVAL_BOX * abs(d)) & (np.abs(ed) <= ARRIVAL_BOX * peak_v)
              & (np.abs(edd) <= ARRIVAL_BOX * peak_a))
    arrival = t[np.flatnonzero(inside)[0]]
    return T, t[changes[:2]], blips, arrival, np.abs(edd).max(), np.abs(ed).max()


@settings(max_examples=40)
@given(log_d=st.floats(-5.0, -1.0), sign=st.sampled_from([1.0, -1.0]), log_ratio=st.floats(-5.0, -3.0))
def test_optimal_reaching_reaches_the_origin_in_minimum_time_under_sampling(log_d, sign, log_ratio):
    """Rest-to-rest from e = d on the nominal chain, sampled with period tau (ZOH), tau/T* in
    [1e-5, 1e-3]. Tolerances (tau-dependent, derived):

    - First switch: the trajectory is exactly the continuous one until then (constant u, exact
      ZOH), s crosses 0 at T*/4, and u flips at the next sample: t1 in [T*/4, T*/4 + tau].
    - Second switch: with the first arc late by delta = t1 - T*/4, the middle arc (constant u,
      exact) meets s = 0 late by kappa*delta, where kappa = dt2/dt1 computed from the exact arcs
      is 9 as delta -> 0 and decreases with delta (8.75 at delta = 1e-5 T*, 7.2 at 1e-3 T*);
      u flips at the next sample: t2 in [3T*/4, 3T*/4 + 9*delta + tau]. Not checked when u
      blipped (see _persistent_switches): that happens only when T*/4 falls on a sample, the
      state then lies on M2 to round-off and the sign of s is decided by round-off (seen:
      t2 up to 280 tau late after 2 blips, yet arrival on time).
    - Arrival in the box (every coordinate below 10 % of its peak; the exact path enters it at
      T*(1 - 0.1/4)): laws.md bounds the lateness by a multiple of T*(tau/T*)^(1/3) (the
      minimum-time function is Hoelder-1/3 in e); we allow 0.25 of that (measured <= 0.11) and
      at most one sample early.
    - Peaks: |e''| overshoots by at most alpha_r times the largest switch delay (<= 10 tau):
      relative 40 tau/T*; |e'| by at most 16 tau/T* relative (measured <= 8 tau/T*).
    """
    d = sign * 10.0 ** log_d
    T = (32.0 * abs(d) / ALPHA_R) ** (1.0 / 3.0)
    tau = T * 10.0 ** log_ratio
    T, (t1, t2), blips, arrival, peak_a, peak_v = _switches_and_arrival(d, tau)
    slack = 1e-9 * tau          # round-off of k*tau and of T*: a sample can land on T*/4
    assert T / 4 - slack <= t1 <= T / 4 + tau + slack
    if blips == 0:
        delay = max(t1 - T / 4, 0.0)
        assert 3 * T / 4 - slack <= t2 <= 3 * T / 4 + 9 * delay + tau * (1 + 1e-6), (
            (t1 - T / 4) / tau, (t2 - 3 * T / 4) / tau)
    ideal = T * (1 - ARRIVAL_BOX / 4)
    assert ideal - tau <= arrival <= ideal + 0.25 * T * (tau / T) ** (1.0 / 3.0)
    assert 1 - 4 * tau / T <= peak_a / (ALPHA_R * T / 4) <= 1 + 40 * tau / T
    assert 1 - 4 * tau / T <= peak_v / (ALPHA_R * T ** 2 / 16) <= 1 + 16 * tau / T


@pytest.mark.parametrize("d", [0.02, -0.01, 1e-4])
def test_optimal_reaching_arrival_error_shrinks_with_tau(d):
    T = (32.0 * abs(d) / ALPHA_R) ** (1.0 / 3.0)
    lateness = []
    for ratio in (1e-3, 1e-4, 1e-5):
        _, (t1, t2), _, arrival, _, _ = _switches_and_arrival(d, T * ratio)
        lateness.append((arrival - T * (1 - ARRIVAL_BOX / 4), t2 - 3 * T / 4))
    lateness = np.array(lateness)
    # tau/T* 1e-3 -> 1e-5: the h^(1/3) bound predicts >= 100^(1/3) = 4.6x less lateness (the
    # measured lateness is O(tau), 2..17 samples, i.e. 12x..50x less); between neighbouring
    # tau it need not be monotone (the sample grid against the switching instants).
    assert lateness[-1, 0] < lateness[0, 0] / 4, lateness
    assert lateness[-1, 1] < lateness[0, 1] / 4, lateness
    assert lateness[-1, 0] < 1e-3 * T and lateness[-1, 1] < 1e-3 * T


def test_optimal_reaching_sampled_accuracy_scales_with_tau_cubed():
    """Steady state of a 3rd-order sliding mode under sampling: sup|e| <= a0*tau^3 (laws.md).
    The sampled loop settles on one of several limit cycles depending on the initial state, so
    sup|e| for a single start jumps by ~50x between neighbouring tau; the accuracy bound is the
    worst case over starts, which we take over 12 initial errors. Fit tau in [1e-4, 1e-3]:
    slope in [2.5, 3.5]; and the worst-case constants (measured a0 ~ 200 alpha_r, laws.md's
    'roughly 50 alpha_r' is the typical cycle; a1 ~ 30 alpha_r, a2 ~ 7 alpha_r) stay bounded."""
    taus = np.geomspace(1e-4, 1e-3, 7)
    starts = np.geomspace(1e-3, 0.05, 12) * np.resize([1.0, -1.0], 12)
    sup_e, sup_v, sup_a = [], [], []
    for tau in taus:
        worst = np.zeros(3)
        for d in starts:
            out = simulate_chain("optimal_reaching", None, (d, 0.0, 0.0), tau, 0.4)
            steady = out[out[:, 0] >= 0.2]
            worst = np.maximum(worst, np.abs(steady[:, 1:4]).max(axis=0))
        sup_e.append(worst[0])
        sup_v.append(worst[1])
        sup_a.append(worst[2])
    slope = np.polyfit(np.log(taus), np.log(sup_e), 1)[0]
    assert 2.5 <= slope <= 3.5, slope
    assert np.all(np.array(sup_e) <= 500 * ALPHA_R * taus ** 3)
    assert np.all(np.array(sup_v) <= 100 * ALPHA_R * taus ** 2)
    assert np.all(np.array(sup_a) <= 20 * ALPHA_R * taus)
    # Slopes of e' and e'' are 2 and 1 (same homogeneity argument).
    assert 1.5 <= np.polyfit(np.log(taus), np.log(sup_v), 1)[0] <= 2.5
    assert 0.7 <= np.polyfit(np.log(taus), np.log(sup_a), 1)[0] <= 1.3


# ============================================================================ all 3-SMC laws
_PERTURBED = dict(h_amplitude=30000.0, g_mid=2000.0, g_amplitude=1000.0)   # |h| <= C, g in [Km, KM]


LEVANT_TAU_S = 2e-6


def _levant_resolution_band(tau: float, alpha: float = 100.0, k_max: float = 3000.0, beta2: float = 20.0) -> float:
    """Below |e| ~ (alpha*KM*tau/beta2)^3 Levant's nested law cannot see the sign of its inner
    surface: its outer term beta2*(|e'|^3 + e^2)^(1/6) ~ beta2*|e|^(1/3) (J = 1 m/s^3) is
    smaller than the change of e'' in one sample, alpha*g*tau. (Homogeneous in tau^3, as it must
    be; with the paper's gains the constant is (alpha*KM/beta2)^3 = 3.4e12 m/s^3, 2.4e5 times
    OR's ~200*alpha_r.) 3.4 mm at tau = 1e-5 s, 27 um at 2e-6 s."""
    return (alpha * k_max * tau / beta2) ** 3


@settings(max_examples=12)
@given(law=st.sampled_from(SMC_LAWS),
       e0=st.tuples(st.floats(-0.05, 0.05), st.floats(-0.5, 0.5), st.floats(-100.0, 100.0)),
       h_w=st.floats(0.0, 200.0) | st.sampled_from([0.0, 1e-3, 0.1]),
       g_w=st.floats(0.0, 200.0) | st.sampled_from([0.0, 1e-3, 0.1]))
def test_every_law_converges_in_finite_time_on_the_perturbed_chain(law, e0, h_w, g_w):
    """e''' = h + g*u with h = C sin(w_h t), g = 2000 + 1000 sin(w_g t) (the paper's bounds
    |h| <= 30000, g in [1000, 3000]), alpha = 100, tau = 2 us for every law.

    Why 2 us: at tau = 1e-5 s Levant (paper gains, J = 1 m/s^3) has sampled limit cycles with
    |e| ~ 1e-4..2e-4 m from some starts (h = 0, large e''(0); found by this test), inside its
    resolution band _levant_resolution_band(1e-5) = 3.4 mm; at 2 us that band is 27 um.
    Measured at 2 us (60 random starts incl. those): Levant |e| < 1e-4 m for good after
    <= 0.40 s, band after 1 s <= 1.2e-6 m; QC <= 0.29 s, 6.5e-10 m; OR <= 0.024 s, 7.4e-11 m.
    Asserted: converged within 1 s; the band after 1 s below Levant's resolution band
    (Levant) or 1e-8 m (QC, OR)."""
    out = simulate_chain(law, None, e0, LEVANT_TAU_S, 1.5, h_frequency=h_w, g_frequency=g_w, **_PERTURBED)
    assert np.all(np.isfinite(out))
    t, e, u = out[:, 0], out[:, 1], out[:, 4]
    assert np.abs(u).max() <= 100.0
    assert metrics.convergence_time(t, e, 1e-4) <= 1.0
    band = np.abs(e[t >= 1.0]).max()
    assert band < (_levant_resolution_band(LEVANT_TAU_S) if law == "levant" else 1e-8), band


@pytest.mark.parametrize("law", SMC_LAWS)
def test_steady_band_shrinks_with_the_sampling_period(law):
    """Exactness in the limit: the band after convergence shrinks by >= 50x when tau drops 10x
    (theory 1000x, tau^3; measured 174x Levant, 715x QC, 800x OR over tau = 1e-4 -> 1e-5)."""
    bands = []
    for tau in (1e-4, 1e-5):
        out = simulate_chain(law, None, (0.01, 0.0, 0.0), tau, 2.0, h_frequency=50.0, g_frequency=30.0,
                             **_PERTURBED)
        bands.append(np.abs(out[out[:, 0] >= 1.0, 1]).max())
    assert bands[0] / bands[1] >= 50.0, bands


_finite = st.floats(allow_nan=False, allow_infinity=False)
_EXTREMES = [0.0, 5e-324, 1e-300, 1e-10, 1.0, 1e10, 1e150, 1e300, 1.7976931348623157e308]
_EXTREMES += [-v for v in _EXTREMES[1:]]


@settings(max_examples=500)
@given(law=st.sampled_from(SMC_LAWS + ("pid",)),
       point=st.tuples(_finite | st.sampled_from(_EXTREMES), _finite | st.sampled_from(_EXTREMES),
                       _finite | st.sampled_from(_EXTREMES)))
def test_every_kernel_is_finite_bounded_and_odd_for_any_finite_input(law, point):
    """|u| <= alpha and never NaN for any finite (e, e', e''), incl. the origin, subnormals and
    numbers near the float limit; u(-x) = -u(x) exactly (all laws are odd); and a law pushes
    against an error whose derivatives agree in sign (u <= 0 if e, e', e'' >= 0)."""
    u = _kernel(law)
    value = u(*point)
    assert math.isfinite(value) and abs(value) <= 100.0
    assert u(*(-c for c in point)) == -value
    if all(c >= 0.0 for c in point):
        assert value <= 0.0
