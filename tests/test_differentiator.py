"""Levant's robust exact differentiator (2nd order), sampled form: accuracy orders under
sampling, |z_i - f^(i)| <= mu_i*L*tau^(3-i) (laws.md), and the Python wrapper."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ehs_ros.differentiator import DEFAULT_LAMBDAS, STATE_SIZE, RobustExactDifferentiator, red_step


def _signal(amplitude: float, w: float):
    """f = A sin(w t) + 0.3 A cos(1.7 w t) and its first two derivatives; |f'''| <= L_f."""
    def f(t):
        return amplitude * np.sin(w * t) + 0.3 * amplitude * np.cos(1.7 * w * t)

    def f1(t):
        return amplitude * w * np.cos(w * t) - 0.3 * amplitude * 1.7 * w * np.sin(1.7 * w * t)

    def f2(t):
        return -amplitude * w ** 2 * np.sin(w * t) - 0.3 * amplitude * (1.7 * w) ** 2 * np.cos(1.7 * w * t)

    bound = amplitude * w ** 3 * (1.0 + 0.3 * 1.7 ** 3)
    return f, f1, f2, bound


def _errors(amplitude: float, w: float, lipschitz: float, tau: float, horizon: float = 6.0,
            settle: float = 3.0) -> tuple[float, float]:
    f, f1, f2, _ = _signal(amplitude, w)
    t = np.arange(int(round(horizon / tau))) * tau
    z = np.zeros(STATE_SIZE)
    lam0, lam1, lam2 = DEFAULT_LAMBDAS
    est = np.array([red_step(float(v), tau, lipschitz, lam0, lam1, lam2, z) for v in f(t)])
    after = t >= settle
    return (float(np.abs(est[after, 0] - f1(t[after])).max()),
            float(np.abs(est[after, 1] - f2(t[after])).max()))


@pytest.mark.parametrize("amplitude, w, margin", [
    (1.0, 2.0, 2.0),        # |f'''| <= 19.8, L = 39.6
    (0.05, 0.6283, 30.0),   # the scenarios' reference, L = 30*|f'''|max: L dominates the error
    (0.01, 10.0, 1.01),     # L barely above |f'''|max
])
def test_errors_scale_like_tau_squared_and_tau(amplitude, w, margin):
    """After convergence: sup|z1 - f'| ~ mu1*L*tau^2 and sup|z2 - f''| ~ mu2*L*tau.
    Fit over tau = 3e-4..3e-3: slopes 2 and 1 (asserted [1.8, 2.2] and [0.85, 1.15]); the
    constants measured for the three signals are mu1 = 4.1..7.7, mu2 = 2.4..4.3, asserted
    mu1 <= 10, mu2 <= 6 (they depend on the lambdas (1.1, 1.5, 2), not on the signal)."""
    lipschitz = margin * _signal(amplitude, w)[3]
    taus = np.array([3e-4, 1e-3, 3e-3])
    errs = np.array([_errors(amplitude, w, lipschitz, tau) for tau in taus])
    slope1 = np.polyfit(np.log(taus), np.log(errs[:, 0]), 1)[0]
    slope2 = np.polyfit(np.log(taus), np.log(errs[:, 1]), 1)[0]
    assert 1.8 <= slope1 <= 2.2, (slope1, errs)
    assert 0.85 <= slope2 <= 1.15, (slope2, errs)
    assert np.all(errs[:, 0] <= 10.0 * lipschitz * taus ** 2)
    assert np.all(errs[:, 1] <= 6.0 * lipschitz * taus)


def test_too_small_lipschitz_bound_loses_exactness():
    """The accuracy claim needs L >= |f'''|: with L at half the bound the errors stop shrinking
    with tau (measured: slope ~0 instead of 2). The test guards the test above against a
    differentiator that would only look exact because of a lenient check."""
    amplitude, w = 1.0, 2.0
    lipschitz = 0.5 * _signal(amplitude, w)[3]
    e_coarse = _errors(amplitude, w, lipschitz, 3e-3)[0]
    e_fine = _errors(amplitude, w, lipschitz, 3e-4)[0]
    assert e_fine > 0.1 * e_coarse          # an exact differentiator would give 0.01


def test_one_step_is_the_documented_update():
    """Hand computation of one sample, laws.md form with (lam0, lam1, lam2) = (1.1, 1.5, 2),
    L = 8 (L^(1/3) = 2), tau = 0.01, z = (1, 0.5, -0.25), f = 0 so sigma = 1:
    v0 = -2*2*1 + 0.5 = -3.5; z1 - v0 = 4, so v1 = -1.5*sqrt(8)*4^(1/2) - 0.25 = -8.7353;
    z2 - v1 > 0, so z2' = -1.1*8 = -8.8;
    z0 += 0.01*(-3.5) + 0.01^2/2*(-0.25); z1 += 0.01*v1; z2 += 0.01*(-8.8)."""
    z = np.array([1.0, 0.5, -0.25, 1.0])
    estimates = red_step(0.0, 0.01, 8.0, 1.1, 1.5, 2.0, z)
    assert estimates == (0.5, -0.25)
    v1 = -1.5 * math.sqrt(8.0) * 2.0 - 0.25
    assert z[0] == pytest.approx(1.0 - 0.035 - 0.5e-4 * 0.25, rel=1e-14)
    assert z[1] == pytest.approx(0.5 + 0.01 * v1, rel=1e-14)
    assert z[2] == pytest.approx(-0.25 - 0.088, rel=1e-14)
    assert z[3] == 1.0


def test_first_sample_initializes_and_estimates_come_from_past_samples():
    """First call: z0 = f, z1 = z2 = 0, returns (0, 0); each return value is the state before
    this sample's update (no algebraic loop), so it does not depend on the current f."""
    z = np.zeros(STATE_SIZE)
    assert red_step(0.7, 1e-3, 10.0, 1.1, 1.5, 2.0, z) == (0.0, 0.0)
    assert z[3] == 1.0
    za, zb = z.copy(), z.copy()
    ra = red_step(0.7001, 1e-3, 10.0, 1.1, 1.5, 2.0, za)
    rb = red_step(-5.0, 1e-3, 10.0, 1.1, 1.5, 2.0, zb)
    assert ra == rb
    assert not np.array_equal(za, zb)


@settings(max_examples=30)
@given(slope=st.floats(-1.0, 1.0), offset=st.floats(-1.0, 1.0))
def test_ramp_is_differentiated_exactly_after_convergence(slope, offset):
    """f = offset + slope*t has f'' = f''' = 0: the sampled differentiator converges to
    |z1 - slope| <= mu1*L*tau^2 and |z2| <= mu2*L*tau (L = 1, tau = 1e-3)."""
    tau, lipschitz = 1e-3, 1.0
    diff = RobustExactDifferentiator(lipschitz, tau)
    t = np.arange(8000) * tau
    est = diff.run(offset + slope * t)
    tail = est[t >= 6.0]
    assert np.abs(tail[:, 0] - slope).max() <= 10 * lipschitz * tau ** 2 + 1e-12
    assert np.abs(tail[:, 1]).max() <= 6 * lipschitz * tau


def test_wrapper_matches_kernel_and_resets():
    f = np.sin(np.arange(500) * 1e-3 * 3.0)
    diff = RobustExactDifferentiator(40.0, 1e-3)
    first = diff.run(f)
    z = np.zeros(STATE_SIZE)
    direct = np.array([red_step(float(v), 1e-3, 40.0, *DEFAULT_LAMBDAS, z) for v in f])
    assert np.array_equal(first, direct)
    diff.reset()
    assert np.array_equal(diff.run(f), first)


@pytest.mark.parametrize("lipschitz, tau, word", [
    (0.0, 1e-3, "Lipschitz"), (-1.0, 1e-3, "Lipschitz"), (math.nan, 1e-3, "Lipschitz"),
    (1.0, 0.0, "tau"), (1.0, -1e-3, "tau"), (1.0, math.inf, "tau")])
def test_wrapper_refuses_bad_parameters(lipschitz, tau, word):
    with pytest.raises(ValueError, match=word):
        RobustExactDifferentiator(lipschitz, tau)
