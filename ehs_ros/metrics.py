"""Tracking and chattering metrics of a run (SI units), shared by the offline tools and bags.

All functions take sampled arrays (t [s], e [m], u [V], ...) so they apply equally to a
:class:`~ehs_ros.simulator.SimulationResult` and to series read back from a bag.
"""

from __future__ import annotations

import math
from typing import Any

import numba as nb
import numpy as np

from . import kernel_cache  # noqa: F401 - numba's disk-cache guard, before the first kernel

DEFAULT_CONVERGENCE_TOLERANCE_M = 1e-4


def _window(t: np.ndarray, t_from: float, t_to: float | None) -> np.ndarray:
    mask = t >= t_from
    if t_to is not None:
        mask &= t <= t_to
    return mask


def convergence_time(t: np.ndarray, e: np.ndarray, tolerance: float = DEFAULT_CONVERGENCE_TOLERANCE_M,
                     t_from: float = 0.0) -> float:
    """Earliest sample time >= t_from after which |e| stays below ``tolerance`` to the end.

    Returns t_from if |e| < tolerance throughout, ``math.inf`` if the last sample is not below
    or only the last sample is (a dip at the end of the record is not convergence).
    """
    if tolerance <= 0.0:
        raise ValueError(f"convergence tolerance={tolerance!r} m: must be > 0")
    t = np.asarray(t)
    e = np.asarray(e)
    mask = t >= t_from
    tw = t[mask]
    outside = np.abs(e[mask]) >= tolerance
    if tw.size == 0 or outside[-1]:
        return math.inf
    idx = np.flatnonzero(outside)
    if idx.size == 0:
        return float(tw[0])
    if idx[-1] + 1 == tw.size - 1:
        return math.inf
    return float(tw[idx[-1] + 1])


def mean_abs_error(t: np.ndarray, e: np.ndarray, t_from: float = 0.0, t_to: float | None = None) -> float:
    return float(np.mean(np.abs(e[_window(t, t_from, t_to)])))


def rms(t: np.ndarray, x: np.ndarray, t_from: float = 0.0, t_to: float | None = None) -> float:
    w = x[_window(t, t_from, t_to)]
    return float(np.sqrt(np.mean(w * w))) if w.size else math.nan


def max_abs(t: np.ndarray, x: np.ndarray, t_from: float = 0.0, t_to: float | None = None) -> float:
    w = x[_window(t, t_from, t_to)]
    return float(np.max(np.abs(w))) if w.size else math.nan


def control_variance(t: np.ndarray, u: np.ndarray, t_from: float = 0.0, t_to: float | None = None) -> float:
    """var(u) [V^2], the paper's chattering measure."""
    return float(np.var(u[_window(t, t_from, t_to)]))


def total_variation_rate(t: np.ndarray, u: np.ndarray, t_from: float = 0.0, t_to: float | None = None) -> float:
    """Total variation of u per second [V/s]: sum |u_k+1 - u_k| over the window's length."""
    mask = _window(t, t_from, t_to)
    tw = t[mask]
    uw = u[mask]
    if tw.size < 2 or tw[-1] <= tw[0]:
        return math.nan
    return float(np.sum(np.abs(np.diff(uw))) / (tw[-1] - tw[0]))


# ------------------------------------------------------------------ running accumulator
# The state of :class:`RunningSummary` is a float64 vector (indices ``A_*``) updated one sample
# at a time by :func:`accumulate_sample`, a numba kernel that the offline simulator's metrics
# loop (ehs_ros.simulator.run_metrics) inlines and that RunningSummary.add runs over arrays:
# one implementation, and the same bits whether a run is fed whole, in pieces of any size,
# or accumulated inside the compiled closed loop. Sums are compensated (TwoSum: each sum
# carries its exact rounding error), so a 2e6-sample mean is correct to ~1 ulp.
(A_N_W, A_SUM_ABS_E, A_SUM_ABS_E_C, A_SUM_E2, A_SUM_E2_C, A_MAX_ABS_E, A_U_SHIFT, A_SUM_DU, A_SUM_DU_C,
 A_SUM_DU2, A_SUM_DU2_C, A_TV, A_TV_C, A_T_FIRST_W, A_T_LAST_W, A_U_LAST_W, A_N_ACT, A_T_FIRST_ACT,
 A_OUTSIDE_SEEN, A_LAST_OUTSIDE, A_N_AFTER, A_T_AFTER, A_MAX_AFTER, A_SUM_EDD2, A_SUM_EDD2_C,
 A_N_STEADY, A_MAX_STEADY, A_MAX_ABS_U, A_END_STOP, A_NONFINITE) = range(30)
N_ACCUMULATOR = 30


def new_accumulator() -> np.ndarray:
    """A fresh accumulator state (nothing added yet)."""
    acc = np.zeros(N_ACCUMULATOR)
    acc[A_MAX_ABS_E] = acc[A_MAX_AFTER] = acc[A_MAX_STEADY] = -math.inf
    acc[A_T_FIRST_W] = acc[A_T_LAST_W] = acc[A_U_LAST_W] = acc[A_T_FIRST_ACT] = acc[A_T_AFTER] = math.nan
    return acc


@nb.njit(cache=True, _nrt=False, inline="always")  # type: ignore[untyped-decorator]  # numba has no stubs
def _add_compensated(acc: np.ndarray, i: int, x: float) -> None:
    """acc[i] += x with the rounding error of the addition accumulated in acc[i + 1] (TwoSum)."""
    s = acc[i]
    total = s + x
    z = total - s
    acc[i + 1] += (s - (total - z)) + (x - z)
    acc[i] = total


@nb.njit(cache=True, _nrt=False, inline="always")  # type: ignore[untyped-decorator]  # numba has no stubs
def accumulate_sample(acc: np.ndarray, t: float, e: float, u: float, e_ddot: float, y: float,
                      window_start_s: float, tolerance_m: float, activation_s: float,
                      steady_from_s: float, stroke_min_m: float, stroke_max_m: float) -> None:
    """Add one sample (time t [s], error e [m], valve voltage u [V], e_ddot [m/s^2], position
    y [m]) to the accumulator: window statistics for t >= window_start_s, convergence (|e| <
    tolerance_m from then on) counted from activation_s, sup |e| for t >= steady_from_s, max
    |u| and the samples at a stroke end over the whole run, non-finite values."""
    ae = abs(e)
    if not (ae < math.inf and abs(u) < math.inf and abs(y) < math.inf):
        acc[A_NONFINITE] += 1.0
    acc[A_MAX_ABS_U] = max(acc[A_MAX_ABS_U], abs(u))
    if y <= stroke_min_m or y >= stroke_max_m:
        acc[A_END_STOP] += 1.0
    if t >= steady_from_s:
        acc[A_N_STEADY] += 1.0
        acc[A_MAX_STEADY] = max(acc[A_MAX_STEADY], ae)
    if t >= window_start_s:
        if acc[A_N_W] == 0.0:
            acc[A_T_FIRST_W] = t
            acc[A_U_SHIFT] = u
        else:
            _add_compensated(acc, A_TV, abs(u - acc[A_U_LAST_W]))
        acc[A_N_W] += 1.0
        _add_compensated(acc, A_SUM_ABS_E, ae)
        _add_compensated(acc, A_SUM_E2, e * e)
        acc[A_MAX_ABS_E] = max(acc[A_MAX_ABS_E], ae)
        du = u - acc[A_U_SHIFT]
        _add_compensated(acc, A_SUM_DU, du)
        _add_compensated(acc, A_SUM_DU2, du * du)
        acc[A_T_LAST_W] = t
        acc[A_U_LAST_W] = u
    if t >= activation_s:
        if acc[A_N_ACT] == 0.0:
            acc[A_T_FIRST_ACT] = t
        acc[A_N_ACT] += 1.0
        if ae >= tolerance_m:
            acc[A_OUTSIDE_SEEN] = 1.0
            acc[A_LAST_OUTSIDE] = 1.0
            acc[A_N_AFTER] = 0.0
            acc[A_MAX_AFTER] = -math.inf
            acc[A_SUM_EDD2] = 0.0
            acc[A_SUM_EDD2_C] = 0.0
            acc[A_T_AFTER] = math.nan
        else:
            if acc[A_N_AFTER] == 0.0:
                acc[A_T_AFTER] = t
            acc[A_LAST_OUTSIDE] = 0.0
            acc[A_N_AFTER] += 1.0
            acc[A_MAX_AFTER] = max(acc[A_MAX_AFTER], ae)
            _add_compensated(acc, A_SUM_EDD2, e_ddot * e_ddot)


@nb.njit(cache=True, _nrt=False)  # type: ignore[untyped-decorator]  # numba has no stubs
def accumulate_arrays(acc: np.ndarray, t: np.ndarray, e: np.ndarray, u: np.ndarray, e_ddot: np.ndarray,
                      y: np.ndarray, window_start_s: float, tolerance_m: float, activation_s: float,
                      steady_from_s: float, stroke_min_m: float, stroke_max_m: float) -> None:
    """:func:`accumulate_sample` over arrays of equal length, in time order."""
    for i in range(t.size):
        accumulate_sample(acc, t[i], e[i], u[i], e_ddot[i], y[i], window_start_s, tolerance_m,
                          activation_s, steady_from_s, stroke_min_m, stroke_max_m)


def _float_array(x: Any, n: int, name: str) -> np.ndarray:
    a = np.ascontiguousarray(x, dtype=np.float64)
    if a.ndim != 1 or a.size != n:
        raise ValueError(f"{name}: {a.size} samples where t has {n} (1-D arrays of equal length)")
    return a


class RunningSummary:
    """:func:`summarize` over a run fed in consecutive pieces (memory flat however long the run).

    ``add(t, e, u, e_ddot)`` takes the next samples in time order; ``result()`` gives the same
    dict as :func:`summarize` on the concatenation, bit for bit, whatever the split: the
    samples go one by one through :func:`accumulate_sample` (compensated sums), the kernel the
    compiled metrics loop of the simulator inlines. :func:`summarize` is this class fed once:
    one implementation of each metric. ``steady_from_s`` and the stroke bounds feed
    :meth:`extras` (sup |e| after a deadline, end-stop samples, max |u|).
    """

    def __init__(self, *, window_start_s: float = 0.0, tolerance_m: float = DEFAULT_CONVERGENCE_TOLERANCE_M,
                 tau_s: float | None = None, activation_s: float = 0.0, with_e_ddot: bool = True,
                 steady_from_s: float = math.inf, stroke_min_m: float = -math.inf,
                 stroke_max_m: float = math.inf, accumulator: np.ndarray | None = None):
        if not tolerance_m > 0.0:
            raise ValueError(f"convergence tolerance={tolerance_m!r} m: must be > 0")
        self.window_start_s = float(window_start_s)
        self.tolerance_m = float(tolerance_m)
        self.tau_s = tau_s
        self.activation_s = float(activation_s)
        self.with_e_ddot = with_e_ddot
        self.steady_from_s = float(steady_from_s)
        self.stroke_min_m = float(stroke_min_m)
        self.stroke_max_m = float(stroke_max_m)
        self.acc = new_accumulator() if accumulator is None else accumulator

    def add(self, t: np.ndarray, e: np.ndarray, u: np.ndarray, e_ddot: np.ndarray | None = None,
            y: np.ndarray | None = None) -> RunningSummary:
        t = np.ascontiguousarray(t, dtype=np.float64)
        if t.ndim != 1:
            raise ValueError(f"t: a 1-D array of sample times, got shape {t.shape}")
        n = t.size
        e = _float_array(e, n, "e")
        u = _float_array(u, n, "u")
        if e_ddot is None:
            self.with_e_ddot = False
            e_ddot = np.zeros(n)
        else:
            e_ddot = _float_array(e_ddot, n, "e_ddot")
        y = np.zeros(n) if y is None else _float_array(y, n, "y")
        accumulate_arrays(self.acc, t, e, u, e_ddot, y, self.window_start_s, self.tolerance_m,
                          self.activation_s, self.steady_from_s, self.stroke_min_m, self.stroke_max_m)
        return self

    def convergence_time(self) -> float:
        """As :func:`convergence_time` on everything added so far."""
        acc = self.acc
        if acc[A_N_ACT] == 0.0 or acc[A_LAST_OUTSIDE] != 0.0:
            return math.inf
        if acc[A_OUTSIDE_SEEN] == 0.0:
            return float(acc[A_T_FIRST_ACT])
        if acc[A_N_AFTER] == 1.0:
            return math.inf
        return float(acc[A_T_AFTER])

    def extras(self) -> dict[str, Any]:
        """sup |e| for t >= steady_from_s (None without such a sample), max |u| [V] over every
        sample, the number of samples at a stroke end and of samples with a non-finite value."""
        acc = self.acc
        return {"max_abs_error_steady_m": float(acc[A_MAX_STEADY]) if acc[A_N_STEADY] > 0.0 else None,
                "max_abs_u_V": float(acc[A_MAX_ABS_U]), "end_stop_samples": int(acc[A_END_STOP]),
                "non_finite_samples": int(acc[A_NONFINITE])}

    def result(self) -> dict[str, Any]:
        acc = self.acc
        n = float(acc[A_N_W])
        t_conv = self.convergence_time()
        converged = math.isfinite(t_conv)
        duration = float(acc[A_T_LAST_W] - acc[A_T_FIRST_W])
        sum_du = float(acc[A_SUM_DU] + acc[A_SUM_DU_C])
        out: dict[str, Any] = {
            "mean_abs_error_m": float(acc[A_SUM_ABS_E] + acc[A_SUM_ABS_E_C]) / n if n else math.nan,
            "rms_error_m": math.sqrt(float(acc[A_SUM_E2] + acc[A_SUM_E2_C]) / n) if n else math.nan,
            "max_abs_error_m": float(acc[A_MAX_ABS_E]) if n else math.nan,
            "convergence_time_s": t_conv,
            "convergence_tolerance_m": self.tolerance_m,
            "max_abs_error_after_convergence_m": float(acc[A_MAX_AFTER]) if converged else math.nan,
            "var_u": max(float(acc[A_SUM_DU2] + acc[A_SUM_DU2_C]) / n - (sum_du / n) ** 2, 0.0) if n else math.nan,
            "u_total_variation_per_s": (float(acc[A_TV] + acc[A_TV_C]) / duration
                                        if n >= 2 and duration > 0.0 else math.nan),
            "window_start_s": self.window_start_s,
        }
        if self.with_e_ddot:
            out["rms_e_ddot_after_convergence_m_per_s2"] = (
                math.sqrt(float(acc[A_SUM_EDD2] + acc[A_SUM_EDD2_C]) / acc[A_N_AFTER]) if converged else math.nan)
        if self.tau_s is not None:
            out["tau_s"] = self.tau_s
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


def summarize(t: np.ndarray, e: np.ndarray, u: np.ndarray, e_ddot: np.ndarray | None = None, *,
              window_start_s: float = 0.0, tolerance_m: float = DEFAULT_CONVERGENCE_TOLERANCE_M,
              tau_s: float | None = None, activation_s: float = 0.0) -> dict[str, Any]:
    """The standard metric set of a run, as a JSON-ready dict (inf/NaN become None).

    mean/RMS error over t >= window_start_s; convergence time (|e| < tolerance_m from then on)
    counted from activation_s; max |e|, var(u)-after and RMS of e_ddot after convergence.
    Computed by :class:`RunningSummary` (fed the whole arrays at once).
    """
    return RunningSummary(window_start_s=window_start_s, tolerance_m=tolerance_m, tau_s=tau_s,
                          activation_s=activation_s, with_e_ddot=e_ddot is not None).add(t, e, u, e_ddot).result()
