"""ehs_ros.numerics.fma and the model kernels written around it."""

from __future__ import annotations

import math
from fractions import Fraction

import numba as nb
import numpy as np

from ehs_ros.model import PlantParameters, plant_derivative
from ehs_ros.numerics import cold_path, fma, sqrt2


@nb.njit(cache=False)
def _fma_many(a: np.ndarray, b: np.ndarray, c: np.ndarray, out: np.ndarray) -> None:
    for i in range(a.size):
        out[i] = fma(a[i], b[i], c[i])


@nb.njit(cache=False)
def _sqrt2_many(a: np.ndarray, b: np.ndarray, out_a: np.ndarray, out_b: np.ndarray) -> None:
    for i in range(a.size):
        out_a[i], out_b[i] = sqrt2(a[i], b[i])


@nb.njit(cache=False)
def _clamp_with_cold_path(x: np.ndarray, lo: float, hi: float, out: np.ndarray) -> int:
    taken = 0
    for i in range(x.size):
        v = x[i]
        if not ((v >= lo) & (v <= hi)):
            cold_path()
            taken += 1
            v = min(max(v, lo), hi)
        out[i] = v
    return taken


def test_sqrt2_is_two_square_roots_bit_for_bit():
    """The packed square root gives, in each lane, math.sqrt's bits: over twenty decades,
    subnormals, both zeros, infinities and NaN (negative radicands give NaN in both)."""
    rng = np.random.default_rng(5)
    a = np.abs(rng.normal(size=3000)) * 10.0 ** rng.integers(-10, 11, 3000)
    special = np.array([0.0, -0.0, 5e-324, 2.2e-308, 1.0, 2.0, np.inf, np.nan, -1.0, -np.inf])
    a = np.concatenate([a, special])
    b = np.concatenate([rng.permutation(a[:-special.size]), special[::-1]])
    out_a, out_b = np.empty_like(a), np.empty_like(b)
    _sqrt2_many(a, b, out_a, out_b)
    for got, x in zip(np.concatenate([out_a, out_b]), np.concatenate([a, b])):
        want = math.sqrt(x) if x >= 0.0 or math.isnan(x) else math.nan
        assert (math.isnan(got) and math.isnan(want)) or np.float64(got).view(np.int64) == np.float64(want).view(
            np.int64)


def test_a_cold_path_branch_computes_what_it_says():
    """cold_path only keeps a branch a branch: the clamp written with it clamps what is out of
    range (NaN included, as min/max do) and leaves the rest bit for bit, -0.0 included."""
    x = np.array([-2.0, -0.0, 0.0, 0.5, 1.0, 1.5, np.nan, np.inf, -np.inf])
    out = np.empty_like(x)
    taken = _clamp_with_cold_path(x, 0.0, 1.0, out)
    assert taken == 5
    assert np.array_equal(out[:6], [0.0, -0.0, 0.0, 0.5, 1.0, 1.0]) and math.copysign(1.0, out[1]) == -1.0
    assert out[7] == 1.0 and out[8] == 0.0


def test_fma_rounds_once():
    """fma(a, b, c) is the exactly rounded a*b + c (checked with exact rational arithmetic),
    not the twice-rounded a*b + c."""
    out = np.empty(1)
    _fma_many(np.array([0.1]), np.array([10.0]), np.array([-1.0]), out)
    assert out[0] == 5.551115123125783e-17 and 0.1 * 10.0 - 1.0 == 0.0
    rng = np.random.default_rng(3)
    a = rng.normal(size=2000) * 10.0 ** rng.integers(-5, 6, 2000)
    b = rng.normal(size=2000) * 10.0 ** rng.integers(-5, 6, 2000)
    c = -a * b * (1.0 + rng.normal(size=2000) * 1e-12)           # cancellation: where fma differs
    out = np.empty(2000)
    _fma_many(a, b, c, out)
    exact = [float(Fraction(x) * Fraction(y) + Fraction(z)) for x, y, z in zip(a, b, c)]
    np.testing.assert_array_equal(out, exact)
    assert np.any(out != a * b + c)


def test_valve_roots_from_out_of_range_pressures_equal_the_clamped_ones():
    """The model takes the valve's square roots of the unclamped pressure and fixes them where
    the clamp binds: the derivative at a pressure beyond a bound is bit for bit the derivative
    at the bound, for every sign of u."""
    for pr in (0.0, 1.0e5):
        plant = PlantParameters(Pr_Pa=pr)
        p = plant.packed()
        ps = plant.Ps_Pa
        dx_out, dx_in = np.empty(4), np.empty(4)
        for out1, in1 in ((ps + 1.0, ps), (math.nextafter(ps, math.inf), ps), (pr - 5.0, pr), (6.0e6, 6.0e6)):
            for out2, in2 in ((pr - 1.0, pr), (ps * 2.0, ps), (7.0e6, 7.0e6)):
                for u in (-100.0, -1e-3, 0.0, 1e-3, 100.0):
                    plant_derivative(0.3, np.array([0.01, 0.2, out1, out2]), u, p, dx_out)
                    plant_derivative(0.3, np.array([0.01, 0.2, in1, in2]), u, p, dx_in)
                    np.testing.assert_array_equal(dx_out, dx_in)
