"""Tracking and chattering metrics of a run (SI units), shared by the offline tools and bags.

All functions take sampled arrays (t [s], e [m], u [V], ...) so they apply equally to a
:class:`~ehs_ros.simulator.SimulationResult` and to series read back from a bag.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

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


class RunningSummary:
    """:func:`summarize` over a run fed in consecutive pieces (memory flat however long the run).

    ``add(t, e, u, e_ddot)`` takes the next samples in time order; ``result()`` gives the same
    dict as :func:`summarize` on the concatenation. Fed in one piece the numbers are
    bit-identical to a whole-array computation (same numpy reductions); over several pieces the
    sums are combined piece by piece (var(u) by Chan's pairwise update), equal to ~1e-15
    relative. :func:`summarize` is this class fed once: one implementation of each metric.
    """

    def __init__(self, *, window_start_s: float = 0.0, tolerance_m: float = DEFAULT_CONVERGENCE_TOLERANCE_M,
                 tau_s: float | None = None, activation_s: float = 0.0, with_e_ddot: bool = True):
        if tolerance_m <= 0.0:
            raise ValueError(f"convergence tolerance={tolerance_m!r} m: must be > 0")
        self.window_start_s = window_start_s
        self.tolerance_m = tolerance_m
        self.tau_s = tau_s
        self.activation_s = activation_s
        self.with_e_ddot = with_e_ddot
        # window t >= window_start_s
        self._n_w = 0
        self._sum_abs_e = 0.0
        self._sum_e2 = 0.0
        self._max_abs_e = -math.inf
        self._u_mean = 0.0
        self._u_m2 = 0.0
        self._tv = 0.0
        self._t_first_w = math.nan
        self._t_last_w = math.nan
        self._u_last_w = math.nan
        # convergence: samples t >= activation_s; the "after" part follows the last |e| >= tol
        self._n_act = 0
        self._t_first_act = math.nan
        self._outside_seen = False
        self._last_outside = False
        self._n_after = 0
        self._t_after = math.nan
        self._max_after = -math.inf
        self._sum_edd2_after = 0.0

    def add(self, t: np.ndarray, e: np.ndarray, u: np.ndarray, e_ddot: np.ndarray | None = None) -> RunningSummary:
        t = np.asarray(t, dtype=float)
        e = np.asarray(e, dtype=float)
        u = np.asarray(u, dtype=float)
        if e_ddot is None:
            self.with_e_ddot = False
        else:
            e_ddot = np.asarray(e_ddot, dtype=float)
        # ---- window statistics (no masked copies when the whole piece is inside)
        if t.size and t[0] >= self.window_start_s:
            tw, ew, uw = t, e, u
        else:
            mask = t >= self.window_start_s
            tw, ew, uw = t[mask], e[mask], u[mask]
        n = int(ew.size)
        if n:
            aw = np.abs(ew)
            self._sum_abs_e += float(np.sum(aw))
            self._sum_e2 += float(np.sum(ew * ew))
            self._max_abs_e = max(self._max_abs_e, float(np.max(aw)))
            mean_b = float(np.sum(uw)) / n
            d = uw - mean_b
            m2_b = float(np.sum(d * d))
            if self._n_w == 0:
                self._u_mean, self._u_m2 = mean_b, m2_b
                self._t_first_w = float(tw[0])
            else:
                total = self._n_w + n
                delta = mean_b - self._u_mean
                self._u_mean += delta * n / total
                self._u_m2 += m2_b + delta * delta * self._n_w * n / total
                self._tv += abs(float(uw[0]) - self._u_last_w)
            self._tv += float(np.sum(np.abs(np.diff(uw))))
            self._t_last_w = float(tw[-1])
            self._u_last_w = float(uw[-1])
            self._n_w += n
        # ---- convergence and what follows it
        if t.size and t[0] >= self.activation_s:
            ta, ea, edd = t, np.abs(e), e_ddot if self.with_e_ddot else None
        else:
            mask = t >= self.activation_s
            ta = t[mask]
            ea = np.abs(e[mask])
            edd = e_ddot[mask] if self.with_e_ddot and e_ddot is not None else None
        if ta.size:
            if self._n_act == 0:
                self._t_first_act = float(ta[0])
            self._n_act += int(ta.size)
            outside = np.flatnonzero(ea >= self.tolerance_m)
            start = 0
            if outside.size:
                self._outside_seen = True
                start = int(outside[-1]) + 1
                self._n_after = 0
                self._max_after = -math.inf
                self._sum_edd2_after = 0.0
                self._t_after = math.nan
            if start < ta.size:
                if self._n_after == 0:
                    self._t_after = float(ta[start])
                self._n_after += int(ta.size - start)
                self._max_after = max(self._max_after, float(np.max(ea[start:])))
                if edd is not None:
                    w = edd[start:]
                    self._sum_edd2_after += float(np.sum(w * w))
            self._last_outside = start == ta.size
        return self

    def convergence_time(self) -> float:
        """As :func:`convergence_time` on everything added so far."""
        if self._n_act == 0 or self._last_outside:
            return math.inf
        if not self._outside_seen:
            return self._t_first_act
        if self._n_after == 1:
            return math.inf
        return self._t_after

    def result(self) -> dict[str, Any]:
        n = self._n_w
        t_conv = self.convergence_time()
        converged = math.isfinite(t_conv)
        duration = self._t_last_w - self._t_first_w
        out: dict[str, Any] = {
            "mean_abs_error_m": self._sum_abs_e / n if n else math.nan,
            "rms_error_m": math.sqrt(self._sum_e2 / n) if n else math.nan,
            "max_abs_error_m": self._max_abs_e if n else math.nan,
            "convergence_time_s": t_conv,
            "convergence_tolerance_m": self.tolerance_m,
            "max_abs_error_after_convergence_m": self._max_after if converged else math.nan,
            "var_u": self._u_m2 / n if n else math.nan,
            "u_total_variation_per_s": self._tv / duration if n >= 2 and duration > 0.0 else math.nan,
            "window_start_s": self.window_start_s,
        }
        if self.with_e_ddot:
            out["rms_e_ddot_after_convergence_m_per_s2"] = (
                math.sqrt(self._sum_edd2_after / self._n_after) if converged else math.nan)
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
