"""The metric set every study reports, for any sampled run (simulated or recorded).

:func:`series_metrics` is :func:`ehs_ros.metrics.summarize` (the core's metrics) plus what
the studies add: the signed mean error, the convergence time counted from activation and
at several tolerances. ``reproduce``, ``compare``, ``evaluate`` and
:meth:`ehs_ros.runs.RecordedRun.metrics` all call it, so a metric is computed one way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..metrics import DEFAULT_CONVERGENCE_TOLERANCE_M, convergence_time, summarize
from .report import finite_or_none

# Extra convergence tolerances reported in the JSON (the paper does not state its own).
CONVERGENCE_TOLERANCES_M = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)


def series_metrics(t: np.ndarray, e: np.ndarray, u: np.ndarray, e_ddot: np.ndarray | None, *,
                   window_start_s: float = 0.0, activation_s: float = 0.0,
                   tolerance_m: float = DEFAULT_CONVERGENCE_TOLERANCE_M,
                   tau_s: float | None = None) -> dict[str, Any]:
    """The reported metrics of one run from its samples t [s], e [m], u [V], ë [m/s²]
    (mean errors over t >= window_start_s, convergence counted from activation_s); JSON-ready."""
    t = np.asarray(t, dtype=float)
    e = np.asarray(e, dtype=float)
    m = summarize(t, e, u, e_ddot, window_start_s=window_start_s, tolerance_m=tolerance_m,
                  tau_s=tau_s, activation_s=activation_s)
    t_conv = m["convergence_time_s"]
    m["convergence_after_activation_s"] = None if t_conv is None else t_conv - activation_s
    m["activation_delay_s"] = activation_s
    window = e[t >= window_start_s]
    m["mean_error_m"] = float(np.mean(window)) if window.size else None    # signed: see docs/results.md
    m["convergence_time_by_tolerance_s"] = {
        f"{tol:.0e}": convergence_time(t, e, tol, activation_s) for tol in CONVERGENCE_TOLERANCES_M}
    return finite_or_none(m)


def _rate(tau_s: float | None) -> str:
    if not tau_s:
        return "its rate"
    hz = 1.0 / tau_s
    return f"{hz / 1e3:g} kHz" if hz >= 1e3 else f"{hz:g} Hz"


def why_no_value(metrics: Mapping[str, Any], law: str) -> list[str]:
    """One line for each reported metric of a run that has no value (printed "—"), saying why."""
    lines = []
    if metrics.get("convergence_time_s") is None and "convergence_time_s" in metrics:
        tolerance = metrics.get("convergence_tolerance_m")
        within = f"within {tolerance:g} m" if tolerance else "within the tolerance"
        lines.append(f"{law} never stays {within} at {_rate(metrics.get('tau_s'))} to the end of the run, so "
                     f"there is no convergence time (nor anything 'after convergence'); see --tolerance")
    return lines


def not_comparable_with_paper(metrics: Mapping[str, Any], scenario_duration_s: float,
                              reference_tau_s: float) -> str | None:
    """Why a run set beside the paper's numbers is not comparable with them (None: it is): its
    duration is not the scenario's, or its control period is not the reproduction's
    (``reference_tau_s``; the paper states no step, and the errors scale like τ³)."""
    reasons = []
    duration = metrics.get("duration_s")
    if duration is not None and not math.isclose(duration, scenario_duration_s, rel_tol=1e-9):
        reasons.append(f"it ran {duration:g} s, the paper's scenario {scenario_duration_s:g} s")
    tau = metrics.get("tau_s")
    if tau is not None and not math.isclose(tau, reference_tau_s, rel_tol=1e-9):
        reasons.append(f"τ = {tau:g} s, not the reproduction's {reference_tau_s:g} s (the errors scale like τ³)")
    return "; ".join(reasons) or None
