"""What a campaign worker does with one run: the compiled closed loop, metrics in the loop.

:func:`run_config` builds the simulator settings from a run's JSON configuration and runs
:func:`ehs_ros.simulator.simulate_metrics`: the compiled closed loop of ``simulate`` (the same
samples bit for bit) adds every sample to the running accumulator of
:class:`ehs_ros.metrics.RunningSummary` (the core's metrics, one implementation: the numbers
equal ``summarize`` on simulate()'s arrays bit for bit) plus the campaign's own outcomes: max
|u|, the number of samples at a stroke end, sup |e| after the steady-state deadline,
non-finite values. No series is kept, not even a piece: memory stays flat whatever the
duration, and the whole run stays inside compiled code. Everything here is deterministic: the same configuration
gives the same outcome bit for bit on any worker.
"""

from __future__ import annotations

import math
import time
from typing import Any
from collections.abc import Mapping, Sequence

from ..config import ConfigError
from ..simulator import simulate_metrics

CHUNK_SAMPLES = 1 << 20          # samples per kernel call (no buffer: metrics in the loop)
METRIC_NAMES = ("mean_abs_error_m", "rms_error_m", "max_abs_error_m", "convergence_time_s",
                "convergence_after_activation_s", "max_abs_error_after_convergence_m", "var_u",
                "u_total_variation_per_s", "rms_e_ddot_after_convergence_m_per_s2", "max_abs_error_steady_m",
                "max_abs_u_V", "end_stop_samples")


def core_fingerprint() -> str:
    """sha256 over the sources compiled into the closed loop (model, laws, controller,
    differentiator, numerics, simulator, metrics, law_loop: ehs_ros.kernel_cache.KERNEL_SOURCES,
    whose hash also guards numba's disk cache) and this runner."""
    from ..kernel_cache import KERNEL_SOURCES, hash_files, source_files
    return hash_files(source_files((*KERNEL_SOURCES, "campaign/runner.py")))


def run_config(config: Mapping[str, Any], chunk_samples: int = CHUNK_SAMPLES) -> dict[str, Any]:
    """The outcome of one run: the metrics (None where undefined) and ``error`` (None if it ran)."""
    from .spec import build_settings

    try:
        settings = build_settings(config)
    except ConfigError as exc:
        return {"error": str(exc)}
    summary = simulate_metrics(settings, window_start_s=config["window_start_s"], tolerance_m=config["tolerance_m"],
                               activation_s=config["activation_delay_s"],
                               steady_from_s=config["steady_state_from_s"], chunk_samples=chunk_samples)
    out = summary.result()
    extras = summary.extras()
    t_conv = out["convergence_time_s"]
    row = {k: out.get(k) for k in METRIC_NAMES if k in out}
    row["convergence_after_activation_s"] = None if t_conv is None else t_conv - config["activation_delay_s"]
    row["max_abs_error_steady_m"] = extras["max_abs_error_steady_m"]
    row["max_abs_u_V"] = finite_or_none(extras["max_abs_u_V"])
    row["end_stop_samples"] = extras["end_stop_samples"]
    row["error"] = None if extras["non_finite_samples"] == 0 else "non-finite state or output"
    return {k: row.get(k) for k in (*METRIC_NAMES, "error")}


def run_batch(items: Sequence[tuple[str, Mapping[str, Any]]]) -> list[tuple[str, dict[str, Any], dict[str, float]]]:
    """The task a worker runs: [(hash, config)] -> [(hash, outcome, {wall_s, cpu_s})]; the
    timings are the worker's (wall and process CPU time of the run), kept out of the outcome."""
    results = []
    for key, config in items:
        start = time.perf_counter()
        cpu = time.process_time()
        outcome = run_config(config)
        results.append((key, outcome, {"wall_s": time.perf_counter() - start, "cpu_s": time.process_time() - cpu}))
    return results


def warm_up(laws: Sequence[str]) -> float:
    """Load (or, on a cold disk cache, compile) once per process the closed loop with metrics,
    the one variant a campaign runs, for ``laws``; returns the seconds spent compiling."""
    from ..control import ControllerSettings
    from ..kernel_cache import watch_compiles
    from ..simulator import SimulationSettings
    with watch_compiles(announce=None) as compiles:
        for law in laws:
            simulate_metrics(SimulationSettings(ControllerSettings(law=law), duration_s=2e-3),
                             steady_from_s=0.0)
    return compiles.seconds


def compiled_loops() -> int:
    """How many specializations of the closed loop this process holds, compiled or loaded from
    numba's disk cache (one per law and variant: a task that compiled again would raise it)."""
    from ..law_loop import compiled_law_loops
    return compiled_law_loops()


def finite_or_none(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
