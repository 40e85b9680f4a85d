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


def summarize(t: np.ndarray, e: np.ndarray, u: np.ndarray, e_ddot: np.ndarray | None = None, *,
              window_start_s: float = 0.0, tolerance_m: float = DEFAULT_CONVERGENCE_TOLERANCE_M,
              tau_s: float | None = None, activation_s: float = 0.0) -> dict[str, Any]:
    """The standard metric set of a run, as a JSON-ready dict (inf/NaN become None).

    mean/RMS error over t >= window_start_s; convergence time (|e| < tolerance_m from then on)
    counted from activation_s; max |e|, var(u)-after and RMS of e_ddot after convergence.
    """
    t = np.asarray(t, dtype=float)
    e = np.asarray(e, dtype=float)
    u = np.asarray(u, dtype=float)
    t_conv = convergence_time(t, e, tolerance_m, activation_s)
    after = t_conv if math.isfinite(t_conv) else math.inf
    out: dict[str, Any] = {
        "mean_abs_error_m": mean_abs_error(t, e, window_start_s),
        "rms_error_m": rms(t, e, window_start_s),
        "max_abs_error_m": max_abs(t, e, window_start_s),
        "convergence_time_s": t_conv,
        "convergence_tolerance_m": tolerance_m,
        "max_abs_error_after_convergence_m": max_abs(t, e, after) if math.isfinite(after) else math.nan,
        "var_u": control_variance(t, u, window_start_s),
        "u_total_variation_per_s": total_variation_rate(t, u, window_start_s),
        "window_start_s": window_start_s,
    }
    if e_ddot is not None:
        out["rms_e_ddot_after_convergence_m_per_s2"] = (
            rms(t, np.asarray(e_ddot, dtype=float), after) if math.isfinite(after) else math.nan)
    if tau_s is not None:
        out["tau_s"] = tau_s
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}
